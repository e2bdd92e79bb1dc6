"""The closed triangle solid that flows from `extract` into `fracture`.

Kept in its own small module because both the runtime stages and the training package use it,
and neither should import the other's stage to get at a data type.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import manifold3d
import numpy as np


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
        (`.status()`), the site sampling's ray casts and fracture's booleans each built their own, which on a
        200k-triangle solid cost about as much as the booleans. Face ID = triangle index; one run whose original ID
        is `manifold_id`, so booleans can tell the solid's triangles from the cutters'."""
        return manifold3d.Manifold(manifold3d.Mesh64(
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
