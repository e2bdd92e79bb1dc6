"""Ground truth on Voronoi pieces, the paper's "flip": one simulated fracture labels many tessellations.

A shape is Voronoi-fractured with usdfrac (any cell count and seed); each piece takes the fragment of the tet that
contains its center of mass (the nearest tet when a non-convex piece's centroid falls outside the tet mesh). A
fragment's pieces that do not touch through the contact graph become separate groups, the same post-processing
every clustering method gets (usdfrac.cluster.split_disconnected), so a ground-truth labelling is exactly something
a method could output. Fragments that get no piece vanish: K is the number of groups the pieces carry, which is
smaller than the simulated fragment count. Labellings are deduplicated up to relabelling.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from usdfrac.fracture import Fracture, fracture, sample_sites
from usdfrac.solid import Solid

from .impacts import canonical
from .tetmesh import TetMesh

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PieceCloud:
    """What the dataset keeps of one Voronoi tessellation (the raw inputs of usdfrac.features).

    centroid:     (n, 3) float64 piece centres of mass, in the shape's unit-cube frame
    volume:       (n,) float64
    surface_area: (n,) float64, all faces
    cut_area:     (n,) float64, the interior (cut) faces
    pairs:        (e, 2) int64 contact graph, pairs[:, 0] < pairs[:, 1]
    contact_area: (e,) float64
    """

    centroid: np.ndarray
    volume: np.ndarray
    surface_area: np.ndarray
    cut_area: np.ndarray
    pairs: np.ndarray
    contact_area: np.ndarray

    @property
    def degree(self) -> np.ndarray:
        """(n,) int64 number of contacts of each piece."""
        return np.bincount(self.pairs.ravel(), minlength=len(self.volume))

    @property
    def contact_area_sum(self) -> np.ndarray:
        """(n,) float64 total contact area of each piece."""
        return np.bincount(self.pairs.ravel(), np.repeat(self.contact_area, 2), len(self.volume))


@dataclass(frozen=True)
class Labellings:
    """Distinct ground-truth labellings of one piece cloud.

    labels:       (L, n) int16, canonical (groups numbered by first piece), every group connected
    fracture:     (L,) int32, the first simulated fracture (index into the shape's Fractures) giving each
    weight:       (L,) int32, the summed weights of the simulated fractures giving it (with the fractures'
                  multiplicities as weights: how many impacts and modes give this grouping of the pieces)
    """

    labels: np.ndarray
    fracture: np.ndarray
    weight: np.ndarray

    @property
    def group_counts(self) -> np.ndarray:
        return self.labels.max(axis=1).astype(np.int64) + 1 if len(self.labels) else np.zeros(0, np.int64)


def _area(positions: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    a, b, c = (positions[triangles[:, k]] for k in range(3))
    return np.linalg.norm(np.cross(b - a, c - a), axis=1) / 2


def piece_cloud(result: Fracture) -> PieceCloud:
    """The per-piece arrays of a usdfrac Fracture."""
    areas = [_area(p.positions, p.triangles) for p in result.pieces]
    return PieceCloud(
        centroid=np.array([p.centroid for p in result.pieces], np.float64).reshape(-1, 3),
        volume=np.array([p.volume for p in result.pieces], np.float64),
        surface_area=np.array([a.sum() for a in areas]),
        cut_area=np.array([a[np.asarray(p.interior, bool)].sum() for a, p in zip(areas, result.pieces)]),
        pairs=np.asarray(result.contacts.pairs, np.int64).reshape(-1, 2),
        contact_area=np.asarray(result.contacts.area, np.float64),
    )


def tessellate(solid: Solid, cells: int, *, seed: int) -> PieceCloud:
    """Voronoi-fracture `solid` with `cells` sites drawn with `seed` (usdfrac.fracture)."""
    return piece_cloud(fracture(solid, sample_sites(solid, cells, seed=seed)))


def split_disconnected(labels: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    """(n,) labels -> canonical labels in which every group is connected through the (e, 2) contact pairs."""
    n = len(labels)
    same = pairs[labels[pairs[:, 0]] == labels[pairs[:, 1]]]
    graph = sp.coo_matrix((np.ones(len(same)), (same[:, 0], same[:, 1])), shape=(n, n))
    return canonical(connected_components(graph, directed=False)[1])


def distinct_labellings(rows: np.ndarray, pairs: np.ndarray, *, weights: np.ndarray | None = None,
                        min_groups: int = 2, max_groups: int = 20) -> Labellings:
    """Distinct connected labellings from (f, n) raw fragment labels of n pieces (one row per simulated
    fracture, with (f,) int `weights`, default 1 each), kept when they carry `min_groups`..`max_groups` groups."""
    rows = np.asarray(rows)
    weights = np.ones(len(rows), np.int64) if weights is None else np.asarray(weights)
    found: dict[bytes, int] = {}
    labels, first, weight = [], [], []
    for f, row in enumerate(rows):
        lab = split_disconnected(row.astype(np.int64), pairs)
        if not min_groups <= lab.max() + 1 <= max_groups:
            continue
        key = lab.astype(np.int16).tobytes()
        if key in found:
            weight[found[key]] += int(weights[f])
            continue
        found[key] = len(labels)
        labels.append(lab.astype(np.int16))
        first.append(f)
        weight.append(int(weights[f]))
    return Labellings(np.array(labels, np.int16).reshape(-1, rows.shape[1]), np.array(first, np.int32),
                      np.array(weight, np.int32))


def label_pieces(mesh: TetMesh, tet_labels: np.ndarray, cloud: PieceCloud, *, weights: np.ndarray | None = None,
                 min_groups: int = 2, max_groups: int = 20) -> Labellings:
    """Distinct labellings of the pieces of `cloud` by the (f, n_tets) simulated fractures `tet_labels`: each
    piece takes the fragment of the tet containing its centroid."""
    rows = np.asarray(tet_labels)[:, mesh.locate(cloud.centroid)]
    return distinct_labellings(rows, cloud.pairs, weights=weights, min_groups=min_groups, max_groups=max_groups)
