"""Clustering baselines and the paper's post-processing on real fractures."""
import numpy as np
import pytest
from manifold3d import Manifold
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from usdfrac.cluster import cluster_seeds, renumber, sample_labels, smooth_labels, split_disconnected
from usdfrac.fracture import fracture, sample_sites
from usdfrac.solid import Solid

from usd_helpers import manifold_arrays


@pytest.fixture(scope="module")
def bar():
    """A 4 x 1 x 1 bar cut into 24 pieces."""
    points, triangles = manifold_arrays(Manifold.cube([4, 1, 1]))
    solid = Solid(points, triangles)
    return fracture(solid, sample_sites(solid, 24, seed=1))


def groups_connected(labels, contacts):
    for g in np.unique(labels):
        members = np.flatnonzero(labels == g)
        keep = np.isin(contacts.pairs, members).all(axis=1)
        local = np.searchsorted(members, contacts.pairs[keep])
        n = len(members)
        graph = coo_matrix((np.ones(len(local)), (local[:, 0], local[:, 1])), shape=(n, n))
        if connected_components(graph, directed=False)[0] != 1:
            return False
    return True


@pytest.mark.parametrize("method", ["voronoi", "kmeans"])
def test_baselines_give_connected_groups_deterministically(bar, method):
    labels = cluster_seeds(bar, 4, method=method, seeds=[0, 1, 2])
    for seed, group in labels.items():
        assert len(group) == len(bar.pieces)
        assert groups_connected(group, bar.contacts)
        assert group[0] == 0 and set(group) == set(range(group.max() + 1))  # renumbered
    assert len({tuple(g) for g in labels.values()}) > 1  # seeds give different groupings
    again = cluster_seeds(bar, 4, method=method, seeds=[0, 1, 2])
    assert all(np.array_equal(labels[s], again[s]) for s in labels)


def test_kmeans_keeps_the_requested_count_on_a_connected_object(bar):
    for seed in range(5):
        (labels,) = cluster_seeds(bar, 4, method="kmeans", seeds=[seed]).values()
        assert labels.max() + 1 == 4


def test_kmeans_groups_are_spatially_compact(bar):
    """On a long bar, k-means groups are slabs along x: their x ranges barely overlap."""
    (labels,) = cluster_seeds(bar, 2, method="kmeans", seeds=[0]).values()
    x = np.array([p.centroid[0] for p in bar.pieces])
    ranges = sorted((x[labels == g].min(), x[labels == g].max()) for g in range(2))
    assert ranges[0][1] < ranges[1][0] + 0.5


def test_split_disconnected_splits_only_disconnected_groups(bar):
    x = np.array([p.centroid[0] for p in bar.pieces])
    ends = (x < 1) | (x > 3)  # the two ends of the bar, not touching each other
    labels = np.where(ends, 0, 1)
    split = split_disconnected(labels, bar.contacts)
    assert split.max() + 1 == 3
    assert len(set(split[x < 1])) == 1 and len(set(split[x > 3])) == 1
    assert set(split[x < 1]).isdisjoint(split[x > 3])
    middle = split_disconnected(np.zeros(len(x), dtype=int), bar.contacts)
    assert middle.max() == 0


def test_renumber_and_sampling():
    assert renumber(np.array([5, 5, 2, 9, 2])).tolist() == [0, 0, 1, 2, 1]
    probabilities = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.5, 0.5, 0.0]] * 200)
    draws = np.array([sample_labels(probabilities, seed=seed) for seed in range(400)])
    assert (draws[:, 0::3] == 0).all() and (draws[:, 1::3] == 2).all()
    assert 0.4 < (draws[:, 2::3] == 0).mean() < 0.6  # each piece's marginal is its row of P
    assert (draws[:, 2::3] == draws[:, 2:3]).all()  # alike pieces draw alike: one uniform per seed
    assert np.array_equal(draws[3], sample_labels(probabilities, seed=3))


def test_unknown_method_is_named(bar):
    with pytest.raises(ValueError, match="unknown clustering method 'magic'"):
        cluster_seeds(bar, 2, method="magic", seeds=[0])


def test_smoothing_removes_a_lone_piece_and_keeps_large_groups(bar):
    x = np.array([p.centroid[0] for p in bar.pieces])
    labels = (x > 2).astype(int)
    lone = int(np.argmin(np.abs(x - 1.0)))  # a piece deep inside group 0
    noisy = labels.copy()
    noisy[lone] = 1
    smoothed = smooth_labels(noisy, bar.contacts, passes=1)
    assert smoothed[lone] == 0
    assert np.array_equal(smooth_labels(labels, bar.contacts, passes=2), labels)  # a clean split stays


def test_neural_sampling_keeps_the_requested_count_near_k(bar):
    labels = cluster_seeds(bar, 3, method="neural", seeds=range(5))
    counts = [l.max() + 1 for l in labels.values()]
    assert max(counts) <= 2 * 3, counts  # independent draws without smoothing scatter to 3x K


def test_a_seed_never_leaves_the_object_whole_when_the_network_hesitates(bar):
    from usdfrac.cluster import neural_seeds

    # Every piece leans to slot 0; the half with x > 2 only a little. A shared uniform u < 0.6 puts every piece
    # in slot 0 (the object whole), so that draw is repeated from the seed's stream.
    x = np.array([p.centroid[0] for p in bar.pieces])
    p0 = np.where(x > 2, 0.6, 0.95)
    probabilities = np.stack([p0, 1 - p0], axis=1)
    labels = neural_seeds(probabilities, bar.contacts, range(30))
    assert all(l.max() >= 1 for l in labels.values())
    split = [l for l in labels.values() if np.array_equal(l, split_disconnected((x > 2).astype(int), bar.contacts))]
    assert len(split) >= 20  # most seeds cut where the network puts the two halves apart
    again = neural_seeds(probabilities, bar.contacts, [7, 3])
    assert np.array_equal(again[7], labels[7]) and np.array_equal(again[3], labels[3])  # per seed, not per call
