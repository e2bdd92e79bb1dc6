"""Which sampler: the choices measured for issue 11 on the validation shapes (training/EVAL.md, "Choosing the
sampler"). For every (example, K) cell of the split, 10 seeds of each candidate, held to the group-count contract
as the pipeline holds them, scored set-wise (ARI) against the physics labellings with that K:

    neural-T<t>       the network's draws at sampling temperature t (the shipped weights' T is 1)
    modes             the runtime's `modes`: mode atoms of the shortest prefix with >= 2K, random area merges
    atoms<m>k-b<b>    the atoms of the shortest prefix with >= mK, merged at random with probability ~ contact area x
                      (Bhattacharyya affinity of the two atoms' mean network distributions) ** b
    mix<m>[-T1.5]     the first m seeds from neural (at T 1, or 1.5), the other 10 - m from modes (`hybrid` is
                      mix5 by seed parity)

    python training/experiments/sampler_choice.py --data training/data/v1 --split val --tessellations 2 \
        --out choice.json
    python training/experiments/sampler_choice.py --summary choice.json     # the table, paired against modes
"""
from __future__ import annotations

import argparse
import json

import numpy as np

from usdfrac.cluster import (MIN_FRAGMENT_SIZE, cluster_groupings, hold_group_count, neural_groupings,
                             piece_graph_modes, probability_affinity, renumber)
from usdfrac.model import group_probabilities, shipped_model
from usdfrac_training.dataset import iter_dataset
from usdfrac_training.evaluate import _cell_ks, dedup, rebuild_fracture, set_diversity, set_scores
from usdfrac_training.impacts import canonical

SAMPLES = 10
TEMPERATURES = (1.0, 1.5, 2.0, 3.0)


def guided_merges(atoms, probabilities, contacts, volumes, k, rng, power):
    """Adjacent atoms merged until k remain, a pair drawn with probability ~ area x affinity ** power."""
    labels = renumber(atoms)
    pairs, area = contacts.pairs.reshape(-1, 2), np.asarray(contacts.area)
    while labels.max() + 1 > k:
        count = labels.max() + 1
        mass = np.zeros((count, probabilities.shape[1]))
        np.add.at(mass, labels, probabilities * volumes[:, None])
        mean = mass / mass.sum(axis=1, keepdims=True)
        a, b = labels[pairs[:, 0]], labels[pairs[:, 1]]
        cross = a != b
        if not cross.any():
            break
        key, inverse = np.unique(np.minimum(a[cross], b[cross]) * count + np.maximum(a[cross], b[cross]),
                                 return_inverse=True)
        shared = np.bincount(inverse.ravel(), weights=area[cross])
        i, j = np.divmod(key, count)
        weight = shared * np.clip(np.sqrt(mean[i] * mean[j]).sum(axis=1), 1e-6, 1) ** power
        keep, gone = divmod(int(key[rng.choice(len(key), p=weight / weight.sum())]), count)
        labels = renumber(np.where(labels == gone, keep, labels))
    return labels


def candidates(fr, graph, k, volumes, model) -> dict[str, list[np.ndarray]]:
    out = {}
    probabilities = {t: group_probabilities(fr, k, model=model, temperature=t) for t in TEMPERATURES}
    for t, p in probabilities.items():
        made = neural_groupings(p, fr.contacts, volumes, range(SAMPLES))
        out[f"neural-T{t}"] = [made[s].labels for s in range(SAMPLES)]
    made = cluster_groupings(fr, k, method="modes", seeds=range(SAMPLES), mode_graph=graph)
    out["modes"] = [made[s].labels for s in range(SAMPLES)]
    p1, min_volume = probabilities[1.0], MIN_FRAGMENT_SIZE * volumes.sum()
    weight = fr.contacts.area * probability_affinity(p1, fr.contacts)
    for multiple in (2, 3):
        atoms = graph.prefix_atoms(multiple * k)
        for power in (1.0, 2.0, 4.0):
            out[f"atoms{multiple}k-b{power}"] = [
                hold_group_count(guided_merges(atoms, p1, fr.contacts, volumes, k, np.random.default_rng(s), power),
                                 fr.contacts, volumes, k, min_volume=min_volume, weight=weight,
                                 probabilities=p1).labels for s in range(SAMPLES)]
    for m in (5, 7):
        out[f"mix{m}"] = out["neural-T1.0"][:m] + out["modes"][m:]
        out[f"mix{m}-T1.5"] = out["neural-T1.5"][:m] + out["modes"][m:]
    return out


def measure(data: str, split: str, tessellations: int) -> list[dict]:
    model, rows = shipped_model(), []
    for example in iter_dataset(data, split=split):
        if int(example.path.stem.rsplit("_t", 1)[1]) >= tessellations:
            continue
        fr = rebuild_fracture(example)
        volumes = np.array([p.volume for p in fr.pieces])
        graph = piece_graph_modes(fr)
        labels, counts = example.labels.labels.astype(np.int64), example.labels.group_counts
        for k in _cell_ks(example, 3):
            truths, weights = dedup(labels[counts == k]), example.labels.weight[counts == k]
            for name, samples in candidates(fr, graph, k, volumes, model).items():
                sampled = np.array([canonical(s) for s in samples])
                scores = set_scores(sampled, truths, similarity="ari", weights=weights)
                rows.append(dict(method=name, shape=example.shape_id, k=int(k), **scores,
                                 exact_k=float(np.mean(sampled.max(axis=1) + 1 == k))))
            rows.append(dict(method="ground truth", shape=example.shape_id, k=int(k),
                             diversity=set_diversity(truths)))
        print(example.path.name, flush=True)
    return rows


def summary(rows: list[dict], baseline: str = "modes") -> str:
    """Means per candidate and its paired difference to `baseline`, 95 % bootstrap intervals over shapes."""
    shapes = sorted({r["shape"] for r in rows})
    truth = np.mean([r["diversity"] for r in rows if r["method"] == "ground truth"])
    base = [r for r in rows if r["method"] == baseline]
    lines = [f"{len(base)} cells, {len(shapes)} shapes; the ground truth's diversity {truth:.3f}", "",
             f"| sampler | plausibility | coverage | diversity | exactly K | plausibility − {baseline} | "
             f"coverage − {baseline} |", "|---|---:|---:|---:|---:|---:|---:|"]
    rng = np.random.default_rng(0)
    for name in sorted({r["method"] for r in rows} - {"ground truth"}):
        mine = [r for r in rows if r["method"] == name]
        column = {c: np.array([r[c] for r in mine]) for c in ("plausibility", "coverage", "diversity", "exact_k")}
        delta = {c: column[c] - np.array([r[c] for r in base]) for c in ("plausibility", "coverage")}
        shape_of = np.array([shapes.index(r["shape"]) for r in mine])
        cells = [np.flatnonzero(shape_of == s) for s in range(len(shapes))]
        boots = []
        for _ in range(2000):
            picked = np.concatenate([cells[s] for s in rng.integers(len(shapes), size=len(shapes))])
            boots.append([delta[c][picked].mean() for c in ("plausibility", "coverage")])
        lo, hi = np.percentile(np.array(boots), [2.5, 97.5], axis=0)
        shown = [f"{delta[c].mean():+.3f} [{lo[i]:+.3f}, {hi[i]:+.3f}]" for i, c in enumerate(("plausibility",
                                                                                              "coverage"))]
        lines.append(f"| {name} | {column['plausibility'].mean():.3f} | {column['coverage'].mean():.3f} | "
                     f"{column['diversity'].mean():.3f} | {column['exact_k'].mean():.3f} | {shown[0]} | {shown[1]} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default="training/data/v1")
    parser.add_argument("--split", default="val")
    parser.add_argument("--tessellations", type=int, default=2)
    parser.add_argument("--out", default="sampler_choice.json")
    parser.add_argument("--summary", metavar="JSON", help="Print the table of a finished run instead.")
    args = parser.parse_args()
    if args.summary:
        print(summary(json.load(open(args.summary))))
        return
    rows = measure(args.data, args.split, args.tessellations)
    with open(args.out, "w") as f:
        json.dump(rows, f)
    print(summary(rows))


if __name__ == "__main__":
    main()
