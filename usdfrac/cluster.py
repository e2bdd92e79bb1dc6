"""Cluster: fine pieces -> per-seed group labels, post-processed as in the paper, then held to the group count.

Methods give raw labels per seed:
- `neural`:  the Point Transformer gives P (n x K) once per prim; each seed samples k ~ P[i] (see below).
- `impacts`: the ground truth's physics run on the pieces themselves (usdfrac.modes.CellImpacts, not
             learned): random impacts diffused through the piece graph, projected on its fracture modes and cut
             where the field jumps; a seed's is the first of its impacts giving exactly K fragments.
- `modes`:   fracture modes on the piece contact graph (usdfrac.modes, not learned): the atoms of the shortest
             prefix of modes giving at least 2K of them, merged at random, an adjacent pair drawn by contact area.
- `kmeans`:  Unreal-style auto-cluster: seeded k-means on piece centroids, connectivity enforced.
- `voronoi`: the paper's "Voronoi only" baseline: K coarse sites, each piece joins the nearest.
- `volume-impacts`: the same impacts on a volume mesh of the object (usdfrac.voxels, ~1,000 adaptive voxel cells
             whatever the cell count), as the ground truth simulates them on tets; each piece takes the fragment of
             the cell at its centroid. Where the cells still lose a part of the pieces, the pieces' impacts instead.
- `physics`: even seeds are `volume-impacts`', odd seeds `impacts`' (see `mixed_groupings`).
- `hybrid`:  even seeds are `neural`'s, odd seeds `impacts`' (see `mixed_groupings`).
The non-learned ones are picked from a plain dict (`METHODS`), like trimesh picks a boolean backend.

Every method's labels then go through `hold_group_count`, the group-count contract: groups are split into connected
ones (`split_disconnected`); groups under the minimum fragment size join the neighbour they share the most contact
with; while more than K groups remain, the two with the strongest joint are joined; while fewer remain, the
largest group that can be cut is cut along its weakest cut on the contact graph. So every seed gets exactly K
connected groups unless the contact graph does not allow it (fewer pieces, more separate parts than K, or no cut
leaving both sides above the minimum size); `Grouping.shortfall` then says why. For `neural` the contact areas are
weighted by how alike the network's distributions of the two pieces are, so merges and cuts follow its
probabilities. Labels are renumbered by first piece, so equal partitions give equal arrays.
"""
from __future__ import annotations

import hashlib
import logging
from collections import OrderedDict
from dataclasses import dataclass, replace
from functools import cached_property
from typing import TYPE_CHECKING, Callable, Sequence

import numpy as np
import scipy.sparse as sp
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree

from .features import smallest_eigenvectors
from .fracture import Contacts, Fracture

if TYPE_CHECKING:
    from .modes import CellImpacts, PieceGraphModes
    from .voxels import VoxelMesh

log = logging.getLogger(__name__)


def split_disconnected(labels: np.ndarray, contacts: Contacts) -> np.ndarray:
    """(n,) int labels -> labels where every group is connected through contacts, renumbered."""
    a, b = contacts.pairs.T if len(contacts.pairs) else (np.zeros(0, int), np.zeros(0, int))
    same = labels[a] == labels[b]
    return connected_parts(len(labels), a[same], b[same])


def connected_parts(n: int, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(n,) the connected component of each of n nodes joined by the edges (a, b), numbered in order of their lowest
    node, as scipy's connected_components numbers them. Hooks and pointer jumping in numpy: building a scipy sparse
    matrix per call cost more than the search, and the contract calls this hundreds of times per seed."""
    root = np.arange(n)
    while True:
        ra, rb = root[a], root[b]  # every entry of `root` is a root here
        low, high = np.minimum(ra, rb), np.maximum(ra, rb)
        apart = low != high
        if not apart.any():
            return renumber(root)
        np.minimum.at(root, high[apart], low[apart])  # hang each root under the lowest root it touches
        while True:  # then point every node at its root
            above = root[root]
            if np.array_equal(above, root):
                break
            root = above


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


def neural_probabilities(fracture: Fracture, group_count: int, seeds: Sequence[int], *, threads: int = 1,
                         model=None) -> dict[int, np.ndarray]:
    """Per seed, (n, K) group probabilities from `model` (default: the shipped one; imports torch only when used):
    from the seed's latent where the model has one, else the same for every seed."""
    try:
        from .model import group_probabilities
    except ImportError as error:
        raise RuntimeError(f"clustering = neural needs PyTorch: pip install 'torch==2.13.0' ({error})") from error
    seeds = list(seeds)
    return dict(zip(seeds, group_probabilities(fracture, group_count, threads=threads, model=model, seeds=seeds)))


def smoothing_weights(contacts: Contacts, n: int) -> sp.csr_matrix:
    """(n, n) the votes of `smooth_labels`: contact areas, and half its total contact area on each piece's own."""
    pairs, area = contacts.pairs.reshape(-1, 2), contacts.area
    rows = np.concatenate([pairs[:, 0], pairs[:, 1], np.arange(n)])
    cols = np.concatenate([pairs[:, 1], pairs[:, 0], np.arange(n)])
    own = 0.5 * np.bincount(pairs.ravel(), weights=np.tile(area, 2), minlength=n)
    return coo_matrix((np.concatenate([area, area, own]), (rows, cols)), shape=(n, n)).tocsr()


def smooth_labels(labels: np.ndarray, contacts: Contacts, *, passes: int = SMOOTHING_PASSES,
                  weights: sp.csr_matrix | None = None) -> np.ndarray:
    """Each pass, every piece takes the label it shares most contact area with, its own label
    counting half its total contact area (a majority vote on the contact graph, weighted by area).
    `weights`: smoothing_weights(contacts, n), when already made."""
    n = len(labels)
    weights = smoothing_weights(contacts, n) if weights is None else weights
    for _ in range(passes):
        one_hot = coo_matrix((np.ones(n), (np.arange(n), labels)), shape=(n, labels.max() + 1)).tocsr()
        votes = (weights @ one_hot).toarray()
        labels = np.argmax(votes, axis=1)  # ties go to the lower label: deterministic
    return labels


def sample_labels(probabilities: np.ndarray, *, seed: int | np.random.Generator) -> np.ndarray:
    """One draw k ~ P[i] per piece (the paper samples rather than takes the argmax), by inverse CDF with one
    uniform u shared by all pieces. Each piece's marginal is still exactly P[i]; sharing u couples the draws, so
    pieces the network gives alike distributions take the same group. Independent uniforms broke up what the
    network leaves open (a hourglass's top half at 50/50 became salt and pepper, not "with the base or not"):
    on the validation shapes the coupling raised coverage from 0.49 to 0.55 ARI at the same plausibility."""
    u = np.random.default_rng(seed).random()
    cumulative = np.cumsum(probabilities, axis=1)
    return np.minimum((cumulative < u * cumulative[:, -1:]).sum(axis=1), probabilities.shape[1] - 1)


def draw_neural_labels(probabilities: np.ndarray, contacts: Contacts, *, seed: int | np.random.Generator,
                       weights: sp.csr_matrix | None = None) -> np.ndarray:
    """One draw's labels (n,) from the model's probabilities: the coupled draws, then the smoothing passes."""
    return smooth_labels(sample_labels(probabilities, seed=seed), contacts, weights=weights)


# A draw that leaves the object whole (one group when K >= 2 was asked for) is no fracture at all: with one shared
# uniform, the u at which every piece leans the same way give that. Such draws are repeated from the seed's own
# stream (at most this many times): on 40 validation clouds that raised plausibility from 0.594 to 0.619 ARI at the
# same coverage. Drawing again until exactly K groups came out was worse (coverage fell from 0.57 to 0.49,
# diversity from 0.43 to 0.31, at 8x the cost); `hold_group_count` reaches K by merges and cuts instead.
DRAWS_PER_SEED = 16


def neural_seed_labels(probabilities: np.ndarray, contacts: Contacts, *, seed: int,
                       weights: sp.csr_matrix | None = None) -> np.ndarray:
    """One seed's labels (n,): draws from `seed`'s stream until one breaks the object, split into connected groups."""
    stream = np.random.default_rng(seed)
    weights = smoothing_weights(contacts, len(probabilities)) if weights is None else weights
    for _ in range(DRAWS_PER_SEED):
        labels = split_disconnected(draw_neural_labels(probabilities, contacts, seed=stream, weights=weights),
                                    contacts)
        if labels.max() > 0 or probabilities.shape[1] < 2:
            break
    return labels


def neural_seeds(probabilities: np.ndarray, contacts: Contacts, seeds: Sequence[int]) -> dict[int, np.ndarray]:
    """Labels per seed from the model's probabilities (draws, smoothing, split), before `hold_group_count`."""
    weights = smoothing_weights(contacts, len(probabilities))
    return {seed: neural_seed_labels(probabilities, contacts, seed=seed, weights=weights) for seed in seeds}


# How much an edge between pieces the network gives disjoint distributions still weighs, against one between pieces
# with the same distribution: merges and cuts prefer the boundaries the network draws, yet a large contact the
# network is sure about still outweighs a thin one.
AFFINITY_FLOOR = 0.05


def probability_affinity(probabilities: np.ndarray, contacts: Contacts) -> np.ndarray:
    """(e,) in [FLOOR, 1] per contact: the Bhattacharyya coefficient sum_k sqrt(P[i, k] P[j, k]) of its two pieces'
    distributions (1 when alike, 0 when disjoint), lifted to the floor."""
    pairs = contacts.pairs.reshape(-1, 2)
    root = np.sqrt(np.clip(probabilities, 0.0, None))
    overlap = np.clip(np.einsum("ek,ek->e", root[pairs[:, 0]], root[pairs[:, 1]]), 0.0, 1.0)
    return AFFINITY_FLOOR + (1.0 - AFFINITY_FLOOR) * overlap


# ------------------------------------------------------------------------------------------------ modes


def modes_seeds(fracture: Fracture, group_count: int, seeds: Sequence[int], *,
                graph: PieceGraphModes | None = None) -> dict[int, np.ndarray]:
    """Per seed: the atoms of the shortest prefix of fracture modes with at least 2K atoms, merged at random down to
    K (`random_merges`). `graph` reuses modes already computed for this fracture (they do not depend on K)."""
    if graph is None:
        graph = piece_graph_modes(fracture)
    atoms = graph.prefix_atoms(2 * group_count)
    return {seed: random_merges(atoms, fracture.contacts, group_count, rng=np.random.default_rng(seed))
            for seed in seeds}


# How many impacts each `impacts` seed draws: the first whose fracture has exactly K fragments is the seed's.
IMPACTS_PER_SEED = 256


def impacts_seeds(fracture: Fracture, group_count: int, seeds: Sequence[int], *,
                  graph: PieceGraphModes | None = None) -> dict[int, np.ndarray]:
    """Per seed, the first of its impacts (usdfrac.modes.CellImpacts) whose fracture has exactly K connected
    fragments; failing that, the one nearest above K (the contract merges it down), else nearest below. Each seed
    draws from its own stream, so its labels do not depend on the other seeds."""
    simulation = piece_graph_impacts(fracture, graph)
    cells = np.arange(len(fracture.pieces))
    return {seed: _impact_labels(simulation, cells, fracture.contacts, group_count, seed) for seed in seeds}


# The volume mesh of `volume-impacts`: about as fine as the ground truth's 1,200 tets (usdfrac_training.dataset), but
# cubes split where the surface crosses them (usdfrac.voxels), so thin parts the tets lose stay; and not the ground
# truth's mesh, so that scoring against it does not compare a simulation with itself.
VOLUME_CELLS = 1000
VOLUME_REFINE = 2
# Fewer for a prim of few pieces, each of which takes one cell's fragment anyway: 16 cells per piece, at least 128
# (the most from 63 pieces on, so at the default 64 cells and in every measured set it is VOLUME_CELLS).
VOLUME_CELLS_PER_PIECE, VOLUME_CELLS_MIN = 16, 128
# Components kept: the prop's parts, or the two sides of a neck thinner than a sub-cube (free to come apart, as the
# thinnest of necks would be first to break), not crumbs.
VOLUME_KEEP_SHARE = 0.05
# The most of the pieces' volume that may lie more than a coarse cube from every kept cell for `volume-impacts` to
# run on them: beyond it the cells have lost a part of the prop (thinner than half a sub-cube), where it should break
# first, and the pieces' own impacts see it better (training/EVAL.md, "Impacts on a volume mesh").
VOLUME_MAX_MISSED = 0.01
# Where it does, a finer mesh is tried before giving way: thin walls (a teapot's) need a finer grid than the
# cell count from the volume gives, and 1.5 x the cells keeps the USD Teapot's handle, which 1,000 lose.
VOLUME_RETRY_GROWTH = (1.5, 2.0)


def volume_impacts_seeds(fracture: Fracture, group_count: int, seeds: Sequence[int], *,
                         simulation: VolumeImpacts) -> dict[int, np.ndarray]:
    """`impacts_seeds` with the impacts simulated on a volume mesh of the fractured solid (`simulation`, from
    `volume_impacts(fracture)`): each piece takes the fragment of the cell at its centroid, as the ground truth's
    labelling does with its tets, and a seed's is the first impact giving exactly K connected groups of pieces."""
    centroids, _ = _piece_arrays(fracture)
    cells = simulation.mesh.locate(centroids)
    return {seed: _impact_labels(simulation.impacts, cells, fracture.contacts, group_count, seed) for seed in seeds}


@dataclass
class VolumeImpacts:
    """A volume mesh of a fracture's solid and the impact simulation on its modes, whose linear programs are solved
    on first use (not for a prim whose pieces the mesh misses, `volume_miss`)."""

    mesh: VoxelMesh

    @cached_property
    def impacts(self) -> CellImpacts:
        from .modes import CellImpacts, PieceGraphModes

        mesh = self.mesh
        graph = PieceGraphModes(mesh.volume, mesh.pairs, mesh.face_area, mesh.centroid)
        return CellImpacts(graph, mesh.surface, mesh.surface_cell)


# The last few solids' volume simulations, by content: they depend on the solid alone (and, below 63 pieces, on
# their count), not on the tessellation or the seeds, and a scene often holds copies of one prop (a stack of
# crates) or is processed again with other settings.
_VOLUME_CACHE: OrderedDict[bytes, VolumeImpacts | None] = OrderedDict()
VOLUME_CACHE_SIZE = 8


def volume_impacts(fracture: Fracture, cells: int | None = None) -> VolumeImpacts | None:
    """The impact simulation on a volume mesh of `fracture.solid` (`cells` cells, default `volume_cells`, its
    components of at least VOLUME_KEEP_SHARE of the volume), its 20 fracture modes solved as for the pieces; None
    when no cell fits in the solid. ValueError when the fracture does not carry its solid."""
    solid = fracture.solid
    if solid is None:
        raise ValueError("volume-impacts needs the solid that was fractured (Fracture.solid, set by usdfrac.fracture)")
    cells = volume_cells(len(fracture.pieces)) if cells is None else cells
    key = hashlib.blake2b(np.ascontiguousarray(solid.positions, np.float64).tobytes()
                          + np.ascontiguousarray(solid.triangles, np.int64).tobytes() + cells.to_bytes(4, "little")
                          ).digest()
    if key not in _VOLUME_CACHE:
        _VOLUME_CACHE[key] = _volume_simulation(solid, cells)
        while len(_VOLUME_CACHE) > VOLUME_CACHE_SIZE:
            _VOLUME_CACHE.popitem(last=False)
    _VOLUME_CACHE.move_to_end(key)
    return _VOLUME_CACHE[key]


def fitting_volume_impacts(fracture: Fracture) -> tuple[VolumeImpacts | None, float, int]:
    """The first of the volume meshes of `volume_cells` cells and VOLUME_RETRY_GROWTH times as many that misses at
    most VOLUME_MAX_MISSED of the pieces' volume, else the last: (its simulation, the share missed, its cells)."""
    base = volume_cells(len(fracture.pieces))
    for cells in (base, *(round(base * growth) for growth in VOLUME_RETRY_GROWTH)):
        simulation = volume_impacts(fracture, cells)
        missed = 1.0 if simulation is None else volume_miss(simulation, fracture)
        if missed <= VOLUME_MAX_MISSED:
            break
    return simulation, missed, cells


def volume_cells(pieces: int) -> int:
    """The volume mesh's cell count for a prim of `pieces` pieces."""
    return min(VOLUME_CELLS, max(VOLUME_CELLS_MIN, VOLUME_CELLS_PER_PIECE * pieces))


def _volume_simulation(solid, cells: int) -> VolumeImpacts | None:
    from .voxels import voxelise

    try:
        return VolumeImpacts(voxelise(solid, target_cells=cells, refine=VOLUME_REFINE,
                                      keep_share=VOLUME_KEEP_SHARE))
    except ValueError:  # thinner than the sub-cubes everywhere
        return None


def volume_miss(simulation: VolumeImpacts, fracture: Fracture) -> float:
    """The share of the pieces' volume whose centroids lie more than a coarse cube from every cell of `simulation`:
    the parts of the object its cells lost."""
    centroids, volumes = _piece_arrays(fracture)
    distance, _ = cKDTree(simulation.mesh.centroid).query(centroids)
    return float(volumes[distance > simulation.mesh.voxel].sum() / volumes.sum())


def _impact_labels(simulation, cells: np.ndarray, contacts: Contacts, group_count: int, seed: int) -> np.ndarray:
    """One seed's labels of the pieces, whose cells in `simulation` are `cells` (n,)."""
    fields, sigma = simulation.fields(np.random.default_rng(seed), IMPACTS_PER_SEED)
    best: tuple[tuple[int, int], np.ndarray] | None = None
    for i in range(IMPACTS_PER_SEED):
        fragments = simulation.fracture(fields[:, i], sigma[i])
        if fragments is None:
            continue
        labels = split_disconnected(fragments[cells], contacts)
        count = int(labels.max()) + 1
        if count == group_count:
            return labels
        rank = (0, count) if count > group_count else (1, -count)
        if best is None or rank < best[0]:
            best = (rank, labels)
    return best[1] if best is not None else np.zeros(len(cells), dtype=np.int64)


def piece_graph_impacts(fracture: Fracture, graph: PieceGraphModes | None = None):
    """The impact simulation on a fracture's pieces (usdfrac.modes.CellImpacts), on `graph`'s modes."""
    from .modes import CellImpacts

    graph = piece_graph_modes(fracture) if graph is None else graph
    surface, owner = [], []
    for i, piece in enumerate(fracture.pieces):
        outside = piece.triangles[~np.asarray(piece.interior, dtype=bool)]
        surface.append(piece.positions[outside])
        owner.append(np.full(len(outside), i))
    return CellImpacts(graph, np.concatenate(surface).reshape(-1, 3, 3), np.concatenate(owner))


def piece_graph_modes(fracture: Fracture) -> PieceGraphModes:
    """The (lazily computed) fracture modes of a fracture's piece contact graph."""
    from .modes import PieceGraphModes  # scipy.optimize only when `modes` or `impacts` is used

    centroids, volumes = _piece_arrays(fracture)
    return PieceGraphModes(volumes, fracture.contacts.pairs.reshape(-1, 2), np.asarray(fracture.contacts.area),
                           centroids)


def random_merges(labels: np.ndarray, contacts: Contacts, group_count: int, *,
                  rng: np.random.Generator) -> np.ndarray:
    """Merge adjacent groups, a pair drawn with probability proportional to the contact area between them, until
    `group_count` remain or no two groups touch."""
    labels = renumber(labels)
    pairs, area = contacts.pairs.reshape(-1, 2), contacts.area
    while labels.max() + 1 > group_count:
        a, b = labels[pairs[:, 0]], labels[pairs[:, 1]]
        cross = a != b
        if not cross.any():
            break
        count = labels.max() + 1
        key, inverse = np.unique(np.minimum(a[cross], b[cross]) * count + np.maximum(a[cross], b[cross]),
                                 return_inverse=True)
        shared = np.bincount(inverse.ravel(), weights=area[cross])
        keep, gone = divmod(int(key[rng.choice(len(key), p=shared / shared.sum() if shared.sum() > 0 else None)]),
                            count)
        labels = renumber(np.where(labels == gone, keep, labels))
    return labels


# ------------------------------------------------------------------------------------------------ the contract


@dataclass(frozen=True)
class Grouping:
    """One seed's result: labels (n,) int, groups numbered by first piece; merged_groups: groups under the minimum
    fragment size merged into a neighbour; shortfall: why the group count differs from the one asked ("" if not);
    fallback: why the labels come from `impacts` instead of the volume mesh asked for ("" if not)."""

    labels: np.ndarray
    merged_groups: int = 0
    shortfall: str = ""
    fallback: str = ""

    @property
    def groups(self) -> int:
        return int(self.labels.max()) + 1 if len(self.labels) else 0


def hold_group_count(labels: np.ndarray, contacts: Contacts, volumes: np.ndarray, group_count: int, *,
                     min_volume: float = 0.0, weight: np.ndarray | None = None,
                     probabilities: np.ndarray | None = None) -> Grouping:
    """Connected groups, none under `min_volume` where a neighbour can take it, exactly `group_count` of them
    where the contact graph allows it. Merges go to the neighbour sharing the most contact `weight` (e,) (default:
    the contact areas); cuts follow the weakest cut of the largest group that can be cut with both sides at least
    `min_volume`, along the network's own group slots where its `probabilities` (n, K) tell the group's pieces
    apart (`weakest_cut`)."""
    pairs = contacts.pairs.reshape(-1, 2)
    weight = np.asarray(contacts.area, dtype=np.float64) if weight is None else weight
    labels, merged = merge_small_groups(split_disconnected(labels, contacts), pairs, weight, volumes, min_volume)
    uncuttable: set[bytes] = set()
    inherited: dict[bytes, np.ndarray] = {}
    while True:
        labels = merge_to_count(labels, pairs, weight, volumes, group_count)
        count = labels.max() + 1
        if count >= group_count:
            break
        cut = cut_largest_group(labels, pairs, weight, volumes, min_volume, uncuttable, inherited, probabilities)
        if cut is None:
            break
        # A side of the cut may fall apart into pieces that do not touch; those under the size join a neighbour.
        labels, _ = merge_small_groups(split_disconnected(cut, contacts), pairs, weight, volumes, min_volume)
    return Grouping(labels, merged, _shortfall(labels, contacts, group_count))


def _shortfall(labels: np.ndarray, contacts: Contacts, group_count: int) -> str:
    return group_count_shortfall(group_count, int(labels.max()) + 1, len(labels))


def group_count_shortfall(asked: int, given: int, pieces: int) -> str:
    """Why the contract gave `given` groups of `pieces` pieces where `asked` were asked for ("" when equal). More
    groups remain only when no two touch (each is a separate part); fewer, when no group had a cut left."""
    if given == asked:
        return ""
    if given > asked:
        return f"the pieces form {given} separate parts that share no contact"
    if pieces < asked:
        return f"there are only {pieces} pieces"
    return "no group can be cut into connected parts that are each at least the minimum fragment size"


def _merge_into_neighbour(group: int, labels: np.ndarray, pairs: np.ndarray,
                          weight: np.ndarray) -> np.ndarray | None:
    """Labels with `group` joined to the group it shares the most contact weight with; None if it touches none."""
    a, b = labels[pairs[:, 0]], labels[pairs[:, 1]]
    inside_a = a == group
    touching = inside_a != (b == group)
    if not touching.any():
        return None
    other = np.where(inside_a[touching], b[touching], a[touching])
    shared = np.bincount(other, weights=weight[touching], minlength=labels.max() + 1)
    shared[group] = -np.inf
    return renumber(np.where(labels == group, int(np.argmax(shared)), labels))


def merge_small_groups(labels: np.ndarray, pairs: np.ndarray, weight: np.ndarray, volumes: np.ndarray,
                       min_volume: float) -> tuple[np.ndarray, int]:
    """Groups under `min_volume`, smallest first, join the neighbour they share the most weight with (a group that
    touches none stays). Returns (labels, how many groups were merged)."""
    merged, stuck = 0, set()
    while True:
        volume = np.bincount(labels, weights=volumes)
        small = [g for g in np.argsort(volume, kind="stable") if volume[g] < min_volume and g not in stuck]
        if not small or len(volume) == 1:
            return labels, merged
        joined = _merge_into_neighbour(int(small[0]), labels, pairs, weight)
        if joined is None:
            stuck.add(int(small[0]))  # group numbers stay valid: nothing was renumbered
            continue
        labels, merged, stuck = joined, merged + 1, set()


def merge_to_count(labels: np.ndarray, pairs: np.ndarray, weight: np.ndarray, volumes: np.ndarray,
                   group_count: int) -> np.ndarray:
    """While more than `group_count` groups remain and two of them touch, join the two with the strongest joint:
    the most contact weight per (smaller group's volume)^CUT_SIZE_EXPONENT, the opposite of the weakest cut.
    Joining the smallest group to its most-touching neighbour instead glued a table's legs back to its top (the
    sample table at K = 5 passed for 0.23 of seeds over 3 tessellations, against 0.33) and scored 0.645 / 0.555
    against 0.649 / 0.563 (plausibility / coverage, neural, 120 validation cells)."""
    while labels.max() + 1 > group_count:
        joined = _merge_strongest_joint(labels, pairs, weight, volumes)
        if joined is None:  # no group touches another: separate parts
            return labels
        labels = joined
    return labels


def _merge_strongest_joint(labels: np.ndarray, pairs: np.ndarray, weight: np.ndarray,
                           volumes: np.ndarray) -> np.ndarray | None:
    """Labels with the two touching groups of the strongest joint joined (into the larger); None if none touch."""
    a, b = labels[pairs[:, 0]], labels[pairs[:, 1]]
    cross = a != b
    if not cross.any():
        return None
    count = labels.max() + 1
    key, inverse = np.unique(np.minimum(a[cross], b[cross]) * count + np.maximum(a[cross], b[cross]),
                             return_inverse=True)
    shared = np.bincount(inverse.ravel(), weights=weight[cross])
    volume = np.bincount(labels, weights=volumes)
    first, second = np.divmod(key, count)
    strength = shared / np.maximum(np.minimum(volume[first], volume[second]), 1e-300) ** CUT_SIZE_EXPONENT
    best = int(np.argmax(strength))
    keep, gone = (first[best], second[best]) if volume[first[best]] >= volume[second[best]] else \
        (second[best], first[best])
    return renumber(np.where(labels == gone, keep, labels))


def cut_largest_group(labels: np.ndarray, pairs: np.ndarray, weight: np.ndarray, volumes: np.ndarray,
                      min_volume: float, uncuttable: set[bytes], inherited: dict[bytes, np.ndarray],
                      probabilities: np.ndarray | None = None) -> np.ndarray | None:
    """Labels with the largest group that has a cut (both sides at least `min_volume`) cut along its weakest one,
    the cut side as a new group; None when no group can be cut. Groups whose members are in `uncuttable` (their
    index bytes) are skipped, and a group tried is added to it, so a cut that the clean-up undoes is not retried.

    The sweep vectors (`weakest_cut`) are the network's slots that tell the group's pieces apart, else the group's
    Laplacian eigenvectors. A cut leaves its larger side the group's eigenvectors restricted to it, in `inherited`
    (keyed by its members), for its next cut: most cuts chip a few pieces off, which hardly changes them, and one
    eigensolve per cut was most of the contract's cost (4-5 ms for each cut of a 450-piece group, again and again
    for the rest of it)."""
    volume = np.bincount(labels, weights=volumes)
    for group in np.argsort(-volume, kind="stable"):
        if volume[group] < 2 * min_volume:
            return None
        members = np.flatnonzero(labels == group)
        key = members.tobytes()
        if len(members) < 2 or key in uncuttable:
            continue
        vectors = None if probabilities is None else telling_slots(probabilities[members])
        eigen, side = vectors is None, None
        if eigen and key in inherited:
            # the rest of a group just cut: its parent's eigenvectors first, the group not marked, so that a cut
            # along them that fails or that the clean-up undoes is tried again along the group's own
            vectors = inherited.pop(key)
            side = weakest_cut(members, pairs, weight, volumes, min_volume, vectors)
        if side is None:
            uncuttable.add(key)
            if eigen:
                vectors = laplacian_vectors(members, pairs, weight, volumes)
            side = weakest_cut(members, pairs, weight, volumes, min_volume, vectors)
        if side is not None:
            if eigen:
                inherited[members[~side].tobytes()] = vectors[~side]
            out = labels.copy()
            out[members[side]] = labels.max() + 1
            return renumber(out)
    return None


# Sweep cuts along this many of the group's smallest Laplacian eigenvectors are compared: the first alone often
# runs along the longest axis of a table (two legs and half the top) where the third frees one leg.
CUT_VECTORS = 3
# The weakest cut minimises (contact weight across it) / (smaller side's volume)^CUT_SIZE_EXPONENT. 2/3 (an area
# against an area) prefers halving a compact group to chipping it; the physics' labellings with K groups are mostly
# a few large fragments and chips, and chips cost a grouping far less ARI. Neural with the contract on 120
# validation cells (10 shapes x 4 tessellations), plausibility / coverage: 0 -> 0.645 / 0.559, 0.2 -> 0.651 / 0.561,
# 1/3 -> 0.654 / 0.562, 0.5 -> 0.635 / 0.545, 2/3 -> 0.548 / 0.466 (without the contract: 0.647 / 0.572). A table's
# leg (a thin joint freeing a long part) still beats a chip of its top.
CUT_SIZE_EXPONENT = 1 / 3
# A slot of the network's distribution tells a group's pieces apart when its probability spans at least this much
# across the group; the sweep cuts then run along those slots instead of the eigenvectors.
SLOT_SPREAD = 0.5


def telling_slots(probabilities: np.ndarray) -> np.ndarray | None:
    """(n, s) the columns of a group's probabilities (n, K) spanning at least SLOT_SPREAD, or None if none do."""
    telling = np.ptp(probabilities, axis=0) >= SLOT_SPREAD
    return probabilities[:, telling] if telling.any() else None


def _group_edges(members: np.ndarray, pairs: np.ndarray, weight: np.ndarray,
                 count: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(i, j, w): the contacts inside the group `members` of `count` pieces, in indices into members, and weights."""
    local = np.full(count, -1)
    local[members] = np.arange(len(members))
    inside = (local[pairs[:, 0]] >= 0) & (local[pairs[:, 1]] >= 0)
    return local[pairs[inside, 0]], local[pairs[inside, 1]], weight[inside]


def laplacian_vectors(members: np.ndarray, pairs: np.ndarray, weight: np.ndarray,
                      volumes: np.ndarray) -> np.ndarray:
    """(n, <= CUT_VECTORS) the group's smallest non-constant generalised eigenvectors of L u = lambda V u (L the
    contact-weight Laplacian of the group, V the piece volumes)."""
    n = len(members)
    if n == 2:
        return np.array([[0.0], [1.0]])
    i, j, w = _group_edges(members, pairs, weight, len(volumes))
    lap = sp.coo_matrix((np.r_[-w, -w], (np.r_[i, j], np.r_[j, i])), shape=(n, n)).tocsr()
    lap = lap + sp.diags(np.bincount(i, w, n) + np.bincount(j, w, n))
    volume = volumes[members]
    mass = np.maximum(volume / volume.mean(), 1e-9)
    # a sweep order needs no more than 1e-4 (ARPACK's residual tolerance): 2-3x fewer iterations
    return smallest_eigenvectors(lap.tocsr(), mass, min(CUT_VECTORS + 1, n), tol=1e-4)[:, 1:]


def weakest_cut(members: np.ndarray, pairs: np.ndarray, weight: np.ndarray, volumes: np.ndarray,
                min_volume: float, vectors: np.ndarray) -> np.ndarray | None:
    """(len(members),) bool, the smaller side of the weakest cut of the group `members` (a connected set of
    pieces), connected, or None when no sweep cut leaves both sides at least `min_volume`.

    Candidates are sweep cuts: pieces ordered by one of the `vectors` (len(members), c), every prefix a side. The
    weakest is the one with the least contact weight across it per (smaller side's volume)^CUT_SIZE_EXPONENT: a
    thin joint freeing a large part (a leg) first, else a chip."""
    n = len(members)
    i, j, w = _group_edges(members, pairs, weight, len(volumes))
    volume = volumes[members]
    candidates = []  # (score, index, side) of each vector's best sweep cut
    for vector in vectors.T:
        best = _best_prefix(np.argsort(vector, kind="stable"), i, j, w, volume, min_volume)
        if best is not None:
            candidates.append((best[0], len(candidates), best[1]))
    # The smaller side may fall apart (a vector's extremes can lie in several places): keep its largest connected
    # part, if that is still at least the minimum size, so that the cut makes one more group rather than crumbs
    # that merge back.
    candidates.sort(key=lambda c: c[:2])
    for _, _, side in candidates:
        same = side[i] & side[j]
        part = connected_parts(n, i[same], j[same])
        part_volume = np.bincount(part[side], weights=volume[side])
        largest = int(np.argmax(part_volume))
        if part_volume[largest] >= min_volume:
            return side & (part == largest)
    # Every side fell apart into crumbs, as on a symmetric prop whose vectors' extremes pair up (a bull's two horns,
    # two legs): sweep again in orders grown from each vector's extremes through touching pieces, so that every
    # prefix is connected, and keep the weakest such prefix that is the smaller side (the rest is what stays whole).
    grown = [best for vector in vectors.T for signed in (vector, -vector)
             if (best := _best_prefix(_grown_order(signed, i, j, n), i, j, w, volume, min_volume,
                                      smaller_only=True)) is not None]
    return min(grown, key=lambda c: c[0])[1] if grown else None


def _best_prefix(order: np.ndarray, i: np.ndarray, j: np.ndarray, w: np.ndarray, volume: np.ndarray,
                 min_volume: float, *, smaller_only: bool = False) -> tuple[float, np.ndarray] | None:
    """(score, the smaller side's mask) of the weakest of the prefixes of `order` with both sides at least
    `min_volume` (`weakest_cut`'s score), only among those no larger than the rest if `smaller_only`, or None."""
    n = len(order)
    position = np.empty(n, dtype=np.int64)
    position[order] = np.arange(n)
    lo, hi = np.minimum(position[i], position[j]), np.maximum(position[i], position[j])
    # the prefix of the first p pieces (p = 1 .. n-1) is crossed by every edge with lo < p <= hi
    crossing = np.cumsum(np.bincount(lo + 1, w, n + 1) - np.bincount(hi + 1, w, n + 1))[1:n]
    first = np.cumsum(volume[order])[:-1]
    smaller = np.minimum(first, volume.sum() - first)
    allowed = (smaller >= min_volume) & ((first <= smaller) if smaller_only else True)
    score = np.where(allowed, crossing / np.maximum(smaller, 1e-300) ** CUT_SIZE_EXPONENT, np.inf)
    p = int(np.argmin(score))
    if not np.isfinite(score[p]):
        return None
    prefix = np.zeros(n, dtype=bool)
    prefix[order[:p + 1]] = True
    return float(score[p]), prefix if first[p] <= smaller[p] else ~prefix


def _grown_order(vector: np.ndarray, i: np.ndarray, j: np.ndarray, n: int) -> np.ndarray:
    """The n pieces of a connected group by their distance from the one with the least `vector` value, along
    touching pieces with |the vector's change| (plus a hair, so that every piece lies strictly farther than the one
    it is reached from) as length: every prefix is connected, and it follows the vector out of the extreme."""
    length = np.abs(vector[i] - vector[j]) + 1e-9 * (np.ptp(vector) + 1e-300)
    graph = sp.coo_matrix((length, (i, j)), shape=(n, n)).tocsr()
    distance = dijkstra(graph, directed=False, indices=int(np.argmin(vector)))
    return np.argsort(distance, kind="stable")  # a piece not reached (none: the group is connected) comes last


# ------------------------------------------------------------------------------------------------ entry points


def _each_seed(labels_of: Callable[..., np.ndarray]) -> Callable[..., dict[int, np.ndarray]]:
    """A method drawing one seed at a time -> one taking all seeds."""
    return lambda fracture, group_count, seeds: {seed: labels_of(fracture, group_count, seed=seed) for seed in seeds}


# name -> (fracture, K, seeds) -> raw labels per seed; `neural` is handled by cluster_groupings (it needs a model)
METHODS: dict[str, Callable[..., dict[int, np.ndarray]]] = {
    "voronoi": _each_seed(voronoi_labels),
    "kmeans": _each_seed(kmeans_labels),
    "modes": modes_seeds,
    "impacts": impacts_seeds,
    "volume-impacts": volume_impacts_seeds,
}
MIN_FRAGMENT_SIZE = 0.005  # the fallback of usdfrac:minFragmentSize: a fraction of the object's volume


def cluster_groupings(fracture: Fracture, group_count: int, *, method: str, seeds: Sequence[int],
                      min_fragment_size: float = MIN_FRAGMENT_SIZE, threads: int = 1, model=None,
                      mode_graph: PieceGraphModes | None = None) -> dict[int, Grouping]:
    """Every seed's groups under the group-count contract (`hold_group_count`); the neural model (`model`, default
    the shipped one) runs once for all seeds. `mode_graph` (from `piece_graph_modes(fracture)`) reuses the fracture
    modes across calls for `modes`, `impacts`, `physics` and `hybrid`; the volume mesh of `volume-impacts` and
    `physics` is reused by `volume_impacts`' cache of the solid."""
    _, volumes = _piece_arrays(fracture)
    if method in ("physics", "hybrid"):
        halves = ("volume-impacts", "impacts") if method == "physics" else ("neural", "impacts")
        return mixed_groupings(fracture, group_count, seeds, halves, min_fragment_size=min_fragment_size,
                               threads=threads, model=model, mode_graph=mode_graph)
    if method == "neural":
        probabilities = neural_probabilities(fracture, group_count, seeds, threads=threads, model=model)
        return neural_groupings(probabilities, fracture.contacts, volumes, seeds, min_fragment_size=min_fragment_size)
    if method in ("modes", "impacts"):
        raw = METHODS[method](fracture, group_count, seeds, graph=mode_graph)
    elif method == "volume-impacts":
        simulation, missed, cells = fitting_volume_impacts(fracture)
        if missed > VOLUME_MAX_MISSED:
            fallback = (f"its {cells}-cell volume mesh misses {missed:.0%} of the pieces' volume (parts thinner "
                        f"than half a sub-cube): these seeds are impacts on the pieces")
            log.info(fallback)
            groupings = cluster_groupings(fracture, group_count, method="impacts", seeds=seeds,
                                          min_fragment_size=min_fragment_size, mode_graph=mode_graph)
            return {seed: replace(g, fallback=fallback) for seed, g in groupings.items()}
        raw = volume_impacts_seeds(fracture, group_count, seeds, simulation=simulation)
    elif method in METHODS:
        raw = METHODS[method](fracture, group_count, seeds)
    else:
        raise ValueError(f"unknown clustering method {method!r}; "
                         f"choose one of physics, neural, hybrid, {', '.join(METHODS)}")
    min_volume = min_fragment_size * float(volumes.sum())
    return {seed: hold_group_count(labels, fracture.contacts, volumes, group_count, min_volume=min_volume)
            for seed, labels in raw.items()}


# `physics` and `hybrid` draw half their seeds from one method and half from another, which find different
# fractures of the physics, so that together they cover more of it than either alone.
# - `physics`: the impacts on a volume mesh of the object (`volume-impacts`) and on the pieces (`impacts`). The
#   volume mesh follows the ground truth's fractures more closely (plausibility), the pieces add others; together
#   they covered more of the validation shapes than any other method (training/EVAL.md, "Impacts on a volume mesh").
# - `hybrid`: the network and `impacts` (training/EVAL.md, "Impacts on the pieces").
# The seed's parity decides, so a seed's variant does not depend on which other seeds are asked for.
def mixed_groupings(fracture: Fracture, group_count: int, seeds: Sequence[int], halves: tuple[str, str], *,
                    min_fragment_size: float, threads: int = 1, model=None,
                    mode_graph: PieceGraphModes | None = None) -> dict[int, Grouping]:
    """The groups per seed of `halves[0]` for even seeds and `halves[1]` for odd ones."""
    made: dict[int, Grouping] = {}
    for parity, method in enumerate(halves):
        chosen = [s for s in seeds if s % 2 == parity]
        if chosen:
            made.update(cluster_groupings(fracture, group_count, method=method, seeds=chosen,
                                          min_fragment_size=min_fragment_size, threads=threads, model=model,
                                          mode_graph=mode_graph))
    return {seed: made[seed] for seed in seeds}


def neural_groupings(probabilities: np.ndarray | dict[int, np.ndarray], contacts: Contacts, volumes: np.ndarray,
                     seeds: Sequence[int], *, min_fragment_size: float = MIN_FRAGMENT_SIZE) -> dict[int, Grouping]:
    """`neural`'s groups per seed from the model's (n, K) probabilities (one array for every seed, or one per seed
    from a model with a latent): the draws (`neural_seed_labels`), then the group-count contract along the
    network's probabilities (usdfrac_training scores models so)."""
    min_volume = min_fragment_size * float(np.sum(volumes))
    per_seed = probabilities if isinstance(probabilities, dict) else {seed: probabilities for seed in seeds}
    smoothing = smoothing_weights(contacts, len(volumes))
    made = {}
    for seed in seeds:
        p = per_seed[seed]
        weight = contacts.area * probability_affinity(p, contacts)  # merges and cuts follow the network
        labels = neural_seed_labels(p, contacts, seed=seed, weights=smoothing)
        made[seed] = hold_group_count(labels, contacts, volumes, p.shape[1], min_volume=min_volume, weight=weight,
                                      probabilities=p)
    return made


def cluster_seeds(fracture: Fracture, group_count: int, *, method: str, seeds: Sequence[int],
                  min_fragment_size: float = MIN_FRAGMENT_SIZE, threads: int = 1, model=None) -> dict[int, np.ndarray]:
    """Post-processed labels (n,) for every seed (see `cluster_groupings`)."""
    groupings = cluster_groupings(fracture, group_count, method=method, seeds=seeds,
                                  min_fragment_size=min_fragment_size, threads=threads, model=model)
    return {seed: grouping.labels for seed, grouping in groupings.items()}
