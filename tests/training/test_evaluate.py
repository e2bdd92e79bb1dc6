"""The evaluation harness: similarities, set-level scores, the baselines and the command line."""
from __future__ import annotations

import json

import numpy as np
from click.testing import CliRunner

from usdfrac_training import evaluate as E
from usdfrac_training.cli import main
from usdfrac_training.dataset import iter_dataset


def test_ari_and_f1_known_values_and_permutation_invariance():
    a, b = np.array([0, 0, 1, 1]), np.array([0, 0, 1, 2])
    np.testing.assert_allclose(E.ari(a, b), 4 / 7)  # sklearn's adjusted_rand_score gives 0.5714...
    np.testing.assert_allclose(E.pair_f1(b, a), 2 * 1 / (1 + 2))
    assert E.ari(a, 1 - a) == 1.0 and E.pair_f1(a, 1 - a) == 1.0
    rng = np.random.default_rng(0)
    x, y = rng.integers(5, size=500), rng.integers(5, size=500)
    assert abs(E.ari(x, y)) < 0.02


def test_dedup_is_up_to_relabelling():
    sets = E.dedup([np.array([0, 0, 1]), np.array([1, 1, 0]), np.array([0, 1, 1])])
    assert len(sets) == 2


def test_set_scores_and_the_oracle_never_matches_itself():
    truths = np.array([[0, 0, 1, 1, 1, 1], [0, 0, 0, 0, 1, 1], [0, 1, 1, 1, 1, 1]])
    perfect = E.set_scores(truths, truths)
    assert perfect["plausibility"] == 1.0 and perfect["coverage"] == 1.0
    oracle = E.set_scores(truths, truths, exclude=np.eye(3, dtype=bool))
    assert oracle["plausibility"] < 1.0 and oracle["coverage"] < 1.0
    same = E.set_scores(np.repeat(truths[:1], 4, axis=0), truths)
    assert same["diversity"] == 0.0 and same["plausibility"] == 1.0 and same["coverage"] < 1.0


def test_weighted_coverage_counts_each_truth_as_often_as_the_impacts_give_it():
    truths = np.array([[0, 0, 1, 1, 1, 1], [0, 0, 0, 0, 1, 1], [0, 1, 1, 1, 1, 1]])
    only_first = np.repeat(truths[:1], 3, axis=0)
    plain = E.set_scores(only_first, truths)
    assert "weighted_coverage" not in plain
    likely = E.set_scores(only_first, truths, weights=np.array([98, 1, 1]))["weighted_coverage"]
    rare = E.set_scores(only_first, truths, weights=np.array([1, 98, 1]))["weighted_coverage"]
    assert likely > plain["coverage"] > rare and likely > 0.98
    even = E.set_scores(only_first, truths, weights=np.ones(3))["weighted_coverage"]
    assert np.isclose(even, plain["coverage"])


def test_bootstrap_interval_resamples_shapes_and_pairs_methods():
    def cells(method, values):
        return [E.CellScore(method, f"s{i // 2}", "f", 2, 2, {"ari_coverage": v}) for i, v in enumerate(values)]

    a = cells("a", [0.5, 0.7, 0.4, 0.6, 0.8, 0.0])
    b = cells("b", [0.4, 0.6, 0.3, 0.5, 0.7, -0.1])
    mean, low, high = E.bootstrap_ci(a + b, "a", "ari_coverage")
    assert np.isclose(mean, 0.5) and low < 0.5 < high
    diff = E.bootstrap_ci(a + b, "a", "ari_coverage", baseline="b")
    assert np.allclose(diff, 0.1)  # the same 0.1 on every cell: no spread at all
    assert "| a − b |" not in E.ci_table(a + b) and "+0.100 [+0.100, +0.100]" in E.ci_table(a + b, baseline="b")


def test_every_method_scores_the_tiny_dataset(tiny_dataset):
    examples = list(iter_dataset(tiny_dataset))[:1]
    result = E.evaluate(examples, E.methods(), samples=3, ks_per_example=1)
    cells = result.cells
    assert result.weak_spots and "modes-graph" in result.weak_spots[0][1]  # dumbbells have a neck
    assert "| dumbbell |" in E.summarise_weak_spots(result.weak_spots)
    names = {c.method for c in cells}
    assert {"voronoi", "kmeans", "modes-graph", "modes", "random", "oracle", "ground truth"} <= names
    summary = E.summarise(cells)
    assert summary["overall"]["modes-graph"]["ari_diversity"] == 0.0  # deterministic
    assert all(summary["overall"][n]["exact_k"] == 1.0 for n in ("voronoi", "kmeans", "modes", "oracle"))
    assert 0.0 <= summary["overall"]["ground truth"].get("ari_weighted_coverage", 0.0) <= 1.0
    assert all("ground truth by impacts" in hits for _, hits in result.weak_spots)
    for name in names - {"ground truth"}:
        row = summary["overall"][name]
        assert -1.0 <= row["ari_plausibility"] <= 1.0 and 0.0 <= row["f1_coverage"] <= 1.0


def test_every_command_has_help():
    runner = CliRunner()
    names = main.list_commands(None)
    assert {"gen-data", "eval", "stats", "calibrate", "import-bb", "train", "export"} <= set(names)
    for name in names:
        result = runner.invoke(main, [name, "--help"])
        assert result.exit_code == 0 and main.get_command(None, name).help and len(result.output) > 50, name


def test_eval_and_stats_commands(tiny_dataset, tmp_path):
    runner = CliRunner()
    report, scores = tmp_path / "EVAL.md", tmp_path / "cells.json"
    result = runner.invoke(main, ["eval", "--data", str(tiny_dataset), "--split", "all", "--limit", "1",
                                  "--samples", "2", "--ks-per-example", "1", "--methods", "voronoi,oracle",
                                  "--report", str(report), "--json", str(scores)])
    assert result.exit_code == 0, result.output
    assert "| voronoi |" in report.read_text() and json.loads(scores.read_text())
    bad = runner.invoke(main, ["eval", "--data", str(tiny_dataset), "--methods", "nope"])
    assert bad.exit_code == 2 and "unknown method" in bad.output
    stats = runner.invoke(main, ["stats", "--data", str(tiny_dataset)])
    assert stats.exit_code == 0 and "4 examples" in stats.output


def test_calibrate_command_compares_variants(tiny_dataset):
    result = CliRunner().invoke(main, ["calibrate", "--data", str(tiny_dataset), "--shapes", "2"])
    assert result.exit_code == 0, result.output
    assert "| default |" in result.output and "plain field" in result.output


def test_eval_scores_a_candidate_model_running_it_once_per_cell(tiny_dataset, tmp_path, monkeypatch):
    import torch

    from usdfrac import model as M
    from usdfrac.features import FEATURE_NAMES

    torch.manual_seed(0)
    net = M.PointTransformerUNet(M.small_config(FEATURE_NAMES, k_max=8, widths=(16, 16, 32, 32)))
    weights = tmp_path / M.WEIGHTS_NAME
    sha = M.save_model(net, weights)
    (tmp_path / M.CARD_NAME).write_text(json.dumps({"sha256": sha, "config": net.config.to_dict()}))
    runner = CliRunner()
    result = runner.invoke(main, ["eval", "--data", str(tiny_dataset), "--split", "all", "--limit", "1",
                                  "--samples", "3", "--ks-per-example", "1", "--methods", "neural,voronoi",
                                  "--model", str(weights)])
    assert result.exit_code == 0, result.output
    assert "| neural |" in result.output

    calls = []
    real = M.group_probabilities
    monkeypatch.setattr(M, "group_probabilities", lambda *a, **k: calls.append(1) or real(*a, **k))
    example = next(iter(iter_dataset(tiny_dataset)))
    E.evaluate([example], {"neural": E.runtime_method("neural", model=M.load_model(weights))}, samples=4, ks_per_example=1)
    assert len(calls) == 1 + 1  # the cell's K, then K = 2 for the weak-spot check (a dumbbell has a neck)


def test_gen_data_passes_the_tet_count_to_the_generator(tmp_path, monkeypatch):
    from usdfrac_training import cli

    seen = []
    monkeypatch.setattr(cli, "generate", lambda out, shapes, *, config, **kw: seen.append(config) or 0)
    for extra, tets in (([], 1200), (["--target-tets", "2400"], 2400)):
        result = CliRunner().invoke(main, ["gen-data", "--out", str(tmp_path), "--families", "cup,stand", *extra])
        assert result.exit_code == 0, result.output
        assert seen[-1].target_tets == tets and seen[-1].families == ("cup", "stand")
    assert CliRunner().invoke(main, ["gen-data", "--out", str(tmp_path), "--target-tets", "10"]).exit_code == 2
