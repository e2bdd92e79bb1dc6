"""Calibration of the impact thresholds: re-simulate stored shapes with variants of ImpactConfig.

The thresholds (σ's range, the diffusion steps h, the modal projection's energy power) depend on the
normalisation, so they are chosen by measurement: for each variant, on the physics files of a dataset (tet mesh,
modes and atoms are reused; only the impacts are redrawn), report how many distinct fractures a shape gets, how
fragment counts spread over 2-20, and how often an impact breaks the shape across its weakest cross-section
(mode 1's cut, the cheapest of all: the volume-majority fragments on its two sides differ).
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from .dataset import GeneratorConfig, load_physics
from .impacts import ImpactConfig, simulate
from usdfrac.modes import segment

VARIANTS: dict[str, dict] = {
    "default": {},
    "plain field (no modal projection)": dict(energy_power=None),
    "plain field, short diffusion": dict(energy_power=None, steps=(1e-3, 3e-3, 1e-2, 3e-2), sigma=(0.01, 0.3)),
    "energy power 1": dict(energy_power=1.0),
    "narrow sigma (0.05-0.5)": dict(sigma=(0.05, 0.5)),
}


def _majority(labels: np.ndarray, region: np.ndarray, volume: np.ndarray) -> int:
    return int(np.argmax(np.bincount(labels[region], volume[region])))


def calibrate(folder: str | Path, *, shapes: int = 10, base: ImpactConfig | None = None) -> list[dict]:
    """One row per variant of `base` (default: the dataset's own impact configuration): fractures per shape,
    fragment-count histogram (2..20), and the share of impacts (weighted by multiplicity) that break across the
    cheapest cut."""
    if base is None:
        manifest = json.loads((Path(folder) / "manifest.json").read_text())
        base = GeneratorConfig.from_json(manifest["config"]).impacts
    paths = sorted((Path(folder) / "shapes").glob("*.npz"))
    by_family: dict[str, list[Path]] = {}
    for p in paths:
        by_family.setdefault(p.stem.rsplit("_", 1)[0], []).append(p)
    chosen = [p for group in zip(*by_family.values()) for p in group][:shapes]  # families in turn
    physics = [load_physics(p) for p in chosen]
    rows = []
    for name, change in VARIANTS.items():
        config = dataclasses.replace(base, **change)
        counts, fractures, cut, necked = [], [], 0.0, 0.0
        for ph in physics:
            fr = simulate(ph.mesh, ph.modes, ph.atoms, seed=ph.meta["shape_seed"], config=config)
            counts += fr.fragment_counts.tolist()
            fractures.append(len(fr.labels))
            sides = segment(ph.modes[1], ph.mesh.pairs)
            if sides.max() == 1:
                a, v = sides == 0, ph.mesh.volume
                split = np.array([_majority(lab, a, v) != _majority(lab, ~a, v) for lab in fr.labels.astype(int)])
                impacts = fr.source < 0
                weight = fr.multiplicity[impacts]
                cut += float((split[impacts] * weight).sum())
                necked += float(weight.sum())
        histogram = np.bincount(np.asarray(counts, np.int64), minlength=21)[2:21]
        rows.append(dict(variant=name, shapes=len(physics), fractures_per_shape=float(np.mean(fractures)),
                         histogram=histogram.tolist(), neck_cut=cut / necked if necked else float("nan")))
    return rows


def markdown(rows: list[dict]) -> str:
    lines = ["| variant | fractures / shape | 2-5 | 6-10 | 11-20 | impacts breaking across the cheapest cut |",
             "|---|---:|---:|---:|---:|---:|"]
    for r in rows:
        h = np.asarray(r["histogram"], float)
        share = [h[0:4].sum() / h.sum(), h[4:9].sum() / h.sum(), h[9:].sum() / h.sum()] if h.sum() else [0, 0, 0]
        lines.append(f"| {r['variant']} | {r['fractures_per_shape']:.0f} | {share[0]:.0%} | {share[1]:.0%} | "
                     f"{share[2]:.0%} | {r['neck_cut']:.0%} |")
    return "\n".join(lines)
