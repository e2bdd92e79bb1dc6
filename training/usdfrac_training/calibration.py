"""Calibration of the impact thresholds: re-simulate stored shapes with variants of ImpactConfig.

The thresholds (σ's range, the diffusion steps h, the modal projection's energy power) depend on the
normalisation, so they are chosen by measurement: for each variant, on the physics files of a dataset (tet mesh,
modes and atoms are reused; only the impacts are redrawn), report how many distinct fractures a shape gets, how
fragment counts spread over 2-20, how often an impact breaks the shape across its weakest cross-section (mode 1's
cut, the cheapest of all: the volume-majority fragments on its two sides differ), and the variety of the ground
truth the fractures make: each shape's first Voronoi tessellation (the one gen-data writes as example t00: same
cell count and site seed) is labelled as gen-data does (labelling.label_pieces), and the diversity of the
labellings of each K (evaluate.cell_diversity, plain and weighted by impacts) is averaged over the (shape, K)
cells with at least two labellings, as `usdfrac-train stats` does for a dataset. The tessellation does not
depend on the variant, so it is made once per shape.
"""
from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from .dataset import GeneratorConfig, build_shape, load_physics, split_of
from .evaluate import diversity_by_k
from .impacts import ImpactConfig, simulate
from .labelling import label_pieces, tessellate
from usdfrac.modes import segment

# The issue-11 levers: the modal projection (energy power), the impact distribution (radius, sigma), and how many
# fractures a shape keeps (max_fractures, impacts).
VARIANTS: dict[str, dict] = {
    "default": {},
    "plain field (no modal projection)": dict(energy_power=None),
    "plain field, short diffusion": dict(energy_power=None, steps=(1e-3, 3e-3, 1e-2, 3e-2), sigma=(0.01, 0.3)),
    "energy power 0.25": dict(energy_power=0.25),
    "energy power 0.1": dict(energy_power=0.1),
    "energy power 0 (projection, no weights)": dict(energy_power=0.0),
    "energy power 1": dict(energy_power=1.0),
    "narrow sigma (0.05-0.5)": dict(sigma=(0.05, 0.5)),
    "wide sigma (0.01-0.9)": dict(sigma=(0.01, 0.9)),
    "wide radius (0.02-0.3)": dict(radius=(0.02, 0.3)),
    "max 400 fractures": dict(max_fractures=400),
    "max 800 fractures": dict(max_fractures=800),
    "6000 impacts": dict(impacts=6000),
    "6000 impacts, max 800": dict(impacts=6000, max_fractures=800),
    "energy power 0.25, max 800": dict(energy_power=0.25, max_fractures=800),
    "energy power 0.25, wide radius, max 800": dict(energy_power=0.25, radius=(0.02, 0.3), max_fractures=800),
}


def _majority(labels: np.ndarray, region: np.ndarray, volume: np.ndarray) -> int:
    return int(np.argmax(np.bincount(labels[region], volume[region])))


def _member_split(path: Path) -> str | None:
    member = path.stem.rsplit("_", 1)[-1]
    return split_of(int(member)) if member.isdigit() else None


def choose_shapes(folder: str | Path, shapes: int, split: str | None = None) -> list[Path]:
    """The first `shapes` physics files of `folder`, families in turn, optionally of one split only."""
    paths = sorted((Path(folder) / "shapes").glob("*.npz"))
    if split is not None:
        paths = [p for p in paths if (_member_split(p) or load_physics(p).meta.get("split")) == split]
    by_family: dict[str, list[Path]] = {}
    for p in paths:
        by_family.setdefault(p.stem.rsplit("_", 1)[0], []).append(p)
    longest = max((len(g) for g in by_family.values()), default=0)
    return [g[i] for i in range(longest) for g in by_family.values() if i < len(g)][:shapes]  # families in turn


def calibrate(folder: str | Path, *, shapes: int = 10, base: ImpactConfig | None = None, split: str | None = None,
              variants: list[str] | None = None, diversity: bool = True,
              progress=None) -> list[dict]:
    """One row per variant of `base` (default: the dataset's own impact configuration): fractures per shape,
    fragment-count histogram (2..20), the share of impacts (weighted by multiplicity) that break across the
    cheapest cut, the ground truth's diversity on one tessellation per shape (plain and weighted by impacts, with
    the number of (shape, K) cells) and the seconds the variant took (impacts and labelling; the shared
    tessellations are not counted). Only reads `folder`."""
    manifest = json.loads((Path(folder) / "manifest.json").read_text())
    generator = GeneratorConfig.from_json(manifest["config"])
    base = generator.impacts if base is None else base
    chosen = choose_shapes(folder, shapes, split)
    physics = [load_physics(p) for p in chosen]
    clouds = []
    if diversity:
        for ph in physics:
            meta = ph.meta
            rng = np.random.default_rng(np.random.SeedSequence([meta["shape_seed"], 1]))  # as generate_shape
            cells = rng.choice(np.asarray(generator.cells), size=generator.tessellations)
            site_seeds = rng.integers(0, 2**31 - 1, size=generator.tessellations)
            shape = build_shape(meta["family"], meta["shape_seed"], meta.get("source", ""))
            clouds.append((tessellate(shape.solid, int(cells[0]), seed=int(site_seeds[0])), int(site_seeds[0])))
    rows = []
    for name in variants or list(VARIANTS):
        config = dataclasses.replace(base, **VARIANTS[name])
        start = time.perf_counter()
        counts, fractures, cut, necked, cells = [], [], 0.0, 0.0, []
        for i, ph in enumerate(physics):
            fr = simulate(ph.mesh, ph.modes, ph.atoms, seed=ph.meta["shape_seed"], config=config,
                          mode_threshold=generator.mode_threshold)
            counts += fr.fragment_counts.tolist()
            fractures.append(len(fr.labels))
            sides = segment(ph.modes[1], ph.mesh.pairs)
            if sides.max() == 1:
                a, v = sides == 0, ph.mesh.volume
                split_ = np.array([_majority(lab, a, v) != _majority(lab, ~a, v) for lab in fr.labels.astype(int)])
                impacts = fr.source < 0
                weight = fr.multiplicity[impacts]
                cut += float((split_[impacts] * weight).sum())
                necked += float(weight.sum())
            if diversity:
                cloud, site_seed = clouds[i]
                labels = label_pieces(ph.mesh, fr.labels, cloud, weights=fr.multiplicity,
                                      min_groups=generator.min_groups, max_groups=generator.max_groups)
                cells += diversity_by_k(labels.labels.astype(np.int64), labels.weight, seed=site_seed).values()
        histogram = np.bincount(np.asarray(counts, np.int64), minlength=21)[2:21]
        d = np.asarray(cells, np.float64).reshape(-1, 2)
        rows.append(dict(variant=name, shapes=len(physics), fractures_per_shape=float(np.mean(fractures)),
                         histogram=histogram.tolist(), neck_cut=cut / necked if necked else float("nan"),
                         cells=len(d), diversity=float(d[:, 0].mean()) if len(d) else float("nan"),
                         weighted_diversity=float(d[:, 1].mean()) if len(d) else float("nan"),
                         seconds=time.perf_counter() - start))
        if progress:
            progress(rows[-1])
    return rows


def markdown(rows: list[dict]) -> str:
    header = ("| variant | fractures / shape | 2-5 | 6-10 | 11-20 | impacts breaking across the cheapest cut | "
              "GT diversity (ARI) | GT diversity, by impacts | cells | seconds |")
    lines = [header, "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        h = np.asarray(r["histogram"], float)
        share = [h[0:4].sum() / h.sum(), h[4:9].sum() / h.sum(), h[9:].sum() / h.sum()] if h.sum() else [0, 0, 0]
        lines.append(f"| {r['variant']} | {r['fractures_per_shape']:.0f} | {share[0]:.0%} | {share[1]:.0%} | "
                     f"{share[2]:.0%} | {r['neck_cut']:.0%} | {r.get('diversity', float('nan')):.2f} | "
                     f"{r.get('weighted_diversity', float('nan')):.2f} | {r.get('cells', 0)} | "
                     f"{r.get('seconds', float('nan')):.0f} |")
    return "\n".join(lines)
