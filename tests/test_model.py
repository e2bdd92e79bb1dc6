"""The Point Transformer U-Net: shapes, tiny clouds, point-order independence, masking, checkpoints."""
import json

import numpy as np
import pytest
import torch

from usdfrac import model as M
from usdfrac.features import BASE_FEATURES

pytestmark = pytest.mark.usefixtures("one_torch_thread")


CONFIG = M.small_config(BASE_FEATURES, k_max=8, widths=(16, 32, 32, 64), blocks=(1, 1, 1, 1))


@pytest.fixture(scope="module")
def net():
    torch.manual_seed(0)
    return M.PointTransformerUNet(CONFIG).eval()


def cloud(n, seed=0):
    rng = np.random.default_rng(seed)
    return rng.random((n, 3)), rng.standard_normal((n, 4)).astype(np.float32)


@pytest.mark.parametrize("n", [1, 2, 3, 5, 8, 17, 40])
def test_tiny_clouds_give_finite_rows_on_the_simplex(net, n):
    xyz, feats = cloud(n)
    probs = M.predict(net, xyz, feats, 3)
    assert probs.shape == (n, 3)
    assert np.isfinite(probs).all()
    np.testing.assert_allclose(probs.sum(axis=1), 1.0, atol=1e-6)


def test_level_sizes_are_clamped():
    assert M.level_sizes(1, CONFIG) == [1, 1, 1, 1]
    assert M.level_sizes(30, CONFIG) == [30, 7, 4, 4]
    assert M.level_sizes(1000, CONFIG) == [1000, 250, 62, 15]


def test_outputs_follow_the_points_when_they_are_reordered(net):
    xyz, feats = cloud(120, seed=1)
    perm = np.random.default_rng(2).permutation(120)
    a = M.predict(net, xyz, feats, 5)
    b = M.predict(net, xyz[perm], feats[perm], 5)
    np.testing.assert_allclose(b, a[perm], atol=1e-5)


def test_farthest_point_sampling_starts_far_from_the_centroid_and_is_order_free():
    xyz, _ = cloud(200, seed=3)
    chosen = M.farthest_point_sampling(xyz, 20)
    assert chosen[0] == np.argmax(((xyz - xyz.mean(0)) ** 2).sum(1))
    perm = np.random.default_rng(4).permutation(200)
    again = M.farthest_point_sampling(xyz[perm], 20)
    np.testing.assert_array_equal(perm[again], chosen)


def test_head_is_masked_to_the_requested_group_count(net):
    xyz, feats = cloud(30)
    levels = M.pack([M.neighbourhoods(xyz, CONFIG)])
    with torch.no_grad():
        logits = net(torch.from_numpy(feats), torch.tensor([3]), levels)
    assert logits.shape == (30, CONFIG.k_max)
    assert torch.isinf(logits[:, 3:]).all() and torch.isfinite(logits[:, :3]).all()
    with pytest.raises(ValueError, match="1 to 8 groups"):
        M.predict(net, xyz, feats, 9)


def test_packed_batch_matches_clouds_one_by_one(net):
    clouds = [cloud(n, seed=n) for n in (1, 7, 50)]
    ks = [2, 4, 3]
    levels = M.pack([M.neighbourhoods(x, CONFIG) for x, _ in clouds])
    with torch.no_grad():
        logits = net(torch.from_numpy(np.concatenate([f for _, f in clouds])), torch.tensor(ks), levels)
    start = 0
    for (xyz, feats), k in zip(clouds, ks):
        alone = M.predict(net, xyz, feats, k)
        together = logits[start:start + len(xyz), :k].softmax(1).double().numpy()
        np.testing.assert_allclose(together, alone, atol=1e-5)
        start += len(xyz)


def test_lower_temperature_sharpens_the_distribution(net):
    xyz, feats = cloud(30)
    warm, cold = (M.predict(net, xyz, feats, 4, temperature=t) for t in (1.0, 0.5))
    assert (cold.max(1) >= warm.max(1) - 1e-9).all()
    np.testing.assert_array_equal(cold.argmax(1), warm.argmax(1))


def test_reference_config_has_the_papers_size():
    net = M.PointTransformerUNet(M.reference_config(BASE_FEATURES))
    assert 7.5e6 < sum(p.numel() for p in net.parameters()) < 8.1e6


def write_card(folder, sha, config):
    (folder / M.CARD_NAME).write_text(json.dumps({"sha256": sha, "config": config.to_dict()}))


def test_save_load_round_trip(tmp_path):
    torch.manual_seed(1)
    net = M.PointTransformerUNet(CONFIG, temperature=0.5).eval()
    path = tmp_path / M.WEIGHTS_NAME
    write_card(tmp_path, M.save_model(net, path), net.config)
    loaded = M.load_model(path)
    assert loaded.config == net.config and loaded.temperature == 0.5
    xyz, feats = cloud(25)
    np.testing.assert_array_equal(M.predict(loaded, xyz, feats, 4), M.predict(net, xyz, feats, 4))


def test_corrupt_weights_raise_model_load_error(net, tmp_path):
    path = tmp_path / M.WEIGHTS_NAME
    write_card(tmp_path, M.save_model(net, path), net.config)
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(M.ModelLoadError, match="checksum mismatch"):
        M.load_model(path)


def test_missing_card_or_wrong_architecture_raise_model_load_error(net, tmp_path):
    path = tmp_path / M.WEIGHTS_NAME
    sha = M.save_model(net, path)
    with pytest.raises(M.ModelLoadError, match="model card"):
        M.load_model(path)
    write_card(tmp_path, sha, M.small_config(BASE_FEATURES))
    with pytest.raises(M.ModelLoadError, match="different architecture"):
        M.load_model(path)


def test_group_probabilities_on_a_fracture_like_object(net):
    from types import SimpleNamespace

    def box_piece(lo, hi, interior):
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        tris = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                         [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
        return SimpleNamespace(positions=corners, triangles=tris, interior=np.asarray(interior),
                               volume=float(np.prod(np.subtract(hi, lo))),
                               centroid=(np.asarray(lo) + np.asarray(hi)) / 2)

    pieces = [box_piece((i, 0, 0), (i + 1, 1, 1), [False] * 10 + [True] * 2) for i in range(6)]
    contacts = SimpleNamespace(pairs=np.array([[i, i + 1] for i in range(5)]), area=np.ones(5))
    fracture = SimpleNamespace(pieces=pieces, contacts=contacts)
    before = torch.get_num_threads()
    probs = M.group_probabilities(fracture, 2, model=net, threads=1)
    assert probs.shape == (6, 2) and torch.get_num_threads() == before
    np.testing.assert_allclose(probs.sum(1), 1.0, atol=1e-6)


def test_group_count_encodings():
    k = torch.tensor([1, 2, 3, 32])
    fraction = M.group_count_inputs(k, M.small_config(BASE_FEATURES))
    scales = M.group_count_inputs(k, M.small_config(BASE_FEATURES, group_count_encoding="scales"))
    assert fraction.shape == (4, 1) and scales.shape == (4, 3)
    torch.testing.assert_close(scales[:, 0], fraction[:, 0])
    torch.testing.assert_close(scales[:, 1], torch.tensor([0.0, 0.2, np.log(3) / np.log(32), 1.0], dtype=torch.float32))
    # K = 2 and K = 3 differ by 1/32 in the fraction but by 1/6 in 1 / K
    assert float(scales[1, 2] - scales[2, 2]) == pytest.approx(1 / 6)
    torch.manual_seed(0)
    config = M.small_config(BASE_FEATURES, k_max=8, widths=(16, 32, 32, 64), blocks=(1, 1, 1, 1),
                            group_count_encoding="scales")
    probs = M.predict(M.PointTransformerUNet(config).eval(), *cloud(30), 3)
    assert probs.shape == (30, 3) and np.allclose(probs.sum(1), 1.0)
    with pytest.raises(ValueError, match="group_count_encoding"):
        M.small_config(BASE_FEATURES, group_count_encoding="onehot")


def test_a_zero_latent_layer_leaves_the_model_as_it_was_and_a_trained_one_varies_by_seed(net):
    xyz, feats = cloud(40)
    latent = M.PointTransformerUNet(M.ModelConfig(**{**CONFIG.to_dict(), "latent_dim": 4})).eval()
    missing, unexpected = latent.load_state_dict(net.state_dict(), strict=False)
    assert sorted(missing) == ["latent.bias", "latent.weight"] and not unexpected
    base = M.predict(net, xyz, feats, 5)
    per_seed = M.predict(latent, xyz, feats, 5, seeds=[0, 1, 2])
    assert per_seed.shape == (3, 40, 5)
    np.testing.assert_allclose(per_seed, np.broadcast_to(base, per_seed.shape), atol=1e-6)  # zero-initialised
    np.testing.assert_allclose(M.predict(latent, xyz, feats, 5), base, atol=1e-6)  # no seeds: z = 0
    with torch.no_grad():
        latent.latent.weight.normal_(0.0, 1.0)
    varied = M.predict(latent, xyz, feats, 5, seeds=[0, 1, 2, 0])
    np.testing.assert_allclose(varied.sum(axis=2), 1.0, atol=1e-6)
    assert np.abs(varied[0] - varied[1]).max() > 1e-2 and np.array_equal(varied[0], varied[3])  # z from the seed
    np.testing.assert_array_equal(M.seed_latent(7, 4), M.seed_latent(7, 4))


def test_a_zero_impact_layer_leaves_the_model_as_it_was_and_a_trained_one_follows_the_impact(net):
    from scipy.spatial import cKDTree

    xyz, feats = cloud(40)
    pairs = np.array(sorted(cKDTree(xyz).query_pairs(0.35)))
    box = np.array([[[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 0, 1], [1, 0, 1], [0, 1, 1]],
                    [[0, 0, 0], [0, 1, 0], [0, 0, 1]], [[1, 0, 0], [1, 1, 0], [1, 0, 1]]], dtype=float)
    impact = M.PointTransformerUNet(M.ModelConfig(**{**CONFIG.to_dict(), "impact_conditioning": True})).eval()
    missing, unexpected = impact.load_state_dict(net.state_dict(), strict=False)
    assert sorted(missing) == [f"impact{part}.{layer}.{kind}" for part in ("", "_count") for layer in (0, 2)
                               for kind in ("bias", "weight")]
    assert not unexpected
    seeds = [0, 1, 2, 0]
    from usdfrac.features import IMPACT_FEATURES, ObjectPieces, impact_features

    pieces = ObjectPieces(xyz, pairs, np.full(len(pairs), 0.01), np.full(40, 1e-3), np.full(40, 0.02))
    impacts = M.seed_impacts(seeds, box, pieces, candidates=3)
    assert impacts.impacts.features.shape == (12, 40, len(IMPACT_FEATURES)) and impacts.drawn.shape == (12, 5)
    assert impacts.impacts.struck.shape == (12, 1)
    assert impacts.uniforms.shape == (4,) and impacts.uniforms[0] == impacts.uniforms[3]
    load = [IMPACT_FEATURES.index("impact_load"), IMPACT_FEATURES.index("impact_log_load")]
    assert torch.isnan(impacts.impacts.features[..., load]).all()  # the candidates' load is left to the chosen
    assert not torch.isnan(impacts.impacts.features[..., :load[0]]).any()
    base = M.predict(net, xyz, feats, 5)
    per_seed = M.predict(impact, xyz, feats, 5, seeds=seeds, impacts=impacts)
    np.testing.assert_allclose(per_seed, np.broadcast_to(base, per_seed.shape), atol=1e-6)  # zero-initialised
    with pytest.raises(ValueError, match="impact per seed"):
        M.predict(impact, xyz, feats, 5, seeds=seeds)
    with torch.no_grad():
        impact.impact[2].weight.normal_(0.0, 1.0)
    varied = M.predict(impact, xyz, feats, 5, seeds=seeds, impacts=impacts)
    np.testing.assert_allclose(varied.sum(axis=2), 1.0, atol=1e-6)
    assert np.abs(varied[0] - varied[1]).max() > 1e-2 and np.array_equal(varied[0], varied[3])  # from the seed
    # a seed keeps the candidate its count head finds likely to give K: here the one with the largest radius
    with torch.no_grad():
        head = impact.impact_count
        head[0].weight.zero_(), head[0].bias.zero_(), head[2].weight.zero_()
        head[0].weight[0, -2] = 1.0  # hidden unit 0 = log radius (the first of the two scalars)
        head[2].bias.fill_(-5.0)
        head[2].weight[5, 0] = 40.0  # p(K = 5) rises steeply with the radius
    levels = M.pack([M.neighbourhoods(xyz, impact.config)])
    x = impact.backbone(torch.from_numpy(feats), torch.tensor([5]), levels)
    picked = M.pick_impacts(impact, x, levels, impacts, 5)
    radius = impacts.impacts.features[:, 0, 4].reshape(4, 3)
    assert torch.equal(picked.features[:, 0, 4], radius.max(dim=1).values)
    # the chosen impacts carry their full features, load included
    rows = 3 * np.arange(4) + radius.argmax(dim=1).numpy()
    for features, (x0, y0, z0, r, h) in zip(picked.features.numpy(), impacts.drawn[rows]):
        np.testing.assert_array_equal(features, impact_features(pieces, np.array([x0, y0, z0]), r, h))
    assert np.isfinite(picked.features.numpy()).all()
    with pytest.raises(ValueError, match="not both"):
        M.ModelConfig(**{**CONFIG.to_dict(), "impact_conditioning": True, "latent_dim": 2})


def test_seeds_without_a_latent_share_one_distribution(net):
    xyz, feats = cloud(20)
    per_seed = M.predict(net, xyz, feats, 3, seeds=range(4))
    assert per_seed.shape == (4, 20, 3)
    for p in per_seed:
        np.testing.assert_array_equal(p, M.predict(net, xyz, feats, 3))
