"""Which sampler: the choices measured for issue 11 on the validation shapes (training/EVAL.md, "Choosing the
sampler"). Every candidate is scored by the evaluation harness (usdfrac_training.evaluate) exactly as `eval`
scores the runtime's methods: 10 seeds per (example, K) cell, held to the group-count contract as the pipeline
holds them, set-wise against the physics labellings with that K:

    neural-T<t>       the network's draws at sampling temperature t (the shipped weights' T is 1)
    modes             the runtime's `modes`: mode atoms of the shortest prefix with >= 2K, random area merges
    atoms<m>k-b<b>    the atoms of the shortest prefix with >= mK, merged at random with probability ~ contact area x
                      (Bhattacharyya affinity of the two atoms' mean network distributions) ** b
    neural-perm       neural's draws with the slots in a random order per draw (the shared uniform couples other
                      groups each time; every piece's marginal unchanged)
    neural-up<e>      draws at K + e groups (e = 1, 2), merged down to K by the contract; neural-upmix: seeds in turn
                      from neural-T1.0, neural-up1, neural-up2
    mix<m>[-<x>]      the first m seeds from neural-T1.0 (or neural-<x>: T0.5 ... T3.0, perm, up1, up2, upmix), the
                      other 10 - m from modes (`hybrid` is mix5 by seed parity)

    python training/experiments/sampler_choice.py --data training/data/v1 --split val --tessellations 2 \
        --json choice.json      # prints the harness's table with intervals, paired against modes
"""
from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np

from usdfrac.cluster import (DRAWS_PER_SEED, MIN_FRAGMENT_SIZE, cluster_groupings, hold_group_count,
                             neural_groupings, neural_seed_labels, piece_graph_modes, probability_affinity, renumber,
                             smooth_labels, smoothing_weights, split_disconnected)
from usdfrac.model import group_probabilities, load_model, shipped_model
from usdfrac_training.dataset import iter_dataset
from usdfrac_training.evaluate import ci_table, evaluate, summarise

SAMPLES = 10
TEMPERATURES = (0.5, 0.7, 1.0, 1.5, 2.0, 3.0)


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


def permuted_slot_labels(probabilities, contacts, seed):
    """`neural_seed_labels` with the slots in a random order per draw before the shared-uniform inverse CDF: each
    piece's marginal is still P[i], but which groups the one uniform couples changes from draw to draw."""
    stream, k = np.random.default_rng(seed), probabilities.shape[1]
    weights = smoothing_weights(contacts, len(probabilities))
    for _ in range(DRAWS_PER_SEED):
        order = stream.permutation(k)
        cumulative = np.cumsum(probabilities[:, order], axis=1)
        slot = np.minimum((cumulative < stream.random() * cumulative[:, -1:]).sum(axis=1), k - 1)
        labels = split_disconnected(smooth_labels(order[slot], contacts, weights=weights), contacts)
        if labels.max() > 0 or k < 2:
            break
    return labels


def candidates(fr, graph, k, volumes, model, wanted) -> dict[str, list[np.ndarray]]:
    out = {}
    temperatures = [t for t in TEMPERATURES if any(name.endswith(f"T{t}") for name in wanted)] or [1.0]
    # per seed (from its latent, when the model has one), and the one of z = 0 for the atoms' guidance
    probabilities = {t: dict(enumerate(group_probabilities(fr, k, model=model, temperature=t, seeds=range(SAMPLES))))
                     for t in set(temperatures) | {1.0}}
    for t, p in probabilities.items():
        made = neural_groupings(p, fr.contacts, volumes, range(SAMPLES))
        out[f"neural-T{t}"] = [made[s].labels for s in range(SAMPLES)]
    made = cluster_groupings(fr, k, method="modes", seeds=range(SAMPLES), mode_graph=graph)
    out["modes"] = [made[s].labels for s in range(SAMPLES)]
    min_volume = MIN_FRAGMENT_SIZE * volumes.sum()

    def held(labels, p):  # the group-count contract along the network's probabilities p, as `neural` holds it
        return hold_group_count(labels, fr.contacts, volumes, k, min_volume=min_volume, probabilities=p,
                                weight=fr.contacts.area * probability_affinity(p, fr.contacts)).labels

    if any(name.startswith("atoms") for name in wanted):
        p0 = group_probabilities(fr, k, model=model)  # z = 0 where the model has a latent
        for multiple in (2, 3):
            atoms = graph.prefix_atoms(multiple * k)
            for power in (1.0, 2.0, 4.0):
                name = f"atoms{multiple}k-b{power}"
                if name in wanted:
                    out[name] = [held(guided_merges(atoms, p0, fr.contacts, volumes, k, np.random.default_rng(s),
                                                    power), p0) for s in range(SAMPLES)]
    seeded = probabilities[1.0]
    if any(name.endswith("-perm") for name in wanted):
        out["neural-perm"] = [held(permuted_slot_labels(seeded[s], fr.contacts, s), seeded[s])
                              for s in range(SAMPLES)]
    if any("-up" in name for name in wanted):
        for extra in (1, 2):  # draws at K + extra groups, merged down to K along the network's affinities
            p_up = group_probabilities(fr, k + extra, model=model, seeds=range(SAMPLES))
            out[f"neural-up{extra}"] = [held(neural_seed_labels(p_up[s], fr.contacts, seed=s), p_up[s])
                                        for s in range(SAMPLES)]
        out["neural-upmix"] = [out[("neural-T1.0", "neural-up1", "neural-up2")[s % 3]][s] for s in range(SAMPLES)]
    for name in [n for n in out if n.startswith("neural-")]:  # mixes: the first m seeds from it, the rest modes
        suffix = name.removeprefix("neural-").removeprefix("T1.0")
        for m in (5, 7):
            out[f"mix{m}" + (f"-{suffix}" if suffix else "")] = out[name][:m] + out["modes"][m:]
    return out


def candidate_methods(names: list[str], model=None) -> dict:
    """The candidates as harness methods `(fracture, k, seed) -> labels`: all of them are made together once per
    (fracture, K), so the network runs once per K and the fracture modes once per fracture."""
    model, last = model or shipped_model(), {}

    def samples(fr, k):
        if last.get("fracture") is not fr:
            last.clear()
            last.update(fracture=fr, graph=piece_graph_modes(fr), made={})
        if k not in last["made"]:
            volumes = np.array([p.volume for p in fr.pieces])
            last["made"][k] = candidates(fr, last["graph"], k, volumes, model, set(names))
        return last["made"][k]

    return {name: (lambda fr, k, seed, name=name: samples(fr, k)[name][seed]) for name in names}


CANDIDATES = ([f"neural-T{t}" for t in TEMPERATURES] + ["modes"]
              + [f"atoms{m}k-b{b}" for m in (2, 3) for b in (1.0, 2.0, 4.0)]
              + ["neural-perm"] + [f"mix{m}{t}" for m in (5, 7) for t in ("", "-T1.5", "-perm")])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default="training/data/v1")
    parser.add_argument("--split", default="val")
    parser.add_argument("--tessellations", type=int, default=2)
    parser.add_argument("--json", help="Write the per-cell scores here.")
    parser.add_argument("--candidates", default=",".join(CANDIDATES), help="Comma-separated candidates to score.")
    parser.add_argument("--model", help="model.pt (with its model.json) instead of the shipped weights")
    args = parser.parse_args()
    examples = (e for e in iter_dataset(args.data, split=args.split) if e.meta["tessellation"] < args.tessellations)
    names = [n for n in args.candidates.split(",") if n]
    model = load_model(args.model) if args.model else None
    cells = evaluate(examples, candidate_methods(names, model), samples=SAMPLES, oracle=False).cells
    if args.json:
        Path(args.json).write_text(json.dumps([dataclasses.asdict(c) for c in cells], indent=1))
    overall = summarise(cells)["overall"]
    print(f"{overall['modes']['cells']} cells; the ground truth's diversity {overall['ground truth']['ari_diversity']:.3f}")
    print(ci_table(cells, baseline="modes"))


if __name__ == "__main__":
    main()
