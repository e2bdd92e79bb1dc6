"""Property: every fragment a fracture authors (a group's pieces merged, or a fine piece) is, as USD stores it
(float32 points), a closed, oriented 2-manifold with no degenerate faces, and the fragments' volumes sum to the
solid's; over random shapes, sizes, offsets from the origin, cell counts and groupings (hypothesis, derandomized)."""
import os
from datetime import timedelta

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from manifold3d import CrossSection, Manifold

from usdfrac.fracture import fracture, sample_sites
from usdfrac.solid import Solid, mesh_defects

from usd_helpers import manifold_arrays

SHAPES = {
    "sphere": lambda: Manifold.sphere(0.6, 48),
    "cube": lambda: Manifold.cube([1, 1, 1], center=True),
    "ring": lambda: Manifold.cylinder(0.3, 0.6, 0.6, 32) - Manifold.cylinder(0.3, 0.3, 0.3, 32),
    "turned": lambda: CrossSection([[(0, 0), (1.0, 0), (1.0, 0.15), (0.45, 0.4), (0.3, 1.2), (0.5, 1.4), (0, 1.6)]])
    .revolve(48),
    "stack": lambda: Manifold.cylinder(1, 1, 1, 32) + Manifold.cylinder(1, 0.5, 0.5, 32).translate([0, 0, 1]),
}


def connected_groups(contacts, count: int, groups: int, rng) -> np.ndarray:
    """(count,) labels of `groups` connected groups grown from random seeds along the contact graph."""
    label = np.full(count, -1)
    label[rng.choice(count, size=groups, replace=False)] = np.arange(groups)
    while (label < 0).any():
        pairs = contacts.pairs[rng.permutation(len(contacts.pairs))]
        for a, b in pairs:
            if (label[a] < 0) != (label[b] < 0):
                label[a if label[a] < 0 else b] = label[b if label[a] < 0 else a]
        if not len(pairs):
            break
    return label


@settings(max_examples=int(os.environ.get("USDFRAC_FRAGMENT_EXAMPLES", "30")), derandomize=True, database=None,
          deadline=timedelta(seconds=60), suppress_health_check=[HealthCheck.too_slow])
@given(shape=st.sampled_from(sorted(SHAPES)), scale=st.floats(-2, 3), offset=st.floats(0, 60),
       cells=st.integers(2, 40), seed=st.integers(0, 999), groups=st.integers(1, 6))
def test_every_fragment_is_a_closed_manifold_summing_to_the_solid(shape, scale, offset, cells, seed, groups):
    points, triangles = manifold_arrays(SHAPES[shape]())
    size = 10.0 ** scale
    solid = Solid((points + [offset, -offset / 2, offset / 3]) * size, triangles)
    result = fracture(solid, sample_sites(solid, cells, seed=seed))
    for piece in result.pieces:
        assert mesh_defects(piece.positions, piece.triangles) == []
    count = len(result.pieces)
    label = connected_groups(result.contacts, count, min(groups, count), np.random.default_rng(seed))
    assume(not (label < 0).any())  # pieces without contacts (islands of a cell) cannot join a group
    total = 0.0
    for g in range(label.max() + 1):
        members = np.flatnonzero(label == g)
        fragment = result.merge(members)
        expected = sum(result.pieces[i].volume for i in members)
        assert mesh_defects(fragment.positions, fragment.triangles, volume=expected) == [], (g, members)
        total += fragment.volume
    assert total == pytest.approx(solid.volume, rel=1e-6)


def test_mesh_defects_names_each_problem():
    points, triangles = manifold_arrays(Manifold.cube([1, 1, 1]))
    assert mesh_defects(points, triangles, volume=1.0) == []
    assert mesh_defects(points, triangles[:-1]) == ["3 open boundary edges"]
    assert mesh_defects(points, np.vstack([triangles, triangles[:1]])) == ["3 edges shared by more than two faces"]
    flipped = triangles.copy()
    flipped[0] = flipped[0, ::-1]
    assert mesh_defects(points, flipped) == ["3 edges whose two faces disagree on the winding"]
    assert mesh_defects(points, np.vstack([triangles, [[0, 0, 1]]]))[0] == "1 faces repeat a vertex"
    assert mesh_defects(points, triangles, volume=1.1) == ["encloses a volume of 1, not the 1.1 of its pieces"]
    # Two cubes sharing one corner: closed and manifold along every edge, pinched at the vertex.
    other = points + 1.0
    shared = np.flatnonzero((points == 1.0).all(axis=1))[0]
    corner = np.flatnonzero((other == 1.0).all(axis=1))[0]
    index = np.arange(len(other)) + len(points)
    index[corner] = shared
    pinched = mesh_defects(np.vstack([points, other]), np.vstack([triangles, index[triangles]]))
    assert pinched == ["1 vertices where separate fans of faces meet (pinched)"]
    # A sliver that float32 points flatten: a vertex 1e-9 off the edge of a face, far from the origin.
    far = np.array([[1000.0, 0, 0], [1000.0, 1.0, 0], [1000.0 + 1e-9, 0.5, 0], [999.5, 0.5, 1.0]])
    tetra = np.array([[0, 2, 1], [0, 1, 3], [1, 2, 3], [2, 0, 3]])
    assert mesh_defects(far, tetra) == ["1 faces have zero area in float32"]
