"""Clustering baselines and the paper's post-processing on real fractures."""
import dataclasses

import numpy as np
import pytest
from manifold3d import Manifold
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from usdfrac.cluster import (cluster_seeds, connected_parts, renumber, sample_labels, smooth_labels,
                             split_disconnected)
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


def test_neural_sampling_gives_the_requested_count(bar):
    labels = cluster_seeds(bar, 3, method="neural", seeds=range(5))
    assert [l.max() + 1 for l in labels.values()] == [3] * 5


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



def test_each_seed_is_drawn_from_its_own_distribution_when_the_model_gives_one_per_seed(bar):
    from usdfrac.cluster import neural_groupings

    x = np.array([p.centroid[0] for p in bar.pieces])
    volumes = np.array([p.volume for p in bar.pieces])
    at = {cut: np.stack([x <= cut, x > cut], axis=1).astype(float) * 0.98 + 0.01 for cut in (1.0, 3.0)}
    per_seed = neural_groupings({0: at[1.0], 1: at[3.0]}, bar.contacts, volumes, [0, 1])
    for seed, cut in ((0, 1.0), (1, 3.0)):
        alone = neural_groupings(at[cut], bar.contacts, volumes, [seed])[seed]
        assert np.array_equal(per_seed[seed].labels, alone.labels)
    assert not np.array_equal(per_seed[0].labels, per_seed[1].labels)


# ------------------------------------------------------------------------------------------ the group-count contract

from types import SimpleNamespace  # noqa: E402

from hypothesis import given, settings, strategies as st  # noqa: E402

from usdfrac.cluster import (METHODS, VOLUME_MAX_MISSED, cluster_groupings, fitting_volume_impacts,  # noqa: E402
                             hold_group_count, random_merges, volume_cells, volume_impacts, volume_miss,
                             weakest_cut)

ALL_METHODS = ["neural", "physics", *METHODS]


@st.composite
def contact_graphs(draw):
    """A random contact graph: n pieces, random volumes and contact areas, raw labels, a K and a minimum size."""
    n = draw(st.integers(1, 24))
    possible = [(i, j) for i in range(n) for j in range(i + 1, n)]
    chosen = draw(st.lists(st.sampled_from(possible), unique=True, max_size=3 * n)) if possible else []
    pairs = np.array(sorted(chosen), dtype=np.int64).reshape(-1, 2)
    area = np.array(draw(st.lists(st.floats(0.01, 10.0), min_size=len(pairs), max_size=len(pairs))))
    volumes = np.array(draw(st.lists(st.floats(0.01, 10.0), min_size=n, max_size=n)))
    labels = np.array(draw(st.lists(st.integers(0, 5), min_size=n, max_size=n)))
    k = draw(st.integers(1, 8))
    min_fraction = draw(st.sampled_from([0.0, 0.0, 0.02, 0.1, 0.3]))
    return SimpleNamespace(pairs=pairs, area=area), volumes, labels, k, min_fraction * volumes.sum()


def components(labels, contacts):
    return split_disconnected(np.zeros(len(labels), dtype=np.int64), contacts).max() + 1


@settings(max_examples=150, deadline=None)
@given(contact_graphs())
def test_group_count_contract_on_random_graphs(graph):
    contacts, volumes, labels, k, min_volume = graph
    grouping = hold_group_count(labels, contacts, volumes, k, min_volume=min_volume)
    out = grouping.labels
    assert groups_connected(out, contacts)
    assert np.array_equal(out, renumber(out))
    parts = components(out, contacts)
    count = out.max() + 1
    assert count <= max(k, parts)  # merges always reach K unless separate parts forbid it
    if min_volume == 0 and parts <= k <= len(out):
        assert count == k  # nothing stands in the way: exactly K
    volume = np.bincount(out, weights=volumes)
    for g in np.flatnonzero(volume < min_volume):  # a group under the size touches no other group
        members = out == g
        assert not (members[contacts.pairs[:, 0]] != members[contacts.pairs[:, 1]]).any()
    assert (grouping.shortfall == "") == (count == k)
    again = hold_group_count(labels, contacts, volumes, k, min_volume=min_volume)
    assert np.array_equal(again.labels, out) and again.merged_groups == grouping.merged_groups


def test_the_contract_cuts_along_the_weakest_cut_and_counts_merges():
    # Two blocks of four pieces joined by one thin contact; the raw labels keep them whole plus a tiny group.
    pairs = np.array([[0, 1], [1, 2], [2, 3], [0, 3], [3, 4], [4, 5], [5, 6], [6, 7], [4, 7], [7, 8]])
    area = np.r_[np.ones(4), 0.05, np.ones(4), 1.0]
    contacts = SimpleNamespace(pairs=pairs, area=area)
    volumes = np.r_[np.ones(8), 0.01]
    grouping = hold_group_count(np.r_[np.zeros(8, int), 1], contacts, volumes, 2, min_volume=0.1)
    assert grouping.merged_groups == 1  # piece 8 joined the block it touches
    assert grouping.labels.tolist() == [0, 0, 0, 0, 1, 1, 1, 1, 1]  # cut at the thin contact
    assert grouping.shortfall == ""


def test_a_symmetric_prop_whose_sweeps_fall_apart_into_crumbs_is_still_cut():
    # A spine of 10 pieces with two leaves at each end (a bull's horns and legs), each leaf under the minimum size:
    # the eigenvectors order a pair of leaves first, whose sweep side is two crumbs that merge back. The contract
    # still reaches K through sweeps grown from the extremes, whose sides are connected (before: 1 of K = 3).
    spine = [[i, i + 1] for i in range(9)]
    pairs = np.array(spine + [[0, 10], [0, 11], [9, 12], [9, 13]])
    contacts = SimpleNamespace(pairs=pairs, area=np.r_[np.ones(9), np.full(4, 0.01)])
    volumes = np.r_[np.full(10, 0.1), np.full(4, 0.003)]
    members = np.arange(14)
    vectors = np.r_[np.linspace(-1, 1, 10), -1.1, -1.1, 1.1, 1.1][:, None]  # the leaves pair up at the ends
    side = weakest_cut(members, pairs, contacts.area, volumes, 0.005, vectors)
    assert side is not None and volumes[side].sum() >= 0.005 and groups_connected(side.astype(int), contacts)
    for k in (2, 3, 5):
        grouping = hold_group_count(np.zeros(14, int), contacts, volumes, k, min_volume=0.005)
        assert grouping.groups == k and grouping.shortfall == "" and groups_connected(grouping.labels, contacts)


def test_the_rest_of_a_cut_group_reuses_its_eigenvectors(monkeypatch):
    # A chain of 40 equal pieces in one group, K = 5 at a minimum size of 3 pieces: four cuts, but the rest of a
    # group just cut is cut next along its parent's eigenvectors, without an eigensolve of its own.
    import usdfrac.cluster as cluster

    solves = []
    solve = cluster.laplacian_vectors
    monkeypatch.setattr(cluster, "laplacian_vectors", lambda members, *a: solves.append(len(members)) or
                        solve(members, *a))
    n = 40
    chain = SimpleNamespace(pairs=np.c_[np.arange(n - 1), np.arange(1, n)], area=np.ones(n - 1))
    grouping = hold_group_count(np.zeros(n, int), chain, np.ones(n), 5, min_volume=3.0)
    assert grouping.groups == 5 and groups_connected(grouping.labels, chain)
    assert np.bincount(grouping.labels).min() >= 3
    assert solves[0] == n and len(solves) < grouping.groups - 1


def test_the_contract_says_why_when_k_cannot_be_met():
    chain = SimpleNamespace(pairs=np.array([[0, 1], [1, 2]]), area=np.ones(2))
    few = hold_group_count(np.zeros(3, int), chain, np.ones(3), 5)
    assert few.groups == 3 and "only 3 pieces" in few.shortfall
    big = hold_group_count(np.zeros(3, int), chain, np.ones(3), 2, min_volume=2.0)
    assert big.groups == 1 and "minimum fragment size" in big.shortfall
    apart = SimpleNamespace(pairs=np.array([[0, 1]]), area=np.ones(1))
    parts = hold_group_count(np.zeros(4, int), apart, np.ones(4), 2)
    assert parts.groups == 3 and "3 separate parts" in parts.shortfall


@pytest.fixture(scope="module")
def cube8():
    """The issue's case: a cube tagged 8 cells, 2 groups."""
    points, triangles = manifold_arrays(Manifold.cube([1, 1, 1]))
    solid = Solid(points, triangles)
    return fracture(solid, sample_sites(solid, 8, seed=0))


@pytest.mark.parametrize("method", ALL_METHODS)
def test_a_cube_at_two_groups_never_stays_whole(cube8, method):
    groupings = cluster_groupings(cube8, 2, method=method, seeds=range(40))
    assert [g.groups for g in groupings.values()] == [2] * 40
    assert all(groups_connected(g.labels, cube8.contacts) for g in groupings.values())


@pytest.mark.parametrize("method", ALL_METHODS)
def test_every_method_gives_exactly_k_and_respects_the_minimum_size(bar, method):
    volumes = np.array([p.volume for p in bar.pieces])
    for k, min_size in ((3, 0.005), (6, 0.05), (4, 0.1)):
        groupings = cluster_groupings(bar, k, method=method, seeds=range(8), min_fragment_size=min_size)
        for grouping in groupings.values():
            assert grouping.groups == k and grouping.shortfall == ""
            assert groups_connected(grouping.labels, bar.contacts)
            assert np.bincount(grouping.labels, weights=volumes).min() >= min_size * volumes.sum()


def test_small_groups_are_merged_and_counted(bar):
    volumes = np.array([p.volume for p in bar.pieces])
    merged = cluster_groupings(bar, 12, method="voronoi", seeds=range(6), min_fragment_size=0.06)
    assert sum(g.merged_groups for g in merged.values()) > 0  # 12 sites on 24 pieces leave groups of 1 piece
    for grouping in merged.values():
        assert np.bincount(grouping.labels, weights=volumes).min() >= 0.06 * volumes.sum()


def test_modes_is_deterministic_per_seed_and_varies_across_seeds(bar):
    first = cluster_groupings(bar, 4, method="modes", seeds=[0, 1, 2, 3])
    again = cluster_groupings(bar, 4, method="modes", seeds=[3, 1])
    assert np.array_equal(first[3].labels, again[3].labels) and np.array_equal(first[1].labels, again[1].labels)
    assert all(g.groups == 4 for g in first.values())
    assert len({g.labels.tobytes() for g in first.values()}) > 1


def test_random_merges_follow_contact_area():
    # A chain of 6 pieces; merges keep groups contiguous, and a pair with more area is merged more often.
    pairs = np.array([[i, i + 1] for i in range(5)])
    contacts = SimpleNamespace(pairs=pairs, area=np.array([1.0, 1.0, 20.0, 1.0, 1.0]))
    draws = [random_merges(np.arange(6), contacts, 3, rng=np.random.default_rng(s)) for s in range(200)]
    assert all(d.max() + 1 == 3 and (np.diff(d) >= 0).all() for d in draws)
    assert np.mean([d[2] == d[3] for d in draws]) > 0.8


@pytest.mark.parametrize("method, even, odd", [("hybrid", "neural", "impacts"),
                                               ("physics", "volume-impacts", "impacts")])
def test_a_mixture_takes_even_seeds_from_one_method_and_odd_ones_from_the_other(bar, method, even, odd):
    seeds = [0, 1, 2, 3, 5]
    mixed = cluster_groupings(bar, 4, method=method, seeds=seeds)
    evens = cluster_groupings(bar, 4, method=even, seeds=[0, 2])
    odds = cluster_groupings(bar, 4, method=odd, seeds=[1, 3, 5])
    assert list(mixed) == seeds
    for seed in seeds:
        expected = (evens if seed % 2 == 0 else odds)[seed]
        assert np.array_equal(mixed[seed].labels, expected.labels)
        assert mixed[seed].groups == 4 and groups_connected(mixed[seed].labels, bar.contacts)
    alone = cluster_groupings(bar, 4, method=method, seeds=[3])  # a seed's variant does not depend on the others
    assert np.array_equal(alone[3].labels, mixed[3].labels)


def test_connected_parts_number_the_components_as_scipy_does():
    rng = np.random.default_rng(0)
    for _ in range(300):
        n = int(rng.integers(1, 60))
        a, b = rng.integers(0, n, (2, int(rng.integers(0, 3 * n))))
        _, expected = connected_components(coo_matrix((np.ones(len(a)), (a, b)), shape=(n, n)), directed=False)
        assert np.array_equal(connected_parts(n, a, b), expected)
    path = np.arange(199)  # a long path, numbered backwards: the hooks must still reach its far end
    assert not connected_parts(200, 199 - path, 198 - path).any()


def test_impacts_are_deterministic_per_seed_and_vary_across_seeds(bar):
    first = cluster_groupings(bar, 3, method="impacts", seeds=[0, 1, 2, 3])
    again = cluster_groupings(bar, 3, method="impacts", seeds=[2, 0])
    assert np.array_equal(first[2].labels, again[2].labels) and np.array_equal(first[0].labels, again[0].labels)
    assert len({g.labels.tobytes() for g in first.values()}) > 1


def dumbbell_cut_on_bar(method):
    # A 1 x 1 x 1 block and a 2 x 1.5 x 1.5 one joined by a 0.3 x 0.3 bar, 1 long: the physics' cheapest crack
    # crosses the bar; K coarse Voronoi sites mostly cut a block.
    shape = Manifold.cube([1, 1, 1]) + Manifold.cube([1, 0.3, 0.3]).translate([1, 0.35, 0.35]) + \
        Manifold.cube([2, 1.5, 1.5]).translate([2, -0.25, -0.25])
    solid = Solid(*manifold_arrays(shape))
    fr = fracture(solid, sample_sites(solid, 48, seed=0))
    cuts = []
    for grouping in cluster_groupings(fr, 2, method=method, seeds=range(10)).values():
        assert grouping.groups == 2
        cut = grouping.labels[fr.contacts.pairs[:, 0]] != grouping.labels[fr.contacts.pairs[:, 1]]
        x = fr.contacts.centroid[cut, 0]
        cuts.append(bool(((x > 1) & (x < 2)).all()))
    return cuts


@pytest.mark.parametrize("method", ["impacts", "volume-impacts"])
def test_impacts_break_a_dumbbell_at_its_neck(method):
    assert all(dumbbell_cut_on_bar(method))
    assert sum(dumbbell_cut_on_bar("voronoi")) <= 5  # the check can tell


def test_volume_impacts_are_deterministic_per_seed_and_vary_across_seeds(bar):
    first = cluster_groupings(bar, 3, method="volume-impacts", seeds=range(6))
    again = cluster_groupings(bar, 3, method="volume-impacts", seeds=[4, 0])
    assert np.array_equal(first[4].labels, again[4].labels) and np.array_equal(first[0].labels, again[0].labels)
    assert len({g.labels.tobytes() for g in first.values()}) > 1


def test_volume_impacts_mesh_every_part_of_a_prop():
    # Two blocks apart: the cells fill both, and every piece takes the fragment of a cell of its own block.
    shape = Manifold.cube([1, 1, 1]) + Manifold.cube([1, 1, 1]).translate([2, 0, 0])
    solid = Solid(*manifold_arrays(shape))
    fr = fracture(solid, sample_sites(solid, 32, seed=0))
    simulation = volume_impacts(fr)
    centroids = np.array([p.centroid for p in fr.pieces])
    cell_x = simulation.mesh.centroid[simulation.mesh.locate(centroids), 0]
    assert ((cell_x > 1.5) == (centroids[:, 0] > 1.5)).all()
    for grouping in cluster_groupings(fr, 4, method="volume-impacts", seeds=range(4)).values():
        assert grouping.groups == 4 and groups_connected(grouping.labels, fr.contacts)
        assert not set(grouping.labels[centroids[:, 0] < 1.5]) & set(grouping.labels[centroids[:, 0] > 1.5])


def test_volume_impacts_fall_back_to_the_pieces_where_no_cell_fits():
    # A plate thinner than any sub-cube of a 1,000-cell grid: the pieces' impacts instead, still K groups.
    solid = Solid(*manifold_arrays(Manifold.cube([1, 1, 0.0005])))
    fr = fracture(solid, sample_sites(solid, 24, seed=0))
    assert volume_impacts(fr) is None
    cells = cluster_groupings(fr, 3, method="volume-impacts", seeds=[0, 1])
    pieces = cluster_groupings(fr, 3, method="impacts", seeds=[0, 1])
    assert all(np.array_equal(cells[s].labels, pieces[s].labels) and cells[s].groups == 3 for s in (0, 1))


def test_volume_impacts_give_way_to_the_pieces_where_the_cells_lose_a_thin_part(bar):
    # A block with a fin a third of a sub-cube thick: the cells lose the fin, where it would break.
    shape = Manifold.cube([1, 1, 1]) + Manifold.cube([2, 1, 0.015]).translate([1, 0, 0.5])
    solid = Solid(*manifold_arrays(shape))
    fr = fracture(solid, sample_sites(solid, 24, seed=0))
    assert volume_miss(volume_impacts(fr), fr) > VOLUME_MAX_MISSED >= volume_miss(volume_impacts(bar), bar)
    cells = cluster_groupings(fr, 2, method="volume-impacts", seeds=[0])
    assert np.array_equal(cells[0].labels, cluster_groupings(fr, 2, method="impacts", seeds=[0])[0].labels)
    assert "impacts" not in vars(volume_impacts(fr))  # the cells' linear programs were never solved
    assert "volume mesh misses" in cells[0].fallback and "impacts on the pieces" in cells[0].fallback
    mixed = cluster_groupings(fr, 2, method="physics", seeds=[0, 1])  # the even seed says so, the odd one is impacts
    assert mixed[0].fallback == cells[0].fallback and mixed[1].fallback == ""
    assert not any(g.fallback for g in cluster_groupings(bar, 2, method="physics", seeds=[0, 1]).values())


def test_a_finer_volume_mesh_is_tried_before_giving_way_to_the_pieces():
    # An open cup whose wall (0.1) the 384 cells of its 24 pieces lose in places: 1.5 x the cells keep it, and
    # the seeds come from them, with no fallback.
    cup = Manifold.cylinder(2, 1, 1, 48) - Manifold.cylinder(2, 0.9, 0.9, 48).translate([0, 0, 0.1])
    solid = Solid(*manifold_arrays(cup))
    fr = fracture(solid, sample_sites(solid, 24, seed=0))
    assert volume_miss(volume_impacts(fr, volume_cells(len(fr.pieces))), fr) > VOLUME_MAX_MISSED
    simulation, missed, cells = fitting_volume_impacts(fr)
    assert missed <= VOLUME_MAX_MISSED and cells == round(1.5 * volume_cells(len(fr.pieces)))
    assert simulation is volume_impacts(fr, cells)
    (grouping,) = cluster_groupings(fr, 3, method="volume-impacts", seeds=[0]).values()
    assert grouping.fallback == "" and grouping.groups == 3


def test_volume_impacts_need_the_fractured_solid(bar):
    with pytest.raises(ValueError, match="needs the solid"):
        cluster_groupings(dataclasses.replace(bar, solid=None), 3, method="volume-impacts", seeds=[0])


def test_a_solid_is_meshed_once_whatever_its_tessellation(bar):
    again = fracture(bar.solid, sample_sites(bar.solid, 24, seed=5))
    assert len(again.pieces) == len(bar.pieces) and volume_impacts(again) is volume_impacts(bar)
    fewer = fracture(bar.solid, sample_sites(bar.solid, 12, seed=5))  # 16 cells per piece below 63 pieces
    assert len(volume_impacts(fewer).mesh.volume) < len(volume_impacts(bar).mesh.volume)
    other = Solid(*manifold_arrays(Manifold.cube([3, 1, 1])))
    assert volume_impacts(fracture(other, sample_sites(other, 12, seed=5))) is not volume_impacts(bar)


def _grid_graph(shape=(6, 4, 3), seed=0):
    """Cells of a box grid with random volumes and shared-face areas (no symmetric ties between cuts)."""
    rng = np.random.default_rng(seed)
    index = np.arange(np.prod(shape)).reshape(shape)
    pairs = np.concatenate([np.stack([np.take(index, range(s - 1), axis=a).ravel(),
                                      np.take(index, range(1, s), axis=a).ravel()], 1)
                            for a, s in enumerate(shape)])
    centroid = np.stack(np.unravel_index(np.arange(index.size), shape), 1).astype(float)
    return rng.uniform(0.5, 1.5, index.size), pairs, rng.uniform(0.2, 1.0, len(pairs)), centroid


def _cold_optimum(volume, pairs, weight, basis, guess):
    """The LP of one mode solve from scratch, as usdfrac 0.6.3 solved it (scipy's HiGHS dual simplex)."""
    from scipy.optimize import linprog

    from usdfrac.modes import mode_lp

    objective, a_eq, b_eq, bounds = mode_lp(volume, pairs, weight, basis, guess)
    res = linprog(objective, A_eq=a_eq, b_eq=b_eq, bounds=bounds, method="highs-ds")
    assert res.status == 0
    return res.fun


def test_each_warm_started_mode_solve_reaches_the_cold_optimum():
    from usdfrac.modes import _ModeProgram

    volume, pairs, weight, centroid = _grid_graph()
    program = _ModeProgram(volume, pairs, weight)
    modes = [np.ones(len(volume))]
    program.add_mode(modes[0])
    rng = np.random.default_rng(1)
    for _ in range(5):  # later solves start from the earlier ones' basis, with rows added and replaced
        basis = np.array(modes)
        for _ in range(2):
            guess = rng.standard_normal(len(volume))
            guess -= basis.T @ ((basis @ (volume * guess)) / (basis ** 2 @ volume))
            u = program.solve(guess)
            energy = np.abs(u[pairs[:, 0]] - u[pairs[:, 1]]) @ weight
            np.testing.assert_allclose(energy, _cold_optimum(volume, pairs, weight, basis, guess), rtol=1e-9)
            np.testing.assert_allclose(basis @ (volume * u), 0.0, atol=1e-9 * volume.sum())
            np.testing.assert_allclose(guess @ (volume * u), volume.sum(), rtol=1e-9)
        modes.append(u)
        program.add_mode(u)


def test_modes_fall_back_to_interior_point_where_the_warm_solve_fails(monkeypatch):
    from usdfrac import modes

    volume, pairs, weight, centroid = _grid_graph(seed=2)
    expected = modes.fracture_modes(volume, pairs, weight, centroid, count=4)
    monkeypatch.setattr(modes._ModeProgram, "solve", lambda self, guess: None)
    fallen = modes.fracture_modes(volume, pairs, weight, centroid, count=4)
    assert fallen.failures == 0  # interior point solved every LP
    np.testing.assert_allclose(fallen.energy, expected.energy, rtol=1e-6)
