"""The closed triangle solid that flows from `extract` into `fracture`.

Kept in its own small module because both the runtime stages and the training package use it,
and neither should import the other's stage to get at a data type.
"""
from __future__ import annotations

from dataclasses import dataclass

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
