"""Coarse conforming tetrahedral meshes of a Solid: a voxel grid split into 5 tets per cube.

Licence choice: this is our own code (Apache-2.0 like the rest of the project) on numpy and scipy. TetGen is AGPL
and fTetWild's wrappers pull in large native builds; fracture modes only need a coarse (1-2k tet) volume mesh whose
faces let the field jump, so a regular split is enough. The ground truth simulates on it (the runtime's
`volume-impacts` uses adaptive voxel cells instead, usdfrac.voxels, which keep thin parts these tets lose). Cubes
alternate between the two mirror-image 5-tet splits by the parity of (i + j + k), which makes neighbouring cubes
share their face diagonals: the mesh is conforming. A tet is kept when its centroid lies inside the solid
(usdfrac.voxels.inside), which resolves features down to about half a voxel; then only the largest face-connected
component is kept (the ground truth's shapes are one part).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from usdfrac.solid import Solid
from usdfrac.voxels import inside

log = logging.getLogger(__name__)

# The two mirror-image 5-tet splits of a unit cube; corner c = (x, y, z) bits -> index x + 2y + 4z.
_SPLIT_EVEN = np.array([[0, 1, 2, 4], [3, 1, 2, 7], [5, 1, 4, 7], [6, 2, 4, 7], [1, 2, 4, 7]])
_SPLIT_ODD = np.array([[1, 0, 3, 5], [2, 0, 3, 6], [4, 0, 5, 6], [7, 3, 5, 6], [0, 3, 5, 6]])
_CORNERS = np.array([[x, y, z] for z in (0, 1) for y in (0, 1) for x in (0, 1)])
_FACES = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]])  # outward for a positively oriented tet


@dataclass(frozen=True)
class TetMesh:
    """A conforming tet mesh with its dual graph.

    vertices:      (v, 3) float64
    tets:          (n, 4) int64, positively oriented
    volume:        (n,) float64
    centroid:      (n, 3) float64
    pairs:         (m, 2) int64, tets sharing an interior face, pairs[:, 0] < pairs[:, 1]
    face_area:     (m,) float64, area of each shared face
    boundary:      (b, 3) int64 vertex indices of the boundary faces, outward
    boundary_tet:  (b,) int64, the tet owning each boundary face
    """

    vertices: np.ndarray
    tets: np.ndarray
    volume: np.ndarray
    centroid: np.ndarray
    pairs: np.ndarray
    face_area: np.ndarray
    boundary: np.ndarray
    boundary_tet: np.ndarray

    def locate(self, points: np.ndarray, *, candidates: int = 16) -> np.ndarray:
        """(p,) int64: the tet containing each (p, 3) point, or the nearest one (largest smallest barycentric
        coordinate among the `candidates` tets with the nearest centroids) for points outside the mesh."""
        points = np.asarray(points, float)
        k = min(candidates, len(self.tets))
        _, near = cKDTree(self.centroid).query(points, k=k)
        near = near.reshape(len(points), k)
        corners = self.vertices[self.tets[near]]  # (p, k, 4, 3)
        edges = corners[:, :, 1:] - corners[:, :, :1]  # (p, k, 3, 3)
        rhs = points[:, None, :] - corners[:, :, 0]  # (p, k, 3)
        bary = np.linalg.solve(np.swapaxes(edges, -1, -2), rhs[..., None])[..., 0]  # (p, k, 3)
        bary = np.concatenate([1 - bary.sum(-1, keepdims=True), bary], axis=-1)
        best = bary.min(-1).argmax(-1)
        return near[np.arange(len(points)), best]


def _grid_tets(lo: np.ndarray, h: float, dims: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All tets of the (dims) cube grid: (vertices (v, 3), tets (5 * cubes, 4)) with grid-corner vertex ids."""
    ijk = np.stack(np.meshgrid(*[np.arange(d) for d in dims], indexing="ij"), -1).reshape(-1, 3)
    corner_ijk = ijk[:, None, :] + _CORNERS[None]  # (cubes, 8, 3)
    vdims = dims + 1
    corner_id = (corner_ijk[..., 0] * vdims[1] + corner_ijk[..., 1]) * vdims[2] + corner_ijk[..., 2]
    odd = (ijk.sum(1) % 2).astype(bool)
    split = np.where(odd[:, None, None], _SPLIT_ODD[None], _SPLIT_EVEN[None])  # (cubes, 5, 4)
    tets = np.take_along_axis(corner_id[:, None, :].repeat(5, 1), split, axis=2).reshape(-1, 4)
    vijk = np.stack(np.meshgrid(*[np.arange(d) for d in vdims], indexing="ij"), -1).reshape(-1, 3)
    return lo + vijk * h, tets


def _orient(vertices: np.ndarray, tets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    p = vertices[tets]
    vol = np.einsum("ij,ij->i", p[:, 1] - p[:, 0], np.cross(p[:, 2] - p[:, 0], p[:, 3] - p[:, 0])) / 6
    tets = np.where((vol < 0)[:, None], tets[:, [0, 2, 1, 3]], tets)
    return tets, np.abs(vol)


def _faces(tets: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Interior face pairs (m, 2), boundary faces (b, 3) and their owning tets (b,)."""
    faces = tets[:, _FACES].reshape(-1, 3)  # (4n, 3), outward
    owner = np.repeat(np.arange(len(tets)), 4)
    key = np.sort(faces, axis=1)
    _, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.ravel()
    order = np.argsort(inverse, kind="stable")
    shared = counts[inverse[order]] == 2
    first = order[shared][0::2]
    second = order[shared][1::2]
    pairs = np.sort(np.stack([owner[first], owner[second]], 1), axis=1)
    single = order[~shared]
    return pairs, faces[single], owner[single]


def tetrahedralise(solid: Solid, *, target_tets: int = 1500, passes: int = 3) -> TetMesh:
    """A conforming tet mesh of `solid` with about `target_tets` tets (within ~15% after `passes` refinements
    of the voxel size): its largest face-connected component."""
    lo, hi = solid.bounds
    h = (abs(solid.volume) / (target_tets / 5)) ** (1 / 3)
    for _ in range(passes):
        dims = np.maximum(np.ceil((hi - lo) / h).astype(int) + 1, 1)
        origin = (lo + hi) / 2 - dims * h / 2
        vertices, tets = _grid_tets(origin, h, dims)
        inside_mask = inside(vertices[tets].mean(1), solid)
        count = int(inside_mask.sum())
        if abs(count - target_tets) <= 0.15 * target_tets or count == 0:
            break
        h *= (count / target_tets) ** (1 / 3)
    tets = tets[inside_mask]
    if len(tets) == 0:
        raise ValueError("the solid is thinner than the voxel grid everywhere: no tet kept")
    used, tets = np.unique(tets, return_inverse=True)
    vertices, tets = vertices[used], tets.reshape(-1, 4)
    tets, _ = _orient(vertices, tets)
    pairs, _, _ = _faces(tets)
    n = len(tets)
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    count, comp = connected_components(graph, directed=False)
    if count > 1:
        size = np.bincount(comp)
        keep = (size == size.max())[comp]
        log.info("tet mesh: kept the largest of %d components (%.1f%% of the tets)", count, 100 * keep.mean())
        used, tets = np.unique(tets[keep], return_inverse=True)
        vertices, tets = vertices[used], tets.reshape(-1, 4)
    return from_tets(vertices, tets)


def from_tets(vertices: np.ndarray, tets: np.ndarray) -> TetMesh:
    """The TetMesh (with its dual graph) of (v, 3) vertices and (n, 4) positively oriented tets."""
    tets, volume = _orient(vertices, np.asarray(tets, np.int64))
    pairs, boundary, boundary_tet = _faces(tets)
    centroid = vertices[tets].mean(1)
    return TetMesh(vertices, tets, volume, centroid, pairs, _shared_face_area(vertices, tets, pairs), boundary,
                   boundary_tet)


def _shared_face_area(vertices: np.ndarray, tets: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    """Area of the face shared by each pair: the three vertices the two tets have in common."""
    a, b = tets[pairs[:, 0]], tets[pairs[:, 1]]
    common = (a[:, :, None] == b[:, None, :]).any(2)  # (m, 4): which of a's vertices are also in b
    tri = vertices[a[common].reshape(-1, 3)]
    return np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1) / 2
