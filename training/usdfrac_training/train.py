"""Train the Point Transformer on the physics dataset; `usdfrac-train train` and `usdfrac-train export`.

One training sample is (a Voronoi tessellation of a shape, one of its deduplicated ground-truth labellings, drawn
by `--label-power` as often as the simulated impacts give it): the network sees the pieces and the labelling's
group count K and must reproduce the labelling's same-group matrix.
Tessellations of the same fracture with different cell counts and seeds are separate clouds in the dataset, so
"several tessellations per fracture" comes from the data; on top, every step draws a random rotation (SO(3): the
physics has no preferred direction) and an anisotropic stretch of the centroids, then re-normalises into the
unit-cube frame, exactly as the runtime does (usdfrac.features).

Held-out split by *shape*, the dataset's own (usdfrac_training.dataset.split_of): training uses the "train" shapes
only; progress is scored on "val" shapes (on "test" shapes when a partial dataset has none yet; no checkpoint is
selected by it); export picks the sampling temperature on "val" and scores the model card on "test". No
tessellation of a held-out shape is ever seen. Step s draws its batch from `default_rng([seed, s])`: a run is deterministic given its seed and a
resumed run continues exactly where the killed one stopped (checkpoint = model, optimiser, step, history).
"""
from __future__ import annotations

import dataclasses
import json
import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import click
import numpy as np
import torch
import torch.nn.functional as F

from usdfrac import model as M
from usdfrac.features import (BASE_FEATURES, FEATURE_NAMES, ObjectPieces, face_weights, impact_features,
                              piece_features, unit_cube_frame)
from usdfrac_training.loss import batch_loss, cloud_losses
from usdfrac_training.posterior import LabellingEncoder, kl_to_prior

log = logging.getLogger(__name__)

CONFIGS = {"small": M.small_config, "reference": M.reference_config}
# The inputs a run trains with (the ablation compares them); the model's config records the names it takes.
FEATURE_SETS = {"all": FEATURE_NAMES, "base": BASE_FEATURES, "xyz": ()}


@dataclass(frozen=True)
class Cloud:
    """One tessellation of one shape with its ground-truth labellings (deduplicated up to relabelling).

    split: the dataset's split of the shape, "train", "val" or "test"; centroids (n, 3) unit-cube frame; features
    (n, len(FEATURE_NAMES)) from usdfrac.features.piece_features; pairs (e, 2) contact graph with its areas (e,);
    labellings (m, n) int, each row one physics fracture as carried by the pieces (its K = distinct labels);
    weights (m,) how many simulated impacts (and modes) give each labelling (usdfrac_training.labelling.Labellings).
    """

    shape_id: str
    family: str
    split: str
    centroids: np.ndarray
    features: np.ndarray
    pairs: np.ndarray
    contact_area: np.ndarray
    labellings: np.ndarray
    weights: np.ndarray
    # For an impact-conditioned model (load_clouds(impacts=True)): the pieces in the object's frame (longest side
    # 1, where the impacts were drawn), every impact the physics drew on the shape (m, 5: point, radius, step) and
    # the row of `labellings` each one gives on these pieces (-1: none kept).
    object_pieces: ObjectPieces | None = None
    impacts: np.ndarray | None = None
    impact_labelling: np.ndarray | None = None

    def inputs(self, names: tuple[str, ...]) -> np.ndarray:
        """(n, len(names)) the feature columns a model with these input names takes."""
        return self.features[:, [FEATURE_NAMES.index(name) for name in names]]


@dataclass(frozen=True)
class TrainArgs:
    """Everything that determines a run (stored in its checkpoint; a resume must match)."""

    config: str = "small"
    steps: int = 6000
    batch: int = 8  # clouds per step
    lr: float = 1e-3
    weight_decay: float = 1e-4
    warmup: int = 200
    seed: int = 0
    eval_every: int = 500
    eval_clouds: int = 48
    checkpoint_every: int = 100
    threads: int = 1
    feature_set: str = "all"  # a key of FEATURE_SETS (the ablation)
    group_count_encoding: str = "fraction"  # usdfrac.model.ModelConfig.group_count_encoding
    balance_k: bool = False  # draw K uniformly among a cloud's group counts, then a labelling with that K
    label_power: float = 0.0  # draw a labelling with probability ~ weight ** label_power (0: distinct ones alike)
    init: str = ""  # start from this checkpoint's weights (fine-tuning) instead of a random initialisation
    latent_dim: int = 0  # usdfrac.model.ModelConfig.latent_dim: 0, no latent
    latent_samples: int = 8  # with a latent: z drawn per cloud and step, the loss that of the best (see `loss_of`)
    latent_mean_weight: float = 0.0  # with a latent: this much of each cloud's loss is the mean over its z
    latent_kl: float = 0.0  # with a latent, > 0: train it as a conditional VAE with this KL weight (see `loss_of`)
    impacts: bool = False  # usdfrac.model.ModelConfig.impact_conditioning: learn the fracture each impact gives
    impact_samples: int = 4  # with impacts: impacts per cloud and step, all giving labellings with the cloud's K


# ----------------------------------------------------------------------------------------------------------------
# data


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """(3, 3) uniformly random rotation (QR of a Gaussian matrix, signs fixed)."""
    q, r = np.linalg.qr(rng.standard_normal((3, 3)))
    q *= np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def augment(centroids: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Rotate, stretch each axis by up to ±15 %, and re-normalise into the unit-cube frame: (n, 3)."""
    stretched = centroids @ random_rotation(rng).T * rng.uniform(0.85, 1.15, size=3)
    return unit_cube_frame(stretched)


def labelling_probabilities(weights: np.ndarray, power: float) -> np.ndarray:
    """(m,) probabilities of drawing each labelling: weight ** power, normalised.

    The weight counts the simulated impacts that give a labelling, so power 1 draws fractures as the physics does
    (a neck that thousands of impacts cut outweighs a chip that one impact makes) and power 0 draws every distinct
    labelling alike, which lets the many rare chips dominate."""
    p = np.asarray(weights, np.float64) ** power
    return p / p.sum()


def draw_batch(clouds: list[Cloud], config: M.ModelConfig, rng: np.random.Generator, *, batch: int,
               balance_k: bool = False, label_power: float = 0.0):
    """Pack `batch` random (cloud, labelling) samples: (features (n, F), K (B,), levels, labels (n,)).

    With `balance_k` a cloud's group counts are equally likely: most labellings have many fragments, so uniform
    draws show the network K = 2 (a lone neck or handle) rarely. Within the candidates a labelling is drawn with
    labelling_probabilities(weights, label_power)."""
    xyz_features, ks, labels, levels = [], [], [], []
    for _ in range(batch):
        cloud = clouds[rng.integers(len(clouds))]
        candidates = np.arange(len(cloud.labellings))
        if balance_k:
            counts = cloud.labellings.max(axis=1) + 1
            candidates = np.flatnonzero(counts == rng.choice(np.unique(counts)))
        p = labelling_probabilities(cloud.weights[candidates], label_power)
        labelling = cloud.labellings[candidates[rng.choice(len(candidates), p=p)]]
        _, dense = np.unique(labelling, return_inverse=True)
        k = min(int(dense.max()) + 1, config.k_max)
        xyz = augment(cloud.centroids, rng)
        levels.append(M.neighbourhoods(xyz, config))
        xyz_features.append(cloud.inputs(config.features))
        ks.append(k)
        labels.append(dense)
    return (torch.from_numpy(np.concatenate(xyz_features)), torch.tensor(ks), M.pack(levels),
            torch.from_numpy(np.concatenate(labels)))


def _impact_inputs(cloud: Cloud, rows: np.ndarray, offset: int, *, load: bool = True) -> tuple[np.ndarray, list[int]]:
    """(len(rows), n, F) the impact features of the cloud's drawn impacts `rows` (without the load: NaN there, for
    the count head), and their struck pieces' indices in a batch where the cloud's points start at `offset`."""
    features, struck = [], []
    for row in rows:
        point, radius, step = cloud.impacts[row, :3], cloud.impacts[row, 3], cloud.impacts[row, 4]
        features.append(impact_features(cloud.object_pieces, point, radius, step, load=load))
        struck.append(offset + cloud.object_pieces.nearest(point))
    return np.stack(features), struck


def draw_impact_batch(clouds: list[Cloud], config: M.ModelConfig, rng: np.random.Generator, *, batch: int,
                      samples: int):
    """Pack `batch` random clouds, each with `samples` of the impacts the physics drew on it, all giving labellings
    with one K: (features (n, F), K (B,), levels, labels (S, n), M.Impacts, (M.Impacts, counts (S, B))). The last
    are `samples` more impacts per cloud drawn as the physics draws them, with the group count each gives (0:
    none kept), for the model's count head.

    K is drawn uniformly among the counts the cloud's impacts give (as `balance_k`); within it every impact is as
    likely as in the physics, so a fracture that many impacts give is learned over as much of the surface as they
    cover."""
    xyz_features, ks, labels, levels, offset = [], [], [], [], 0
    inputs, struck, count_inputs, count_struck, counts = [], [], [], [], []
    for _ in range(batch):
        cloud = clouds[rng.integers(len(clouds))]
        given = np.flatnonzero(cloud.impact_labelling >= 0)
        group_counts = cloud.labellings.max(axis=1) + 1
        of_impact = group_counts[cloud.impact_labelling[given]]
        chosen = given[of_impact == rng.choice(np.unique(of_impact))]
        rows = chosen[rng.integers(len(chosen), size=samples)]
        k = min(int(group_counts[cloud.impact_labelling[rows[0]]]), config.k_max)
        labels.append(np.stack([np.unique(cloud.labellings[cloud.impact_labelling[row]], return_inverse=True)[1]
                                for row in rows]))
        features, hit = _impact_inputs(cloud, rows, offset)
        inputs.append(features)
        struck.append(hit)
        anywhere = rng.integers(len(cloud.impacts), size=samples)
        features, hit = _impact_inputs(cloud, anywhere, offset, load=False)
        count_inputs.append(features)
        count_struck.append(hit)
        labelling = cloud.impact_labelling[anywhere]
        counts.append(np.where(labelling >= 0, np.minimum(group_counts[labelling], config.k_max), 0))
        levels.append(M.neighbourhoods(augment(cloud.centroids, rng), config))
        xyz_features.append(cloud.inputs(config.features))
        ks.append(k)
        offset += len(cloud.centroids)

    def packed(features, hit) -> M.Impacts:  # (S, n, F), (S, B)
        return M.Impacts(torch.from_numpy(np.concatenate(features, axis=1)), torch.tensor(hit, dtype=torch.int64).T)

    return (torch.from_numpy(np.concatenate(xyz_features)), torch.tensor(ks), M.pack(levels),
            torch.from_numpy(np.concatenate(labels, axis=1)), packed(inputs, struck),
            (packed(count_inputs, count_struck), torch.tensor(np.stack(counts, axis=1), dtype=torch.int64)))


def cloud_impacts(cloud: Cloud, seeds: Sequence[int], *, candidates: int = M.IMPACT_CANDIDATES) -> M.ImpactCandidates:
    """Each seed's candidate impacts for a held-out cloud, as M.seed_impacts gives them at runtime, drawn among the
    impacts the physics drew on its shape (the same distribution, on the tet mesh's surface)."""
    rows, uniforms = [], []
    for seed in seeds:
        rng = np.random.default_rng([seed, M.IMPACT_STREAM])
        rows.extend(rng.integers(len(cloud.impacts), size=candidates))
        uniforms.append(rng.random())
    return M.ImpactCandidates.of(cloud.impacts[np.array(rows), :5], np.array(uniforms), cloud.object_pieces)


# ----------------------------------------------------------------------------------------------------------------
# held-out metrics (the set-level scores of the physics-data issue)


def score_cells(model: M.PointTransformerUNet, clouds: list[Cloud], *, samples: int = 10,
                ks_per_cloud: int = 3) -> list[tuple[Cloud, int, dict]]:
    """(cloud, K, set scores) per cell (ARI; usdfrac_training.evaluate.set_scores), cells chosen like the harness
    does (K with at least two ground-truth labellings, at most `ks_per_cloud` per cloud): P once per cell,
    `samples` draws with seeds 0.. through usdfrac.cluster's sampler and group-count contract, exactly as the
    runtime does (piece volumes from the log_volume feature, for the minimum fragment size)."""
    from types import SimpleNamespace

    from usdfrac.cluster import neural_groupings
    from usdfrac_training.evaluate import set_scores

    model.eval()
    cells = []
    for index, cloud in enumerate(clouds):
        feats = cloud.inputs(model.config.features)
        counts = cloud.labellings.max(axis=1) + 1
        ks, n = np.unique(counts, return_counts=True)
        ks = ks[(n >= 2) & (ks <= model.config.k_max)]
        chosen = np.random.default_rng(index).choice(ks, size=min(ks_per_cloud, len(ks)), replace=False)
        for k in sorted(chosen.tolist()):
            impacts = cloud_impacts(cloud, range(samples)) if model.config.impact_conditioning else None
            probs = dict(enumerate(M.predict(model, cloud.centroids, feats, k, seeds=range(samples), impacts=impacts)))
            contacts = SimpleNamespace(pairs=cloud.pairs, area=cloud.contact_area)
            volumes = np.exp(cloud.features[:, FEATURE_NAMES.index("log_volume")].astype(np.float64))
            drawn = np.array([g.labels for g in neural_groupings(probs, contacts, volumes, range(samples)).values()])
            cells.append((cloud, k, set_scores(drawn, cloud.labellings[counts == k])))
    return cells


def mean_scores(cells: list[tuple[Cloud, int, dict]]) -> dict[str, float]:
    keys = ("plausibility", "coverage", "diversity")
    return {key: float(np.mean([s[key] for _, _, s in cells])) for key in keys} if cells else {}


def evaluate(model: M.PointTransformerUNet, clouds: list[Cloud], **kwargs) -> dict[str, float]:
    """Mean set scores over the cells of `clouds` (see score_cells)."""
    return mean_scores(score_cells(model, clouds, **kwargs))


# ----------------------------------------------------------------------------------------------------------------
# the loop


COUNT_WEIGHT = 0.1  # of the count head's cross-entropy (about 2 nats at first) beside the labelling loss (about 0.4)
KL_RAMP = 0.3  # the share of a conditional VAE's steps over which its KL weight rises from 0 to --latent-kl


def loss_of(model: M.PointTransformerUNet, features, ks, levels, labels, args: TrainArgs,
            rng: np.random.Generator, *, encoder: LabellingEncoder | None = None, step: int = 0,
            impacts: M.Impacts | None = None, count_targets=None) -> torch.Tensor:
    """The batch's loss. With a latent, `latent_samples` latents z per cloud, each cloud's loss that of its best z
    (implicit maximum likelihood, Li & Malik 2018): every ground-truth labelling pulls only the sample nearest to
    it, so different z learn different fractures instead of one average of them all. The best z alone covers rare
    fractures as readily as common ones (it split the sample bottle's body in 5 of 10 seeds, where the physics
    nearly always cuts the neck); `latent_mean_weight` of the loss is the mean over every z, which pulls each one
    towards the fractures as often as the physics gives them.

    With an `encoder` (`latent_kl` > 0) the latent is a conditional VAE's (usdfrac_training.posterior): one z per
    cloud from the labelling's posterior, the loss at it plus the KL weight × KL(q ‖ N(0, I)). The weight rises
    from 0 over the first KL_RAMP of the steps: the latent layer starts at zero, so z has no effect at first, and a
    full KL from step 0 would make every posterior the prior before the head learns to read z."""
    if impacts is not None:  # labels (S, n): each impact's own labelling; counts: the count head's impacts
        x = model.backbone(features, ks, levels)
        logits = model.head_logits(x, ks, levels, impacts=impacts)  # (S, n, k_max)
        labelling = torch.stack([cloud_losses(logits[s], labels[s], levels[0].batch, len(ks))
                                 for s in range(len(logits))]).mean()
        count_impacts, counts = count_targets
        count = F.cross_entropy(model.count_logits(x, count_impacts, levels).flatten(0, 1), counts.flatten())
        return labelling + COUNT_WEIGHT * count
    if not model.config.latent_dim:
        return batch_loss(model(features, ks, levels), labels, levels[0].batch, len(ks))
    generator = torch.Generator().manual_seed(int(rng.integers(2**62)))  # the step's stream: a resume repeats it
    if encoder is not None:
        x = model.backbone(features, ks, levels)
        mu, log_var = encoder(x.detach(), labels, levels[0].batch, len(ks))  # the encoder does not shape x
        z = mu + (0.5 * log_var).exp() * torch.randn(mu.shape, generator=generator)  # (B, d)
        logits = model.head_logits(x, ks, levels, z[None])[0]  # (n, k_max)
        weight = args.latent_kl * min(1.0, step / max(1.0, KL_RAMP * args.steps))
        return (cloud_losses(logits, labels, levels[0].batch, len(ks)) + weight * kl_to_prior(mu, log_var)).mean()
    latents = torch.randn(args.latent_samples, len(ks), model.config.latent_dim, generator=generator)
    logits = model(features, ks, levels, latents)  # (S, n, k_max)
    losses = torch.stack([cloud_losses(logits[s], labels, levels[0].batch, len(ks)) for s in range(len(latents))])
    best, mean = losses.min(dim=0).values, losses.mean(dim=0)  # (S, B) -> (B,) each
    return ((1.0 - args.latent_mean_weight) * best + args.latent_mean_weight * mean).mean()


def _atomic_save(obj, path: Path) -> None:
    tmp = path.with_suffix(".tmp")
    torch.save(_plain(obj), tmp)
    os.replace(tmp, path)


def _plain(obj):
    """Tensors, and containers of Python numbers and strings only (numpy scalars become Python numbers), so
    that the checkpoint loads with weights_only=True."""
    if isinstance(obj, dict):
        return {key: _plain(value) for key, value in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_plain(value) for value in obj)
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


def load_checkpoint(path: Path | str) -> dict:
    """A training checkpoint, loaded without running pickled code (torch's weights_only unpickler: tensors
    and plain Python data only); a crafted file raises pickle.UnpicklingError instead of running code."""
    return torch.load(path, map_location="cpu", weights_only=True)


def learning_rate(step: int, args: TrainArgs) -> float:
    """Linear warm-up, then cosine decay to 5 % of the peak."""
    if step < args.warmup:
        return args.lr * (step + 1) / args.warmup
    t = (step - args.warmup) / max(1, args.steps - args.warmup)
    return args.lr * (0.05 + 0.95 * 0.5 * (1 + np.cos(np.pi * t)))


def train(clouds: list[Cloud], run_dir: Path, args: TrainArgs, *, data_info: dict | None = None) -> Path:
    """Train (or resume) into run_dir; returns the path of the last checkpoint (run_dir/last.pt)."""
    torch.set_num_threads(args.threads)
    run_dir.mkdir(parents=True, exist_ok=True)
    train_set = [c for c in clouds if c.split == "train"]
    monitor = "val" if any(c.split == "val" for c in clouds) else "test"  # a partial dataset may lack "val" shapes
    held_out = [c for c in clouds if c.split == monitor]
    eval_set = [held_out[i] for i in np.random.default_rng(args.seed).permutation(len(held_out))[:args.eval_clouds]]
    log.info("%d training clouds (%d shapes), %d %s clouds (%d shapes) to monitor", len(train_set),
             len({c.shape_id for c in train_set}), len(held_out), monitor, len({c.shape_id for c in held_out}))
    if args.latent_kl and not args.latent_dim:
        raise click.UsageError("--latent-kl trains a latent: give it a size with --latent-dim")
    if args.impacts and any(c.impacts is None for c in clouds):
        raise click.UsageError("--impacts needs the clouds' impacts: load_clouds(..., impacts=True)")
    if args.impacts:
        train_set = [c for c in train_set if (c.impact_labelling >= 0).any()]
    config = CONFIGS[args.config](FEATURE_SETS[args.feature_set], group_count_encoding=args.group_count_encoding,
                                  latent_dim=args.latent_dim, impact_conditioning=args.impacts)
    torch.manual_seed(args.seed)
    model = M.PointTransformerUNet(config)
    # a conditional VAE's encoder trains beside the model and stays in the checkpoint (export leaves it out)
    encoder = LabellingEncoder(config.widths[0], config.latent_dim) if args.latent_kl else None
    trained = [*model.parameters(), *(encoder.parameters() if encoder else ())]
    optimiser = torch.optim.AdamW(trained, lr=args.lr, weight_decay=args.weight_decay)
    last = run_dir / "last.pt"
    step, history = 0, []
    if last.exists():
        ckpt = load_checkpoint(last)
        if ckpt["args"] != dataclasses.asdict(args):
            raise click.UsageError(f"{last} was made with other arguments: {ckpt['args']}; use a new --run")
        model.load_state_dict(ckpt["model"])
        if encoder is not None:
            encoder.load_state_dict(ckpt["encoder"])
        optimiser.load_state_dict(ckpt["optimiser"])
        step, history = ckpt["step"], ckpt["history"]
        log.info("resumed at step %d", step)
    elif args.init:
        start = load_checkpoint(args.init)
        start_config = M.ModelConfig.from_dict(start["config"])
        # a latent or an impact may be added to weights without one: its layer starts at zero, so the model starts
        # as they are
        adds = dataclasses.replace(start_config, latent_dim=config.latent_dim,
                                   impact_conditioning=config.impact_conditioning) == config
        if start_config != config and not adds:
            raise click.UsageError(f"{args.init} has another model configuration: {start['config']}")
        weights = M.load_model(args.init).state_dict() if "state_dict" in start else start["model"]
        missing, unexpected = model.load_state_dict(weights, strict=False)
        if unexpected or any(not key.startswith(("latent.", "impact.", "impact_count.")) for key in missing):
            raise click.UsageError(f"{args.init} does not fit this model: missing {missing}, unexpected {unexpected}")
        log.info("starting from the weights of %s (step %s)", args.init, start.get("step", "exported"))
    provenance = {"args": dataclasses.asdict(args), "config": config.to_dict(), "data": data_info or {},
                  "monitor_split": monitor, "train_shapes": sorted({c.shape_id for c in train_set}),
                  "monitor_shapes": sorted({c.shape_id for c in held_out})}
    running, started, first_step = [], time.perf_counter(), step
    while step < args.steps:
        model.train()
        rng = np.random.default_rng([args.seed, step])
        impacts = count_targets = None
        if args.impacts:
            features, ks, levels, labels, impacts, count_targets = draw_impact_batch(
                train_set, config, rng, batch=args.batch, samples=args.impact_samples)
        else:
            features, ks, levels, labels = draw_batch(train_set, config, rng, batch=args.batch,
                                                      balance_k=args.balance_k, label_power=args.label_power)
        for group in optimiser.param_groups:
            group["lr"] = learning_rate(step, args)
        loss = loss_of(model, features, ks, levels, labels, args, rng, encoder=encoder, step=step, impacts=impacts,
                       count_targets=count_targets)
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        optimiser.step()
        running.append(loss.item())
        step += 1
        if step % args.eval_every == 0 or step == args.steps:
            scores = evaluate(model, eval_set)
            history.append({"step": step, "loss": float(np.mean(running)), **scores,
                            "seconds": time.perf_counter() - started})
            log.info("step %d  loss %.4f  held-out plausibility %.3f coverage %.3f diversity %.3f", step,
                     np.mean(running), scores.get("plausibility", np.nan), scores.get("coverage", np.nan),
                     scores.get("diversity", np.nan))
            running = []
        elif step % 50 == 0:
            log.info("step %d  loss %.4f  (%.2f s/step)", step, np.mean(running[-50:]),
                     (time.perf_counter() - started) / (step - first_step))
        if step % args.checkpoint_every == 0 or step == args.steps:
            encoder_state = {"encoder": encoder.state_dict()} if encoder is not None else {}
            _atomic_save(dict(provenance, step=step, model=model.state_dict(), optimiser=optimiser.state_dict(),
                              history=history, **encoder_state), last)
    return last


SURFACE_SAMPLES = 200_000  # points on a shape's surface that impacts snap to (about 0.004 apart on our shapes)


def on_surface(points: np.ndarray, solid) -> np.ndarray:
    """(m, 3) each point moved to the nearest of SURFACE_SAMPLES area-weighted points on `solid`'s surface. The
    physics strikes its tet mesh's boundary, which lies up to a voxel (0.015 on average) off the surface, where
    the runtime draws its impacts: at radii of 0.02-0.12 that offset would shift every distance the model reads."""
    from scipy.spatial import cKDTree

    corners = solid.positions[solid.triangles]
    area = face_weights(corners)
    rng = np.random.default_rng(0)
    face = rng.choice(len(area), size=SURFACE_SAMPLES, p=area / area.sum())
    samples = np.einsum("ik,ikj->ij", rng.dirichlet(np.ones(3), size=SURFACE_SAMPLES), corners[face])
    return samples[cKDTree(samples).query(points)[1]]


def impact_rows(example, physics) -> np.ndarray:
    """(m,) the row of the example's labellings that each of the impacts drawn on its shape gives on its pieces
    (-1: none kept), from the shape's physics (with Fractures.drawn)."""
    from usdfrac_training.labelling import split_disconnected

    c, fr = example.cloud, physics.fractures
    rows = fr.labels[:, physics.mesh.locate(c.centroid)]  # (f, n): each piece takes its centroid's tet's fragment
    known = {row.astype(np.int16).tobytes(): i for i, row in enumerate(example.labels.labels)}
    of_fracture = np.array([known.get(split_disconnected(row.astype(np.int64), c.pairs).astype(np.int16).tobytes(), -1)
                            for row in rows] + [-1], np.int64)  # index -1 (no fracture) maps to -1
    return of_fracture[fr.drawn_fracture]


def load_clouds(data_dirs: Path | Sequence[Path], *, impacts: bool = False) -> tuple[list[Cloud], dict]:
    """The examples of one or more usdfrac_training.dataset folders as Clouds (features by usdfrac.features, exactly
    as at runtime), plus their provenance for the model card (manifests and counts). With `impacts`, each cloud
    also gets the impacts the physics drew on its shape, moved onto its surface (`on_surface`), and the labelling
    each gives (`impact_rows`); shapes made before those were kept re-run their impacts once and keep them
    (dataset.with_drawn_impacts)."""
    from usdfrac_training.dataset import (GeneratorConfig, build_shape, iter_dataset, load_physics, save_physics,
                                          with_drawn_impacts)

    folders = [Path(data_dirs)] if isinstance(data_dirs, (str, Path)) else [Path(d) for d in data_dirs]
    clouds = []
    for folder in folders:
        config = GeneratorConfig.from_json(json.loads((folder / "manifest.json").read_text())["config"])
        physics = {}
        for example in iter_dataset(folder, min_labellings=1):
            c = example.cloud
            extra = {}
            if impacts:
                if example.shape_id not in physics:
                    path = folder / "shapes" / f"{example.shape_id}.npz"
                    stored = load_physics(path)
                    shape = with_drawn_impacts(stored, config)
                    if stored.fractures.drawn is None:
                        save_physics(path, shape)
                    meta, drawn = example.meta, shape.fractures.drawn
                    solid = build_shape(meta["family"], meta["shape_seed"], meta.get("source", "")).solid
                    physics = {example.shape_id: (shape, np.column_stack([on_surface(drawn[:, :3], solid),
                                                                          drawn[:, 3:5]]))}
                shape, rows = physics[example.shape_id]
                labelling = impact_rows(example, shape)
                pieces = ObjectPieces(c.centroid, c.pairs, c.contact_area, c.volume, c.surface_area - c.cut_area)
                extra = dict(object_pieces=pieces, impacts=rows, impact_labelling=labelling)
            clouds.append(Cloud(example.shape_id, example.family, example.split, unit_cube_frame(c.centroid),
                                piece_features(c.volume, c.surface_area, c.cut_area, c.pairs, c.contact_area,
                                               c.centroid),
                                c.pairs, c.contact_area, example.labels.labels.astype(np.int64),
                                example.labels.weight.astype(np.float64), **extra))
    if not clouds:
        raise click.UsageError(f"{', '.join(map(str, folders))} hold no examples with labellings")
    manifests = [json.loads((folder / "manifest.json").read_text()) for folder in folders]
    info = dict(manifests[0]) if len(folders) == 1 else {
        "generator_version": ", ".join(sorted({m["generator_version"] for m in manifests})),
        "config": {str(folder): m["config"] for folder, m in zip(folders, manifests)}}
    info.update(folder=", ".join(map(str, folders)), clouds=len(clouds), shapes=len({c.shape_id for c in clouds}),
                labellings=int(sum(len(c.labellings) for c in clouds)),
                splits={s: len({c.shape_id for c in clouds if c.split == s}) for s in ("train", "val", "test")})
    return clouds, info


# ----------------------------------------------------------------------------------------------------------------
# commands


@click.command("train")
@click.option("--data", "data_dirs", type=click.Path(exists=True, file_okay=False, path_type=Path), required=True,
              multiple=True, help="Dataset folder (repeatable: the examples of every folder are used).")
@click.option("--run", "run_dir", type=click.Path(file_okay=False, path_type=Path), required=True,
              help="Checkpoint folder; an existing run with the same arguments is resumed.")
@click.option("--config", type=click.Choice(sorted(CONFIGS)), default=TrainArgs.config, show_default=True)
@click.option("--steps", type=int, default=TrainArgs.steps, show_default=True)
@click.option("--batch", type=int, default=TrainArgs.batch, show_default=True, help="Clouds per step.")
@click.option("--lr", type=float, default=TrainArgs.lr, show_default=True)
@click.option("--seed", type=int, default=TrainArgs.seed, show_default=True)
@click.option("--eval-every", type=int, default=TrainArgs.eval_every, show_default=True)
@click.option("--threads", type=int, default=TrainArgs.threads, show_default=True)
@click.option("--features", "feature_set", type=click.Choice(sorted(FEATURE_SETS)), default="all", show_default=True,
              help="Input features (ablation): 'base' drops the spectral ones, 'xyz' every feature.")
@click.option("--group-count-encoding", type=click.Choice(sorted(M.GROUP_COUNT_CHANNELS)),
              default=TrainArgs.group_count_encoding, show_default=True, help="How K enters the input.")
@click.option("--balance-k/--no-balance-k", default=TrainArgs.balance_k, show_default=True,
              help="Draw each cloud's group counts equally often.")
@click.option("--label-power", type=float, default=TrainArgs.label_power, show_default=True,
              help="Draw labellings with probability ~ (impacts giving them) ** power: 1 as the physics does, "
                   "0 every distinct labelling alike.")
@click.option("--init", "init", type=click.Path(exists=True, dir_okay=False), default=None,
              help="Start from this checkpoint's weights (fine-tuning; same model configuration, or the same without "
                   "a latent).")
@click.option("--latent-dim", type=click.IntRange(min=0), default=TrainArgs.latent_dim, show_default=True,
              help="A random latent of this size per sample modulates the head (0: none).")
@click.option("--latent-samples", type=click.IntRange(min=1), default=TrainArgs.latent_samples, show_default=True,
              help="Latents drawn per cloud and step; each cloud's loss is its best one's.")
@click.option("--latent-mean-weight", type=click.FloatRange(0.0, 1.0), default=TrainArgs.latent_mean_weight,
              show_default=True, help="The share of each cloud's loss that is the mean over its latents.")
@click.option("--latent-kl", type=click.FloatRange(min=0.0), default=TrainArgs.latent_kl, show_default=True,
              help="> 0: train the latent as a conditional VAE (an encoder reads each labelling) with this KL "
                   "weight, instead of on the best of its samples.")
@click.option("--impacts/--no-impacts", default=TrainArgs.impacts, show_default=True,
              help="Condition the network on an impact: it learns the fracture each impact the physics drew gives, "
                   "and a seed at runtime draws its own impact.")
@click.option("--impact-samples", type=click.IntRange(min=1), default=TrainArgs.impact_samples, show_default=True,
              help="With --impacts: impacts per cloud and step.")
def train_command(data_dirs, run_dir, config, steps, batch, lr, seed, eval_every, threads, feature_set,
                  group_count_encoding, balance_k, label_power, init, latent_dim, latent_samples, latent_mean_weight,
                  latent_kl, impacts, impact_samples):
    """Train the neural clustering model (resumable, deterministic given --seed; progress with -v)."""
    clouds, info = load_clouds(data_dirs, impacts=impacts)
    args = TrainArgs(config=config, steps=steps, batch=batch, lr=lr, seed=seed, eval_every=eval_every,
                     threads=threads, feature_set=feature_set, group_count_encoding=group_count_encoding,
                     balance_k=balance_k, label_power=label_power, init=init or "", latent_dim=latent_dim,
                     latent_samples=latent_samples, latent_mean_weight=latent_mean_weight, latent_kl=latent_kl,
                     impacts=impacts, impact_samples=impact_samples)
    last = train(clouds, run_dir, args, data_info=info)
    history = load_checkpoint(last)["history"]
    click.echo(json.dumps(history[-1] if history else {}, indent=2))


@click.command("export")
@click.option("--run", "run_dir", type=click.Path(exists=True, file_okay=False, path_type=Path), required=True)
@click.option("--data", "data_dirs", type=click.Path(exists=True, file_okay=False, path_type=Path), multiple=True,
              help="Dataset to score the held-out shapes on for the model card (repeatable; default: the run's last "
                   "eval).")
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Default: the usdfrac package's model/ folder.")
@click.option("--comparison", type=click.Path(exists=True, dir_okay=False, path_type=Path), default=None,
              help="Markdown report of `usdfrac-train eval` (neural beside the baselines) to quote in the card.")
@click.option("--notes", type=click.Path(exists=True, dir_okay=False, path_type=Path), default=None,
              help="Markdown put near the card's top: the verdict (how the weights compare, the default method).")
def export_command(run_dir, data_dirs, out_dir, comparison, notes):
    """Write the run's weights with a model card (checksum, metrics) where usdfrac loads them."""
    from usdfrac_training.export import export_run

    try:
        card = export_run(run_dir / "last.pt", out_dir=out_dir, data_dir=list(data_dirs) or None,
                          comparison=comparison, notes=notes)
    except (OSError, ValueError) as error:
        raise click.ClickException(str(error)) from error
    click.echo(f"wrote {card['weights']} ({card['size_bytes']} bytes, sha256 {card['sha256']})")
