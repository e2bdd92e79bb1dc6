"""What the physics costs per prim: `impacts` (and `hybrid`, half of whose seeds it makes) and `physics` (the default:
half `impacts`, half `volume-impacts`) against `modes` and `neural`, one core, on the sample creature cut into N = 64
(the default cellCount), 256 and 1,000 cells, K = 8, 10 seeds, each method from a fresh fracture-mode graph and
volume mesh, as the pipeline runs it once per prim. `impacts` solves all 20 fracture modes of the piece graph (one
linear program each, a few iterations); `modes` only the prefix whose atoms reach 2K, so the ratio impacts / modes is
mostly 20 modes against that prefix; `physics` adds the 20 modes of ~1,000 adaptive voxel cells (usdfrac.voxels),
whatever N. Peak memory (max RSS) of `impacts` and `physics` at the largest N is measured in a fresh subprocess each.

    python benchmarks/impacts.py [--sizes 64,256,1000] [--repeats 1]
"""
from __future__ import annotations

import os

for _name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):  # before numpy loads BLAS
    os.environ[_name] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import resource  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "samples"))
from build_samples import creature  # noqa: E402

from usdfrac import cluster  # noqa: E402
from usdfrac.fracture import fracture, sample_sites  # noqa: E402
from usdfrac.solid import Solid  # noqa: E402
from timing import timed  # noqa: E402  (benchmarks/timing.py: the script's folder is on sys.path)

GROUPS = 8
SEEDS = range(10)
METHODS = ("neural", "modes", "impacts", "hybrid", "physics")


def creature_fracture(cells: int):
    mesh = creature().to_mesh64()
    solid = Solid(np.asarray(mesh.vert_properties)[:, :3], np.asarray(mesh.tri_verts, dtype=np.int64))
    return fracture(solid, sample_sites(solid, cells, seed=0))


def cluster_once(fr, method: str) -> None:
    """One prim's clustering, every seed, from a fresh mode graph and volume mesh (nothing computed before is
    reused)."""
    cluster._VOLUME_CACHE.clear()
    cluster.cluster_groupings(fr, GROUPS, method=method, seeds=SEEDS, mode_graph=cluster.piece_graph_modes(fr))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", default="64,256,1000")
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--peak", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--peak-method", default="impacts", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.peak:
        before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # python + usdfrac imported
        cluster_once(creature_fracture(args.peak), args.peak_method)
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        print(json.dumps({"peak_mib": peak, "above_imports_mib": peak - before}))
        return
    import torch  # for neural and hybrid only: the peak above is measured without it

    torch.set_num_threads(1)
    print(f"sample creature, K = {GROUPS}, {len(SEEDS)} seeds per prim, 1 thread; seconds per prim (wall)")
    print(f"{'N':>5} | {'pieces':>6} | " + " | ".join(f"{m:>8}" for m in METHODS)
          + " | impacts/modes | hybrid/neural | physics/impacts")
    sizes = [int(s) for s in args.sizes.split(",")]
    for cells in sizes:
        fr = creature_fracture(cells)
        cluster_once(fr, "neural")  # loads the model and warms torch up
        wall = {m: timed(lambda m=m: cluster_once(fr, m), args.repeats)[0] for m in METHODS}
        print(f"{cells:>5} | {len(fr.pieces):>6} | " + " | ".join(f"{wall[m]:8.2f}" for m in METHODS)
              + f" | {wall['impacts'] / wall['modes']:12.1f}x | {wall['hybrid'] / wall['neural']:12.1f}x"
              + f" | {wall['physics'] / wall['impacts']:14.1f}x", flush=True)
    for method in ("impacts", "physics"):
        out = subprocess.run([sys.executable, __file__, "--peak", str(max(sizes)), "--peak-method", method],
                             capture_output=True, text=True, check=True)
        peak = json.loads(out.stdout)
        print(f"peak RSS of {method} at N = {max(sizes)}: {peak['peak_mib']:.0f} MiB "
              f"(+{peak['above_imports_mib']:.0f} over the imports; the fracture included)")


if __name__ == "__main__":
    main()
