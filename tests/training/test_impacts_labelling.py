"""Impacts give connected fragments that tile the shape; piece labels do not depend on piece order."""
from __future__ import annotations

import numpy as np
import pytest

from usdfrac_training.impacts import canonical
from usdfrac_training.labelling import PieceCloud, label_pieces, split_disconnected, tessellate


def _components_per_label(labels, pairs):
    return len(np.unique(split_disconnected(labels, pairs))) == labels.max() + 1


def test_impacts_give_connected_fragments_whose_union_is_the_shape(dumbbell_mesh, dumbbell_fractures):
    m, fr = dumbbell_mesh, dumbbell_fractures
    assert len(fr.labels) >= 10
    assert (fr.source < 0).any() and (fr.source > 0).any()  # impacts and the modes themselves
    assert fr.labels.shape[1] == len(m.tets)  # every tet belongs to exactly one fragment
    counts = fr.fragment_counts
    assert counts.min() >= 2 and counts.max() <= 20
    for lab in fr.labels.astype(np.int64):
        assert _components_per_label(lab, m.pairs)
        np.testing.assert_allclose(np.bincount(lab, m.volume).sum(), m.volume.sum())
        assert np.bincount(lab, m.volume).min() >= m.volume.sum() / 50 / (lab.max() + 1)  # the volume rule
    keys = {canonical(lab).tobytes() for lab in fr.labels.astype(np.int64)}
    assert len(keys) == len(fr.labels)  # distinct up to relabelling
    assert fr.multiplicity.min() >= 1


def test_impacts_are_deterministic(dumbbell_mesh, dumbbell_modes, dumbbell_atoms, dumbbell_fractures):
    from usdfrac_training.impacts import ImpactConfig, simulate

    again = simulate(dumbbell_mesh, dumbbell_modes.values, dumbbell_atoms, seed=0,
                     config=ImpactConfig(impacts=300, max_fractures=60))
    np.testing.assert_array_equal(again.labels, dumbbell_fractures.labels)


@pytest.fixture(scope="module")
def cloud(dumbbell):
    return tessellate(dumbbell.solid, 40, seed=1)


def test_labels_are_invariant_to_piece_order(dumbbell_mesh, dumbbell_fractures, cloud):
    base = label_pieces(dumbbell_mesh, dumbbell_fractures.labels, cloud)
    assert len(base.labels) >= 3
    n = len(cloud.volume)
    perm = np.random.default_rng(0).permutation(n)  # new piece i is old piece perm[i]
    inverse = np.argsort(perm)
    pairs = np.sort(inverse[cloud.pairs], axis=1)
    order = np.lexsort(pairs.T[::-1])
    shuffled = PieceCloud(cloud.centroid[perm], cloud.volume[perm], cloud.surface_area[perm], cloud.cut_area[perm],
                          pairs[order], cloud.contact_area[order])
    moved = label_pieces(dumbbell_mesh, dumbbell_fractures.labels, shuffled)
    back = {canonical(lab[inverse].astype(np.int64)).tobytes() for lab in moved.labels}
    assert back == {lab.astype(np.int64).tobytes() for lab in base.labels}
    assert sorted(moved.weight) == sorted(base.weight)


def test_piece_labellings_are_connected_distinct_and_in_range(dumbbell_mesh, dumbbell_fractures, cloud):
    labels = label_pieces(dumbbell_mesh, dumbbell_fractures.labels, cloud, weights=dumbbell_fractures.multiplicity)
    assert labels.group_counts.min() >= 2 and labels.group_counts.max() <= 20
    assert len({lab.tobytes() for lab in labels.labels}) == len(labels.labels)
    for lab in labels.labels.astype(np.int64):
        assert _components_per_label(lab, cloud.pairs)
    assert labels.weight.sum() <= dumbbell_fractures.multiplicity.sum()


def test_the_runtime_impacts_simulate_with_the_ground_truths_knobs():
    # usdfrac's `impacts` clustering claims to run the ground truth's simulation on the pieces
    import dataclasses

    from usdfrac.modes import ImpactKnobs
    from usdfrac_training.impacts import ImpactConfig

    truth = dataclasses.asdict(ImpactConfig())
    assert dataclasses.asdict(ImpactKnobs()) == {name: truth[name] for name in dataclasses.asdict(ImpactKnobs())}
