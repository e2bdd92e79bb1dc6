"""Export a training run's weights into the usdfrac package with a model card.

Writes three files into `usdfrac/model/` (or --out):
- model.pt       config + weights (usdfrac.model.save_model)
- model.json     the machine-readable card: SHA-256 of model.pt (verified by usdfrac.model.load_model), architecture,
                 features, training arguments, the dataset's provenance (generator version), held-out metrics, date
- MODEL_CARD.md  the same for people
"""
from __future__ import annotations

import datetime
import json
import logging
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

import usdfrac
from usdfrac import model as M
from usdfrac_training.train import load_checkpoint

log = logging.getLogger(__name__)


def held_out_metrics(model: M.PointTransformerUNet, clouds, *, split: str = "test") -> dict:
    """Set scores on the clouds of one held-out split's shapes, overall and per family."""
    from usdfrac_training.train import mean_scores, score_cells

    held = [c for c in clouds if c.split == split]
    cells = score_cells(model, held)
    per_family = {f: mean_scores([cell for cell in cells if cell[0].family == f])
                  for f in sorted({c.family for c in held})}
    return {"overall": mean_scores(cells), "per_family": per_family, "clouds": len(held), "cells": len(cells),
            "shapes": len({c.shape_id for c in held}), "split": split, "shape_ids": sorted({c.shape_id for c in held})}


TEMPERATURES = (1.5, 1.0, 0.7, 0.5, 0.35, 0.25)
# Samples must first look like physics (plausibility), then cover as much of it as they can: the temperature is
# the one with the best coverage among those whose samples are at most this much (ARI) less plausible than the
# most plausible temperature's on the validation shapes. Coverage alone picks the hottest T, whose samples are least
# plausible. The margin is relative because the plausibility a model reaches depends on which clouds are scored: an
# absolute floor of 0.6 chose T 1.0 for the 0.2.0 weights and T 0.25 (the most plausible, none reaching 0.6) for a
# model whose every T scored 0.59-0.60, losing 0.01 of coverage and 0.05 of diversity for 0.005 of plausibility.
PLAUSIBILITY_MARGIN = 0.05


def choose_temperature(calibration: dict[float, dict]) -> float:
    """The sampling temperature from calibrate_temperature's scores (see PLAUSIBILITY_MARGIN)."""
    best = max(s["plausibility"] for s in calibration.values())
    plausible = [t for t, s in calibration.items() if s["plausibility"] >= best - PLAUSIBILITY_MARGIN]
    return max(plausible, key=lambda t: (calibration[t]["coverage"], t))


def calibrate_temperature(model: M.PointTransformerUNet, clouds, *, limit: int = 40) -> dict[float, dict]:
    """Set scores on (at most `limit`) validation clouds for each sampling temperature T of softmax(logits / T).

    Scored with the runtime's sampler (usdfrac.cluster.neural_seeds at T): a lower T trades diversity for coherent
    groups, a higher one the reverse."""
    from usdfrac_training.train import evaluate

    picked = [clouds[i] for i in np.random.default_rng(0).permutation(len(clouds))[:limit]]
    scores = {}
    for t in TEMPERATURES:
        model.temperature = t
        scores[t] = evaluate(model, picked)
        log.info("temperature %.2f: %s", t, scores[t])
    return scores


def _data_summary(data: dict) -> str:
    counts = ", ".join(f"{k} {data[k]}" for k in ("clouds", "shapes", "labellings") if k in data)
    return (f"- folder `{data.get('folder')}`, generator version {data.get('generator_version')}: {counts}; shapes per "
            f"split {data.get('splits')}\n- generator configuration: `{json.dumps(data.get('config'), sort_keys=True)}`")


def _clouds(metrics: dict) -> str:
    clouds = metrics.get("clouds")
    return f"{clouds} clouds" if isinstance(clouds, int) else "the clouds of the run's last evaluation"


def render_card(card: dict) -> str:
    cfg, metrics = card["config"], card["held_out_metrics"]
    rows = [("overall", metrics.get("overall", {}))] + sorted(metrics.get("per_family", {}).items())
    table = "\n".join(f"| {name} | {m.get('plausibility', float('nan')):.3f} | {m.get('coverage', float('nan')):.3f} "
                      f"| {m.get('diversity', float('nan')):.3f} |" for name, m in rows)
    if "temperature_calibration" in metrics:
        temperature = (f"chosen on\n  the validation shapes as the one with the best coverage among those at most "
                       f"{PLAUSIBILITY_MARGIN} less plausible\n  than the most plausible one, see model.json")
    else:
        temperature = "not calibrated at this export (no --data):\n  the default"
    curve = "\n".join(f"| {h['step']} | {h['loss']:.4f} | {h.get('plausibility', float('nan')):.3f} | "
                      f"{h.get('coverage', float('nan')):.3f} | {h.get('diversity', float('nan')):.3f} |"
                      for h in card["training"]["history"])
    return f"""# usdfrac neural clustering model

Point Transformer U-Net (Zhao et al. 2021) as in Kim, Park, Lee, "Neural Clustering for Prefractured Mesh Generation
in Real-time Object Destruction" (SIGGRAPH Asia 2024): per piece of a Voronoi fracture, a softmax over K group slots.
Trained and exported with `usdfrac-train train` / `usdfrac-train export`; loaded by `usdfrac.model.load_model`,
which refuses the weights unless their SHA-256 matches `model.json`.

- weights: `{card['weights']}`, {card['size_bytes']:,} bytes, SHA-256 `{card['sha256']}`
- exported: {card['date']} with torch {card['torch']}
- architecture: {len(cfg['widths'])} levels, widths {cfg['widths']}, encoder blocks {cfg['blocks']}, strides
  {cfg['strides']}, neighbours {cfg['neighbours']}, share_planes {cfg['share_planes']}, decoder blocks
  {cfg['decoder_blocks']} per stage, LayerNorm, {card['parameters']:,} parameters, up to {cfg['k_max']} groups
- inputs per piece: centroid in the unit-cube frame of the centroids, {', '.join(card['features'])}
  (usdfrac/features.py defines them; the spectral ones are the contact graph's smallest Laplacian eigenvectors);
  the requested K (encoding "{cfg.get('group_count_encoding', 'fraction')}", see usdfrac.model.ModelConfig)
- sampling temperature T = {card['sampling_temperature']} (group_probabilities returns softmax(logits / T); {temperature})
- loss: Σ_ij −A log S − (1−A) log(1−S) + 0.1 S with S = P Pᵀ (divided by n²)
{chr(10) + card["notes"].strip() + chr(10) if card.get("notes") else ""}
## Training data

{_data_summary(card['training']['data'])}

Scored on the "{metrics.get('split')}" split of the dataset ({metrics.get('shapes')} shapes, {_clouds(metrics)}, never
trained on): {', '.join(metrics.get('shape_ids', []))}

Training runs, first to last (a run started with `--init` continues the one before it):

{_lineage_lines(card['training']['lineage'])}

## Held-out set scores (ARI; 10 seeded samples per cloud and K, drawn by usdfrac's sampler: coupled draws at T, two smoothing passes over the contact graph, split into connected groups, drawn again when that leaves one group)

| split | plausibility | coverage | diversity |
|---|---|---|---|
{table}

## Training curve (scored while training on the run's monitor split "{card['training']['monitor_split']}", T = 1)

| step | loss | plausibility | coverage | diversity |
|---|---|---|---|---|
{curve}

{"## Against the baselines (the evaluation harness, same cells for every method)" + chr(10) * 2 + card["comparison"]
   if card["comparison"] else ""}
## Limits

Trained on procedural shapes generated by usdfrac_training (fracture modes, Sellán et al. 2023), not on Breaking
Bad; 1 to {cfg['k_max']} groups accepted, group counts outside the training data's range are extrapolation.
"""


def lineage(ckpt: dict) -> list[dict]:
    """The runs a checkpoint was trained through, first to last: each one's arguments, steps, data and training
    shapes (a run started with --init continues the checkpoint it names, which must still be there)."""
    runs, earlier = [ckpt], []
    while runs[0]["args"].get("init"):
        start = Path(runs[0]["args"]["init"])
        try:
            previous = load_checkpoint(start)
            if "state_dict" in previous:  # exported weights: their model card holds the runs that made them
                earlier = json.loads((start.parent / M.CARD_NAME).read_text())["training"]["lineage"]
                break
        except (OSError, ValueError, KeyError) as error:
            raise ValueError(f"cannot trace the training back through {start}: {error}") from error
        runs.insert(0, previous)
    return earlier + [{"args": r["args"], "steps": r["step"], "train_shapes": r["train_shapes"],
                       "data": {k: r["data"].get(k) for k in ("folder", "generator_version", "clouds", "shapes",
                                                              "labellings")}}
                      for r in runs]


def _lineage_lines(runs: list[dict]) -> str:
    return "\n".join(f"{i + 1}. {r['steps']} steps on {r['data'].get('shapes')} shapes ({len(r['train_shapes'])} for "
                     f"training, {r['data'].get('clouds')} clouds): `{json.dumps(r['args'], sort_keys=True)}`"
                     for i, r in enumerate(runs))


def export_run(checkpoint: Path, *, out_dir: Path | None = None, data_dir: Path | Sequence[Path] | None = None,
               comparison: Path | None = None, notes: Path | None = None) -> dict:
    """Write model.pt, model.json and MODEL_CARD.md for the run's checkpoint; returns the card.

    comparison: a markdown report of the evaluation harness (`usdfrac-train eval --report`), quoted in the card;
    notes: markdown put near the card's top (the verdict: how the weights compare, which method is the default)."""
    ckpt = load_checkpoint(checkpoint)
    config = M.ModelConfig.from_dict(ckpt["config"])
    model = M.PointTransformerUNet(config)
    model.load_state_dict(ckpt["model"])
    model.eval()
    runs = lineage(ckpt)
    if data_dir is not None:
        from usdfrac_training.train import load_clouds

        clouds, _ = load_clouds(data_dir, impacts=model.config.impact_conditioning)
        trained_on = {shape for run in runs for shape in run["train_shapes"]}
        leaked = sorted({c.shape_id for c in clouds if c.split != "train"} & trained_on)
        if leaked:
            raise ValueError(f"held-out shapes were trained on: {', '.join(leaked)}")
        validation = [c for c in clouds if c.split == "val"]
        if not validation:
            raise ValueError(f"{data_dir} has no validation shapes to choose the sampling temperature on")
        calibration = calibrate_temperature(model, validation)
        model.temperature = choose_temperature(calibration)
        metrics = dict(held_out_metrics(model, clouds, split="test"), temperature_calibration=calibration)
    else:
        last = ckpt["history"][-1] if ckpt["history"] else {}
        metrics = {"overall": {k: last[k] for k in ("plausibility", "coverage", "diversity") if k in last},
                   "split": ckpt["monitor_split"], "shape_ids": ckpt["monitor_shapes"],
                   "shapes": len(ckpt["monitor_shapes"]),
                   "clouds": "(the run's last evaluation)"}
    out_dir = Path(out_dir) if out_dir is not None else Path(usdfrac.__file__).parent / "model"
    out_dir.mkdir(parents=True, exist_ok=True)
    weights = out_dir / M.WEIGHTS_NAME
    sha = M.save_model(model, weights)
    card = {
        "format": M.CHECKPOINT_FORMAT, "weights": M.WEIGHTS_NAME, "sha256": sha, "size_bytes": weights.stat().st_size,
        "config": config.to_dict(), "parameters": int(sum(p.numel() for p in model.parameters())),
        "features": list(config.features), "sampling_temperature": model.temperature, "date": datetime.date.today().isoformat(), "torch": torch.__version__,
        "training": {"args": ckpt["args"], "steps": ckpt["step"], "data": ckpt["data"],
                     "monitor_split": ckpt["monitor_split"], "history": ckpt["history"],
                     "train_shapes": ckpt["train_shapes"], "lineage": runs},
        "held_out_metrics": metrics,
        "comparison": Path(comparison).read_text() if comparison is not None else None,
        "notes": Path(notes).read_text() if notes is not None else None,
    }
    (out_dir / M.CARD_NAME).write_text(json.dumps(card, indent=2, sort_keys=True, default=_plain) + "\n")
    (out_dir / "MODEL_CARD.md").write_text(render_card(card))
    log.info("exported %s (%d bytes, sha256 %s)", weights, card["size_bytes"], sha)
    return card


def _plain(value):
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"not JSON-serialisable: {type(value)}")
