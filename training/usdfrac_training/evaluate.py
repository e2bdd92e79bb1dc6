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
dict: usdfrac's baselines (`voronoi`, `kmeans`, and `neural` when a model is shipped), random labels, and the
non-learned "fracture modes on the piece contact graph" (the same L1 problem with pieces as cells and contact areas
as weights): `modes-graph` takes the shortest prefix of modes whose atoms number at least K and merges the smallest
atom into its most-touching neighbour until K remain (deterministic); `modes-graph-random` merges atoms of a longer
prefix at random, adjacent pairs drawn by contact area.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Callable, Iterable, Sequence

import numpy as np

from usdfrac.fracture import Fracture, fracture, sample_sites

from .dataset import Example, build_shape
from .impacts import canonical
from .labelling import split_disconnected
from .modes import iter_modes, segment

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
    sim = SIMILARITIES[similarity]
    among = [sim(labellings[i], labellings[j]) for i in range(len(labellings)) for j in range(i + 1, len(labellings))]
    return 1.0 - float(np.mean(among)) if among else 0.0


# ---------------------------------------------------------------------------------------------------- methods


def _usdfrac_method(name: str) -> Method:
    from usdfrac.cluster import cluster_labels

    return lambda fr, k, seed: cluster_labels(fr, k, method=name, seed=seed)


def random_labels(fr: Fracture, k: int, seed: int) -> np.ndarray:
    """Uniform random groups, split into connected ones."""
    labels = np.random.default_rng(seed).integers(k, size=len(fr.pieces))
    return split_disconnected(labels, np.asarray(fr.contacts.pairs))


@dataclass
class PieceGraphModes:
    """Fracture modes on the piece contact graph of one Fracture at a time, computed lazily: methods see many K
    and seeds, and a prefix of a few modes usually gives enough atoms (each LP costs ~0.1-0.3 s at 256 pieces)."""

    count: int = 20
    iterations: int = 2
    _state: tuple | None = field(default=None, repr=False)

    def _graph(self, fr: Fracture):
        if self._state is None or self._state[0] is not fr:
            volume = np.array([p.volume for p in fr.pieces])
            centroid = np.array([p.centroid for p in fr.pieces])
            pairs, area = np.asarray(fr.contacts.pairs), np.asarray(fr.contacts.area)
            modes = iter_modes(volume, pairs, area, centroid, count=self.count, iterations=self.iterations)
            self._state = (fr, pairs, area, volume, modes, [])
        return self._state[1:]

    def prefix_atoms(self, fr: Fracture, k: int) -> np.ndarray:
        """Atoms of the shortest prefix of modes giving at least `k` of them (all modes when none does)."""
        pairs, _, _, modes, values = self._graph(fr)
        j = 1
        while True:
            while len(values) < j:
                mode = next(modes, None)
                if mode is None:
                    return segment(np.array(values), pairs)
                values.append(mode[0])
            atoms = segment(np.array(values[:j]), pairs)
            if atoms.max() + 1 >= k:
                return atoms
            j += 1

    def deterministic(self, fr: Fracture, k: int, seed: int) -> np.ndarray:
        pairs, area, volume, _, _ = self._graph(fr)
        return merge_atoms(self.prefix_atoms(fr, k), pairs, area, volume, k)

    def randomised(self, fr: Fracture, k: int, seed: int) -> np.ndarray:
        pairs, area, volume, _, _ = self._graph(fr)
        return merge_atoms(self.prefix_atoms(fr, 2 * k), pairs, area, volume, k, rng=np.random.default_rng(seed))


def merge_atoms(atoms: np.ndarray, pairs: np.ndarray, area: np.ndarray, volume: np.ndarray, k: int, *,
                rng: np.random.Generator | None = None) -> np.ndarray:
    """Merge adjacent atoms until `k` groups remain (or no adjacent pair is left).

    Without `rng` the smallest group joins the neighbour it shares most contact area with; with `rng` an adjacent
    pair of groups is drawn with probability proportional to their contact area."""
    labels = canonical(atoms)
    while labels.max() + 1 > k:
        a, b = labels[pairs[:, 0]], labels[pairs[:, 1]]
        cross = a != b
        if not cross.any():
            break
        ga, gb = np.minimum(a[cross], b[cross]), np.maximum(a[cross], b[cross])
        count = labels.max() + 1
        shared = np.zeros((count, count))
        np.add.at(shared, (ga, gb), area[cross])
        shared += shared.T
        if rng is None:
            small = int(np.argmin(np.where(shared.sum(1) > 0, np.bincount(labels, volume, count), np.inf)))
            other = int(np.argmax(shared[small]))
        else:
            upper = np.triu(shared, 1).ravel()
            small, other = divmod(int(rng.choice(len(upper), p=upper / upper.sum())), count)
        labels = canonical(np.where(labels == small, other, labels))
    return labels


def neural_method(model=None) -> Method:
    """usdfrac's `neural` clustering with `model` (default: the shipped one), exactly the runtime's sampler and
    post-processing; the model runs once per (fracture, K), not once per seed, as in usdfrac.cluster.cluster_seeds."""
    from usdfrac.cluster import neural_probabilities, neural_seeds

    last: dict = {}

    def run(fr: Fracture, k: int, seed: int) -> np.ndarray:
        if last.get("fracture") is not fr or last.get("k") != k:
            last.update(fracture=fr, k=k, probabilities=neural_probabilities(fr, k, model=model))
        return neural_seeds(last["probabilities"], fr.contacts, [seed])[seed]

    return run


def methods(*, neural: bool = False, model=None) -> dict[str, Method]:
    """The clustering methods the harness knows, by name (the oracle is handled by `evaluate`); `neural` scores
    `model` (a usdfrac.model.PointTransformerUNet) or, by default, the shipped weights."""
    graph = PieceGraphModes()
    table: dict[str, Method] = {
        "random": random_labels,
        "voronoi": _usdfrac_method("voronoi"),
        "kmeans": _usdfrac_method("kmeans"),
        "modes-graph": graph.deterministic,
        "modes-graph-random": graph.randomised,
    }
    if neural:
        table["neural"] = neural_method(model)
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
            scores = {}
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
           "f1_plausibility", "f1_coverage", "f1_diversity")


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
