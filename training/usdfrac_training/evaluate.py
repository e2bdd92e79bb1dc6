"""Score clustering methods against physics: sets of samples against sets of ground-truth fractures.

A shape's ground truth is a set of fractures (one per impact) and a method sees no impact, so single samples are
scored against the whole set. For one example (a Voronoi tessellation of a held-out shape), a group count K and
S samples drawn with seeds 0..S-1, against the deduplicated ground-truth labellings with K groups:

    plausibility = mean over samples of the best similarity to any ground-truth labelling
    coverage     = mean over ground-truth labellings of the best similarity to any sample
    diversity    = 1 - mean pairwise similarity among the samples (the ground truth's own is reported too)
    pair         = mean similarity over all (sample, ground truth) pairs: the misleading single-pair score

with similarity the adjusted Rand index (ARI) or the pairwise F1 of "same group" decisions. Samples are
deduplicated nowhere: a deterministic method scores diversity 0. The oracle sampler draws ground-truth labellings
of the same K and is scored against the *other* ones (a sample is never matched with itself): it is the ceiling a
sampler that knows the physics of other impacts reaches. A cell (example, K) is scored when it has at least two
ground-truth labellings; each example contributes up to `ks_per_example` values of K.

Methods are callables `(fracture, k, seed) -> (n,) labels` on a usdfrac Fracture, picked from `methods()`, a plain
dict: usdfrac's runtime methods exactly as the pipeline calls them, group-count contract and default minimum
fragment size included (`voronoi`, `kmeans`, `modes`: the fracture modes of the piece contact graph, atoms of the
shortest prefix with at least 2K of them merged at random, adjacent pairs drawn by contact area; `impacts`;
`volume-impacts`: the ground truth's impacts on adaptive voxel cells of the shape (usdfrac.voxels), not its tets;
`physics`: `volume-impacts` for even seeds, `impacts` for odd ones; `neural`; and `hybrid`: `neural` for even
seeds, `impacts` for odd ones),
random labels, and `modes-graph`: the shortest prefix of modes whose atoms number at least K, the smallest atom
merged into its most-touching neighbour until K remain (deterministic). Every cell also records `exact_k`, the share
of samples with exactly K groups.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Callable, Iterable, Sequence

import numpy as np

from usdfrac.cluster import cluster_groupings, hold_group_count, piece_graph_modes
from usdfrac.fracture import Fracture, fracture, sample_sites

from .dataset import Example, build_shape
from .impacts import canonical
from .labelling import split_disconnected

log = logging.getLogger(__name__)

Method = Callable[[Fracture, int, int], np.ndarray]
ORACLE = "oracle"


# ------------------------------------------------------------------------------------------------- similarity


def _contingency(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a, b = canonical(a), canonical(b)
    table = np.zeros((a.max() + 1, b.max() + 1), np.int64)
    np.add.at(table, (a, b), 1)
    return table


def _pairs(x: np.ndarray) -> np.ndarray:
    return x * (x - 1) / 2


def ari(a: np.ndarray, b: np.ndarray) -> float:
    """Adjusted Rand index of two (n,) labellings (1 when equal up to relabelling, ~0 for independent ones)."""
    table = _contingency(a, b)
    same = _pairs(table).sum()
    sa, sb = _pairs(table.sum(1)).sum(), _pairs(table.sum(0)).sum()
    expected = sa * sb / _pairs(float(len(a))) if len(a) > 1 else 0.0
    top = (sa + sb) / 2
    return 1.0 if top == expected else float((same - expected) / (top - expected))


def pair_f1(a: np.ndarray, b: np.ndarray) -> float:
    """F1 of the "same group" decisions over all piece pairs of prediction `a` against truth `b`."""
    table = _contingency(a, b)
    same = _pairs(table).sum()
    total = _pairs(table.sum(1)).sum() + _pairs(table.sum(0)).sum()
    return 1.0 if total == 0 else float(2 * same / total)


SIMILARITIES = {"ari": ari, "f1": pair_f1}


def dedup(labellings: Iterable[np.ndarray]) -> np.ndarray:
    """(L, n) distinct labellings up to relabelling, in first-seen order."""
    seen: dict[bytes, np.ndarray] = {}
    for lab in labellings:
        c = canonical(np.asarray(lab))
        seen.setdefault(c.tobytes(), c)
    return np.array(list(seen.values()))


def set_scores(samples: np.ndarray, truths: np.ndarray, *, similarity: str = "ari",
               exclude: np.ndarray | None = None, weights: np.ndarray | None = None) -> dict[str, float]:
    """Plausibility, coverage, diversity and mean pair score of (S, n) samples against (G, n) truths.

    exclude: (S, G) bool, pairs never matched (the oracle's sample with the truth it was drawn from).
    weights: (G,) how many impacts give each truth; adds `weighted_coverage`, the coverage of the truths as
    likely as the physics makes them (plain coverage counts a one-impact chip as much as a thousand-impact neck)."""
    sim = SIMILARITIES[similarity]
    matrix = np.array([[sim(s, t) for t in truths] for s in samples])  # (S, G)
    masked = np.where(exclude, -np.inf, matrix) if exclude is not None else matrix
    best_sample, best_truth = masked.max(1), masked.max(0)
    s = len(samples)
    among = [sim(samples[i], samples[j]) for i in range(s) for j in range(i + 1, s)]
    out = dict(plausibility=_finite_mean(best_sample), coverage=_finite_mean(best_truth),
               diversity=1.0 - float(np.mean(among)) if among else 0.0,
               pair=float(matrix[np.isfinite(masked)].mean()))
    if weights is not None:
        seen = np.isfinite(best_truth)
        w = np.asarray(weights, np.float64)[seen]
        out["weighted_coverage"] = float(w @ best_truth[seen] / w.sum()) if w.sum() else float("nan")
    return out


def _finite_mean(x: np.ndarray) -> float:
    x = x[np.isfinite(x)]
    return float(x.mean()) if len(x) else float("nan")


def set_diversity(labellings: np.ndarray, *, similarity: str = "ari") -> float:
    """1 - mean pairwise similarity of a set of labellings (the ground truth's own diversity)."""
    if len(labellings) < 2:
        return 0.0
    if similarity == "ari":  # every pair at once
        return 1.0 - float(pairwise_ari(labellings)[np.triu_indices(len(labellings), 1)].mean())
    sim = SIMILARITIES[similarity]
    among = [sim(labellings[i], labellings[j]) for i in range(len(labellings)) for j in range(i + 1, len(labellings))]
    return 1.0 - float(np.mean(among))


def pairwise_ari(labellings: np.ndarray) -> np.ndarray:
    """(L, L) adjusted Rand index of every pair of (L, n) labellings, vectorised (equal to `ari` pair by pair):
    all contingency tables at once as one product of one-hot matrices."""
    labellings = np.asarray(labellings)
    count, n = labellings.shape
    canon = np.array([canonical(lab) for lab in labellings]).reshape(count, n)
    k = int(canon.max()) + 1 if canon.size else 1
    onehot = np.zeros((n, count * k))
    onehot[np.repeat(np.arange(n)[None], count, 0), canon + k * np.arange(count)[:, None]] = 1.0
    table = (onehot.T @ onehot).reshape(count, k, count, k)  # [i, a, j, b]: pieces in group a of i and b of j
    same = ((table ** 2).sum(axis=(1, 3)) - n) / 2
    sizes = onehot.sum(0).reshape(count, k)
    own = _pairs(sizes).sum(1)  # (L,) same-group pairs of each labelling
    sa, sb = own[:, None], own[None, :]
    expected = sa * sb / _pairs(float(n)) if n > 1 else np.zeros((count, count))
    top = (sa + sb) / 2
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.where(top == expected, 1.0, (same - expected) / (top - expected))
    return out


DIVERSITY_CAP = 50  # labellings per (example, K) cell in `cell_diversity`


def cell_diversity(labellings: np.ndarray, weights: np.ndarray | None = None, *, cap: int = DIVERSITY_CAP,
                   seed: int = 0) -> tuple[float, float]:
    """(plain, weighted) ARI diversity of one cell's (L, n) distinct labellings, L >= 2: `set_diversity` (1 - the
    mean ARI over distinct pairs) and 1 - the mean ARI over distinct pairs weighted by w_i w_j, with (L,)
    `weights` the impacts giving each labelling (NaN without weights). At most `cap` labellings: the plain mean
    on a uniform draw without replacement (numpy's default_rng(seed)), the weighted one on the `cap` heaviest
    (ties by index), which hold most of the impacts."""
    labellings = np.asarray(labellings)
    count = len(labellings)
    if count < 2:
        return 0.0, float("nan")
    upper = np.triu(np.ones((min(count, cap),) * 2, bool), 1)
    plain_rows = np.sort(np.random.default_rng(seed).choice(count, cap, replace=False)) if count > cap \
        else np.arange(count)
    plain = 1.0 - float(pairwise_ari(labellings[plain_rows])[upper].mean())
    if weights is None:
        return plain, float("nan")
    w = np.asarray(weights, np.float64)
    heavy = np.sort(np.argsort(-w, kind="stable")[:cap])
    pair_weight = np.outer(w[heavy], w[heavy])[upper]
    similarity = pairwise_ari(labellings[heavy])[upper]
    weighted = 1.0 - float(pair_weight @ similarity / pair_weight.sum()) if pair_weight.sum() else float("nan")
    return plain, weighted


def diversity_by_k(labellings: np.ndarray, weights: np.ndarray | None = None, *, cap: int = DIVERSITY_CAP,
                   seed: int = 0) -> dict[int, tuple[float, float]]:
    """{K: cell_diversity of the labellings with K groups} for every K with at least two distinct labellings
    (as `score_example` picks a cell's truths: `counts == k`)."""
    labellings = np.asarray(labellings)
    if not len(labellings):
        return {}
    counts = labellings.max(axis=1).astype(np.int64) + 1
    out = {}
    for k in np.unique(counts):
        rows = np.flatnonzero(counts == k)
        if len(rows) >= 2:
            out[int(k)] = cell_diversity(labellings[rows], None if weights is None else np.asarray(weights)[rows],
                                         cap=cap, seed=seed + int(k))
    return out


# ---------------------------------------------------------------------------------------------------- methods


# Seeds a runtime method makes at once (the harness asks for seeds 0, 1, ... in turn).
SEED_BATCH = 10


def runtime_method(name: str, *, model=None, graphs: dict | None = None) -> Method:
    """usdfrac's clustering `name` as the pipeline runs it (usdfrac.cluster.cluster_groupings). Seeds are made
    SEED_BATCH at a time and kept for the last fracture, so the network runs once per (fracture, K). The fracture
    modes of the last fracture are kept in `graphs`, which methods may share, so each fracture's are computed once,
    as far as the methods need them (a shape's volume mesh is cached by usdfrac.cluster.volume_impacts)."""
    last: dict = {}
    graphs = {} if graphs is None else graphs

    def run(fr: Fracture, k: int, seed: int) -> np.ndarray:
        if last.get("fracture") is not fr:
            last.clear()
            last.update(fracture=fr, labels={})
        if graphs.get("fracture") is not fr:
            graphs.update(fracture=fr, graph=piece_graph_modes(fr))
        if (k, seed) not in last["labels"]:
            made = cluster_groupings(fr, k, method=name, seeds=range(seed, seed + SEED_BATCH), model=model,
                                     mode_graph=graphs["graph"])
            last["labels"].update({(k, s): grouping.labels for s, grouping in made.items()})
        return last["labels"][(k, seed)]

    return run


def random_labels(fr: Fracture, k: int, seed: int) -> np.ndarray:
    """Uniform random groups, split into connected ones."""
    labels = np.random.default_rng(seed).integers(k, size=len(fr.pieces))
    return split_disconnected(labels, np.asarray(fr.contacts.pairs))


def modes_graph_method() -> Method:
    """`modes-graph`: the atoms of the shortest prefix of fracture modes giving at least K, the smallest joining its
    most-touching neighbour until K remain (usdfrac.cluster.hold_group_count without a minimum size)."""
    last: dict = {}

    def run(fr: Fracture, k: int, seed: int) -> np.ndarray:
        if last.get("fracture") is not fr:
            last.update(fracture=fr, graph=piece_graph_modes(fr))
        volumes = np.array([p.volume for p in fr.pieces])
        return hold_group_count(last["graph"].prefix_atoms(k), fr.contacts, volumes, k).labels

    return run


def methods(*, neural: bool = False, model=None) -> dict[str, Method]:
    """The clustering methods the harness knows, by name (the oracle is handled by `evaluate`); `neural` scores
    `model` (a usdfrac.model.PointTransformerUNet) or, by default, the shipped weights."""
    graphs: dict = {}  # the last fracture's modes, shared by the methods that use them
    table: dict[str, Method] = {
        "random": random_labels,
        "voronoi": runtime_method("voronoi"),
        "kmeans": runtime_method("kmeans"),
        "modes-graph": modes_graph_method(),
        "modes": runtime_method("modes", graphs=graphs),
        "impacts": runtime_method("impacts", graphs=graphs),
        "volume-impacts": runtime_method("volume-impacts", graphs=graphs),
        "physics": runtime_method("physics", graphs=graphs),
    }
    if neural:
        table["neural"] = runtime_method("neural", model=model)
        table["hybrid"] = runtime_method("hybrid", model=model, graphs=graphs)
    return table


# ------------------------------------------------------------------------------------------------- evaluation


def rebuild_fracture(example: Example) -> Fracture:
    """The usdfrac Fracture an example was made from (shape and sites are deterministic given its meta)."""
    meta = example.meta
    solid = build_shape(meta["family"], meta["shape_seed"], meta.get("source", "")).solid
    fr = fracture(solid, sample_sites(solid, meta["cells"], seed=meta["site_seed"]))
    centroid = np.array([p.centroid for p in fr.pieces]).reshape(-1, 3)
    if centroid.shape != example.cloud.centroid.shape or not np.allclose(centroid, example.cloud.centroid):
        raise RuntimeError(f"{example.path}: re-tessellation does not match the stored pieces")
    return fr


@dataclass(frozen=True)
class CellScore:
    """Scores of one method on one (example, K) cell."""

    method: str
    shape_id: str
    family: str
    k: int
    truths: int
    scores: dict  # "<similarity>_<measure>" -> float


def _cell_ks(example: Example, ks_per_example: int) -> list[int]:
    counts = example.labels.group_counts
    ks, n = np.unique(counts, return_counts=True)
    ks = ks[n >= 2]
    rng = np.random.default_rng(example.meta["site_seed"])
    return sorted(rng.choice(ks, size=min(ks_per_example, len(ks)), replace=False).tolist()) if len(ks) else []


def score_example(example: Example, fr: Fracture, table: dict[str, Method], *, samples: int = 10,
                  ks_per_example: int = 3, oracle: bool = True) -> list[CellScore]:
    """Every method's scores on the cells of one example."""
    out = []
    labels = example.labels.labels.astype(np.int64)
    counts = example.labels.group_counts
    for k in _cell_ks(example, ks_per_example):
        truths = dedup(labels[counts == k])
        weights = example.labels.weight[counts == k]
        assert len(weights) == len(truths), "stored labellings are distinct"
        runs: dict[str, tuple[np.ndarray, np.ndarray | None]] = {}
        for name, method in table.items():
            runs[name] = (np.array([canonical(method(fr, k, seed)) for seed in range(samples)]), None)
        if oracle:
            drawn = np.random.default_rng(k).choice(len(truths), size=samples, replace=len(truths) < samples)
            runs[ORACLE] = (truths[drawn], drawn[:, None] == np.arange(len(truths))[None])
        for name, (sampled, exclude) in runs.items():
            scores = {"exact_k": float(np.mean(sampled.max(axis=1) + 1 == k))}
            for similarity in SIMILARITIES:
                for measure, value in set_scores(sampled, truths, similarity=similarity, exclude=exclude,
                                                 weights=weights).items():
                    scores[f"{similarity}_{measure}"] = value
            out.append(CellScore(name, example.shape_id, example.family, int(k), len(truths), scores))
        truth_scores = {f"{s}_diversity": set_diversity(truths, similarity=s) for s in SIMILARITIES}
        out.append(CellScore("ground truth", example.shape_id, example.family, int(k), len(truths), truth_scores))
    return out


@dataclass(frozen=True)
class Evaluation:
    """cells: every method's scores per (example, K); weak_spots: (family, {method: hit rate}) per example that
    has a "neck" landmark."""

    cells: list[CellScore]
    weak_spots: list[tuple[str, dict[str, float]]]


def evaluate(examples: Iterable[Example], table: dict[str, Method], *, samples: int = 10,
             ks_per_example: int = 3, oracle: bool = True) -> Evaluation:
    """Scores of every method on every cell of the examples, and the weak-spot check (re-tessellating each
    example once)."""
    cells, weak = [], []
    for example in examples:
        fr = rebuild_fracture(example)
        cells += score_example(example, fr, table, samples=samples, ks_per_example=ks_per_example, oracle=oracle)
        if "neck" in example.meta.get("landmarks", {}):
            weak.append((example.family, weak_spot_hits(example, fr, table, samples=samples)))
        log.info("scored %s (%d cells so far)", example.path.name, len(cells))
    return Evaluation(cells, weak)


def summarise_weak_spots(weak: Sequence[tuple[str, dict[str, float]]]) -> str:
    """Markdown table: per family with a neck, the share of K = 2 samples cut at the neck, per method."""
    families = sorted({f for f, _ in weak})
    names = list(dict.fromkeys(name for _, hits in weak for name in hits))
    lines = ["| family | examples | " + " | ".join(names) + " |", "|---|---:|" + "---:|" * len(names)]
    for family in families + ["overall"]:
        rows = [hits for f, hits in weak if family in (f, "overall")]
        values = " | ".join(f"{np.mean([h[n] for h in rows if n in h]):.2f}" if any(n in h for h in rows) else ""
                            for n in names)
        lines.append(f"| {family} | {len(rows)} | {values} |")
    return "\n".join(lines)


COLUMNS = ("ari_plausibility", "ari_coverage", "ari_diversity", "ari_pair", "ari_weighted_coverage",
           "f1_plausibility", "f1_coverage", "f1_diversity", "exact_k")


def summarise(cells: Sequence[CellScore]) -> dict[str, dict[str, dict[str, float]]]:
    """group ("overall" or a family) -> method -> column -> mean over that group's cells (plus "cells")."""
    groups = ["overall"] + sorted({c.family for c in cells})
    out: dict = {}
    for group in groups:
        chosen = [c for c in cells if group == "overall" or c.family == group]
        out[group] = {}
        for name in dict.fromkeys(c.method for c in chosen):
            rows = [c for c in chosen if c.method == name]
            means = {col: float(np.nanmean([r.scores[col] for r in rows if col in r.scores]))
                     for col in COLUMNS if any(col in r.scores for r in rows)}
            out[group][name] = dict(means, cells=len(rows))
    return out


def bootstrap_ci(cells: Sequence[CellScore], method: str, column: str, *, baseline: str | None = None,
                 resamples: int = 2000, level: float = 0.95, seed: int = 0) -> tuple[float, float, float]:
    """(mean, low, high): the mean of `column` over `method`'s cells, minus `baseline`'s on the same cells when
    given, with its `level` confidence interval by the percentile bootstrap over shapes (the cells of one shape
    share its physics, so they are resampled together)."""
    rows = [c for c in cells if c.method == method]
    values = np.array([c.scores.get(column, np.nan) for c in rows], dtype=np.float64)
    if baseline is not None:
        base = [c for c in cells if c.method == baseline]
        if [(c.shape_id, c.k) for c in base] != [(c.shape_id, c.k) for c in rows]:
            raise ValueError(f"{method} and {baseline} were not scored on the same cells")
        values = values - np.array([c.scores.get(column, np.nan) for c in base], dtype=np.float64)
    kept = np.isfinite(values)
    _, shape = np.unique(np.array([c.shape_id for c in rows])[kept], return_inverse=True)
    if not kept.any():
        return float("nan"), float("nan"), float("nan")
    sums = np.bincount(shape, weights=values[kept])
    counts = np.bincount(shape).astype(np.float64)
    draws = np.random.default_rng(seed).integers(len(sums), size=(resamples, len(sums)))
    means = sums[draws].sum(axis=1) / counts[draws].sum(axis=1)
    low, high = np.quantile(means, [(1 - level) / 2, (1 + level) / 2])
    return float(values[kept].mean()), float(low), float(high)


CI_COLUMNS = ("ari_plausibility", "ari_coverage", "ari_diversity", "exact_k")


def ci_table(cells: Sequence[CellScore], *, baseline: str | None = None) -> str:
    """Markdown: every method's means with 95 % bootstrap intervals over shapes (CI_COLUMNS), then each method's
    paired difference to `baseline` on the same cells."""
    names = [n for n in dict.fromkeys(c.method for c in cells) if n != "ground truth"]

    def cell(method, column, against=None):
        mean, low, high = bootstrap_ci(cells, method, column, baseline=against)
        return f"{mean:+.3f} [{low:+.3f}, {high:+.3f}]" if against else f"{mean:.3f} [{low:.3f}, {high:.3f}]"

    header = "| method | " + " | ".join(c.replace("_", " ") for c in CI_COLUMNS) + " |"
    lines = [header, "|---|" + "---:|" * len(CI_COLUMNS)]
    lines += [f"| {n} | " + " | ".join(cell(n, c) for c in CI_COLUMNS) + " |" for n in names]
    if baseline in names:
        lines += ["", f"Paired differences to `{baseline}` (same cells), 95 % bootstrap intervals over shapes:", "",
                  header.replace("| method |", "| method − " + baseline + " |"), lines[1]]
        lines += [f"| {n} | " + " | ".join(cell(n, c, baseline) for c in CI_COLUMNS) + " |"
                  for n in names if n != baseline]
    return "\n".join(lines)


def markdown_table(summary: dict, group: str) -> str:
    """One group's summary as a markdown table (methods as rows)."""
    lines = ["| method | cells | " + " | ".join(c.replace("_", " ") for c in COLUMNS) + " |",
             "|---|---:|" + "---:|" * len(COLUMNS)]
    for name, row in summary[group].items():
        values = " | ".join(f"{row[c]:.2f}" if c in row else "" for c in COLUMNS)
        lines.append(f"| {name} | {row['cells']} | {values} |")
    return "\n".join(lines)


def weak_spot_hits(example: Example, fr: Fracture, table: dict[str, Method], *, samples: int = 10,
                   landmark: str = "neck", radius: float = 0.1) -> dict[str, float]:
    """Share of K = 2 samples whose boundary between groups lies at the shape's `landmark` (the area-weighted
    centroid of the contacts between different groups within `radius` of it), per method and for the
    ground-truth labellings with two groups: distinct ones alike ("ground truth") and each counted as often as
    the impacts give it ("ground truth by impacts")."""
    point = np.asarray(example.meta["landmarks"][landmark])
    pairs, area = np.asarray(fr.contacts.pairs), np.asarray(fr.contacts.area)
    centre = np.asarray(fr.contacts.centroid)

    def hit(labels: np.ndarray) -> bool:
        cut = labels[pairs[:, 0]] != labels[pairs[:, 1]]
        if not cut.any():
            return False
        return bool(np.linalg.norm((area[cut] @ centre[cut]) / area[cut].sum() - point) < radius)

    out = {name: float(np.mean([hit(method(fr, 2, seed)) for seed in range(samples)]))
           for name, method in table.items()}
    two = example.labels.group_counts == 2
    if two.any():
        hits = np.array([hit(t.astype(np.int64)) for t in example.labels.labels[two]])
        out["ground truth"] = float(hits.mean())
        weights = example.labels.weight[two].astype(np.float64)
        out["ground truth by impacts"] = float(weights @ hits / weights.sum())
    return out
