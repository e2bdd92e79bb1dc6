"""The whole neural clustering step per prim, one core: features, network, sampling and post-processing.

For N = 100, 500, 1,000, 2,000 pieces (random centroids with their Delaunay graph as the contact graph), BLAS and
torch held to one thread, median of several runs:

- features:        usdfrac.features.piece_features (the spectral ones included), and the ratio against the solver
                   they used before (ARPACK shift-invert with SuperLU's default COLAMD ordering, dense below 800)
- neighbourhoods:  FPS + k-d trees (numpy/scipy), forward: the shipped network
- impact:          for an impact-conditioned model, one seed's impact: its candidates' features (a graph search
                   each), the count head's pick, the chosen one's load (one diffusion step's factorisation, as
                   for a prim's first seed) and the head (the backbone runs once for all seeds)
- sample + post:   one seed's draws, smoothing and group-count contract at K = 8 (usdfrac.cluster.neural_groupings)
                   on the shipped model's probabilities for that cloud, the median over seeds 0-9 (one seed's cost
                   varies tenfold: a draw with fewer than K groups needs cuts, an eigensolve for each group not
                   just cut from another, one with more only merges); seed 0 alone in brackets
- total:           all of it, for the shipped configuration and for the paper's reference default (random weights,
                   the same features and post-processing), and the ratio reference / shipped
- before:          the same step as it was before the group-count contract (the previous eigensolver, the draws
                   without the contract: usdfrac.cluster.neural_seeds), and the ratio before / now.

Peak memory (max RSS) is measured in a fresh subprocess per configuration, so one configuration's peak does not hide
the other's.

    python benchmarks/cluster.py [--repeats 7] [--model CANDIDATE/model.pt]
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
from types import SimpleNamespace  # noqa: E402

import numpy as np  # noqa: E402
import scipy.linalg  # noqa: E402
import scipy.sparse as sp  # noqa: E402
import torch  # noqa: E402
from scipy.sparse.linalg import eigsh  # noqa: E402

from usdfrac import features as F  # noqa: E402
from usdfrac import model as M  # noqa: E402
from usdfrac.cluster import neural_groupings, neural_seeds  # noqa: E402
from timing import timed  # noqa: E402  (benchmarks/timing.py: the script's folder is on sys.path)

SIZES = (100, 500, 1000, 2000)
SEEDS = range(10)
GROUPS = 8


def configs(model_path: str | None = None) -> dict[str, tuple[M.ModelConfig, M.PointTransformerUNet]]:
    """The shipped weights (or a candidate's, `--model`) and the paper's reference configuration beside them."""
    try:
        shipped = M.load_model(Path(model_path)) if model_path else M.shipped_model()
    except M.ModelLoadError:
        if model_path:
            raise
        torch.manual_seed(0)
        shipped = M.PointTransformerUNet(M.small_config(F.FEATURE_NAMES)).eval()
    torch.manual_seed(0)
    reference = M.PointTransformerUNet(M.reference_config(shipped.config.features, k_max=shipped.config.k_max,
                                                          impact_conditioning=shipped.config.impact_conditioning))
    return {"shipped": (shipped.config, shipped), "reference": (reference.config, reference.eval())}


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


def previous_eigenvectors(lap, mass, count):
    """The solver the spectral features used before (the baseline): dense up to 800 pieces, else ARPACK's
    shift-invert with SuperLU's default ordering."""
    n = lap.shape[0]
    if n <= 800:
        return scipy.linalg.eigh(lap.toarray(), np.diag(mass), subset_by_index=[0, count - 1])[1]
    shift = -1e-6 * lap.diagonal().mean()
    vals, vecs = eigsh(lap, k=count, M=sp.diags(mass), sigma=shift, which="LM",
                       v0=np.random.default_rng(0).standard_normal(n))
    return vecs[:, np.argsort(vals)]


def median_seconds(run, repeats: int) -> float:
    """Median wall seconds of `repeats` runs after one dropped warm-up run."""
    return timed(run, repeats, warmup=1)[0]


def time_features(n: int, repeats: int, names) -> tuple[float, float]:
    """Median seconds of usdfrac.features.piece_features on n pieces, with today's solver and the previous one."""
    inputs = random_pieces(n)
    now = median_seconds(lambda: F.piece_features(*inputs, names=names), repeats)
    current = F.smallest_eigenvectors
    F.smallest_eigenvectors = previous_eigenvectors
    try:
        before = median_seconds(lambda: F.piece_features(*inputs, names=names), repeats)
    finally:
        F.smallest_eigenvectors = current
    return now, before


def time_config(config: M.ModelConfig, net: M.PointTransformerUNet, n: int, repeats: int) -> dict[str, float]:
    """Median seconds for the neighbourhoods, the forward pass, and one seed's sampling and post-processing."""
    inputs = random_pieces(n)
    volume, pairs, areas, xyz = inputs[0], inputs[3], inputs[4], inputs[5]
    feats = torch.from_numpy(F.piece_features(*inputs, names=config.features))
    levels = M.pack([M.neighbourhoods(xyz, config)])
    # one seed's latent where the model has one (the backbone runs once for all seeds, the head once per seed)
    latents = torch.from_numpy(M.seed_latent(0, config.latent_dim))[None, None] if config.latent_dim else None
    with torch.no_grad():
        logits = net(feats, torch.tensor([GROUPS]), levels, latents).reshape(len(xyz), -1)
        probabilities = (logits[:, :GROUPS] / net.temperature).softmax(1).double()
    contacts = SimpleNamespace(pairs=pairs, area=areas)
    out = {"neighbourhoods": median_seconds(lambda: M.pack([M.neighbourhoods(xyz, config)]), repeats)}
    with torch.no_grad():
        out["forward"] = median_seconds(lambda: net(feats, torch.tensor([GROUPS]), levels, latents), repeats)
    out["impact"] = 0.0
    if config.impact_conditioning:  # one seed's candidate impacts on the centroids' hull, its pick and its head
        from scipy.spatial import ConvexHull

        hull = xyz[ConvexHull(xyz).simplices]
        x = net.backbone(feats, torch.tensor([GROUPS]), levels).detach()

        def impact_head():  # from scratch: the diffusion's factorisations too, as for a prim's first seed
            pieces = F.ObjectPieces(xyz, pairs, areas, volume, inputs[1] - inputs[2])
            with torch.no_grad():
                chosen = M.pick_impacts(net, x, levels, M.seed_impacts([0], hull, pieces), GROUPS)
                net.head_logits(x, torch.tensor([GROUPS]), levels, impacts=chosen)

        out["impact"] = median_seconds(impact_head, repeats)
    per_seed = [median_seconds(lambda: neural_groupings(probabilities.numpy(), contacts, volume, [seed]), repeats)
                for seed in SEEDS]
    out["sample"], out["sample seed 0"] = float(np.median(per_seed)), per_seed[0]
    out["sample before"] = float(np.median([median_seconds(lambda: neural_seeds(probabilities.numpy(), contacts,
                                                                                   [seed]), repeats)
                                            for seed in SEEDS]))
    return out


def real_prop_line(net: M.PointTransformerUNet, repeats: int) -> str:
    """The whole step on a real fracture: the sample creature cut into 1,000 cells, K = 8, median over seeds 0-9."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "samples"))
    from build_samples import creature

    from usdfrac.fracture import fracture, sample_sites
    from usdfrac.model import group_probabilities
    from usdfrac.solid import Solid

    mesh = creature().to_mesh64()
    solid = Solid(np.asarray(mesh.vert_properties)[:, :3], np.asarray(mesh.tri_verts, dtype=np.int64))
    fr = fracture(solid, sample_sites(solid, 1000, seed=0))
    volume = np.array([p.volume for p in fr.pieces])

    def step(seed):
        neural_groupings(group_probabilities(fr, GROUPS, model=net, seeds=[seed])[0], fr.contacts, volume, [seed])

    per_seed = [median_seconds(lambda: step(seed), max(1, repeats // 2)) for seed in SEEDS]
    return (f"sample creature, {len(fr.pieces)} pieces, K = {GROUPS}: the whole step (features, network, sampling, "
            f"post-processing) {np.median(per_seed) * 1e3:.1f} ms, median over seeds 0-9 (slowest seed "
            f"{max(per_seed) * 1e3:.1f} ms)")


def peak_memory_mib(name: str, model_path: str | None) -> dict[str, float]:
    """Max RSS of a fresh process that runs the config at the largest N, and its growth over the imports alone."""
    model = ["--model", model_path] if model_path else []
    out = subprocess.run([sys.executable, __file__, "--peak", name, *model], capture_output=True, text=True,
                         check=True)
    return json.loads(out.stdout)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--sizes", default=",".join(map(str, SIZES)))
    parser.add_argument("--model", help="a candidate's model.pt (with its model.json) to time instead of the shipped one")
    parser.add_argument("--peak", help=argparse.SUPPRESS)
    args = parser.parse_args()
    torch.set_num_threads(1)
    cfgs = configs(args.model)
    if args.peak:
        config, net = cfgs[args.peak]
        before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # python + torch + usdfrac imported
        time_config(config, net, max(SIZES), 1)
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        print(json.dumps({"peak_mib": peak, "above_imports_mib": peak - before}))
        return
    params = {k: sum(p.numel() for p in net.parameters()) for k, (_, net) in cfgs.items()}
    print(f"torch {torch.__version__}, 1 thread (BLAS too), K = {GROUPS}; shipped {cfgs['shipped'][0].widths} "
          f"{params['shipped'] / 1e6:.2f}M params, reference {cfgs['reference'][0].widths} "
          f"{params['reference'] / 1e6:.2f}M params")
    print(f"{'N':>5} | {'features ms (previous solver)':>29} | {'nbhd ms':>7} | {'forward ms':>10} | {'impact ms':>9} | "
          f"{'sample+post ms (seed 0)':>23} | {'total ms':>8} | {'reference total ms':>18} | ref/shipped | "
          "before ms (before/now)")
    for n in [int(s) for s in args.sizes.split(",")]:
        features, previous = time_features(n, args.repeats, cfgs["shipped"][0].features)
        s, r = (time_config(*cfgs[k], n, args.repeats) for k in ("shipped", "reference"))
        total = {k: features + t["neighbourhoods"] + t["forward"] + t["impact"] + t["sample"]
                 for k, t in (("shipped", s), ("reference", r))}
        before = previous + s["neighbourhoods"] + s["forward"] + s["sample before"]
        cell = f"{features * 1e3:6.1f} ({previous * 1e3:6.1f}, {previous / features:4.1f}x)"
        print(f"{n:>5} | {cell:>29} | {s['neighbourhoods'] * 1e3:7.1f} | {s['forward'] * 1e3:10.1f} | "
              f"{s['impact'] * 1e3:9.1f} | "
              f"{s['sample'] * 1e3:9.1f} ({s['sample seed 0'] * 1e3:7.1f})      | {total['shipped'] * 1e3:8.1f} | {total['reference'] * 1e3:18.1f} | "
              f"{total['reference'] / total['shipped']:10.2f}x | "
              f"{before * 1e3:7.1f} ({before / total['shipped']:4.2f}x)",
              flush=True)
    print(real_prop_line(cfgs["shipped"][1], args.repeats), flush=True)
    mem = {k: peak_memory_mib(k, args.model) for k in cfgs}
    print(f"peak RSS at N = {max(SIZES)}: shipped {mem['shipped']['peak_mib']:.0f} MiB "
          f"(+{mem['shipped']['above_imports_mib']:.0f} over the imports), reference {mem['reference']['peak_mib']:.0f} "
          f"MiB (+{mem['reference']['above_imports_mib']:.0f})")


if __name__ == "__main__":
    main()
