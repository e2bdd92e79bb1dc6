"""Cluster: fine pieces -> per-seed group labels, post-processed as in the paper.

Methods are picked from a plain dict (`METHODS`), like trimesh picks a boolean backend:
- `neural`:  the Point Transformer gives P (n x K) once per prim; each seed samples k ~ P[i].
- `kmeans`:  Unreal-style auto-cluster: seeded k-means on piece centroids, connectivity enforced.
- `voronoi`: the paper's "Voronoi only" baseline: K coarse sites, each piece joins the nearest.
Every method's labels then go through `split_disconnected` (a group's pieces that do not touch
through the contact graph become separate groups), so every group is one connected fragment.
Labels are renumbered by first piece, so equal partitions give equal arrays.
"""
from __future__ import annotations

import logging
from typing import Callable, Sequence

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from .fracture import Contacts, Fracture

log = logging.getLogger(__name__)


def split_disconnected(labels: np.ndarray, contacts: Contacts) -> np.ndarray:
    """(n,) int labels -> labels where every group is connected through contacts, renumbered."""
    n = len(labels)
    a, b = contacts.pairs.T if len(contacts.pairs) else (np.zeros(0, int), np.zeros(0, int))
    same = labels[a] == labels[b]
    graph = coo_matrix((np.ones(same.sum()), (a[same], b[same])), shape=(n, n))
    _, component = connected_components(graph, directed=False)
    return renumber(component)


def renumber(labels: np.ndarray) -> np.ndarray:
    """Relabel groups 0, 1, ... in order of their lowest piece index."""
    _, first, inverse = np.unique(labels, return_index=True, return_inverse=True)
    rank = np.empty(len(first), dtype=np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(len(first))
    return rank[inverse.ravel()]


def _piece_arrays(fracture: Fracture) -> tuple[np.ndarray, np.ndarray]:
    centroids = np.array([p.centroid for p in fracture.pieces], dtype=np.float64).reshape(-1, 3)
    volumes = np.array([p.volume for p in fracture.pieces], dtype=np.float64)
    return centroids, volumes


def voronoi_labels(fracture: Fracture, group_count: int, *, seed: int) -> np.ndarray:
    """K coarse sites drawn from the piece centroids with probability by volume (so uniform in
    the solid at the pieces' resolution); each piece joins its nearest coarse site."""
    centroids, volumes = _piece_arrays(fracture)
    k = min(group_count, len(centroids))
    rng = np.random.default_rng(seed)
    sites = rng.choice(len(centroids), size=k, replace=False, p=volumes / volumes.sum())
    return cKDTree(centroids[sites]).query(centroids)[1]


def kmeans_labels(fracture: Fracture, group_count: int, *, seed: int, iterations: int = 50) -> np.ndarray:
    """Volume-weighted k-means++ on piece centroids, then connectivity enforced like Unreal's
    auto-cluster: stray components of a group join the neighbour they share most contact with."""
    centroids, volumes = _piece_arrays(fracture)
    k = min(group_count, len(centroids))
    rng = np.random.default_rng(seed)
    centres = _kmeans_plus_plus(centroids, volumes, k, rng)
    labels = np.zeros(len(centroids), dtype=np.int64)
    for _ in range(iterations):
        labels = cKDTree(centres).query(centroids)[1]
        weight = np.bincount(labels, weights=volumes, minlength=k)
        moved = np.stack([np.bincount(labels, weights=volumes * centroids[:, d], minlength=k)
                          for d in range(3)], axis=1)
        filled = weight > 0
        new = centres.copy()
        new[filled] = moved[filled] / weight[filled, None]
        if np.allclose(new, centres):
            break
        centres = new
    return _enforce_connectivity(labels, volumes, fracture.contacts)


def _kmeans_plus_plus(points, weights, k, rng):
    chosen = [rng.choice(len(points), p=weights / weights.sum())]
    distance = np.sum((points - points[chosen[0]]) ** 2, axis=1)
    for _ in range(1, k):
        score = distance * weights
        if score.sum() <= 0:
            break
        chosen.append(rng.choice(len(points), p=score / score.sum()))
        distance = np.minimum(distance, np.sum((points - points[chosen[-1]]) ** 2, axis=1))
    return points[chosen]


def _enforce_connectivity(labels, volumes, contacts: Contacts) -> np.ndarray:
    """Move every component but the largest (by volume) of each group to the adjacent group it
    shares most contact area with; isolated components stay (they are split afterwards).
    Each move joins the component to a touching one, so the component count drops every round."""
    labels = labels.copy()
    pairs, area = contacts.pairs.reshape(-1, 2), contacts.area
    while True:
        component = split_disconnected(labels, contacts)
        volume = np.bincount(component, weights=volumes)
        group_of = np.zeros(len(volume), dtype=np.int64)
        group_of[component] = labels
        largest = {}
        for c in np.argsort(-volume, kind="stable"):
            largest.setdefault(group_of[c], c)
        for c in np.argsort(volume, kind="stable"):  # smallest strays first
            if largest[group_of[c]] == c:
                continue
            members = component == c
            touching = members[pairs[:, 0]] != members[pairs[:, 1]]
            if touching.any():
                other = np.where(members[pairs[touching, 0]], pairs[touching, 1], pairs[touching, 0])
                shared = np.bincount(labels[other], weights=area[touching])
                labels[members] = int(np.argmax(shared))
                break
        else:
            return labels


# Independent draws k ~ P[i] scatter labels (3.3-3.6x the requested K survived the split in the
# held-out measurement); smoothing the draws over the contact graph keeps groups whole (1.2x K), and
# one uniform shared by all pieces (sample_labels) keeps the groups the network hesitates about whole.
# The sampling temperature is the model's own, chosen at export with this sampler (usdfrac-train export).
SMOOTHING_PASSES = 2


def neural_probabilities(fracture: Fracture, group_count: int, *, threads: int = 1, model=None) -> np.ndarray:
    """(n, K) group probabilities from `model` (default: the shipped one; imports torch only when used)."""
    try:
        from .model import group_probabilities
    except ImportError as error:
        raise RuntimeError(f"clustering = neural needs PyTorch: pip install 'torch==2.13.0' ({error})") from error
    return group_probabilities(fracture, group_count, threads=threads, model=model)


def smooth_labels(labels: np.ndarray, contacts: Contacts, *, passes: int = SMOOTHING_PASSES) -> np.ndarray:
    """Each pass, every piece takes the label it shares most contact area with, its own label
    counting half its total contact area (a majority vote on the contact graph, weighted by area)."""
    n = len(labels)
    pairs, area = contacts.pairs.reshape(-1, 2), contacts.area
    rows = np.concatenate([pairs[:, 0], pairs[:, 1], np.arange(n)])
    cols = np.concatenate([pairs[:, 1], pairs[:, 0], np.arange(n)])
    own = 0.5 * np.bincount(pairs.ravel(), weights=np.tile(area, 2), minlength=n)
    weights = coo_matrix((np.concatenate([area, area, own]), (rows, cols)), shape=(n, n)).tocsr()
    for _ in range(passes):
        one_hot = coo_matrix((np.ones(n), (np.arange(n), labels)), shape=(n, labels.max() + 1)).tocsr()
        votes = (weights @ one_hot).toarray()
        labels = np.argmax(votes, axis=1)  # ties go to the lower label: deterministic
    return labels


def model_checksum(method: str) -> str:
    """SHA-256 of the shipped weights when `method` uses them, else "" (part of the cache key)."""
    if method != "neural":
        return ""
    from .model import shipped_checksum

    return shipped_checksum()


def sample_labels(probabilities: np.ndarray, *, seed: int | np.random.Generator) -> np.ndarray:
    """One draw k ~ P[i] per piece (the paper samples rather than takes the argmax), by inverse CDF with one
    uniform u shared by all pieces. Each piece's marginal is still exactly P[i]; sharing u couples the draws, so
    pieces the network gives alike distributions take the same group. Independent uniforms broke up what the
    network leaves open (a hourglass's top half at 50/50 became salt and pepper, not "with the base or not"):
    on the validation shapes the coupling raised coverage from 0.49 to 0.55 ARI at the same plausibility."""
    u = np.random.default_rng(seed).random()
    cumulative = np.cumsum(probabilities, axis=1)
    return np.minimum((cumulative < u * cumulative[:, -1:]).sum(axis=1), probabilities.shape[1] - 1)


def draw_neural_labels(probabilities: np.ndarray, contacts: Contacts, *,
                       seed: int | np.random.Generator) -> np.ndarray:
    """One draw's labels (n,) from the model's probabilities: the coupled draws, then the smoothing passes."""
    return smooth_labels(sample_labels(probabilities, seed=seed), contacts)


# A draw that leaves the object whole (one group when K >= 2 was asked for) is no fracture at all: with one shared
# uniform, the u at which every piece leans the same way give that. Such draws are repeated from the seed's own
# stream (at most this many times): on 40 validation clouds that raised plausibility from 0.594 to 0.619 ARI at the
# same coverage. Asking for exactly K groups instead was worse: coverage fell from 0.57 to 0.49 and diversity from
# 0.43 to 0.31, at 8x the cost.
DRAWS_PER_SEED = 16


def neural_seed_labels(probabilities: np.ndarray, contacts: Contacts, *, seed: int) -> np.ndarray:
    """One seed's post-processed labels (n,): draws from `seed`'s stream until one breaks the object."""
    stream = np.random.default_rng(seed)
    for _ in range(DRAWS_PER_SEED):
        labels = split_disconnected(draw_neural_labels(probabilities, contacts, seed=stream), contacts)
        if labels.max() > 0 or probabilities.shape[1] < 2:
            break
    return labels


def neural_seeds(probabilities: np.ndarray, contacts: Contacts, seeds: Sequence[int]) -> dict[int, np.ndarray]:
    """Post-processed labels per seed from the model's probabilities: draws, smoothing, split."""
    return {seed: neural_seed_labels(probabilities, contacts, seed=seed) for seed in seeds}


METHODS: dict[str, Callable[..., np.ndarray]] = {
    "voronoi": voronoi_labels,
    "kmeans": kmeans_labels,
}


def cluster_seeds(fracture: Fracture, group_count: int, *, method: str, seeds: Sequence[int],
                  threads: int = 1, model=None) -> dict[int, np.ndarray]:
    """Post-processed labels for every seed; the neural model (`model`, default the shipped one) runs once for
    all seeds."""
    if method == "neural":
        probabilities = neural_probabilities(fracture, group_count, threads=threads, model=model)
        return neural_seeds(probabilities, fracture.contacts, seeds)
    if method not in METHODS:
        raise ValueError(f"unknown clustering method {method!r}; choose one of neural, {', '.join(METHODS)}")
    raw = {seed: METHODS[method](fracture, group_count, seed=seed) for seed in seeds}
    return {seed: split_disconnected(labels, fracture.contacts) for seed, labels in raw.items()}


def cluster_labels(fracture: Fracture, group_count: int, *, method: str, seed: int) -> np.ndarray:
    """Post-processed labels (n,) for one seed."""
    return cluster_seeds(fracture, group_count, method=method, seeds=[seed])[seed]
