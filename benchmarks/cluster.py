"""Neural clustering inference per prim: the shipped configuration beside the paper's reference default.

For N = 100, 500, 1,000, 2,000 pieces (random centroids with their Delaunay graph as the contact graph; the time
does not depend on the weights), one thread, median of several runs: the per-piece features (usdfrac.features, the
spectral ones included; the same for both configurations), the neighbourhoods (FPS + k-d tree, numpy/scipy), the
network forward, and the total; then the ratio reference / shipped. Peak memory (max RSS) is measured in a fresh subprocess per
configuration, so one configuration's peak does not hide the other's.

    python benchmarks/cluster.py [--repeats 7]
"""
from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time

import numpy as np
import torch

from usdfrac import model as M
from usdfrac.features import FEATURE_NAMES, piece_features

SIZES = (100, 500, 1000, 2000)


def configs() -> dict[str, M.ModelConfig]:
    try:
        shipped = M.shipped_model().config
    except M.ModelLoadError:
        shipped = M.small_config(FEATURE_NAMES)
    return {"shipped": shipped, "reference": M.reference_config(shipped.features, k_max=shipped.k_max)}


def random_pieces(n: int) -> tuple:
    """Arguments of usdfrac.features.piece_features for n pieces: Delaunay neighbours stand in for contacts."""
    from scipy.spatial import Delaunay

    rng = np.random.default_rng(n)
    centroids = rng.random((n, 3))
    tets = Delaunay(centroids).simplices
    pairs = np.unique(np.sort(tets[:, [[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]]].reshape(-1, 2), axis=1), axis=0)
    volume = rng.uniform(0.5, 1.5, n) / n
    return volume, 6 * volume ** (2 / 3), 3 * volume ** (2 / 3), pairs, rng.uniform(0.2, 1.0, len(pairs)) / n ** (2 / 3), \
        centroids


def time_features(n: int, repeats: int, names) -> float:
    """Median seconds of usdfrac.features.piece_features on n pieces."""
    inputs = random_pieces(n)
    times = []
    for _ in range(repeats + 1):
        t0 = time.perf_counter()
        piece_features(*inputs, names=names)
        times.append(time.perf_counter() - t0)
    return float(np.median(times[1:]))


def time_config(config: M.ModelConfig, n: int, repeats: int) -> dict[str, float]:
    """Median seconds for the neighbourhoods, the forward pass and both, on one random cloud of n points."""
    torch.manual_seed(0)
    net = M.PointTransformerUNet(config).eval()
    inputs = random_pieces(n)
    xyz, feats = inputs[-1], torch.from_numpy(piece_features(*inputs, names=config.features))
    prep, forward = [], []
    for _ in range(repeats + 1):  # the first run warms up allocators and is dropped
        t0 = time.perf_counter()
        levels = M.pack([M.neighbourhoods(xyz, config)])
        t1 = time.perf_counter()
        with torch.no_grad():
            net(feats, torch.tensor([8]), levels)
        t2 = time.perf_counter()
        prep.append(t1 - t0)
        forward.append(t2 - t1)
    prep, forward = np.median(prep[1:]), np.median(forward[1:])
    return {"neighbourhoods": prep, "forward": forward, "total": prep + forward}


def peak_memory_mib(name: str) -> dict[str, float]:
    """Max RSS of a fresh process that runs the config at the largest N, and its growth over the imports alone."""
    out = subprocess.run([sys.executable, __file__, "--peak", name], capture_output=True, text=True, check=True)
    return json.loads(out.stdout)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--peak", help=argparse.SUPPRESS)
    args = parser.parse_args()
    torch.set_num_threads(1)
    if args.peak:
        config = configs()[args.peak]
        before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # python + torch + usdfrac imported
        time_config(config, max(SIZES), 1)
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        print(json.dumps({"peak_mib": peak, "above_imports_mib": peak - before}))
        return
    cfgs = configs()
    params = {k: sum(p.numel() for p in M.PointTransformerUNet(c).parameters()) for k, c in cfgs.items()}
    print(f"torch {torch.__version__}, 1 thread; shipped {cfgs['shipped'].widths} {params['shipped'] / 1e6:.2f}M "
          f"params, reference {cfgs['reference'].widths} {params['reference'] / 1e6:.2f}M params")
    print(f"{'N':>5} | {'features ms':>11} | {'shipped ms (nbhd + fwd)':>24} | {'reference ms (nbhd + fwd)':>26} | "
          "ref/shipped (total, features included)")
    for n in SIZES:
        features = time_features(n, args.repeats, cfgs["shipped"].features)
        s, r = (time_config(cfgs[k], n, args.repeats) for k in ("shipped", "reference"))
        cell = lambda t: f"{t['total'] * 1e3:7.1f} ({t['neighbourhoods'] * 1e3:5.1f} + {t['forward'] * 1e3:6.1f})"  # noqa: E731
        ratio = (r["total"] + features) / (s["total"] + features)
        print(f"{n:>5} | {features * 1e3:11.1f} | {cell(s):>24} | {cell(r):>26} | {ratio:6.2f}x")
    mem = {k: peak_memory_mib(k) for k in cfgs}
    print(f"peak RSS at N = {max(SIZES)}: shipped {mem['shipped']['peak_mib']:.0f} MiB "
          f"(+{mem['shipped']['above_imports_mib']:.0f} over the imports), reference {mem['reference']['peak_mib']:.0f} "
          f"MiB (+{mem['reference']['above_imports_mib']:.0f})")


if __name__ == "__main__":
    main()
