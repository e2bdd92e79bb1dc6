"""Voronoi fracture: valid pieces, conserved volume and area, the contact graph, attributes, merging, determinism."""
from __future__ import annotations

import numpy as np
import pytest
from manifold3d import Error, Manifold

from usdfrac.fracture import fracture, piece_to_manifold, sample_sites
from usdfrac.solid import Solid


def planar_uv(points: np.ndarray) -> np.ndarray:
    """A linear UV map, so interpolation along cut edges reproduces it exactly."""
    return np.stack([points[..., 0] + 0.5 * points[..., 1], points[..., 2] - 0.25 * points[..., 1]], axis=-1)


def solid_of(manifold: Manifold) -> Solid:
    """A solid with the planar UVs and flat normals per corner."""
    mesh = manifold.to_mesh64()
    positions = np.asarray(mesh.vert_properties)[:, :3].copy()
    triangles = np.asarray(mesh.tri_verts, dtype=np.int64).copy()
    corners = positions[triangles]
    return Solid(positions, triangles, planar_uv(corners), np.repeat(unit_normals(corners)[:, None], 3, axis=1))


def unit_normals(corners: np.ndarray) -> np.ndarray:
    n = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def areas(corners: np.ndarray) -> np.ndarray:
    return 0.5 * np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)


def face_areas(piece, interior: bool) -> float:
    mask = piece.interior if interior else ~piece.interior
    return float(areas(piece.positions[piece.triangles[mask]]).sum())


def box(lo, hi) -> Manifold:
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    return Manifold.cube(tuple(hi - lo)).translate(tuple(lo))


@pytest.fixture(scope="module")
def sphere():
    return solid_of(Manifold.sphere(1.0, 40))


@pytest.fixture(scope="module")
def sphere_fracture(sphere):
    return fracture(sphere, sample_sites(sphere, 40, seed=3))


@pytest.fixture(scope="module")
def u_shape():
    """A U: two arms (x in [0, 1] and [2, 3]) on a base (z < 1); a site between the arm tips sees both arms."""
    solid = solid_of(box([0, 0, 0], [3, 1, 3]) - box([1, -1, 1], [2, 2, 4]))
    return solid, fracture(solid, np.array([[1.5, 0.5, 2.5], [1.5, 0.5, 0.2]]))


def assert_valid(piece):
    manifold = piece_to_manifold(piece)
    assert manifold.status() == Error.NoError
    assert manifold.genus() == 0
    assert manifold.volume() == pytest.approx(piece.volume, rel=1e-9)
    assert len(piece.interior) == len(piece.triangles)


def test_cube_split_by_two_sites_has_one_contact_of_its_cross_section():
    cube = solid_of(Manifold.cube((1.0, 2.0, 3.0)))
    result = fracture(cube, np.array([[0.2, 1.0, 1.5], [0.8, 1.0, 1.5]]))

    assert [p.cell for p in result.pieces] == [0, 1]
    assert [p.volume for p in result.pieces] == pytest.approx([3.0, 3.0], rel=1e-12)
    np.testing.assert_allclose(result.pieces[0].centroid, [0.25, 1.0, 1.5], atol=1e-12)
    np.testing.assert_array_equal(result.contacts.pairs, [[0, 1]])
    np.testing.assert_allclose(result.contacts.area, [6.0], rtol=1e-12)
    np.testing.assert_allclose(result.contacts.centroid, [[0.5, 1.0, 1.5]], atol=1e-12)
    np.testing.assert_allclose(result.contacts.normal, [[1.0, 0.0, 0.0]], atol=1e-12)
    for piece in result.pieces:
        assert face_areas(piece, interior=True) == pytest.approx(6.0, rel=1e-12)


def test_pieces_are_valid_and_conserve_volume_and_surface(sphere, sphere_fracture):
    pieces = sphere_fracture.pieces
    assert len(pieces) == 40
    assert sorted(p.cell for p in pieces) == list(range(40))
    for piece in pieces:
        assert_valid(piece)
    assert sum(p.volume for p in pieces) == pytest.approx(sphere.volume, rel=1e-9)
    surface = areas(sphere.positions[sphere.triangles]).sum()
    assert sum(face_areas(p, interior=False) for p in pieces) == pytest.approx(surface, rel=1e-9)
    # Every cut face of a piece inside the sphere touches another piece: cut area = twice the contact area.
    assert sum(face_areas(p, interior=True) for p in pieces) == pytest.approx(
        2 * sphere_fracture.contacts.area.sum(), rel=1e-9)


def test_contact_graph_is_consistent_with_the_cells(sphere_fracture):
    contacts, pieces, sites = sphere_fracture.contacts, sphere_fracture.pieces, sphere_fracture.sites
    pairs = contacts.pairs
    assert (pairs[:, 0] < pairs[:, 1]).all()
    assert len(np.unique(pairs, axis=0)) == len(pairs)
    np.testing.assert_array_equal(pairs, pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))])
    assert (contacts.area > 0).all()
    a = sites[[pieces[i].cell for i in pairs[:, 0]]]
    b = sites[[pieces[j].cell for j in pairs[:, 1]]]
    expected = (b - a) / np.linalg.norm(b - a, axis=1, keepdims=True)
    np.testing.assert_allclose(contacts.normal, expected, atol=1e-12)
    # The shared face lies on the bisector plane of the two sites.
    np.testing.assert_allclose(np.einsum("ij,ij->i", contacts.centroid - (a + b) / 2, expected), 0, atol=1e-9)
    # Each piece's cut area is the sum of its contacts' areas.
    per_piece = np.bincount(pairs.ravel(), np.repeat(contacts.area, 2), minlength=len(pieces))
    np.testing.assert_allclose(per_piece, [face_areas(p, interior=True) for p in pieces], rtol=1e-9)


def test_voronoi_neighbours_across_a_gap_are_not_contacts():
    # Two boxes joined by a thin bar along the bottom; sites high in each box and one in the bar.
    dumbbell = solid_of(box([0, 0, 0], [1, 1, 1]) + box([2, 0, 0], [3, 1, 1]) + box([0.5, 0, 0], [2.5, 1, 0.1]))
    sites = np.array([[0.5, 0.5, 0.8], [2.5, 0.5, 0.8], [1.5, 0.5, 0.05]])
    # Above the gap, (1.5, 0.5, 1.1) is nearer to the two box sites than to the bar's: their cells share a face.
    distance = np.linalg.norm(sites - [1.5, 0.5, 1.1], axis=1)
    assert distance[0] == pytest.approx(distance[1]) and distance[0] < distance[2]

    result = fracture(dumbbell, sites)

    assert [p.cell for p in result.pieces] == [0, 1, 2]
    np.testing.assert_array_equal(result.contacts.pairs, [[0, 2], [1, 2]])
    # All cut faces of the box pieces face the bar piece.
    np.testing.assert_allclose(result.contacts.area, [face_areas(p, interior=True) for p in result.pieces[:2]],
                               rtol=1e-9)


def test_a_cell_cut_into_two_islands_gives_two_pieces(u_shape):
    solid, result = u_shape
    cells = [p.cell for p in result.pieces]
    assert cells == [0, 0, 1]
    left, right, base = result.pieces
    assert left.centroid[0] < 1 < 2 < right.centroid[0]
    for piece in result.pieces:
        assert_valid(piece)
    # The bisector is z = 1.35: each arm tip is 1 x 1 x 1.65.
    assert [left.volume, right.volume] == pytest.approx([1.65, 1.65], rel=1e-12)
    assert sum(p.volume for p in result.pieces) == pytest.approx(solid.volume, rel=1e-12)
    np.testing.assert_array_equal(result.contacts.pairs, [[0, 2], [1, 2]])
    np.testing.assert_allclose(result.contacts.area, [1.0, 1.0], rtol=1e-12)
    np.testing.assert_allclose(result.contacts.centroid, [[0.5, 0.5, 1.35], [2.5, 0.5, 1.35]], atol=1e-12)


def test_grid_sites_touching_at_edges_and_vertices_stay_apart():
    # A 2 x 2 x 2 grid: all eight cells meet at the centre, so a colouring that ignored vertex contacts would fuse
    # pieces; only the 12 face-sharing pairs are contacts.
    cube = solid_of(Manifold.cube((2.0, 2.0, 2.0)))
    grid = np.stack(np.meshgrid([0.5, 1.5], [0.5, 1.5], [0.5, 1.5], indexing="ij"), axis=-1).reshape(-1, 3)
    result = fracture(cube, grid)

    assert len(result.pieces) == 8
    for piece in result.pieces:
        assert_valid(piece)
        assert piece.volume == pytest.approx(1.0, rel=1e-12)
    assert len(result.contacts.pairs) == 12
    np.testing.assert_allclose(result.contacts.area, 1.0, rtol=1e-12)
    # An L of three cubes around the centre, where all eight cells meet: 2 + 1 + 2 cut faces to the others remain.
    merged = result.merge([0, 4, 6])
    assert_valid_merge(merged, [result.pieces[i] for i in (0, 4, 6)])
    assert face_areas(merged, interior=True) == pytest.approx(5.0, rel=1e-12)


def test_merge_welds_shared_faces_of_a_degenerate_lattice():
    # A 4 x 4 x 4 lattice: cells meet eight at a vertex, where the two sides of a cut can differ by rounding.
    cube = solid_of(Manifold.cube((1.0, 1.0, 1.0)))
    axis = np.linspace(0.125, 0.875, 4)
    result = fracture(cube, np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), axis=-1).reshape(-1, 3))
    half = [i for i, p in enumerate(result.pieces) if p.centroid[0] < 0.5]
    merged = result.merge(half)
    assert_valid_merge(merged, [result.pieces[i] for i in half])
    assert merged.volume == pytest.approx(0.5, rel=1e-12)
    assert face_areas(merged, interior=True) == pytest.approx(1.0, rel=1e-12)


def test_one_site_keeps_disjoint_components_as_separate_pieces():
    two_boxes = solid_of(box([0, 0, 0], [1, 1, 1]) + box([2, 0, 0], [3, 1, 1]))
    result = fracture(two_boxes, np.array([[0.5, 0.5, 0.5]]))
    assert [p.cell for p in result.pieces] == [0, 0]
    assert [p.interior.any() for p in result.pieces] == [False, False]
    assert len(result.contacts.pairs) == 0


def test_uvs_and_normals_are_carried_and_generated(sphere, sphere_fracture):
    assert any(p.interior.all() for p in sphere_fracture.pieces)  # a piece with no exterior faces is fine too
    for piece in sphere_fracture.pieces:
        corners = piece.positions[piece.triangles]
        outside, inside = ~piece.interior, piece.interior
        np.testing.assert_allclose(piece.corner_uvs[outside], planar_uv(corners[outside]), atol=1e-12)
        # Flat source normals: an exterior triangle keeps the normal of the sphere facet it was cut from.
        facing = np.einsum("tcj,tj->tc", piece.corner_normals[outside], unit_normals(corners[outside]))
        assert (facing > 1 - 1e-9).all()
        # Interior faces: the flat outward plane normal, and an isometric projection scaled by 1 / size.
        facing = np.einsum("tcj,tj->tc", piece.corner_normals[inside], unit_normals(corners[inside]))
        np.testing.assert_allclose(facing, 1.0, atol=1e-9)
        uv_edges = np.linalg.norm(piece.corner_uvs[inside] - np.roll(piece.corner_uvs[inside], 1, axis=1), axis=2)
        edges = np.linalg.norm(corners[inside] - np.roll(corners[inside], 1, axis=1), axis=2)
        np.testing.assert_allclose(uv_edges * sphere.size, edges, atol=1e-9)


def test_attributes_are_none_when_the_solid_has_none(sphere):
    bare = Solid(sphere.positions, sphere.triangles)
    piece = fracture(bare, np.array([[0.1, 0.0, 0.0], [-0.1, 0.0, 0.0]])).pieces[0]
    assert piece.corner_uvs is None and piece.corner_normals is None


def test_same_sites_give_byte_identical_pieces(sphere):
    first = fracture(sphere, sample_sites(sphere, 24, seed=11))
    second = fracture(sphere, sample_sites(sphere, 24, seed=11))
    assert len(first.pieces) == len(second.pieces)
    for a, b in zip(first.pieces, second.pieces):
        for name in ("positions", "triangles", "interior", "corner_uvs", "corner_normals", "centroid"):
            assert getattr(a, name).tobytes() == getattr(b, name).tobytes()
        assert (a.cell, a.volume) == (b.cell, b.volume)
    for name in ("pairs", "area", "centroid", "normal"):
        assert getattr(first.contacts, name).tobytes() == getattr(second.contacts, name).tobytes()


def test_a_solid_builds_its_manifold_once_and_pickles_without_it(sphere):
    import pickle

    solid = Solid(sphere.positions, sphere.triangles, sphere.corner_uvs, sphere.corner_normals)
    sites = sample_sites(solid, 12, seed=3)
    built = solid.manifold
    fracture(solid, sites)
    assert solid.manifold is built  # sampling and fracture shared one build
    copy = pickle.loads(pickle.dumps(solid))  # a worker process gets the arrays and builds its own
    assert "manifold" not in copy.__dict__ and copy.manifold is not built
    assert copy.manifold.volume() == pytest.approx(built.volume())
    assert [p.volume for p in fracture(copy, sites).pieces] == [p.volume for p in fracture(solid, sites).pieces]


def test_sample_sites_are_inside_spread_and_deterministic(sphere):
    sites = sample_sites(sphere, 300, seed=5)
    assert sites.shape == (300, 3) and sites.dtype == np.float64
    assert (np.linalg.norm(sites, axis=1) < 1.0).all()
    np.testing.assert_array_equal(sites, sample_sites(sphere, 300, seed=5))
    assert not np.array_equal(sites, sample_sites(sphere, 300, seed=6))
    # Near-duplicates are dropped: no two sites closer than min_spacing times the mean spacing.
    spread = sample_sites(sphere, 300, seed=5, min_spacing=0.5)
    gaps = np.linalg.norm(spread[:, None] - spread[None], axis=2) + np.eye(300) * 10
    assert gaps.min() >= 0.5 * (sphere.volume / 300) ** (1 / 3)
    # Uniform in volume: about 1/8 of the sites lie within half the radius.
    assert 0.06 < (np.linalg.norm(sites, axis=1) < 0.5).mean() < 0.2


def test_sample_sites_handles_a_thin_solid():
    plate = solid_of(Manifold.cube((1.0, 1.0, 0.01)).rotate((30, 40, 0)))
    sites = sample_sites(plate, 20, seed=0)
    assert (piece_to_manifold(plate).volume() > 0) and len(sites) == 20


@pytest.mark.parametrize("sites, message", [
    (np.empty((0, 3)), "c >= 1"),
    (np.zeros((4, 2)), "c >= 1"),
    (np.array([[0.0, 0.0, np.nan]]), "finite"),
    (np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 9.0]]), "outside"),
    (np.array([[0.1, 0.0, 0.0], [0.1, 0.0, 0.0]]), "coincide"),
])
def test_bad_sites_raise_value_error(sphere, sites, message):
    with pytest.raises(ValueError, match=message):
        fracture(sphere, sites)


def test_bad_padding_raises_value_error(sphere):
    with pytest.raises(ValueError, match="padding"):
        fracture(sphere, np.zeros((1, 3)), padding=0.0)


def test_merge_removes_shared_faces_and_keeps_the_cuts_to_other_pieces(sphere_fracture):
    pieces, contacts = sphere_fracture.pieces, sphere_fracture.contacts
    group = np.unique([0, *contacts.pairs[contacts.pairs[:, 0] == 0, 1]])
    assert len(group) >= 3
    merged = sphere_fracture.merge(group)

    assert_valid_merge(merged, [pieces[i] for i in group])
    leaving = np.isin(contacts.pairs, group).sum(axis=1) == 1
    assert face_areas(merged, interior=True) == pytest.approx(contacts.area[leaving].sum(), rel=1e-9)
    corners = merged.positions[merged.triangles[~merged.interior]]
    np.testing.assert_allclose(merged.corner_uvs[~merged.interior], planar_uv(corners), atol=1e-12)


def test_merge_of_part_of_a_cell_drops_its_other_islands(u_shape):
    solid, result = u_shape
    left, right, base = result.pieces
    merged = result.merge([0, 2])
    assert_valid_merge(merged, [left, base])
    assert merged.positions[:, 0].max() == pytest.approx(3.0)  # the base still spans the whole width
    assert (merged.positions[:, 2][merged.positions[:, 0] > 2] <= 1.35 + 1e-12).all()  # no right arm tip
    # Only the cut to the right arm tip remains interior.
    assert face_areas(merged, interior=True) == pytest.approx(1.0, rel=1e-12)


def test_merge_of_all_pieces_is_the_solid(sphere, sphere_fracture):
    merged = sphere_fracture.merge(range(len(sphere_fracture.pieces)))
    assert_valid_merge(merged, sphere_fracture.pieces)
    assert not merged.interior.any()
    assert merged.volume == pytest.approx(sphere.volume, rel=1e-9)


def test_merge_rejects_unconnected_or_missing_pieces(u_shape):
    _, result = u_shape
    assert result.merge([1]) is result.pieces[1]
    with pytest.raises(ValueError, match="unconnected"):
        result.merge([0, 1])
    with pytest.raises(ValueError, match="subset"):
        result.merge([])
    with pytest.raises(ValueError, match="subset"):
        result.merge([0, 7])


def assert_valid_merge(merged, parts):
    manifold = piece_to_manifold(merged)
    assert manifold.status() == Error.NoError
    assert len(manifold.decompose()) == 1
    assert merged.cell == -1
    assert merged.volume == pytest.approx(sum(p.volume for p in parts), rel=1e-9)
    assert face_areas(merged, interior=False) == pytest.approx(sum(face_areas(p, interior=False) for p in parts),
                                                              rel=1e-9)


def test_a_drone_of_many_shells_merges_whole_across_every_shared_face():
    """NVIDIA Newton's crazyflie (in its package, Apache-2.0): 39 shells, some touching. manifold3d leaves a sliver
    cut face of 1e-13 of its area on one side of a ridge only, which once paired with the piece across made every
    merge through it drop the sliver and fail as 'not manifold'; and a flat face along a crease of its frame could
    not be flipped. Each connected part of the contact graph now merges into a closed authorable mesh, of the
    volume of its pieces."""
    from pathlib import Path

    from pxr import Usd
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    from usdfrac.cache import SITE_SEED
    from usdfrac.discover import discover
    from usdfrac.extract import extract
    from usdfrac.solid import mesh_defects

    newton = pytest.importorskip("newton")
    stage = Usd.Stage.Open(str(Path(newton.__file__).parent / "examples/assets/crazyflie.usd"))
    stage.GetPrimAtPath("/root/body").ApplyAPI("UsdFracFractureAPI")  # in memory only
    (prim,), _ = discover(stage)
    solid, _ = extract(prim.meshes, prim=prim.path)
    result = fracture(solid, sample_sites(solid, prim.params.cell_count, seed=SITE_SEED))
    n = len(result.pieces)
    pairs = result.contacts.pairs
    parts, label = connected_components(coo_matrix((np.ones(len(pairs)), tuple(pairs.T)), shape=(n, n)),
                                        directed=False)
    assert parts == 1  # the shells are fused (the motors by pillars across their gaps) and cut across the seams
    for part in range(parts):
        members = np.flatnonzero(label == part)
        merged = result.merge(members)
        volume = sum(result.pieces[i].volume for i in members)
        assert mesh_defects(merged.positions, merged.triangles, volume=volume) == [], members
