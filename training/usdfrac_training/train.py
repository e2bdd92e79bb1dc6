"""Train the Point Transformer on the physics dataset; `usdfrac-train train` and `usdfrac-train export`.

One training sample is (a Voronoi tessellation of a shape, one of its deduplicated ground-truth labellings): the
network sees the pieces and the labelling's group count K and must reproduce the labelling's same-group matrix.
Tessellations of the same fracture with different cell counts and seeds are separate clouds in the dataset, so
"several tessellations per fracture" comes from the data; on top, every step draws a random rotation (SO(3): the
physics has no preferred direction) and an anisotropic stretch of the centroids, then re-normalises into the
unit-cube frame, exactly as the runtime does (usdfrac.features).

Held-out split by *shape*, the dataset's own (usdfrac_training.dataset.split_of): training uses the "train" shapes
only, progress is scored on "val" shapes, the model card on "test" shapes; no tessellation of a held-out shape is
ever seen. Step s draws its batch from `default_rng([seed, s])`: a run is deterministic given its seed and a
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

import click
import numpy as np
import torch

from usdfrac import model as M
from usdfrac.features import FEATURE_NAMES, piece_features, unit_cube_frame
from usdfrac_training.loss import batch_loss

log = logging.getLogger(__name__)

CONFIGS = {"small": M.small_config, "reference": M.reference_config}


@dataclass(frozen=True)
class Cloud:
    """One tessellation of one shape with its ground-truth labellings (deduplicated up to relabelling).

    split is the dataset's split of the shape: "train", "val" (monitored while training) or "test" (the model card).

    centroids (n, 3) unit-cube frame; features (n, F) from usdfrac.features.piece_features; pairs (e, 2) contact
    graph; labellings (m, n) int, each row one physics fracture as carried by the pieces (its K = distinct labels).
    """

    shape_id: str
    family: str
    split: str
    centroids: np.ndarray
    features: np.ndarray
    pairs: np.ndarray
    labellings: np.ndarray


@dataclass(frozen=True)
class TrainArgs:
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
    feature_set: str = "all"  # "all" or "xyz" (the ablation: features zeroed)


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


def draw_batch(clouds: list[Cloud], config: M.ModelConfig, rng: np.random.Generator, *, batch: int,
               feature_set: str):
    """Pack `batch` random (cloud, labelling) samples: (features (n, F), K (B,), levels, labels (n,))."""
    xyz_features, ks, labels, levels = [], [], [], []
    for _ in range(batch):
        cloud = clouds[rng.integers(len(clouds))]
        labelling = cloud.labellings[rng.integers(len(cloud.labellings))]
        _, dense = np.unique(labelling, return_inverse=True)
        k = min(int(dense.max()) + 1, config.k_max)
        xyz = augment(cloud.centroids, rng)
        levels.append(M.neighbourhoods(xyz, config))
        xyz_features.append(cloud.features if feature_set == "all" else np.zeros_like(cloud.features))
        ks.append(k)
        labels.append(dense)
    return (torch.from_numpy(np.concatenate(xyz_features)), torch.tensor(ks), M.pack(levels),
            torch.from_numpy(np.concatenate(labels)))


# ----------------------------------------------------------------------------------------------------------------
# held-out metrics (the set-level scores of the physics-data issue)


def adjusted_rand_index(a: np.ndarray, b: np.ndarray) -> float:
    """ARI of two labellings (n,) (Hubert & Arabie); 1.0 when both put everything in one group."""
    _, a = np.unique(a, return_inverse=True)
    _, b = np.unique(b, return_inverse=True)
    n = len(a)
    table = np.zeros((a.max() + 1, b.max() + 1))
    np.add.at(table, (a, b), 1)
    pairs = lambda x: (x * (x - 1) / 2).sum()  # noqa: E731
    index, rows, cols, total = pairs(table), pairs(table.sum(1)), pairs(table.sum(0)), n * (n - 1) / 2
    expected = rows * cols / total if total else 0.0
    maximum = (rows + cols) / 2
    return 1.0 if maximum == expected else float((index - expected) / (maximum - expected))


def set_scores(samples: list[np.ndarray], truths: list[np.ndarray]) -> dict[str, float]:
    """plausibility (each sample's best ARI over the truths), coverage (each truth's best over the samples),
    diversity (1 − mean pairwise ARI among samples)."""
    ari = np.array([[adjusted_rand_index(s, t) for t in truths] for s in samples])  # (S, T)
    pair = [adjusted_rand_index(samples[i], samples[j]) for i in range(len(samples))
            for j in range(i + 1, len(samples))]
    return {"plausibility": float(ari.max(1).mean()), "coverage": float(ari.max(0).mean()),
            "diversity": float(1.0 - np.mean(pair)) if pair else 0.0}


def evaluate(model: M.PointTransformerUNet, clouds: list[Cloud], *, samples: int = 10,
             feature_set: str = "all") -> dict[str, float]:
    """Mean set scores over (held-out cloud, K) cells: P once, `samples` seeded draws, split by contact graph."""
    from types import SimpleNamespace

    from usdfrac.cluster import sample_labels, split_disconnected

    model.eval()
    scores = []
    for cloud in clouds:
        feats = cloud.features if feature_set == "all" else np.zeros_like(cloud.features)
        by_k: dict[int, list[np.ndarray]] = {}
        for labelling in cloud.labellings:
            by_k.setdefault(len(np.unique(labelling)), []).append(labelling)
        for k, truths in sorted(by_k.items()):
            if k > model.config.k_max:
                continue
            probs = M.predict(model, cloud.centroids, feats, k)
            contacts = SimpleNamespace(pairs=cloud.pairs)
            drawn = [split_disconnected(sample_labels(probs, seed=s), contacts) for s in range(samples)]
            scores.append(set_scores(drawn, truths))
    return {key: float(np.mean([s[key] for s in scores])) for key in scores[0]} if scores else {}


# ----------------------------------------------------------------------------------------------------------------
# the loop


def _atomic_save(obj, path: Path) -> None:
    tmp = path.with_suffix(".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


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
    held_out = [c for c in clouds if c.split == "val"]
    eval_set = [held_out[i] for i in np.random.default_rng(args.seed).permutation(len(held_out))[:args.eval_clouds]]
    log.info("%d training clouds (%d shapes), %d validation clouds (%d shapes)", len(train_set),
             len({c.shape_id for c in train_set}), len(held_out), len({c.shape_id for c in held_out}))
    config = CONFIGS[args.config](len(FEATURE_NAMES))
    torch.manual_seed(args.seed)
    model = M.PointTransformerUNet(config)
    optimiser = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=args.weight_decay)
    last = run_dir / "last.pt"
    step, history = 0, []
    if last.exists():
        ckpt = torch.load(last, map_location="cpu", weights_only=False)
        if ckpt["args"] != dataclasses.asdict(args):
            raise click.UsageError(f"{last} was made with other arguments: {ckpt['args']}; use a new --run")
        model.load_state_dict(ckpt["model"])
        optimiser.load_state_dict(ckpt["optimiser"])
        step, history = ckpt["step"], ckpt["history"]
        log.info("resumed at step %d", step)
    running, started, first_step = [], time.perf_counter(), step
    while step < args.steps:
        model.train()
        rng = np.random.default_rng([args.seed, step])
        features, ks, levels, labels = draw_batch(train_set, config, rng, batch=args.batch,
                                                  feature_set=args.feature_set)
        for group in optimiser.param_groups:
            group["lr"] = learning_rate(step, args)
        loss = batch_loss(model(features, ks, levels), labels, levels[0].batch, len(ks))
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        optimiser.step()
        running.append(loss.item())
        step += 1
        if step % args.eval_every == 0 or step == args.steps:
            scores = evaluate(model, eval_set, feature_set=args.feature_set)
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
            _atomic_save({"args": dataclasses.asdict(args), "config": config.to_dict(), "step": step,
                          "model": model.state_dict(), "optimiser": optimiser.state_dict(), "history": history,
                          "data": data_info or {}, "val_shapes": sorted({c.shape_id for c in held_out})},
                         last)
    return last


def load_clouds(data_dir: Path) -> tuple[list[Cloud], dict]:
    """The examples of a usdfrac_training.dataset folder as Clouds (features by usdfrac.features, exactly as at
    runtime), plus the dataset's provenance for the model card (its manifest and counts)."""
    from usdfrac_training.dataset import iter_dataset

    clouds = []
    for example in iter_dataset(data_dir, min_labellings=1):
        c = example.cloud
        clouds.append(Cloud(example.shape_id, example.family, example.split, unit_cube_frame(c.centroid),
                            piece_features(c.volume, c.surface_area, c.cut_area, c.pairs, c.contact_area),
                            c.pairs, example.labels.labels.astype(np.int64)))
    if not clouds:
        raise click.UsageError(f"{data_dir} holds no examples with labellings")
    info = json.loads((Path(data_dir) / "manifest.json").read_text())
    info.update(folder=str(data_dir), clouds=len(clouds), shapes=len({c.shape_id for c in clouds}),
                labellings=int(sum(len(c.labellings) for c in clouds)),
                splits={s: len({c.shape_id for c in clouds if c.split == s}) for s in ("train", "val", "test")})
    return clouds, info


# ----------------------------------------------------------------------------------------------------------------
# commands


@click.command("train")
@click.option("--data", "data_dir", type=click.Path(exists=True, file_okay=False, path_type=Path), required=True)
@click.option("--run", "run_dir", type=click.Path(file_okay=False, path_type=Path), required=True,
              help="Checkpoint folder; an existing run with the same arguments is resumed.")
@click.option("--config", type=click.Choice(sorted(CONFIGS)), default=TrainArgs.config, show_default=True)
@click.option("--steps", type=int, default=TrainArgs.steps, show_default=True)
@click.option("--batch", type=int, default=TrainArgs.batch, show_default=True, help="Clouds per step.")
@click.option("--lr", type=float, default=TrainArgs.lr, show_default=True)
@click.option("--seed", type=int, default=TrainArgs.seed, show_default=True)
@click.option("--eval-every", type=int, default=TrainArgs.eval_every, show_default=True)
@click.option("--threads", type=int, default=TrainArgs.threads, show_default=True)
@click.option("--features", "feature_set", type=click.Choice(["all", "xyz"]), default="all", show_default=True,
              help="'xyz' zeroes the per-piece features (ablation).")
def train_command(data_dir, run_dir, config, steps, batch, lr, seed, eval_every, threads, feature_set):
    """Train the neural clustering model (resumable, deterministic given --seed)."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    clouds, info = load_clouds(data_dir)
    args = TrainArgs(config=config, steps=steps, batch=batch, lr=lr, seed=seed, eval_every=eval_every,
                     threads=threads, feature_set=feature_set)
    last = train(clouds, run_dir, args, data_info=info)
    history = torch.load(last, map_location="cpu", weights_only=False)["history"]
    click.echo(json.dumps(history[-1] if history else {}, indent=2))


@click.command("export")
@click.option("--run", "run_dir", type=click.Path(exists=True, file_okay=False, path_type=Path), required=True)
@click.option("--data", "data_dir", type=click.Path(exists=True, file_okay=False, path_type=Path), default=None,
              help="Dataset to score the held-out shapes on for the model card (default: the run's last eval).")
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Default: the usdfrac package's model/ folder.")
def export_command(run_dir, data_dir, out_dir):
    """Write the run's weights with a model card (checksum, metrics) where usdfrac loads them."""
    from usdfrac_training.export import export_run

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    card = export_run(run_dir / "last.pt", out_dir=out_dir, data_dir=data_dir)
    click.echo(f"wrote {card['weights']} ({card['size_bytes']} bytes, sha256 {card['sha256']})")
