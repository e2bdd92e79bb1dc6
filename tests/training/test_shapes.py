"""The shape families of issue 11 (shelf, frame, bowl, vase, bucket, lamp, cup, stand): closed, connected, deterministic solids
in the unit-cube frame whose coarse tet mesh stays in one piece; and dataset v1's default keeps the original ten."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from usdfrac_training import tetmesh
from usdfrac_training.dataset import FAMILIES_INDEX, GeneratorConfig, plan
from usdfrac_training.shapes import FAMILIES, V1_FAMILIES, make_shape

from usdfrac.solid import mesh_defects

NEW = ("shelf", "frame", "bowl", "vase", "bucket", "lamp", "cup", "stand")
SEEDS = (0, 1, 2, 3)
# The stand's legs and the cup's handle are about one voxel thick at 1,200 tets: their data is made with
# gen-data --target-tets 2400.
TARGET_TETS = {"cup": 2400, "stand": 2400}


def test_the_new_families_come_after_the_ten_of_dataset_v1():
    assert tuple(FAMILIES) == V1_FAMILIES + NEW  # append-only: seeds use this order (FAMILIES_INDEX)
    assert V1_FAMILIES == ("hourglass", "dumbbell", "table", "chair", "mug", "wineglass", "bottle", "ring",
                           "creature", "tree")
    assert [FAMILIES_INDEX[f] for f in V1_FAMILIES] == list(range(10))


def test_the_default_configuration_is_still_dataset_v1s():
    config = GeneratorConfig()
    assert config.families == V1_FAMILIES
    assert config.to_json()["families"] == list(V1_FAMILIES)  # the manifest, so v1 folders still resume
    assert [plan(i, config).shape_id for i in (0, 9, 10)] == ["hourglass_000", "tree_000", "hourglass_001"]


@pytest.mark.parametrize("family", NEW)
def test_new_family_builds_one_closed_solid_in_the_unit_cube_frame(family):
    for seed in SEEDS:
        shape = make_shape(family, seed)
        solid = shape.solid
        assert mesh_defects(solid.positions, solid.triangles) == [], (family, seed)
        assert len(solid.manifold.decompose()) == 1, (family, seed)  # one connected solid after the union
        assert solid.volume > 0.01, (family, seed)
        lo, hi = solid.bounds
        np.testing.assert_allclose((hi - lo).max(), 1.0)
        np.testing.assert_allclose((lo + hi) / 2, 0.0, atol=1e-12)
        assert shape.landmarks and all(np.all(np.abs(p) <= 0.5 + 1e-9) for p in shape.landmarks.values())


@pytest.mark.parametrize("family", NEW)
def test_new_family_is_deterministic_per_seed_and_varies_between_seeds(family):
    a, b, c = make_shape(family, 5), make_shape(family, 5), make_shape(family, 6)
    np.testing.assert_array_equal(a.solid.positions, b.solid.positions)
    assert a.params == b.params
    assert a.params != c.params
    assert a.solid.positions.shape != c.solid.positions.shape or not np.array_equal(a.solid.positions,
                                                                                   c.solid.positions)


@pytest.mark.parametrize("family", NEW)
def test_new_family_tetrahedralises_into_one_connected_mesh(family, monkeypatch):
    """The voxel tets inside the solid form one face-connected mesh (at most a few stray tets dropped), so no thin
    part is lost to the coarse grid, and the kept tets fill the solid."""
    found = []

    def spy(graph, **kwargs):
        count, labels = connected_components(graph, **kwargs)
        found.append(np.bincount(labels))
        return count, labels

    monkeypatch.setattr(tetmesh, "connected_components", spy)
    for seed in SEEDS:
        found.clear()
        shape = make_shape(family, seed)
        target = TARGET_TETS.get(family, 1200)
        mesh = tetmesh.tetrahedralise(shape.solid, target_tets=target)
        sizes = found[0]
        assert sizes.max() >= 0.97 * sizes.sum(), (family, seed, sizes)
        assert 0.75 * target <= len(mesh.tets) <= 1.25 * target, (family, seed)
        assert 0.75 <= mesh.volume.sum() / shape.solid.volume <= 1.25, (family, seed)
        n, pairs = len(mesh.tets), mesh.pairs  # and the kept mesh is one component
        graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
        assert connected_components(graph, directed=False)[0] == 1
