"""Extraction (triangulate, refine, weld, repair, validate) against the fracture of the same prim at 64 cells.

Two chess-like props from samples/chess_defects.py, each measured in a fresh subprocess so its peak memory (max RSS)
is its own:

    king    one 20k-quad catmullClark cage, refined by one level to about 160k triangles
    shells  five stacked polygonal shells that touch (a rook, 384 segments, 14 rings per cap and side, about
            155k triangles): fused into one solid (welded at their flat contacts)

Per prop: extract's time per stage (from cProfile's cumulative times of the stage functions, in a separate profiled
run, so they add up to more than the plain total), the plain extract total, the fracture at 64 cells (sites
sampled and cut, `usdfrac.fracture`) as the baseline, and the ratio extract / fracture (issue 10 asks for <= 1).
Times are wall-clock seconds, median of --repeats runs, with the process's CPU seconds in brackets.

    python benchmarks/extract.py [--repeats 3] [--quick]
"""
from __future__ import annotations

import argparse
import cProfile
import json
import pstats
import resource
import subprocess
import sys
from pathlib import Path


sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "samples"))

from chess_defects import cage_with_quads, rook_shells  # noqa: E402
from timing import timed  # noqa: E402

from usdfrac.discover import SourceMesh  # noqa: E402
from usdfrac.extract import extract  # noqa: E402
from usdfrac.fracture import fracture, sample_sites  # noqa: E402

# Stage functions whose cumulative time is reported (module, function); missing ones (older code) are skipped.
STAGES = [("extract", "_subdivide"), ("extract", "weld"), ("repair", "weld_boundary"),
          ("repair", "drop_duplicate_faces"), ("repair", "pair_edges"), ("repair", "split_non_manifold"),
          ("repair", "orient_consistently"), ("repair", "fill_holes"), ("repair", "plan_shells"),
          ("repair", "winding_numbers"), ("repair", "flat_contacts"), ("repair", "weld_flat_contacts"),
          ("repair", "touching_shells"), ("repair", "_facing_faces"), ("repair", "_slab"), ("repair", "unite"),
          ("repair", "united_surface"),
          ("repair", "repair_surface"), ("extract", "_check_edges"), ("extract", "_check_volume_and_overlaps"),
          ("solid", "manifold")]


def props(quick: bool) -> dict:
    quads = 4000 if quick else 20000
    segments, rings = (192, 8) if quick else (384, 14)
    king = cage_with_quads(quads)
    return {
        "king": [SourceMesh("/King/Geom", *king, False, "catmullClark")],
        "shells": [SourceMesh(f"/Rook/Shell_{k}", *shell, False, "none")
                   for k, shell in enumerate(rook_shells(segments=segments, rings=rings))],
    }


def measure(name: str, repeats: int, quick: bool) -> dict:
    meshes = props(quick)[name]
    solid, repairs = extract(meshes, prim=f"/{name}")
    extract_s = timed(lambda: extract(meshes, prim=f"/{name}"), repeats)
    sites = sample_sites(solid, 64, seed=0)
    fracture_s = timed(lambda: fracture(solid, sample_sites(solid, 64, seed=0)), repeats)
    profile = cProfile.Profile()
    profile.enable()
    extract(meshes, prim=f"/{name}")
    profile.disable()
    stats = pstats.Stats(profile).stats
    stages = {}
    for module, function in STAGES:
        found = [value[3] for (path, _, func), value in stats.items() if func == function and
                 path.endswith(f"usdfrac/{module}.py")]
        if found:
            stages[f"{module}.{function}"] = sum(found)
    return {"name": name, "cage_faces": sum(len(m.face_counts) for m in meshes), "triangles": len(solid.triangles),
            "repairs": {r.code: r.count for r in repairs}, "pieces": len(fracture(solid, sites).pieces),
            "extract": extract_s, "fracture": fracture_s, "stages": stages,
            "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--quick", action="store_true", help="smaller props (4k quads; 192 segments, 8 rings)")
    parser.add_argument("--one", help=argparse.SUPPRESS)  # internal: measure one prop in this process
    args = parser.parse_args()
    if args.one:
        print(json.dumps(measure(args.one, args.repeats, args.quick)))
        return
    for name in ("king", "shells"):
        command = [sys.executable, __file__, "--one", name, "--repeats", str(args.repeats)] + ["--quick"] * args.quick
        row = json.loads(subprocess.run(command, check=True, capture_output=True, text=True).stdout)
        (wall, cpu), (f_wall, f_cpu) = row["extract"], row["fracture"]
        print(f"{name}: {row['cage_faces']:,} cage faces -> {row['triangles']:,} triangles, repairs {row['repairs']}, "
              f"{row['pieces']} pieces at 64 cells; peak RSS {row['peak_rss_mib']:.0f} MiB")
        for stage, seconds in row["stages"].items():
            print(f"    {stage:<40} {seconds:7.3f} s (profiled)")
        print(f"    extract {wall:.2f} s [{cpu:.2f} cpu]   fracture(64) {f_wall:.2f} s [{f_cpu:.2f} cpu]   "
              f"extract / fracture = {wall / f_wall:.2f}")


if __name__ == "__main__":
    main()
