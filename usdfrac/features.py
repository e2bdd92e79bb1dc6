"""Per-piece inputs of the neural clustering, computed from raw arrays so that training and runtime agree exactly.

A cloud is the pieces' centroids in the *unit-cube frame* (centred on the bounding box of the centroids, longest side
1, the way Breaking Bad normalises its objects; using the centroids' box rather than the mesh's keeps the frame
computable after the rotations of training augmentation) plus named features, all invariant to the object's scale,
position and orientation:

- log_volume:        log(volume / mean piece volume)
- exterior_fraction: share of the piece's surface that is original (not cut) surface; 0 for a piece deep inside
- log_degree:        log(1 + number of contacts) - 2 (a Voronoi cell has about 6-15 neighbours)
- log_contact_area:  log(sum of contact areas / volume^(2/3)): how much material the piece is glued to, per size
- spectral_1..8:     the smallest non-constant generalised eigenvectors of the contact graph's finite-volume
                     Laplacian (weights contact area / centroid distance) against the piece volumes. A centroid's
                     neighbourhood cannot tell a thin neck from a thick waist; these vectors can: they are the
                     smooth relaxations of the fracture modes (the modes' own starting guesses, Sellán et al. 2023)
                     and change fastest across small cross-sections. Each is scaled to unit volume-weighted RMS and
                     its sign fixed by a positive volume-weighted third moment, so the values do not depend on the
                     eigensolver's arbitrary sign.

A model's card lists the features it was trained with; the runtime computes exactly those (`features_from_fracture`).
An impact-conditioned model also reads, per seed, an impact's features (`impact_features`, below).
The requested group count is not a feature here: the model concatenates K / k_max itself (usdfrac.model).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
import scipy.linalg
import scipy.sparse as sp
from scipy.sparse.linalg import LinearOperator, eigsh, splu

from .fracture import concatenate_pieces

BASE_FEATURES = ("log_volume", "exterior_fraction", "log_degree", "log_contact_area")
SPECTRAL_COUNT = 8
SPECTRAL_FEATURES = tuple(f"spectral_{i + 1}" for i in range(SPECTRAL_COUNT))
FEATURE_NAMES = BASE_FEATURES + SPECTRAL_FEATURES  # what a model trained today takes
_TINY = 1e-12
_DENSE_UP_TO = 300  # pieces; dense eigh up to here (exact, fast), shift-invert Lanczos above (2x faster at 400)


def unit_cube_frame(centroids: np.ndarray) -> np.ndarray:
    """(n, 3) float64: centroids centred on their bounding box and scaled so its longest side is 1."""
    centroids = np.asarray(centroids, dtype=np.float64)
    lo, hi = centroids.min(axis=0), centroids.max(axis=0)
    side = float((hi - lo).max())
    return (centroids - (lo + hi) / 2) / (side if side > _TINY else 1.0)


def contact_laplacian(volumes: np.ndarray, centroids: np.ndarray, pairs: np.ndarray,
                      areas: np.ndarray) -> sp.csr_matrix:
    """(n, n) finite-volume Laplacian of the contact graph, edge weights area / |c_p - c_q| (scale-free: the
    areas are divided by the squared mean piece size first)."""
    n = len(volumes)
    size = max(float(np.mean(volumes)), _TINY) ** (1.0 / 3.0)
    length = np.linalg.norm(centroids[pairs[:, 0]] - centroids[pairs[:, 1]], axis=1) / size
    w = (areas / size ** 2) / np.maximum(length, 1e-6)
    i, j = pairs[:, 0], pairs[:, 1]
    off = sp.coo_matrix((np.r_[-w, -w], (np.r_[i, j], np.r_[j, i])), shape=(n, n))
    return (off + sp.diags(np.bincount(i, w, n) + np.bincount(j, w, n))).tocsr()


def spectral_features(volumes: np.ndarray, centroids: np.ndarray, pairs: np.ndarray, areas: np.ndarray, *,
                      count: int = SPECTRAL_COUNT) -> np.ndarray:
    """(n, count) float64: eigenvectors 1..count of L u = lambda M u (M = volumes / their mean), unit M-RMS, sign
    fixed by the third moment, clipped to +-4; columns beyond n - 1 are zero. A graph in several components gets
    their indicator vectors first (eigenvalue 0), which is what they are: separate pieces of material."""
    volumes = np.asarray(volumes, dtype=np.float64)
    n = len(volumes)
    out = np.zeros((n, count))
    m = min(count, n - 1)
    if m <= 0:
        return out
    mass = np.maximum(volumes / max(volumes.mean(), _TINY), 1e-9)
    lap = contact_laplacian(volumes, np.asarray(centroids, dtype=np.float64), pairs, np.asarray(areas, float))
    vecs = smallest_eigenvectors(lap, mass, m + 1)[:, 1:]  # drop the constant
    vecs = vecs - (mass @ vecs) / mass.sum()  # exactly M-orthogonal to the constant (components, round-off)
    rms = np.sqrt((mass @ vecs ** 2) / mass.sum())
    vecs = vecs / np.maximum(rms, _TINY)
    sign = np.where(mass @ vecs ** 3 < 0, -1.0, 1.0)
    out[:, :m] = np.clip(vecs * sign, -4.0, 4.0)
    return out


def smallest_eigenvectors(lap: sp.csr_matrix, mass: np.ndarray, count: int, *, tol: float = 1e-8) -> np.ndarray:
    """(n, count) generalised eigenvectors of L u = lambda M u (M = diag(mass)) with the smallest eigenvalues, in
    increasing order; `tol` is ARPACK's relative residual tolerance above 300 pieces."""
    n = lap.shape[0]
    if n <= _DENSE_UP_TO:
        return scipy.linalg.eigh(lap.toarray(), np.diag(mass), subset_by_index=[0, count - 1])[1]
    # The standard problem A v = lambda v with A = M^-1/2 L M^-1/2 and u = M^-1/2 v has the same eigenvalues and
    # spares ARPACK the products with M. A - shift I is symmetric positive definite (shift just below 0, even for
    # several components), so SuperLU needs no pivoting, and a minimum-degree ordering of A + A^T fills in half as
    # much as its default (COLAMD). At 1,000 pieces the solve took 13-15 ms instead of 31 (one core), with the same
    # eigenvectors to 1e-15.
    scale = sp.diags(1.0 / np.sqrt(mass))
    a = (scale @ lap @ scale).tocsc()
    shift = -1e-6 * a.diagonal().mean()
    factor = splu((a - shift * sp.identity(n, format="csc")).tocsc(), permc_spec="MMD_AT_PLUS_A",
                  diag_pivot_thresh=0.0, options={"SymmetricMode": True})
    v0 = np.random.default_rng(0).standard_normal(n)  # ARPACK is otherwise seeded randomly
    vals, vecs = eigsh(a, k=count, sigma=shift, which="LM", v0=v0, tol=tol,
                       OPinv=LinearOperator((n, n), matvec=factor.solve, dtype=np.float64))
    return (scale @ vecs)[:, np.argsort(vals)]


def piece_features(volumes: np.ndarray, surface_areas: np.ndarray, cut_areas: np.ndarray,
                   contact_pairs: np.ndarray, contact_areas: np.ndarray, centroids: np.ndarray, *,
                   names: Sequence[str] = FEATURE_NAMES) -> np.ndarray:
    """(n, len(names)) float32 from per-piece volumes (n,), surface areas (n,) (all faces), cut areas (n,) (the
    interior faces), the contact graph (pairs (e, 2) int of piece indices with their areas (e,)) and the piece
    centroids (n, 3) in any frame. `names` picks and orders the columns (a model card's list)."""
    volumes = np.asarray(volumes, dtype=np.float64)
    n = len(volumes)
    pairs = np.asarray(contact_pairs, dtype=np.int64).reshape(-1, 2)
    areas = np.asarray(contact_areas, dtype=np.float64).reshape(-1)
    degree = np.bincount(pairs.ravel(), minlength=n).astype(np.float64)  # (n,)
    glued = np.bincount(pairs.ravel(), weights=np.repeat(areas, 2), minlength=n)  # (n,) contact area per piece
    surface = np.maximum(np.asarray(surface_areas, dtype=np.float64), _TINY)
    size = np.maximum(volumes, _TINY) ** (2.0 / 3.0)  # an area scale per piece
    columns = {
        "log_volume": np.log(np.maximum(volumes, _TINY) / max(volumes.mean(), _TINY)),
        "exterior_fraction": np.clip(1.0 - np.asarray(cut_areas, dtype=np.float64) / surface, 0.0, 1.0),
        "log_degree": np.log1p(degree) - 2.0,
        "log_contact_area": np.log((glued + _TINY * size) / size),
    }
    unknown = [name for name in names if name not in columns and name not in SPECTRAL_FEATURES]
    if unknown:
        raise ValueError(f"unknown piece features {unknown}; known: {', '.join(FEATURE_NAMES)}")
    if any(name in SPECTRAL_FEATURES for name in names):
        spectral = spectral_features(volumes, centroids, pairs, areas)
        columns.update(zip(SPECTRAL_FEATURES, spectral.T))
    table = np.array([columns[name] for name in names], dtype=np.float32).reshape(len(names), n)
    return np.ascontiguousarray(table.T)


def triangle_areas(positions: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(t,) float64 areas of the triangles (t, 3) over positions (v, 3)."""
    a, b, c = (np.asarray(positions, dtype=np.float64)[triangles[:, k]] for k in range(3))
    u, v = (b - a).T, (c - a).T
    # the cross product and its norm written out: the same floats as np.cross and np.linalg.norm, in 0.6x the
    # time (a fracture of 1,000 pieces has 70,000 triangles)
    x, y, z = u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]
    return 0.5 * np.sqrt(x * x + y * y + z * z)


def features_from_fracture(fracture, names: Sequence[str] = FEATURE_NAMES) -> tuple[np.ndarray, np.ndarray]:
    """(xyz (n, 3) float64 in the unit-cube frame, features (n, len(names)) float32) for a usdfrac.fracture.Fracture."""
    pieces = fracture.pieces
    # All pieces' triangles at once: a loop over a thousand small pieces cost more than the network.
    positions, triangles = concatenate_pieces(pieces)
    owner = np.repeat(np.arange(len(pieces)), [len(p.triangles) for p in pieces])
    interior = np.concatenate([np.asarray(p.interior, dtype=bool) for p in pieces]).reshape(-1)
    areas = triangle_areas(positions, triangles)
    surface = np.bincount(owner, weights=areas, minlength=len(pieces))
    cut = np.bincount(owner[interior], weights=areas[interior], minlength=len(pieces))
    centroids = np.array([p.centroid for p in pieces], dtype=np.float64).reshape(-1, 3)
    volumes = np.array([p.volume for p in pieces], dtype=np.float64)
    contacts = fracture.contacts
    features = piece_features(volumes, surface, cut, contacts.pairs, contacts.area, centroids, names=names)
    return unit_cube_frame(centroids), features


# ----------------------------------------------------------------------------------------------------- impacts
# An impact-conditioned model (usdfrac.model.ModelConfig.impact_conditioning) reads, per seed, one impact drawn as
# the ground truth draws them: a point on the object's surface (area-weighted), a radius and a diffusion step, in the
# frame where the object's longest side is 1. Per piece it gets these, all invariant to rotation:
IMPACT_FEATURES = ("impact_near", "impact_graph_near", "impact_distance", "impact_graph_distance",
                   "impact_log_radius", "impact_log_step", "impact_load", "impact_log_load")
_GRAPH_FAR = 2.0  # the graph distance of pieces the struck one does not reach (in units of the object's size)
_LOAD_FLOOR = 1e-4  # of the diffused load's peak, for its log


@dataclass
class ObjectPieces:
    """A cloud's pieces in the object's frame (longest side 1, where impacts are drawn): centroids (n, 3), the
    contact pairs (e, 2) and areas (e,), volumes (n,) and original-surface areas (n,). Keeps the factorised
    (M + hL) of each diffusion step it was asked for."""

    centroids: np.ndarray
    pairs: np.ndarray
    contact_area: np.ndarray
    volume: np.ndarray
    exterior_area: np.ndarray
    _solvers: dict = field(default_factory=dict, repr=False)
    _graph: sp.csr_matrix | None = field(default=None, repr=False)

    def graph(self) -> sp.csr_matrix:
        """The contact graph, each edge as long as its centroids are apart (built once: every impact searches it)."""
        if self._graph is None:
            pairs = np.asarray(self.pairs, np.int64).reshape(-1, 2)
            centroids = np.asarray(self.centroids, np.float64)
            length = np.maximum(np.linalg.norm(centroids[pairs[:, 0]] - centroids[pairs[:, 1]], axis=1), _TINY)
            n = len(centroids)
            self._graph = sp.coo_matrix((length, (pairs[:, 0], pairs[:, 1])), shape=(n, n)).tocsr()
        return self._graph

    def nearest(self, point: np.ndarray) -> int:
        """The piece whose centroid is nearest `point` (3,): the one an impact there strikes."""
        return int(np.argmin(np.linalg.norm(np.asarray(self.centroids, np.float64) - point, axis=1)))

    def diffuse(self, load: np.ndarray, step: float) -> np.ndarray:
        """(n,) u with (M + hL) u = load: the ground truth's one implicit diffusion step, on the pieces."""
        if step not in self._solvers:
            from .modes import dual_laplacian

            lap = dual_laplacian(self.volume, self.pairs, self.contact_area, self.centroids)
            # symmetric positive definite: a symmetric ordering and no pivoting, as smallest_eigenvectors (a
            # quarter of COLAMD's time at 1,000 pieces)
            self._solvers[step] = splu((sp.diags(self.volume) + step * lap).tocsc(), permc_spec="MMD_AT_PLUS_A",
                                       diag_pivot_thresh=0.0, options={"SymmetricMode": True})
        return self._solvers[step].solve(load)


def impact_features(pieces: ObjectPieces, point: np.ndarray, radius: float, step: float, *,
                    load: bool = True) -> np.ndarray:
    """(n, len(IMPACT_FEATURES)) float32 for one impact at `point` (3,) in the object's frame. d is each centroid's
    distance to the point, g its distance along the contact graph (edges as long as their centroids are apart) from
    the piece nearest the point, plus that piece's d: a mug's handle is near its wall in space but not through the
    material. exp(-(d/r)^2) and exp(-(g/r)^2) say what the load reaches. The load itself, the original surface of
    the struck piece and of every piece whose centroid lies within r, diffuses through the pieces as the ground
    truth's does, (M + hL) u = f; u scaled to a peak of 1 and its log follow necks and walls as no distance can.
    Without `load` its two columns are NaN: the count head, which picks a seed's impact among candidates, does not
    read them, and the diffusion is most of the cost."""
    from scipy.sparse.csgraph import dijkstra

    centroids = np.asarray(pieces.centroids, np.float64)
    n = len(centroids)
    d = np.linalg.norm(centroids - np.asarray(point, np.float64), axis=1)
    source = int(np.argmin(d))
    g = np.minimum(dijkstra(pieces.graph(), directed=False, indices=source) + d[source], _GRAPH_FAR)
    u = np.full(n, np.nan)
    if load:
        reach = (d < radius).astype(np.float64)  # the ground truth loads the surface within the radius
        reach[source] = 1.0
        u = pieces.diffuse(np.asarray(pieces.exterior_area, np.float64) * reach, step)
        u = np.clip(u / max(float(u.max()), _TINY), 0.0, 1.0)
    columns = [np.exp(-(d / radius) ** 2), np.exp(-(g / radius) ** 2), d, g,
               np.full(n, np.log(radius / 0.05)), np.full(n, np.log(step / 0.05)), u, np.log(u + _LOAD_FLOOR)]
    return np.stack(columns, axis=1).astype(np.float32)


def object_frame(fracture) -> tuple[np.ndarray, ObjectPieces]:
    """(exterior triangles (t, 3, 3), the pieces) of a fracture in the object's frame: the bounding box of its
    original surface moved to the origin and scaled so its longest side is 1 (the ground truth's frame)."""
    pieces = fracture.pieces
    outside = [np.asarray(p.triangles)[~np.asarray(p.interior, dtype=bool)] for p in pieces]
    surface = np.concatenate([p.positions[t] for p, t in zip(pieces, outside)]).reshape(-1, 3, 3)
    lo, hi = surface.reshape(-1, 3).min(0), surface.reshape(-1, 3).max(0)
    scale = 1.0 / max(float((hi - lo).max()), _TINY)
    centroids = np.array([p.centroid for p in pieces], dtype=np.float64).reshape(-1, 3)
    owner = np.repeat(np.arange(len(pieces)), [len(t) for t in outside])  # each exterior triangle's piece
    exterior = np.bincount(owner, weights=face_weights(surface) / 2, minlength=len(pieces))
    volume = np.array([p.volume for p in pieces], dtype=np.float64)
    contacts = fracture.contacts
    return (surface - lo) * scale, ObjectPieces((centroids - lo) * scale, np.asarray(contacts.pairs).reshape(-1, 2),
                                                np.asarray(contacts.area) * scale ** 2, volume * scale ** 3,
                                                exterior * scale ** 2)


def face_weights(triangles: np.ndarray) -> np.ndarray:
    """(t,) twice the areas of the (t, 3, 3) triangles: what an area-weighted draw on them weighs each by."""
    return np.linalg.norm(np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0]), axis=1)


def draw_impact(rng: np.random.Generator, triangles: np.ndarray,
                radius_range: tuple[float, float] = (0.02, 0.12),
                steps: tuple[float, ...] = (0.01, 0.03, 0.1, 0.3), *,
                weights: np.ndarray | None = None) -> tuple[np.ndarray, float, float]:
    """(point (3,), radius, step) of one impact, drawn as the ground truth draws them (its ImpactConfig's ranges):
    an area-weighted point on the (t, 3, 3) triangles, a uniform radius, one of the steps. `weights`: the
    triangles' face_weights, for a caller that draws many impacts on one surface."""
    weights = face_weights(triangles) if weights is None else weights
    face = rng.choice(len(weights), p=weights / weights.sum())
    point = rng.dirichlet(np.ones(3)) @ triangles[face]
    return point, float(rng.uniform(*radius_range)), float(steps[rng.integers(len(steps))])
