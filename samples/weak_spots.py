"""The weak-spot check on the sample props: does a clustering break them where they are weak?

- Hourglass, K = 2: a seed passes when at least 80 % of the contact area between the two groups lies within 10 %
  of the height of the neck (y = 16 of 0..32).
- Bottle, K = 2: a seed passes when at least 80 % of the contact area between the two groups lies on the neck
  (y = 23 to 32; the shoulder ends at 24, the lip begins at 31.5).
- Mug, K = 3 (build_samples.sturdy_mug: a hollow cup with a 1.4 cm wall and a handle tube 1.2 cm across): a seed
  passes when no group holds both a piece of the handle (wholly outside the cup's outer radius, 5) and a piece of
  the cup (wholly inside it): the handle comes off whole or in parts, never with a piece of the wall. Not the sample
  scene's mug: its 0.8 cm wall is thinner than its 1.8 cm tube, and the ground-truth physics (`usdfrac-train
  gen-data --mesh`, 3 tessellations) frees its handle in 0 of 44 distinct K = 3 labellings (0 of 514 impacts); on
  this mug in 33 of 81 (186 of 260 impacts).
- Table, K = 5 (a top and four legs): a seed passes when no group holds both a piece of the top (wholly above the
  top's underside, y = 40) and a piece of a leg (wholly below it). A piece that straddles the joint (a Voronoi cell
  holding the head of a leg and a corner of the top) can go either way: the break then runs through the leg just
  below it or through the top just above it. Classifying pieces by centroid instead (top above y = 40, legs below
  y = 34) counted such a cell (y 24-44, centroid 33) as leg and failed every seed that kept it with the top.

In the mug and table checks a piece under the minimum fragment size (usdfrac:minFragmentSize's fallback, 0.5 % of
the volume) also goes either way: every method's group-count contract merges it into the neighbour it shares most
area with, so its group says nothing about where the prop breaks. The sturdy mug's 64-cell tessellation has such a
crumb at the handle (0.01 % of the volume, touching the handle's other piece over 0.3 cm² and a root piece over
more): counted as handle, it put the cup in the handle's group in every seed of every method.

Each prop is cut as `usdfrac process` cuts it (sample cell count, usdfrac.pipeline.SITE_SEED) and, to see that a
result is not one lucky tessellation, with other site seeds too. Prints one line per (prop, method):

    python samples/weak_spots.py [--methods physics,volume-impacts,impacts,hybrid,neural,modes,kmeans,voronoi]
        [--site-seeds 3] [--model model.pt] [--cells 64]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Callable

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from build_samples import bottle, hourglass, sturdy_mug, table  # noqa: E402

from usdfrac.cluster import MIN_FRAGMENT_SIZE, cluster_seeds  # noqa: E402
from usdfrac.fracture import Fracture, fracture, sample_sites  # noqa: E402
from usdfrac.pipeline import SITE_SEED  # noqa: E402
from usdfrac.solid import Solid  # noqa: E402

CELLS = 64  # build_samples.build_scene's default cellCount
NECK_Y, HEIGHT = 16.0, 32.0
TABLE_UNDERSIDE_Y = 40.0
BOTTLE_NECK_Y = (23.0, 32.0)
MUG_RADIUS = 5.0


def cut_fracture(build, site_seed: int, cells: int = CELLS) -> Fracture:
    mesh = build().to_mesh64()
    solid = Solid(np.asarray(mesh.vert_properties)[:, :3], np.asarray(mesh.tri_verts, dtype=np.int64))
    return fracture(solid, sample_sites(solid, cells, seed=site_seed))


def cut_between(low: float, high: float) -> Callable[[Fracture, np.ndarray], bool]:
    """A check: at least 80 % of the contact area between different groups lies at heights y in [low, high]."""
    def check(fr: Fracture, labels: np.ndarray) -> bool:
        pairs, area, centroid = fr.contacts.pairs, fr.contacts.area, fr.contacts.centroid
        cut = labels[pairs[:, 0]] != labels[pairs[:, 1]]
        if not cut.any():
            return False
        near = (centroid[cut, 1] >= low) & (centroid[cut, 1] <= high)
        return float(area[cut][near].sum()) >= 0.8 * float(area[cut].sum())

    return check


cut_at_neck = cut_between(NECK_Y - 0.1 * HEIGHT, NECK_Y + 0.1 * HEIGHT)
cut_at_bottle_neck = cut_between(*BOTTLE_NECK_Y)


def counted(fr: Fracture) -> np.ndarray:
    """(n,) bool: the pieces at least the minimum fragment size, whose groups the checks read."""
    volume = np.array([p.volume for p in fr.pieces])
    return volume >= MIN_FRAGMENT_SIZE * volume.sum()


def legs_off_the_top(fr: Fracture, labels: np.ndarray) -> bool:
    low = np.array([p.positions[:, 1].min() for p in fr.pieces])
    high = np.array([p.positions[:, 1].max() for p in fr.pieces])
    tolerance = 1e-6 * TABLE_UNDERSIDE_Y
    top = set(labels[(low >= TABLE_UNDERSIDE_Y - tolerance) & counted(fr)].tolist())
    legs = set(labels[(high <= TABLE_UNDERSIDE_Y + tolerance) & counted(fr)].tolist())
    return not (top & legs)


def handle_off_the_cup(fr: Fracture, labels: np.ndarray) -> bool:
    radius = [np.hypot(p.positions[:, 0], p.positions[:, 2]) for p in fr.pieces]  # the cup's axis is y
    tolerance = 1e-6 * MUG_RADIUS
    handle = set(labels[np.array([r.min() >= MUG_RADIUS - tolerance for r in radius]) & counted(fr)].tolist())
    cup = set(labels[np.array([r.max() <= MUG_RADIUS + tolerance for r in radius]) & counted(fr)].tolist())
    return bool(handle) and not (handle & cup)


CHECKS = {"hourglass": (hourglass, 2, cut_at_neck), "table": (table, 5, legs_off_the_top),
          "bottle": (bottle, 2, cut_at_bottle_neck), "mug": (sturdy_mug, 3, handle_off_the_cup)}


def pass_rate(prop: str, method: str, *, site_seed: int = SITE_SEED, seeds=range(10), model=None,
              cells: int = CELLS) -> float:
    """Share of `seeds` whose grouping of the prop passes its check; `model` replaces the shipped weights for
    `neural`."""
    build, k, check = CHECKS[prop]
    fr = cut_fracture(build, site_seed, cells)
    labels = cluster_seeds(fr, k, method=method, seeds=list(seeds), model=model)
    return float(np.mean([check(fr, labels[s]) for s in seeds]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--methods", default="physics,volume-impacts,impacts,hybrid,neural,modes,kmeans,voronoi")
    parser.add_argument("--props", default=",".join(CHECKS), help="Comma-separated props to check.")
    parser.add_argument("--site-seeds", type=int, default=3, help="Tessellations per prop (the first is SITE_SEED).")
    parser.add_argument("--model", type=Path, help="model.pt (with its model.json) to score instead of the shipped one")
    parser.add_argument("--cells", type=int, default=CELLS, help="Voronoi cells per prop (the sample scene's: 64).")
    args = parser.parse_args()
    model = None
    if args.model:
        from usdfrac.model import load_model

        model = load_model(args.model)
    site_seeds = [SITE_SEED] + [s for s in range(args.site_seeds + 1) if s != SITE_SEED][:args.site_seeds - 1]
    print("| prop | K | method | pass rate, usdfrac's tessellation | mean over", len(site_seeds), "tessellations |")
    print("|---|---:|---|---:|---:|")
    for prop in args.props.split(","):
        k = CHECKS[prop][1]
        for method in args.methods.split(","):
            rates = [pass_rate(prop, method, site_seed=s, model=model, cells=args.cells) for s in site_seeds]
            print(f"| {prop} | {k} | {method} | {rates[0]:.1f} | {np.mean(rates):.2f} |", flush=True)


if __name__ == "__main__":
    main()
