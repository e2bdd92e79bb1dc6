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
                              features, pairs, area, labellings, np.array([1.0, 1.0, 6.0, 2.0])))
    return clouds


ARGS = T.TrainArgs(steps=4, batch=2, warmup=2, eval_every=4, eval_clouds=2, checkpoint_every=2)


def straight_and_resumed(args, tmp_path, monkeypatch) -> tuple[dict, dict]:
    """The checkpoints of a run made in one go (in a/) and of the same run killed at step 2 and resumed (in b/)."""
    straight = torch.load(T.train(toy_clouds(), tmp_path / "a", args), weights_only=False)
    save = T._atomic_save

    def save_then_die(obj, path):
        save(obj, path)
        if obj["step"] == 2:
            raise KeyboardInterrupt

    monkeypatch.setattr(T, "_atomic_save", save_then_die)
    with pytest.raises(KeyboardInterrupt):
        T.train(toy_clouds(), tmp_path / "b", args)
    monkeypatch.setattr(T, "_atomic_save", save)
    return straight, torch.load(T.train(toy_clouds(), tmp_path / "b", args), weights_only=False)


def test_a_killed_run_resumes_to_the_same_weights(tmp_path, monkeypatch):
    straight, resumed = straight_and_resumed(ARGS, tmp_path, monkeypatch)
    assert resumed["step"] == straight["step"] == 4
    for key, value in straight["model"].items():
        assert torch.equal(value, resumed["model"][key]), key
    assert straight["history"][-1]["coverage"] == resumed["history"][-1]["coverage"]


def test_export_writes_weights_that_load_with_their_card(tmp_path, monkeypatch):
    from usdfrac import model as M
    from usdfrac_training import export

    clouds = toy_clouds()
    last = T.train(clouds, tmp_path / "run", ARGS)
    monkeypatch.setattr(T, "load_clouds", lambda folder, **_: (clouds, {}))
    (tmp_path / "notes.md").write_text("## Verdict\n\nThese weights lose to modes.\n")
    card = export.export_run(last, out_dir=tmp_path / "model", data_dir=tmp_path, notes=tmp_path / "notes.md")
    assert "## Verdict\n\nThese weights lose to modes." in (tmp_path / "model" / "MODEL_CARD.md").read_text()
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


def test_label_power_draws_labellings_as_often_as_the_impacts_give_them():
    from usdfrac import model as M
    from usdfrac.features import FEATURE_NAMES

    cloud = toy_clouds()[0]  # weights 1, 1, 6, 2: the cut at x = 2 is three times likelier than K = 3
    config = M.small_config(FEATURE_NAMES, k_max=8)
    assert np.allclose(T.labelling_probabilities(cloud.weights, 1.0), [0.1, 0.1, 0.6, 0.2])
    assert np.allclose(T.labelling_probabilities(cloud.weights, 0.0), 0.25)
    rng = np.random.default_rng(0)
    cut_at_two = (cloud.centroids[:, 0] * 3 > 2.0).astype(int)
    drawn = [T.draw_batch([cloud], config, rng, batch=1, label_power=1.0)[3].numpy() for _ in range(300)]
    share = np.mean([np.array_equal(d, cut_at_two) or np.array_equal(d, 1 - cut_at_two) for d in drawn])
    assert 0.5 < share < 0.7
    balanced = [T.draw_batch([cloud], config, rng, batch=1, balance_k=True, label_power=1.0)[1].item()
                for _ in range(300)]
    assert 0.4 < np.mean(np.array(balanced) == 3) < 0.6  # K stays balanced; the weights act within a K


def test_fine_tuning_starts_from_the_given_weights(tmp_path):
    clouds = toy_clouds()
    first = T.train(clouds, tmp_path / "a", ARGS)
    tuned = T.TrainArgs(**{**ARGS.__dict__, "init": str(first), "lr": 0.0, "warmup": 1})
    after = torch.load(T.train(clouds, tmp_path / "b", tuned), weights_only=False)
    before = torch.load(first, weights_only=False)
    for key, value in before["model"].items():  # lr 0: the weights are the starting ones
        assert torch.equal(value, after["model"][key]), key
    other = T.TrainArgs(**{**tuned.__dict__, "config": "reference"})
    with pytest.raises(Exception, match="another model configuration"):
        T.train(clouds, tmp_path / "c", other)


def test_the_temperature_is_the_best_coverage_among_plausible_ones():
    from usdfrac_training.export import choose_temperature

    scores = {1.5: dict(plausibility=0.55, coverage=0.58), 1.0: dict(plausibility=0.61, coverage=0.55),
              0.7: dict(plausibility=0.64, coverage=0.53)}
    assert choose_temperature(scores) == 1.0  # the hottest covers most but is not plausible enough
    below = {t: dict(s, plausibility=s["plausibility"] - 0.1) for t, s in scores.items()}
    assert choose_temperature(below) == 1.0  # relative to the most plausible: the same clouds' scale
    flat = {t: dict(s, plausibility=0.59 + 0.001 * (t < 1)) for t, s in scores.items()}
    assert choose_temperature(flat) == 1.5  # every T about as plausible: the best coverage


def test_export_traces_a_fine_tuned_run_back_and_checks_every_run_for_leaks(tmp_path, monkeypatch):
    from usdfrac_training import export

    clouds = toy_clouds()
    first = T.train(clouds, tmp_path / "a", ARGS)
    tuned = T.train(clouds, tmp_path / "b", T.TrainArgs(**{**ARGS.__dict__, "init": str(first)}))
    monkeypatch.setattr(T, "load_clouds", lambda folder, **_: (clouds, {}))
    card = export.export_run(tuned, out_dir=tmp_path / "model", data_dir=tmp_path)
    assert [run["args"]["init"] for run in card["training"]["lineage"]] == ["", str(first)]
    assert "2. 4 steps" in (tmp_path / "model" / "MODEL_CARD.md").read_text()
    leaky = torch.load(first, weights_only=False)
    leaky["train_shapes"] = leaky["train_shapes"] + ["shape4"]  # a test shape, trained on by the first run
    torch.save(leaky, first)
    with pytest.raises(ValueError, match="held-out shapes were trained on: shape4"):
        export.export_run(tuned, out_dir=tmp_path / "model2", data_dir=tmp_path)


def test_clouds_load_from_several_folders_with_each_manifest(tmp_path, tiny_dataset, tiny_config):
    import dataclasses

    from usdfrac_training.dataset import generate

    other = tmp_path / "other"
    generate(other, 1, config=dataclasses.replace(tiny_config, families=("hourglass",), seed=3))
    one, _ = T.load_clouds(tiny_dataset)
    both, info = T.load_clouds([tiny_dataset, other])
    assert len(both) == len(one) + 2  # the second folder's one shape, two tessellations
    assert set(info["config"]) == {str(tiny_dataset), str(other)}
    assert info["clouds"] == len(both) and info["folder"] == f"{tiny_dataset}, {other}"


def test_fine_tuning_from_exported_weights_keeps_their_lineage(tmp_path, monkeypatch):
    from usdfrac import model as M
    from usdfrac_training import export

    clouds = toy_clouds()
    monkeypatch.setattr(T, "load_clouds", lambda folder, **_: (clouds, {}))
    export.export_run(T.train(clouds, tmp_path / "a", ARGS), out_dir=tmp_path / "shipped", data_dir=tmp_path)
    shipped = tmp_path / "shipped" / M.WEIGHTS_NAME
    frozen = T.TrainArgs(**{**ARGS.__dict__, "init": str(shipped), "lr": 0.0, "warmup": 1})
    tuned = T.train(clouds, tmp_path / "b", frozen)
    start = M.load_model(shipped).state_dict()
    for key, value in torch.load(tuned, weights_only=False)["model"].items():  # lr 0: the exported weights
        assert torch.equal(value, start[key]), key
    card = export.export_run(tuned, out_dir=tmp_path / "next", data_dir=tmp_path)
    assert [run["args"]["init"] for run in card["training"]["lineage"]] == ["", str(shipped)]
    card_path = shipped.parent / M.CARD_NAME  # weights that no longer match their card are refused
    card_path.write_text(card_path.read_text().replace(M.sha256_file(shipped), "0" * 64))
    with pytest.raises(M.ModelLoadError):
        T.train(clouds, tmp_path / "c", T.TrainArgs(**{**frozen.__dict__, "seed": 1}))


def test_a_latent_is_added_to_weights_without_one_and_trained_on_the_best_of_its_samples(tmp_path):
    clouds = toy_clouds()
    first = T.train(clouds, tmp_path / "a", ARGS)
    frozen = T.TrainArgs(**{**ARGS.__dict__, "init": str(first), "lr": 0.0, "warmup": 1, "latent_dim": 4})
    after = torch.load(T.train(clouds, tmp_path / "b", frozen), weights_only=False)["model"]
    before = torch.load(first, weights_only=False)["model"]
    assert set(after) - set(before) == {"latent.weight", "latent.bias"}
    assert all(torch.equal(before[key], after[key]) for key in before)  # lr 0: the starting weights, latent at 0
    assert not after["latent.weight"].any()

    latent = T.TrainArgs(**{**ARGS.__dict__, "latent_dim": 4, "latent_samples": 3})
    config = T.CONFIGS[latent.config](T.FEATURE_SETS[latent.feature_set], latent_dim=4)
    torch.manual_seed(0)
    model = T.M.PointTransformerUNet(config)
    torch.nn.init.normal_(model.latent.weight)
    features, ks, levels, labels = T.draw_batch(clouds, config, np.random.default_rng(0), batch=2)
    loss = T.loss_of(model, features, ks, levels, labels, latent, np.random.default_rng(1))
    stream = torch.Generator().manual_seed(int(np.random.default_rng(1).integers(2**62)))
    z = torch.randn(3, 2, 4, generator=stream)  # the same latents, scored one by one
    each = torch.stack([T.cloud_losses(model(features, ks, levels, z[s:s + 1])[0], labels, levels[0].batch, 2)
                        for s in range(3)])
    torch.testing.assert_close(loss, each.min(dim=0).values.mean())
    assert loss < each.mean()  # the best sample of each cloud, not their mean
    half = T.TrainArgs(**{**latent.__dict__, "latent_mean_weight": 0.5})
    mixed = T.loss_of(model, features, ks, levels, labels, half, np.random.default_rng(1))
    torch.testing.assert_close(mixed, 0.5 * each.min(dim=0).values.mean() + 0.5 * each.mean())


def test_a_conditional_vae_latent_trains_resumes_and_exports_without_its_encoder(tmp_path, monkeypatch):
    from usdfrac import model as M
    from usdfrac_training import export

    cvae = T.TrainArgs(**{**ARGS.__dict__, "latent_dim": 4, "latent_kl": 0.1})
    straight, resumed = straight_and_resumed(cvae, tmp_path, monkeypatch)
    assert set(straight["encoder"]) and "latent.weight" in straight["model"]
    assert straight["model"]["latent.weight"].any()  # the head learned to read z
    for part in ("model", "encoder"):
        for key, value in straight[part].items():
            assert torch.equal(value, resumed[part][key]), (part, key)

    export.export_run(tmp_path / "a" / "last.pt", out_dir=tmp_path / "model")
    exported = M.load_model(tmp_path / "model" / "model.pt").state_dict()
    assert set(exported) == set(straight["model"])  # the model's weights and nothing of the encoder
    with pytest.raises(T.click.UsageError, match="--latent-dim"):
        T.train(toy_clouds(), tmp_path / "c", T.TrainArgs(**{**ARGS.__dict__, "latent_kl": 0.1}))


def test_the_labelling_encoder_ignores_how_groups_are_numbered_and_the_kl_weight_rises():
    from usdfrac_training.posterior import LabellingEncoder, kl_to_prior

    clouds = toy_clouds()
    config = T.CONFIGS["small"](T.FEATURE_SETS["all"], latent_dim=4)
    torch.manual_seed(0)
    model, encoder = T.M.PointTransformerUNet(config), LabellingEncoder(config.widths[0], 4)
    features, ks, levels, labels = T.draw_batch(clouds, config, np.random.default_rng(0), batch=3)
    x = model.backbone(features, ks, levels)
    torch.testing.assert_close(model.head_logits(x, ks, levels), model(features, ks, levels))
    batch = levels[0].batch
    mu, log_var = encoder(x, labels, batch, 3)
    swapped = torch.where(batch == 0, ks[0] - 1 - labels, labels)  # the first cloud's groups numbered backwards
    mu_swapped, log_var_swapped = encoder(x, swapped, batch, 3)
    torch.testing.assert_close(mu, mu_swapped)
    torch.testing.assert_close(log_var, log_var_swapped)
    other = torch.where(batch == 0, torch.zeros_like(labels), labels)  # the first cloud in one group: another labelling
    assert not torch.allclose(encoder(x, other, batch, 3)[0][0], mu[0])
    torch.testing.assert_close(encoder(x, other, batch, 3)[0][1:], mu[1:])  # the other clouds keep theirs
    assert torch.equal(kl_to_prior(torch.zeros(2, 4), torch.zeros(2, 4)), torch.zeros(2))
    assert (kl_to_prior(mu, log_var) > 0).all()

    cvae = T.TrainArgs(**{**ARGS.__dict__, "latent_dim": 4, "latent_kl": 1.0, "steps": 10})
    at = {step: T.loss_of(model, features, ks, levels, labels, cvae, np.random.default_rng(1), encoder=encoder,
                          step=step) for step in (0, 1, 3, 100)}
    # the latent layer is zero, so z has no effect: the loss differs only by the KL at its rising weight, which
    # reaches its full value after KL_RAMP of the 10 steps
    kl = kl_to_prior(mu, log_var).mean()
    torch.testing.assert_close(at[1] - at[0], kl / 3, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(at[3] - at[0], kl, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(at[100] - at[0], kl, rtol=1e-4, atol=1e-5)


def test_an_impact_conditioned_model_learns_each_impacts_labelling_and_runs_as_the_runtime_does(tmp_path,
                                                                                                tiny_dataset):
    from usdfrac import model as M
    from usdfrac.cluster import cluster_groupings
    from usdfrac_training import export
    from usdfrac_training.evaluate import rebuild_fracture
    from usdfrac_training.dataset import iter_dataset

    clouds, _ = T.load_clouds(tiny_dataset, impacts=True)
    for cloud in clouds:
        given = cloud.impact_labelling
        assert len(cloud.impacts) == len(given) and given.max() < len(cloud.labellings)
        hits = np.bincount(given[given >= 0], minlength=len(cloud.labellings))
        assert (hits <= cloud.weights).all() and hits.sum() > 0  # the weights count these impacts (and modes)
    config = T.CONFIGS["small"](T.FEATURE_SETS["all"], impact_conditioning=True)
    features, ks, levels, labels, impacts, (anywhere, counts) = T.draw_impact_batch(
        clouds, config, np.random.default_rng(0), batch=3, samples=2)
    width = len(T.M.IMPACT_FEATURES)
    assert labels.shape == (2, len(features)) and impacts.features.shape == (2, len(features), width)
    assert anywhere.features.shape == (2, len(features), width) and counts.shape == (2, 3)
    for b in range(3):  # both impacts of a cloud give labellings with its K, and strike one of its own pieces
        members = levels[0].batch == b
        assert all(int(labels[s][members].max()) + 1 == int(ks[b]) for s in range(2))
        assert all(bool(members[int(impacts.struck[s, b])]) and bool(members[int(anywhere.struck[s, b])])
                   for s in range(2))
    assert ((counts == 0) | (counts >= 2)).all()  # none kept, or a labelling with at least two groups

    args = T.TrainArgs(**{**ARGS.__dict__, "impacts": True, "impact_samples": 2})
    run = torch.load(T.train(clouds, tmp_path / "run", args), weights_only=False)
    assert run["model"]["impact.2.weight"].any() and run["config"]["impact_conditioning"]
    assert "impact_count.2.weight" in run["model"]
    export.export_run(tmp_path / "run" / "last.pt", out_dir=tmp_path / "model")
    model = M.load_model(tmp_path / "model" / "model.pt")
    fr = rebuild_fracture(next(iter_dataset(tiny_dataset)))
    per_seed = M.group_probabilities(fr, 3, model=model, seeds=[0, 1, 0])
    assert np.array_equal(per_seed[0], per_seed[2]) and not np.array_equal(per_seed[0], per_seed[1])
    made = cluster_groupings(fr, 3, method="neural", seeds=[0, 1], model=model)
    assert all(g.labels.max() + 1 == 3 for g in made.values())
