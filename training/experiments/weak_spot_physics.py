"""Does the ground-truth physics break a sample prop where samples/weak_spots.py checks it? (training/EVAL.md, "Weak
spots on the sample props".) Counts the K = 2..5 labellings of a `gen-data --mesh` folder that pass the prop's check
(weak_spots.CHECKS: hourglass, table, bottle, mug), as distinct labellings and by impacts (the labellings' weights):
on the folder's own tessellations (re-cut from each example's cells and site seed, mapped back to the mesh's
centimetres), then at the check's K on its own tessellations (64 cells or --cells, site seeds 0, 1, 2) labelled by
the same fractures: what a sampler of the physics' own distribution would score.

    python training/experiments/weak_spot_physics.py obj mug /tmp/sturdy_mug.obj
    usdfrac-train gen-data --out /tmp/mugphys --mesh /tmp/sturdy_mug.obj --tessellations 3
    python training/experiments/weak_spot_physics.py count /tmp/mugphys mug
    python training/experiments/weak_spot_physics.py count OLD_FOLDER mug --build mug --shape mesh_sample_mug
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "samples"))
import build_samples  # noqa: E402
import weak_spots  # noqa: E402

from usdfrac.fracture import fracture, sample_sites  # noqa: E402
from usdfrac_training.dataset import iter_dataset, load_physics  # noqa: E402
from usdfrac_training.labelling import distinct_labellings  # noqa: E402
from usdfrac_training.shapes import load_mesh, normalise  # noqa: E402


def write_obj(prop: str, path: Path) -> None:
    """The prop's mesh (as the check builds it) as a plain OBJ, in centimetres."""
    mesh = weak_spots.CHECKS[prop][0]().to_mesh()
    lines = [f"v {x} {y} {z}" for x, y, z in np.asarray(mesh.vert_properties, np.float64)[:, :3].tolist()]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in np.asarray(mesh.tri_verts).tolist()]
    path.write_text("\n".join(lines) + "\n")


def tally(fr, labellings, rows: dict, check) -> None:
    """Adds each labelling with K in `rows` to rows[K] = [distinct, passing, impacts, passing impacts]."""
    for labels, weight, k in zip(labellings.labels, labellings.weight, labellings.group_counts):
        if k in rows:
            ok = check(fr, labels.astype(np.int64))
            rows[k] += [1, ok, weight, ok * weight]


def report(title: str, rows: dict) -> None:
    print(title)
    for k, (n, ok, w, ok_w) in rows.items():
        print(f"  K = {k}: distinct {ok} / {n} ({ok / max(n, 1):.0%}), "
              f"by impacts {ok_w} / {w} ({ok_w / max(w, 1):.0%})")


def count(folder: Path, prop: str, shape_id: str | None, build: str | None, cells: int) -> None:
    builder, group_count, check = weak_spots.CHECKS[prop]
    builder = getattr(build_samples, build) if build else builder
    examples = list(iter_dataset(folder))
    shape_ids = sorted({ex.shape_id for ex in examples})
    if shape_id is None and len(shape_ids) > 1:
        raise SystemExit(f"{folder} holds {', '.join(shape_ids)}: pick one with --shape")
    shape_id = shape_id or shape_ids[0]
    examples = [ex for ex in examples if ex.shape_id == shape_id]
    source = examples[0].meta["source"]
    _, offset, scale = normalise(load_mesh(source, normalised=False).solid)
    shape = load_mesh(source)
    rows = {k: np.zeros(4, np.int64) for k in range(2, 6)}
    for ex in examples:
        fr = fracture(shape.solid, sample_sites(shape.solid, ex.meta["cells"], seed=ex.meta["site_seed"]))
        assert np.allclose([p.centroid for p in fr.pieces], ex.cloud.centroid), "not the example's tessellation"
        tally(SimpleNamespace(pieces=[SimpleNamespace(positions=p.positions / scale + offset, volume=p.volume)
                                      for p in fr.pieces]),
              ex.labels, rows, check)
    report(f"{folder}, {shape_id}: the dataset's {len(examples)} tessellations", rows)
    physics = load_physics(folder / "shapes" / f"{shape_id}.npz")
    rows = {group_count: np.zeros(4, np.int64)}
    for site_seed in (0, 1, 2):
        fr = weak_spots.cut_fracture(builder, site_seed, cells)
        tets = physics.mesh.locate((np.array([p.centroid for p in fr.pieces]) - offset) * scale)
        tally(fr, distinct_labellings(physics.fractures.labels[:, tets], np.asarray(fr.contacts.pairs, np.int64),
                                      weights=physics.fractures.multiplicity), rows, check)
    report(f"{prop}: the weak-spot check's tessellations ({cells} cells, site seeds 0, 1, 2)", rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    obj = sub.add_parser("obj", help="write a checked prop's mesh to OBJ")
    obj.add_argument("prop", choices=weak_spots.CHECKS)
    obj.add_argument("path", type=Path)
    counting = sub.add_parser("count", help="count the labellings that pass the prop's check")
    counting.add_argument("folder", type=Path)
    counting.add_argument("prop", choices=weak_spots.CHECKS, help="the check, and the prop whose tessellations it cuts")
    counting.add_argument("--build", help="another samples/build_samples.py builder for the check's tessellations")
    counting.add_argument("--cells", type=int, default=weak_spots.CELLS, help="cells of the check's tessellations")
    counting.add_argument("--shape", help="the shape id, when the folder holds several")
    args = parser.parse_args()
    if args.command == "obj":
        write_obj(args.prop, args.path)
    else:
        count(args.folder, args.prop, args.shape, args.build, args.cells)


if __name__ == "__main__":
    main()
