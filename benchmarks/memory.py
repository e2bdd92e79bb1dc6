"""Calibrate the memory guard: pipeline.estimate_memory against the measured peak of real runs.

Each case fractures one tagged sphere (a triangle count, a cell count, levels, clustering) with
usdfrac.process in a fresh process, whose peak resident memory the kernel reports (wait4's ru_maxrss).
Prints, per case, the estimate, the peak and their ratio, and whether it lies within 2x (0.5 .. 2).

    python benchmarks/memory.py           # 6 cases (about a minute)
    python benchmarks/memory.py --all     # all 20 cases (several minutes)

The baseline is the smallest case's peak (the interpreter and its libraries); the `over base` column
shows each case's growth over it.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# (sphere segments, cells, levels, clustering); a sphere of n segments has about n^2 / 2 triangles
CASES = [
    (32, 8, 1, "kmeans"), (32, 512, 1, "kmeans"), (64, 64, 1, "kmeans"), (64, 1024, 1, "kmeans"),
    (128, 16, 1, "kmeans"), (128, 256, 1, "kmeans"), (128, 2048, 1, "kmeans"), (192, 128, 1, "kmeans"),
    (192, 512, 2, "kmeans"), (256, 32, 1, "kmeans"), (256, 1024, 1, "kmeans"), (384, 64, 1, "kmeans"),
    (384, 512, 1, "kmeans"), (512, 16, 1, "kmeans"), (512, 256, 1, "kmeans"), (96, 256, 2, "kmeans"),
    (64, 64, 1, "neural"), (192, 256, 1, "neural"), (96, 512, 1, "voronoi"), (32, 4096, 1, "kmeans"),
]
DEFAULT = [0, 3, 5, 9, 15, 16]


def run_case(segments: int, cells: int, levels: int, clustering: str) -> dict:
    """In this (fresh) process: build the scene, estimate, fracture; returns what the parent prints."""
    sys.path.insert(0, str(ROOT / "tests"))
    from manifold3d import Manifold
    from pxr import Sdf, UsdGeom
    from usd_helpers import add_mesh, manifold_arrays, new_stage, tag_prim

    import usdfrac
    from usdfrac import discover, pipeline

    points, triangles = manifold_arrays(Manifold.sphere(1.0, segments))
    folder = Path(tempfile.mkdtemp(prefix="usdfrac-memory-"))
    stage = new_stage(folder / "scene.usda")
    prop = UsdGeom.Xform.Define(stage, "/World/Prop").GetPrim()
    tag_prim(prop, cellCount=cells, groupCount=min(8, cells), clustering=clustering, levels=levels)
    add_mesh(stage, "/World/Prop/Geom", points, triangles, uvs=False)
    stage.Save()
    (tagged,), _ = discover.discover(stage)
    estimate = pipeline.estimate_memory(tagged)
    report = usdfrac.process(folder / "scene.usda", memory_limit=1 << 50)
    del stage, prop
    Sdf.Layer  # keep pxr loaded: the peak is the whole run's
    return {"triangles": len(triangles), "estimate": estimate, "exit_code": report.exit_code,
            "pieces": report.prims[0].pieces}


def measure(case) -> dict:
    child = subprocess.Popen([sys.executable, __file__, "--one", json.dumps(case)], stdout=subprocess.PIPE,
                             cwd=ROOT, env={**os.environ, "PYTHONPATH": f"{ROOT}:{os.environ.get('PYTHONPATH', '')}"})
    out = child.stdout.read()
    _, status, usage = os.wait4(child.pid, 0)
    child.returncode = os.waitstatus_to_exitcode(status)
    if child.returncode:
        raise SystemExit(f"case {case} failed with exit status {child.returncode}")
    result = json.loads(out)
    result["peak"] = usage.ru_maxrss * 1024  # kilobytes on Linux
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--all", action="store_true", help="all 20 cases")
    parser.add_argument("--one", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:
        print(json.dumps(run_case(*json.loads(args.one))))
        return
    chosen = CASES if args.all else [CASES[i] for i in DEFAULT]
    rows = [(case, measure(case)) for case in chosen]
    base = min(result["peak"] for _, result in rows)
    mib = 2**20
    print(f"{'triangles':>9} {'cells':>5} {'lv':>2} {'clustering':>10} {'estimate':>9} {'peak':>8} {'over base':>9} "
          f"{'est/peak':>8}")
    ratios = []
    for (segments, cells, levels, clustering), result in rows:
        ratio = result["estimate"] / result["peak"]
        ratios.append(ratio)
        print(f"{result['triangles']:>9,} {cells:>5} {levels:>2} {clustering:>10} {result['estimate'] / mib:>7.0f}Mi "
              f"{result['peak'] / mib:>6.0f}Mi {(result['peak'] - base) / mib:>7.0f}Mi {ratio:>8.2f}"
              f"{'' if 0.5 <= ratio <= 2 else '  OUTSIDE 2x'}")
    inside = sum(0.5 <= r <= 2 for r in ratios)
    print(f"{inside}/{len(ratios)} cases within 2x; estimate/peak from {min(ratios):.2f} to {max(ratios):.2f} "
          f"(baseline peak {base / mib:.0f} MiB)")


if __name__ == "__main__":
    main()
