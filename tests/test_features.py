"""The neural clustering's per-piece inputs: invariances, the neck signal of the spectral features, edge cases."""
import numpy as np
import pytest
from manifold3d import Manifold

from usdfrac import features as F
from usdfrac.fracture import fracture, sample_sites
from usdfrac.solid import Solid

from usd_helpers import manifold_arrays


def delaunay_graph(points):
    """Contact-like graph of random points: Delaunay edges, areas falling with length."""
    from scipy.spatial import Delaunay

    edges = set()
    for simplex in Delaunay(points).simplices:
        for a in range(4):
            for b in range(a + 1, 4):
                edges.add(tuple(sorted((int(simplex[a]), int(simplex[b])))))
    pairs = np.array(sorted(edges), dtype=np.int64)
    area = 1.0 / (1.0 + np.linalg.norm(points[pairs[:, 0]] - points[pairs[:, 1]], axis=1))
    return pairs, area


def random_inputs(n=120, seed=0):
    rng = np.random.default_rng(seed)
    centroids = rng.random((n, 3)) * [2.0, 1.0, 0.7]
    pairs, area = delaunay_graph(centroids)
    volume = rng.uniform(0.5, 1.5, n)
    return volume, 6 * volume, 2 * volume, pairs, area, centroids


def test_features_are_invariant_to_scale_rotation_and_translation():
    volume, surface, cut, pairs, area, centroids = random_inputs()
    q, _ = np.linalg.qr(np.random.default_rng(1).standard_normal((3, 3)))
    s = 7.5
    base = F.piece_features(volume, surface, cut, pairs, area, centroids)
    moved = F.piece_features(volume * s ** 3, surface * s ** 2, cut * s ** 2, pairs, area * s ** 2,
                             centroids @ q.T * s + [10.0, -3.0, 2.0])
    assert base.shape == (len(volume), len(F.FEATURE_NAMES))
    np.testing.assert_allclose(moved, base, atol=2e-4)


def test_features_follow_the_pieces_when_they_are_renumbered():
    volume, surface, cut, pairs, area, centroids = random_inputs()
    order = np.random.default_rng(2).permutation(len(volume))
    where = np.argsort(order)  # new index of each old piece
    renamed = np.sort(where[pairs], axis=1)
    shuffled = F.piece_features(volume[order], surface[order], cut[order], renamed, area, centroids[order])
    np.testing.assert_allclose(shuffled, F.piece_features(volume, surface, cut, pairs, area, centroids)[order],
                               atol=2e-4)


def test_the_first_spectral_feature_changes_sign_at_a_thin_neck():
    """Two blobs of pieces joined by one small contact: the field separates them."""
    rng = np.random.default_rng(3)
    left, right = rng.random((40, 3)), rng.random((40, 3)) + [3.0, 0.0, 0.0]
    centroids = np.vstack([left, right])
    pairs_l, area_l = delaunay_graph(left)
    pairs_r, area_r = delaunay_graph(right)
    neck = np.array([[int(np.argmax(left[:, 0])), 40 + int(np.argmin(right[:, 0]))]])
    pairs = np.vstack([pairs_l, pairs_r + 40, neck])
    area = np.r_[area_l, area_r, 0.01]
    first = F.spectral_features(np.ones(80), centroids, pairs, area)[:, 0]
    assert (np.sign(first[:40]) == -np.sign(first[40:])).all()
    assert (np.sign(first[:40]) == np.sign(first[0])).all()


def test_spectral_features_on_a_real_fracture_are_unit_rms_with_a_fixed_sign():
    points, triangles = manifold_arrays(Manifold.cube((3.0, 1.0, 1.0), True))
    solid = Solid(points, triangles)
    result = fracture(solid, sample_sites(solid, 48, seed=0))
    xyz, feats = F.features_from_fracture(result)
    spectral = feats[:, len(F.BASE_FEATURES):].astype(np.float64)
    volumes = np.array([p.volume for p in result.pieces])
    mass = volumes / volumes.mean()
    np.testing.assert_allclose((mass @ spectral ** 2) / mass.sum(), 1.0, rtol=0.05)  # clipping aside
    assert ((mass @ spectral ** 3) >= 0).all()
    # along a 3:1:1 bar the slowest field varies along the long axis
    assert abs(np.corrcoef(spectral[:, 0], xyz[:, 0])[0, 1]) > 0.9


@pytest.mark.parametrize("n", [1, 2, 3, 9])
def test_tiny_and_disconnected_graphs_give_finite_features(n):
    centroids = np.arange(3 * n, dtype=float).reshape(n, 3)
    pairs = np.array([[i, i + 1] for i in range(0, n - 1, 2)], dtype=np.int64).reshape(-1, 2)  # islands of 2
    feats = F.piece_features(np.ones(n), np.full(n, 6.0), np.full(n, 1.0), pairs, np.ones(len(pairs)), centroids)
    assert feats.shape == (n, len(F.FEATURE_NAMES)) and np.isfinite(feats).all()
    assert (feats[:, len(F.BASE_FEATURES) + max(n - 1, 0):] == 0).all()  # no eigenvectors beyond n - 1


def test_sparse_solver_agrees_with_the_dense_one(monkeypatch):
    volume, _, _, pairs, area, centroids = random_inputs(n=300, seed=4)
    dense = F.spectral_features(volume, centroids, pairs, area, count=4)
    monkeypatch.setattr(F, "_DENSE_UP_TO", 10)
    sparse = F.spectral_features(volume, centroids, pairs, area, count=4)
    np.testing.assert_allclose(sparse, dense, atol=1e-5)


def test_names_pick_the_columns_and_unknown_names_are_refused():
    volume, surface, cut, pairs, area, centroids = random_inputs(n=30)
    full = F.piece_features(volume, surface, cut, pairs, area, centroids)
    some = F.piece_features(volume, surface, cut, pairs, area, centroids, names=("spectral_2", "log_volume"))
    np.testing.assert_array_equal(some, full[:, [F.FEATURE_NAMES.index("spectral_2"), 0]])
    assert F.piece_features(volume, surface, cut, pairs, area, centroids, names=()).shape == (30, 0)
    with pytest.raises(ValueError, match="unknown piece features"):
        F.piece_features(volume, surface, cut, pairs, area, centroids, names=("curvature",))


def u_chain():
    """Pieces in a U: two arms 0.2 apart in space, 2.2 apart through the material."""
    arm = np.linspace(1.0, 0.0, 11)
    points = np.r_[np.c_[np.zeros(11), arm, np.zeros(11)], np.c_[[0.1], [-0.05], [0.0]],
                   np.c_[np.full(11, 0.2), arm[::-1], np.zeros(11)]]
    pairs = np.c_[np.arange(22), np.arange(1, 23)]
    return points, pairs


def u_pieces(points, pairs):
    from usdfrac.features import ObjectPieces

    return ObjectPieces(points, pairs, np.full(len(pairs), 0.01), np.full(len(points), 1e-3), np.full(len(points), 0.02))


def test_impact_features_measure_through_the_material_and_ignore_rotation():
    from usdfrac.features import IMPACT_FEATURES, impact_features

    points, pairs = u_chain()
    top_of_a = np.array([0.0, 1.02, 0.0])
    f = impact_features(u_pieces(points, pairs), top_of_a, 0.1, 0.03)
    assert f.shape == (23, len(IMPACT_FEATURES)) and f.dtype == np.float32
    near, graph_near, d, g = f[:, 0], f[:, 1], f[:, 2], f[:, 3]
    assert (g >= d - 1e-6).all()  # no path is shorter than the straight line
    assert d[-1] == pytest.approx(0.2, abs=1e-3) and g[-1] > 2.0 - 1e-6  # the other arm's top: near, yet far along
    assert near[0] > 0.9 and graph_near[-1] < 1e-6
    np.testing.assert_allclose(f[:, 4:6], np.log([[0.1 / 0.05, 0.03 / 0.05]] * 23), rtol=1e-6)
    load = f[:, 6]  # the diffused load falls along the U, and the other arm's top gets the least of it
    assert load[0] == pytest.approx(1.0) and (np.diff(load[:12]) < 0).all() and load.argmin() == 22
    np.testing.assert_allclose(f[:, 7], np.log(load + 1e-4), atol=1e-6)
    wider = impact_features(u_pieces(points, pairs), top_of_a, 0.1, 0.3)[:, 6]  # a longer step spreads it further
    assert wider[11] > load[11]
    rotation = np.linalg.qr(np.random.default_rng(3).standard_normal((3, 3)))[0]
    np.testing.assert_allclose(impact_features(u_pieces(points @ rotation.T, pairs), rotation @ top_of_a, 0.1, 0.03),
                               f, atol=1e-5)


def test_impacts_are_drawn_on_the_surface_from_the_ground_truths_ranges():
    from usdfrac.features import draw_impact, object_frame

    points, triangles = manifold_arrays(Manifold.cube((3.0, 1.0, 1.0), True))
    solid = Solid(points, triangles)
    result = fracture(solid, sample_sites(solid, 24, seed=0))
    triangles, pieces = object_frame(result)
    np.testing.assert_allclose(np.ptp(triangles.reshape(-1, 3), axis=0), [1.0, 1 / 3, 1 / 3])
    assert len(pieces.centroids) == len(result.pieces)
    np.testing.assert_allclose(np.ptp(pieces.centroids, axis=0).max(), 1.0, atol=0.3)
    # in the frame where the bar is 1 long: its volume and original surface
    assert pieces.volume.sum() == pytest.approx(1 / 9, rel=1e-6)
    assert pieces.exterior_area.sum() == pytest.approx(4 / 3 + 2 / 9, rel=1e-6)
    drawn = [draw_impact(np.random.default_rng(s), triangles) for s in range(50)]
    for point, radius, step in drawn:
        assert 0.02 <= radius <= 0.12 and step in (0.01, 0.03, 0.1, 0.3)
        # on the bar's surface: some coordinate at a face of its box
        assert np.isclose(point, 0.0, atol=1e-9).any() or np.isclose(point - [1, 1 / 3, 1 / 3], 0, atol=1e-9).any()
    assert len({tuple(np.round(p, 9)) for p, _, _ in drawn}) == 50
