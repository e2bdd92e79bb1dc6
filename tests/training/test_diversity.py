"""The ground truth's own diversity: the vectorised ARI, the per-cell diversity (capped, weighted by impacts),
`usdfrac-train stats` and `calibrate` report it, and calibrate's default variant reproduces the dataset's."""
from __future__ import annotations

import numpy as np
import pytest

from usdfrac_training import dataset as D
from usdfrac_training.calibration import calibrate
from usdfrac_training.evaluate import ari, cell_diversity, diversity_by_k, pairwise_ari, set_diversity


def _labellings(count, n=40, k=4, seed=0):
    rng = np.random.default_rng(seed)
    out = rng.integers(0, k, size=(count, n))
    out[:, :k] = np.arange(k)  # every labelling has exactly k groups
    return out


def test_pairwise_ari_equals_ari_pair_by_pair():
    labs = np.r_[_labellings(9), _labellings(1, seed=5)[:, ::-1], np.zeros((1, 40), np.int64)]
    labs[-1, 20:] = 1
    expected = np.array([[ari(a, b) for b in labs] for a in labs])
    assert np.allclose(pairwise_ari(labs), expected, atol=1e-12)
    same = np.array([np.arange(6), np.arange(6)[::-1]])  # all-singleton partitions: equal, ARI 1 as `ari` says
    assert np.allclose(pairwise_ari(same), 1.0)


def test_cell_diversity_plain_weighted_and_capped():
    labs = _labellings(7)
    plain, weighted = cell_diversity(labs, np.ones(7))
    assert plain == pytest.approx(set_diversity(labs)) and weighted == pytest.approx(plain)
    # all the impacts on two labellings: the weighted diversity is theirs alone
    _, two = cell_diversity(labs, np.r_[5, 5, np.zeros(5)])
    assert two == pytest.approx(1 - ari(labs[0], labs[1]))
    assert np.isnan(cell_diversity(labs)[1])
    # more than `cap`: a deterministic subset of `cap` for the plain mean, the heaviest for the weighted one
    many = _labellings(12, seed=1)
    weights = np.r_[np.ones(9), 100, 100, 100]
    capped = cell_diversity(many, weights, cap=5, seed=3)
    assert capped == cell_diversity(many, weights, cap=5, seed=3)
    drawn = np.sort(np.random.default_rng(3).choice(12, 5, replace=False))
    assert capped[0] == pytest.approx(set_diversity(many[drawn]))
    heavy = many[[0, 1, 9, 10, 11]]  # the three heavy ones and the first two of the ties
    w = np.array([1, 1, 100, 100, 100.0])
    num = sum(w[i] * w[j] * ari(heavy[i], heavy[j]) for i in range(5) for j in range(i + 1, 5))
    den = sum(w[i] * w[j] for i in range(5) for j in range(i + 1, 5))
    assert capped[1] == pytest.approx(1 - num / den)


def test_diversity_by_k_picks_cells_like_the_harness():
    labs = np.r_[_labellings(3, k=2), _labellings(4, k=3, seed=2), _labellings(1, k=5, seed=3)]
    found = diversity_by_k(labs)
    assert sorted(found) == [2, 3]  # K = 5 has one labelling: no cell
    assert found[3][0] == pytest.approx(set_diversity(labs[3:7]))


def _expected(examples):
    """The stats' diversity recomputed the slow way: set_diversity and explicit weighted pair sums per cell."""
    plain, weighted = [], []
    for ex in examples:
        labs, w = ex.labels.labels.astype(np.int64), ex.labels.weight.astype(float)
        counts = labs.max(1) + 1
        for k in np.unique(counts):
            rows = np.flatnonzero(counts == k)
            if len(rows) < 2:
                continue
            assert len(rows) <= 50  # the tiny data stays under the cap: every labelling counts
            plain.append(set_diversity(labs[rows]))
            pairs = [(i, j) for a, i in enumerate(rows) for j in rows[a + 1:]]
            weighted.append(1 - sum(w[i] * w[j] * ari(labs[i], labs[j]) for i, j in pairs)
                            / sum(w[i] * w[j] for i, j in pairs))
    return len(plain), float(np.mean(plain)), float(np.mean(weighted))


def test_stats_report_the_ground_truth_diversity(tiny_dataset):
    examples = list(D.iter_dataset(tiny_dataset, min_labellings=0))
    cells, plain, weighted = _expected(examples)
    assert cells > 0 and 0 < plain < 1
    found = D.ground_truth_diversity(examples)
    assert found["overall"]["cells"] == cells
    assert found["overall"]["diversity"] == pytest.approx(plain)
    assert found["overall"]["weighted"] == pytest.approx(weighted)
    assert found["overall"]["weights"]  # impacts give some labellings more than once
    dumbbell = [e for e in examples if e.family == "dumbbell"]
    assert found["dumbbell"]["diversity"] == pytest.approx(_expected(dumbbell)[1])
    text = D.dataset_stats(tiny_dataset)
    line = next(l for l in text.splitlines() if l.startswith("overall"))
    assert line.split() == ["overall", str(cells), f"{plain:.3f}", f"{weighted:.3f}"]
    assert "at most 50 labellings per cell" in text


def test_calibrate_default_variant_reproduces_the_datasets_diversity(tiny_dataset):
    rows = calibrate(tiny_dataset, shapes=2, variants=["default", "max 400 fractures"])
    first = [e for e in D.iter_dataset(tiny_dataset, min_labellings=0) if e.meta["tessellation"] == 0]
    cells, plain, weighted = _expected(first)
    default = rows[0]
    assert default["cells"] == cells
    assert default["diversity"] == pytest.approx(plain) and default["weighted_diversity"] == pytest.approx(weighted)
    assert default["fractures_per_shape"] == pytest.approx(np.mean(
        [len(D.load_physics(p).fractures.labels) for p in sorted((tiny_dataset / "shapes").glob("*.npz"))]))
    assert rows[1]["fractures_per_shape"] >= default["fractures_per_shape"] and rows[1]["seconds"] > 0
