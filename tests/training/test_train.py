"""The training loop: deterministic given a seed, and a killed run resumes exactly."""
import numpy as np
import pytest
import torch

from usdfrac.features import piece_features
from usdfrac_training import train as T


def toy_clouds():
    rng = np.random.default_rng(0)
    clouds = []
    for s in range(6):
        n = int(rng.integers(12, 30))
        x = rng.random((n, 3)) * [3, 1, 1]
        pairs = np.array([[i, j] for i in range(n) for j in range(i + 1, n) if np.linalg.norm(x[i] - x[j]) < 0.8])
        labellings = np.stack([(x[:, 0] > c).astype(int) for c in (1.0, 1.5, 2.0)] + [np.digitize(x[:, 0], [1, 2])])
        volume, area = rng.uniform(0.5, 1.5, n), rng.uniform(0.1, 1.0, len(pairs))
        features = piece_features(volume, 6 * volume, 3 * volume, pairs, area, x)
        clouds.append(T.Cloud(f"shape{s}", "bar" if s % 2 else "rod", {4: "test", 5: "val"}.get(s, "train"), x / 3,
                              features, pairs, area, labellings))
    return clouds


ARGS = T.TrainArgs(steps=4, batch=2, warmup=2, eval_every=4, eval_clouds=2, checkpoint_every=2)


def test_a_killed_run_resumes_to_the_same_weights(tmp_path, monkeypatch):
    straight = torch.load(T.train(toy_clouds(), tmp_path / "a", ARGS), weights_only=False)
    save = T._atomic_save

    def save_then_die(obj, path):
        save(obj, path)
        if obj["step"] == 2:
            raise KeyboardInterrupt

    monkeypatch.setattr(T, "_atomic_save", save_then_die)
    with pytest.raises(KeyboardInterrupt):
        T.train(toy_clouds(), tmp_path / "b", ARGS)
    monkeypatch.setattr(T, "_atomic_save", save)
    resumed = torch.load(T.train(toy_clouds(), tmp_path / "b", ARGS), weights_only=False)
    assert resumed["step"] == straight["step"] == 4
    for key, value in straight["model"].items():
        assert torch.equal(value, resumed["model"][key]), key
    assert straight["history"][-1]["coverage"] == resumed["history"][-1]["coverage"]


def test_export_writes_weights_that_load_with_their_card(tmp_path, monkeypatch):
    from usdfrac import model as M
    from usdfrac_training import export

    clouds = toy_clouds()
    last = T.train(clouds, tmp_path / "run", ARGS)
    monkeypatch.setattr(T, "load_clouds", lambda folder: (clouds, {}))
    card = export.export_run(last, out_dir=tmp_path / "model", data_dir=tmp_path)
    loaded = M.load_model(tmp_path / "model" / M.WEIGHTS_NAME)
    assert loaded.temperature == card["sampling_temperature"] in export.TEMPERATURES
    assert card["sha256"] == M.sha256_file(tmp_path / "model" / M.WEIGHTS_NAME)
    assert card["held_out_metrics"]["split"] == "test" and (tmp_path / "model" / "MODEL_CARD.md").exists()


def test_balanced_draws_show_every_group_count_equally_often():
    from usdfrac import model as M
    from usdfrac.features import FEATURE_NAMES

    cloud = toy_clouds()[0]  # labellings with K = 2, 2, 2 and 3
    config = M.small_config(FEATURE_NAMES, k_max=8)
    rng = np.random.default_rng(0)
    plain = np.concatenate([T.draw_batch([cloud], config, rng, batch=50)[1].numpy() for _ in range(4)])
    balanced = np.concatenate([T.draw_batch([cloud], config, rng, batch=50, balance_k=True)[1].numpy()
                               for _ in range(4)])
    assert 0.15 < (plain == 3).mean() < 0.35  # one labelling in four has K = 3
    assert 0.4 < (balanced == 3).mean() < 0.6
