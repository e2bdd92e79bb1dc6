"""Voronoi fracture: batched booleans (one per cell colour) against the textbook loop of one boolean per cell.

On manifold3d spheres of about 20k and 200k triangles (with UVs and normals) and 64, 256 and 1,024 sites from
`sample_sites`, three measurements, each in a fresh subprocess so its peak memory (max RSS) is its own:

    fracture   usdfrac.fracture.fracture end to end (cells, booleans, pieces, attributes, contact graph)
    batched    its booleans alone: the solid intersected with each colour's compound of cells
    per-cell   the textbook loop: the solid intersected with each cell, on the same cells

Times are medians of --repeats runs (the per-cell loop runs once where it takes long), wall-clock seconds with the
process's CPU seconds in brackets: manifold3d runs on all cores, and on a shared machine CPU time is the steadier
measure of work. The speed-ups per-cell / fracture and per-cell / batched are of wall-clock times.

    python benchmarks/fracture.py [--quick] [--repeats 3]
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import resource
import subprocess
import sys

import manifold3d
import numpy as np

from timing import timed

from usdfrac import fracture as F
from usdfrac.solid import Solid

# Circular segments of manifold3d spheres: a sphere of s segments has s * s / 2 triangles.
SPHERES = {"20k": 200, "200k": 632}
SITES = (64, 256, 1024)
METHODS = ("fracture", "batched", "per-cell")
SLOW_BASELINE_S = 10.0  # above this, the per-cell loop runs once


def sphere(segments: int) -> Solid:
    """A unit sphere with spherical-projection UVs and smooth normals per corner."""
    mesh = manifold3d.Manifold.sphere(1.0, segments).to_mesh64()
    positions = np.array(mesh.vert_properties)[:, :3]
    triangles = np.array(mesh.tri_verts, dtype=np.int64)
    corners = positions[triangles]
    normals = corners / np.linalg.norm(corners, axis=2, keepdims=True)
    uvs = np.stack([np.arctan2(normals[..., 1], normals[..., 0]) / (2 * np.pi), np.arccos(normals[..., 2]) / np.pi],
                   axis=-1)
    return Solid(positions, triangles, uvs, normals)


def measure(method: str, segments: int, count: int, repeats: int) -> dict:
    """Run one method (in this process) and return its median seconds and what it produced."""
    solid = sphere(segments)
    sites = F.sample_sites(solid, count, seed=0)
    info: dict = {"triangles": len(solid.triangles)}
    if method == "fracture":
        def run():
            fresh = dataclasses.replace(solid)  # a Solid builds its manifold once: time that build too
            info["pieces"] = len(F.fracture(fresh, sites).pieces)
    else:
        lo, hi = solid.bounds
        margin = 0.05 * solid.size
        cells = F._voronoi_cells(sites, lo - margin, hi + margin, F._VERTEX_MERGE_TOLERANCE * solid.size)
        target = F._SolidManifold.build(solid).manifold
        if method == "batched":
            colours = range(cells.colour.max() + 1)
            cutters = [F._cells_manifold(cells, np.flatnonzero(cells.colour == c)) for c in colours]
        else:
            cutters = [F._cells_manifold(cells, [c]) for c in range(count)]
        info["cutters"] = len(cutters)

        def run():
            info["output_triangles"] = sum((target ^ cutter).num_tri() for cutter in cutters)  # num_tri evaluates
    info["seconds"], info["cpu_seconds"] = timed(run, repeats,
                                                 enough=SLOW_BASELINE_S if method == "per-cell" else np.inf)
    info["peak_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return info


def in_subprocess(method: str, segments: int, count: int, repeats: int) -> dict:
    out = subprocess.run([sys.executable, __file__, "--one", method, str(segments), str(count), "--repeats",
                          str(repeats)], capture_output=True, text=True, check=True)
    return json.loads(out.stdout)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="smoke run: the 20k sphere with 64 and 256 sites")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--one", nargs=3, metavar=("METHOD", "SEGMENTS", "SITES"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:
        method, segments, count = args.one
        print(json.dumps(measure(method, int(segments), int(count), args.repeats)))
        return

    spheres = {"20k": SPHERES["20k"]} if args.quick else SPHERES
    sites = SITES[:2] if args.quick else SITES
    repeats = 1 if args.quick else args.repeats
    print(f"cores: {os.cpu_count()}, load average: {os.getloadavg()[0]:.1f}, repeats: {repeats}")
    header = ("triangles", "sites", "pieces", "colours", "fracture s (cpu)", "batched s (cpu)", "per-cell s (cpu)",
              "x vs fracture", "x vs batched", "RSS fracture", "RSS batched", "RSS per-cell")
    print(" | ".join(header))
    for segments in spheres.values():
        for count in sites:
            r = {m: in_subprocess(m, segments, count, repeats) for m in METHODS}
            baseline = r["per-cell"]["seconds"]
            row = (f"{r['fracture']['triangles']:,}", str(count), str(r["fracture"]["pieces"]),
                   str(r["batched"]["cutters"]),
                   *(f"{r[m]['seconds']:.2f} ({r[m]['cpu_seconds']:.2f})" for m in METHODS),
                   f"{baseline / r['fracture']['seconds']:.1f}", f"{baseline / r['batched']['seconds']:.1f}",
                   *(f"{r[m]['peak_mib']:.0f} MiB" for m in METHODS))
            print(" | ".join(row), flush=True)
    print(f"load average at the end: {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
