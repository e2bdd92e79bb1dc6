"""Batch builds of a generated library, as CI runs them: the `usdfrac process` command, each run a fresh process.

The library (samples/library.py): FILES scenes in a small folder tree, PROPS tagged props each, every prop its own
solid, few cells and kmeans clustering. Runs, in order, each timed wall-clock with its peak memory (the largest
max RSS of the command and its workers):

    serial     -j 1, an empty cache                       (the baseline)
    jobs 2     -j 2, another empty cache                  (output bytes checked identical to serial)
    cached     -j 2 again on the jobs-2 cache             (every prim a hit: no extract, no fracture, no torch)
    touched    after editing every prop of one file       (only that file's prims may miss)

CPU seconds (user + system, the command and its workers) are printed beside wall times: on a shared machine the
wall-clock gain of -j 2 depends on how many cores are free, which the load average before and after shows.

    python benchmarks/batch.py [--files 10] [--props 5] [--cells 48] [--segments 160] [--out build/bench-batch]
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "samples"))


def run(library: Path, out: Path, cache_dir: Path, jobs: int) -> dict:
    """One `usdfrac process` run in a fresh process: wall seconds, peak memory, the report."""
    report = out.with_suffix(".report.json")
    command = [sys.executable, "-m", "usdfrac.cli", "process", str(library), "-o", str(out), "-j", str(jobs),
               "--cache-dir", str(cache_dir), "--report", str(report)]
    started = time.perf_counter()
    # Each run's peak from its own short-lived helper, so one run's peak does not hide the next one's.
    helper = ("import resource, subprocess, sys; code = subprocess.run(sys.argv[1:], stdout=subprocess.DEVNULL)"
              ".returncode; use = resource.getrusage(resource.RUSAGE_CHILDREN); "
              "print(use.ru_maxrss, use.ru_utime + use.ru_stime); sys.exit(code)")
    done = subprocess.run([sys.executable, "-c", helper, *command], capture_output=True, text=True)
    seconds = time.perf_counter() - started
    if done.returncode != 0:
        raise SystemExit(f"usdfrac process failed ({done.returncode}):\n{done.stderr}")
    data = json.loads(report.read_text())
    prims = [(scene["inputs"][0]["path"], prim) for scene in data["scenes"] for prim in scene["prims"]]
    peak_kib, cpu = done.stdout.split()[-2:]
    return {"seconds": seconds, "peak_mib": int(peak_kib) / 1024, "cpu": float(cpu), "prims": prims}


def folder_bytes(folder: Path) -> dict[str, bytes]:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file() and not p.name.endswith(".report.json")}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--files", type=int, default=10)
    parser.add_argument("--props", type=int, default=5)
    parser.add_argument("--cells", type=int, default=48)
    parser.add_argument("--segments", type=int, default=160, help="Circular segments of the props' curves.")
    parser.add_argument("--out", type=Path, default=ROOT / "build" / "bench-batch")
    args = parser.parse_args()

    from library import build_library, scene_path
    from pxr import Sdf

    shutil.rmtree(args.out, ignore_errors=True)
    library = args.out / "library"
    build_library(library, files=args.files, props=args.props, cells=args.cells, groups=3, segments=args.segments)
    print(f"library: {args.files} files x {args.props} props = {args.files * args.props} tagged props, "
          f"{args.cells} cells, {args.segments} segments, kmeans; {os.cpu_count()} cores")

    load = os.getloadavg()
    serial = run(library, args.out / "serial", args.out / "cache-serial", jobs=1)
    parallel = run(library, args.out / "jobs2", args.out / "cache-jobs2", jobs=2)
    identical = folder_bytes(args.out / "serial") == folder_bytes(args.out / "jobs2")
    cached = run(library, args.out / "jobs2", args.out / "cache-jobs2", jobs=2)

    touched_file = scene_path(library, args.files // 2)
    layer = Sdf.Layer.FindOrOpen(str(touched_file))
    for prop in layer.GetPrimAtPath("/World").nameChildren:
        layer.GetAttributeAtPath(f"{prop.path}.usdfrac:cellCount").default = args.cells + 1
    layer.Save()
    touched = run(library, args.out / "jobs2", args.out / "cache-jobs2", jobs=2)

    def misses(result):
        return sorted({Path(scene).name for scene, prim in result["prims"] if prim["cache"] == "miss"})

    def line(name, result, note=""):
        hits = sum(prim["cache"] == "hit" for _, prim in result["prims"])
        print(f"{name:8s} {result['seconds']:7.2f} s  {result['seconds'] / serial['seconds']:6.3f} x serial  "
              f"cpu {result['cpu']:6.2f} s  peak {result['peak_mib']:5.0f} MiB  hits {hits:3d}/{len(result['prims'])}  "
              f"{note}")

    print(f"load average before: {load[0]:.1f} (1 min) on {os.cpu_count()} cores; after: {os.getloadavg()[0]:.1f}")
    print(f"{'run':8s} {'wall':>9s}  {'ratio':>14s}  {'cpu (all processes)':>13s}")
    line("serial", serial, "(baseline)")
    line("jobs 2", parallel, f"speed-up {serial['seconds'] / parallel['seconds']:.2f}x; bytes identical: {identical}")
    line("cached", cached, f"{100 * cached['seconds'] / parallel['seconds']:.1f} % of the jobs-2 cold run, "
         f"{100 * cached['seconds'] / serial['seconds']:.1f} % of serial")
    line("touched", touched, f"recomputed: {', '.join(misses(touched))} (touched {touched_file.name})")
    ok = (identical and not misses(cached) and misses(touched) == [touched_file.name]
          and cached["seconds"] < 0.05 * serial["seconds"])
    print("checks:", "pass" if ok else "FAIL")


if __name__ == "__main__":
    main()
