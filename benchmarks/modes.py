"""What warm-starting the fracture-mode linear programs saves: `usdfrac.modes.fracture_modes` (one HiGHS instance per
mode sequence, each solve from the last one's basis) against the same modes solved cold, one `scipy.optimize.linprog`
dual simplex per LP (usdfrac 0.6.3 and before), on the ~1,000-cell volume mesh that the default `physics` builds for
each prim (usdfrac.voxels), and on the piece contact graphs of the sample creature (`impacts`), one core. Per graph:
both wall times (CPU seconds agree), their ratio, the largest difference between the two sets of modes and whether
their atoms agree (the LPs of a symmetric prop have several optimal vertices: there they may differ, each as cheap),
and the peak memory (max RSS) of the whole run.

    python benchmarks/modes.py [--props cube,sphere,bottle,creature,mug] [--pieces 64,256] [--repeats 1]
"""
from __future__ import annotations

import os

for _name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):  # before numpy loads BLAS
    os.environ[_name] = "1"

import argparse  # noqa: E402
import resource  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from manifold3d import Manifold  # noqa: E402
from scipy.optimize import linprog  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "samples"))
import build_samples  # noqa: E402

from usdfrac import modes  # noqa: E402
from usdfrac.cluster import VOLUME_CELLS, VOLUME_KEEP_SHARE, VOLUME_REFINE, piece_graph_modes  # noqa: E402
from usdfrac.fracture import fracture, sample_sites  # noqa: E402
from usdfrac.solid import Solid  # noqa: E402
from usdfrac.voxels import voxelise  # noqa: E402
from timing import timed  # noqa: E402  (benchmarks/timing.py: the script's folder is on sys.path)

PROPS = {"cube": lambda: Manifold.cube([1, 1, 1], True), "sphere": lambda: Manifold.sphere(0.5, 64),
         "bottle": build_samples.bottle, "creature": build_samples.creature, "mug": build_samples.mug}


def cold_modes(volume, pairs, weight, centroid, *, count=20, iterations=3, tolerance=1e-6) -> np.ndarray:
    """The baseline: `iter_modes`' iteration with each LP built and solved from scratch."""
    n = len(volume)
    found = [np.ones(n)]
    for guess in modes.starting_guesses(volume, pairs, weight, centroid, min(n - 1, count + 6))[1:]:
        if len(found) == count:
            break
        basis = np.array(found)
        c = modes._rms_normalise(guess - basis.T @ ((basis @ (volume * guess)) / (basis ** 2 @ volume)), volume)
        u = None
        for _ in range(iterations):
            objective, a_eq, b_eq, bounds = modes.mode_lp(volume, pairs, weight, basis, c)
            res = linprog(objective, A_eq=a_eq, b_eq=b_eq, bounds=bounds, method="highs-ds")
            if res.status != 0:
                break
            u = modes._rms_normalise(res.x[:n], volume)
            if float((u - c) ** 2 @ volume) < tolerance * volume.sum():
                break
            c = u
        if u is not None:
            found.append(u)
    return np.array(found)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--props", default=",".join(PROPS))
    parser.add_argument("--pieces", default="64,256", help="cell counts of the creature's piece graphs")
    parser.add_argument("--repeats", type=int, default=1)
    args = parser.parse_args()
    graphs = {}
    for name in args.props.split(","):
        mesh = PROPS[name]().to_mesh64()
        solid = Solid(np.asarray(mesh.vert_properties)[:, :3], np.asarray(mesh.tri_verts, dtype=np.int64))
        cells = voxelise(solid, target_cells=VOLUME_CELLS, refine=VOLUME_REFINE, keep_share=VOLUME_KEEP_SHARE)
        graphs[f"{name} volume mesh"] = (cells.volume, cells.pairs, cells.face_area, cells.centroid)
    mesh = build_samples.creature().to_mesh64()
    solid = Solid(np.asarray(mesh.vert_properties)[:, :3], np.asarray(mesh.tri_verts, dtype=np.int64))
    for count in filter(None, args.pieces.split(",")):
        piece_graph = piece_graph_modes(fracture(solid, sample_sites(solid, int(count), seed=0)))  # as `impacts`'
        graphs[f"creature, {count} pieces"] = (piece_graph.volume, piece_graph.pairs, piece_graph.area,
                                               piece_graph.centroid)
    print(f"{'graph':>22} | cells | cold s | warm s | cold / warm | max |mode diff| | atoms agree")
    for name, graph in graphs.items():
        pairs = graph[1]
        result = {}
        cold, _ = timed(lambda: result.update(cold=cold_modes(*graph)), args.repeats)
        warm, _ = timed(lambda: result.update(warm=modes.fracture_modes(*graph).values), args.repeats)
        a, b = result["cold"], result["warm"]
        same = len(a) == len(b)
        gap = float(np.abs(a - b).max()) if same else float("nan")
        atoms = same and bool((modes.segment(a, pairs) == modes.segment(b, pairs)).all())
        print(f"{name:>22} | {len(graph[0]):5d} | {cold:6.2f} | {warm:6.2f} | {cold / warm:10.2f}x | "
              f"{gap:18.1e} | {'yes' if atoms else 'no'}", flush=True)
    print(f"peak memory (max RSS): {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB")


if __name__ == "__main__":
    main()
