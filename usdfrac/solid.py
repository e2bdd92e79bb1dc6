"""The closed triangle solid that flows from `extract` into `fracture`.

Kept in its own small module because both the runtime stages and the training package use it,
and neither should import the other's stage to get at a data type.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import manifold3d
import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

# Fragments get no edge shorter, and no triangle flatter, than this many float32 steps of their largest coordinate:
# USD stores points as float32, where such triangles (a cut passing a hair from a vertex) would have no area.
AUTHORED_STEPS = 8


class NotAManifold(ValueError):
    """manifold3d would not build a Manifold of a mesh (open, non-manifold, ...); the message is manifold3d's."""


def mesh_arrays(manifold: manifold3d.Manifold) -> tuple[np.ndarray, np.ndarray]:
    """(v, 3) float64 positions and (t, 3) int64 triangles of a Manifold."""
    mesh = manifold.to_mesh64()
    return np.asarray(mesh.vert_properties)[:, :3].astype(np.float64), np.asarray(mesh.tri_verts, dtype=np.int64)


def manifold_of(mesh: manifold3d.Mesh | manifold3d.Mesh64) -> manifold3d.Manifold:
    """manifold3d's Manifold of a mesh, or NotAManifold where manifold3d rejects it: manifold3d 4 raises its
    ManifoldError for that, where 3 returned a Manifold whose status() named the fault."""
    try:
        manifold = manifold3d.Manifold(mesh)
    except manifold3d.ManifoldError as error:
        raise NotAManifold(str(error)) from None
    if manifold.status() != manifold3d.Error.NoError:
        raise NotAManifold(manifold.status().name)
    return manifold


@dataclass(frozen=True)
class Solid:
    """A closed, oriented, manifold triangle mesh with optional per-corner attributes.

    positions:      (v, 3) float64, welded (no two vertices closer than the weld tolerance)
    triangles:      (t, 3) int64 into positions, counter-clockwise seen from outside (right-handed)
    corner_uvs:     (t, 3, 2) float64 or None, texture coordinates per triangle corner
    corner_normals: (t, 3, 3) float64 or None, shading normals per triangle corner
    """

    positions: np.ndarray
    triangles: np.ndarray
    corner_uvs: np.ndarray | None = None
    corner_normals: np.ndarray | None = None

    @cached_property
    def manifold(self) -> manifold3d.Manifold:
        """The solid as a manifold3d Manifold, built on first use and then shared: extract's validity check
        (NotAManifold where manifold3d rejects it), the site sampling's ray casts and fracture's booleans each built
        their own, which on a 200k-triangle solid cost about as much as the booleans. Face ID = triangle index; one
        run whose original ID is `manifold_id`, so booleans can tell the solid's triangles from the cutters'."""
        return manifold_of(manifold3d.Mesh64(
            np.array(self.positions, dtype=np.float64), self.triangles.astype(np.uint64),
            run_index=np.array([0, self.triangles.size], dtype=np.uint64),
            run_original_id=np.array([self.manifold_id], dtype=np.uint32),
            face_id=np.arange(len(self.triangles), dtype=np.uint64)))

    @cached_property
    def manifold_id(self) -> int:
        """manifold3d's original ID of `manifold`'s triangles (reserved once per solid)."""
        return int(manifold3d.Manifold.reserve_ids(1))

    def __getstate__(self) -> dict:
        # The manifold stays in its process (manifold3d objects do not pickle); a copy builds its own.
        return {k: v for k, v in self.__dict__.items() if k not in ("manifold", "manifold_id")}

    @property
    def bounds(self) -> np.ndarray:
        """(2, 3) float64: min and max corner of the axis-aligned bounding box."""
        return np.stack([self.positions.min(axis=0), self.positions.max(axis=0)])

    @property
    def size(self) -> float:
        """Length of the bounding-box diagonal; tolerances are relative to it."""
        lo, hi = self.bounds
        return float(np.linalg.norm(hi - lo))

    @property
    def volume(self) -> float:
        """Signed volume by the divergence theorem (positive for outward orientation).

        Tetrahedra are taken from the mean point, not the origin: far from the origin the plain
        sum cancels large terms and loses digits."""
        reference = self.positions.mean(axis=0)
        a, b, c = (self.positions[self.triangles[:, k]] - reference for k in range(3))
        return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def authored_step(positions: np.ndarray) -> float:
    """The float32 step at a mesh's largest coordinate (or extent): how finely USD's float32 points place it."""
    scale = float(max(np.abs(positions).max(), np.ptp(positions, axis=0).max())) if len(positions) else 0.0
    return float(np.spacing(np.float32(scale)))


def triangle_heights(positions: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(t,) each triangle's smallest height (twice its area over its longest edge); 0 for a repeated vertex."""
    corners = positions[triangles]
    longest = np.linalg.norm(corners[:, [1, 2, 0]] - corners, axis=2).max(axis=1)
    area2 = np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)
    return np.divide(area2, longest, out=np.zeros_like(area2), where=longest > 0)


def mesh_defects(positions: np.ndarray, triangles: np.ndarray, *, volume: float | None = None) -> list[str]:
    """What keeps a triangle mesh, as USD stores it (float32 points), from being a closed, oriented 2-manifold with
    no degenerate faces, one phrase with its count per problem; [] for a valid mesh. `volume`, when given, is what
    it must enclose (a fragment: the sum of its pieces), to within its area times AUTHORED_STEPS float32 steps."""
    problems = []
    triangles = np.asarray(triangles, dtype=np.int64)
    if len(triangles) == 0:
        return ["no faces"]
    repeated = (triangles[:, 0] == triangles[:, 1]) | (triangles[:, 1] == triangles[:, 2]) | (
        triangles[:, 2] == triangles[:, 0])
    stored = np.asarray(positions, dtype=np.float32).astype(np.float64)[triangles]
    flat = np.linalg.norm(np.cross(stored[:, 1] - stored[:, 0], stored[:, 2] - stored[:, 0]), axis=1) == 0
    _count(problems, repeated, "faces repeat a vertex")
    _count(problems, flat & ~repeated, "faces have zero area in float32")
    start, end = triangles.ravel(), triangles[:, [1, 2, 0]].ravel()
    n = int(triangles.max()) + 1
    key = np.minimum(start, end) * n + np.maximum(start, end)
    _, edge, uses = np.unique(key, return_inverse=True, return_counts=True)
    forward = np.bincount(edge, weights=start < end, minlength=len(uses))
    _count(problems, uses == 1, "open boundary edges")
    _count(problems, uses > 2, "edges shared by more than two faces")
    _count(problems, (uses == 2) & (forward != 1), "edges whose two faces disagree on the winding")
    if not problems:
        _count(problems, np.bincount(corner_fans(triangles)[1], minlength=n) > 1,
               "vertices where separate fans of faces meet (pinched)")
    if volume is not None:
        a, b, c = (positions[triangles[:, k]] - positions.mean(axis=0) for k in range(3))
        cross = np.cross(b - a, c - a)
        enclosed = float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)
        allowed = 0.5 * np.linalg.norm(cross, axis=1).sum() * AUTHORED_STEPS * authored_step(positions)
        if not abs(enclosed - volume) <= allowed + 1e-12 * abs(volume):
            problems.append(f"encloses a volume of {enclosed:.6g}, not the {volume:.6g} of its pieces")
    return problems


def _count(problems: list[str], mask: np.ndarray, what: str) -> None:
    if mask.any():
        problems.append(f"{int(mask.sum())} {what}")


def corner_fans(triangles: np.ndarray, pairs: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Split each vertex into its fans: the face corners at a vertex that are joined through paired edges.

    pairs: (p, 2) int64 directed face edges (3 * face + k: corner k to k + 1) glued together, by default every edge
    used by exactly two faces. Returns ((3t,) fan of each face corner, numbered 0.., (fans,) the vertex of each fan):
    a vertex with more than one fan is pinched; giving each fan its own vertex separates the surface there."""
    start, end = triangles.ravel(), triangles[:, [1, 2, 0]].ravel()
    if pairs is None:
        n = int(triangles.max()) + 1 if len(triangles) else 1
        key = np.minimum(start, end) * n + np.maximum(start, end)
        order = np.argsort(key, kind="stable")
        sorted_key = key[order]
        first = np.flatnonzero(np.concatenate([[True], sorted_key[1:] != sorted_key[:-1]]))
        uses = np.diff(np.concatenate([first, [len(key)]]))
        pairs = np.stack([order[first[uses == 2]], order[first[uses == 2] + 1]], axis=1)
    h, g = pairs[:, 0], pairs[:, 1]
    next_h, next_g = h - h % 3 + (h % 3 + 1) % 3, g - g % 3 + (g % 3 + 1) % 3  # the corners at each edge's end
    same = start[h] == start[g]  # both faces run the edge the same way (inconsistent winding): glue alike
    links = np.concatenate([np.stack([h, np.where(same, g, next_g)], 1), np.stack([next_h, np.where(same, next_g, g)], 1)])
    corners = len(start)
    graph = coo_matrix((np.ones(len(links)), (links[:, 0], links[:, 1])), shape=(corners, corners))
    _, fan = connected_components(graph, directed=False)
    # Number fans by their first corner so the numbering follows the faces.
    first_corner = np.full(fan.max() + 1 if corners else 0, corners)
    np.minimum.at(first_corner, fan, np.arange(corners))
    rank = np.empty_like(first_corner)
    rank[np.argsort(first_corner, kind="stable")] = np.arange(len(first_corner))
    fan = rank[fan]
    vertex = np.empty(len(first_corner), dtype=np.int64)
    vertex[fan] = start
    return fan, vertex
