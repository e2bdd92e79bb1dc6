"""Per-piece inputs of the neural clustering, computed from raw arrays so that training and runtime agree exactly.

A cloud is the pieces' centroids in the *unit-cube frame* (centred on the bounding box of the centroids, longest side
1, the way Breaking Bad normalises its objects; using the centroids' box rather than the mesh's keeps the frame
computable after the rotations of training augmentation) plus FEATURE_NAMES, all invariant to the object's scale:

- log_volume:        log(volume / mean piece volume)
- exterior_fraction: share of the piece's surface that is original (not cut) surface; 0 for a piece deep inside
- log_degree:        log(1 + number of contacts) - 2 (a Voronoi cell has about 6-15 neighbours)
- log_contact_area:  log(sum of contact areas / volume^(2/3)): how much material the piece is glued to, per size

The requested group count is not a feature here: the model concatenates K / k_max itself (usdfrac.model).
"""
from __future__ import annotations

import numpy as np

FEATURE_NAMES = ("log_volume", "exterior_fraction", "log_degree", "log_contact_area")
_TINY = 1e-12


def unit_cube_frame(centroids: np.ndarray) -> np.ndarray:
    """(n, 3) float64: centroids centred on their bounding box and scaled so its longest side is 1."""
    centroids = np.asarray(centroids, dtype=np.float64)
    lo, hi = centroids.min(axis=0), centroids.max(axis=0)
    side = float((hi - lo).max())
    return (centroids - (lo + hi) / 2) / (side if side > _TINY else 1.0)


def piece_features(volumes: np.ndarray, surface_areas: np.ndarray, cut_areas: np.ndarray,
                   contact_pairs: np.ndarray, contact_areas: np.ndarray) -> np.ndarray:
    """(n, len(FEATURE_NAMES)) float32 from per-piece volumes (n,), surface areas (n,) (all faces), cut areas (n,)
    (the interior faces) and the contact graph: pairs (e, 2) int of piece indices with their areas (e,)."""
    volumes = np.asarray(volumes, dtype=np.float64)
    n = len(volumes)
    pairs = np.asarray(contact_pairs, dtype=np.int64).reshape(-1, 2)
    areas = np.asarray(contact_areas, dtype=np.float64).reshape(-1)
    degree = np.bincount(pairs.ravel(), minlength=n).astype(np.float64)  # (n,)
    glued = np.bincount(pairs.ravel(), weights=np.repeat(areas, 2), minlength=n)  # (n,) contact area per piece
    surface = np.maximum(np.asarray(surface_areas, dtype=np.float64), _TINY)
    size = np.maximum(volumes, _TINY) ** (2.0 / 3.0)  # an area scale per piece
    features = np.stack([
        np.log(np.maximum(volumes, _TINY) / max(volumes.mean(), _TINY)),
        np.clip(1.0 - np.asarray(cut_areas, dtype=np.float64) / surface, 0.0, 1.0),
        np.log1p(degree) - 2.0,
        np.log((glued + _TINY * size) / size),
    ], axis=1)
    return features.astype(np.float32)


def triangle_areas(positions: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(t,) float64 areas of the triangles (t, 3) over positions (v, 3)."""
    a, b, c = (np.asarray(positions, dtype=np.float64)[triangles[:, k]] for k in range(3))
    return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)


def features_from_fracture(fracture) -> tuple[np.ndarray, np.ndarray]:
    """(xyz (n, 3) float64 in the unit-cube frame, features (n, F) float32) for a usdfrac.fracture.Fracture."""
    pieces = fracture.pieces
    areas = [triangle_areas(p.positions, p.triangles) for p in pieces]
    surface = np.array([a.sum() for a in areas])
    cut = np.array([a[np.asarray(p.interior, dtype=bool)].sum() for a, p in zip(areas, pieces)])
    centroids = np.array([p.centroid for p in pieces], dtype=np.float64).reshape(-1, 3)
    volumes = np.array([p.volume for p in pieces], dtype=np.float64)
    contacts = fracture.contacts
    features = piece_features(volumes, surface, cut, contacts.pairs, contacts.area)
    return unit_cube_frame(centroids), features
