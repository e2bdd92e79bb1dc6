"""Scalar fracture modes (Breaking Good, Sellán et al. 2023) as linear programs, and the atoms they define.

Cells (tets, or Voronoi pieces for the piece-graph baseline) carry one value each, so the field may jump across
every shared face. Mode k minimises the total jump weighted by face area,

    E(u) = sum_f A_f |u_p - u_q|        subject to  u^T M u_j = 0 (j < k),  u^T M c = 1,

with M the diagonal of cell volumes and c a starting guess, then c <- u / |u|_M and again, a few times, until c
stops changing. With u free and the jumps split into positive and negative parts s+ - s- = D u this is a linear
program; HiGHS' dual simplex returns a vertex, i.e. an exactly piecewise-constant field that jumps across the
cheapest (smallest) cross-sections: necks, handles, legs. Mode 0 is the constant.

Starting guesses are the smallest generalised eigenvectors of the finite-volume Laplacian on the dual graph
(weights A_f / |x_p - x_q|, the per-cell analogue of the cotangent Laplacian) against M. When an LP fails (HiGHS
occasionally reports a numerical failure), the solve is retried with the interior-point method; if that fails too,
the previous iterate is kept, or for a first iterate the guess is dropped and the next eigenvector used.

Modes are scaled to unit M-weighted RMS (u^T M u = sum M), so segmentation thresholds do not depend on the
object's volume.

The runtime's `modes` clustering (usdfrac.cluster) solves the same problem with the Voronoi pieces as cells and
their contact areas as face weights (`PieceGraphModes`); usdfrac_training uses it on tetrahedra for the ground truth.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Iterator

import numpy as np
import scipy.sparse as sp
from scipy.optimize import linprog
from scipy.sparse.csgraph import connected_components
from scipy.sparse.linalg import eigsh

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Modes:
    """values: (k, n) float64, one row per mode (row 0 constant), M-orthogonal, unit M-weighted RMS
    energy:    (k,) float64, E(u) of each mode
    failures:  how many LP solves failed (and were handled by the fallback)"""

    values: np.ndarray
    energy: np.ndarray
    failures: int = 0


def dual_laplacian(volume: np.ndarray, pairs: np.ndarray, weight: np.ndarray, centroid: np.ndarray) -> sp.csr_matrix:
    """(n, n) positive semi-definite finite-volume Laplacian with edge weights weight_f / |x_p - x_q|."""
    n = len(volume)
    w = weight / np.maximum(np.linalg.norm(centroid[pairs[:, 0]] - centroid[pairs[:, 1]], axis=1), 1e-12)
    i, j = pairs[:, 0], pairs[:, 1]
    off = sp.coo_matrix((np.concatenate([-w, -w]), (np.concatenate([i, j]), np.concatenate([j, i]))), shape=(n, n))
    return (off + sp.diags(np.bincount(i, w, n) + np.bincount(j, w, n))).tocsr()


def starting_guesses(volume: np.ndarray, pairs: np.ndarray, weight: np.ndarray, centroid: np.ndarray,
                     count: int) -> np.ndarray:
    """(count, n) smallest generalised eigenvectors of the dual Laplacian against M, constant first."""
    n = len(volume)
    count = min(count, n - 1)
    lap = dual_laplacian(volume, pairs, weight, centroid)
    mass = sp.diags(volume)
    shift = -1e-6 * lap.diagonal().mean() / volume.mean()
    v0 = np.random.default_rng(0).standard_normal(n)  # fixed start vector: ARPACK is otherwise seeded randomly
    vals, vecs = eigsh(lap, k=count, M=mass, sigma=shift, which="LM", v0=v0)
    return vecs[:, np.argsort(vals)].T


def _rms_normalise(u: np.ndarray, volume: np.ndarray) -> np.ndarray:
    return u * np.sqrt(volume.sum() / float(u @ (volume * u)))


def _solve(objective, a_eq, b_eq, n) -> np.ndarray | None:
    bounds = [(None, None)] * n + [(0, None)] * (len(objective) - n)
    for method in ("highs-ds", "highs-ipm"):
        res = linprog(objective, A_eq=a_eq, b_eq=b_eq, bounds=bounds, method=method)
        if res.status == 0:
            return res.x[:n]
        log.warning("fracture-mode LP failed with %s (status %d: %s)", method, res.status, res.message)
    return None


def iter_modes(volume: np.ndarray, pairs: np.ndarray, weight: np.ndarray, centroid: np.ndarray, *,
               count: int = 20, iterations: int = 3, tolerance: float = 1e-6) -> Iterator[tuple[np.ndarray, int]]:
    """The scalar fracture modes of a cell graph one at a time, as (mode (n,), LP failures while computing it),
    the constant first; at most `count` (fewer when starting guesses run out). Arguments as `fracture_modes`."""
    n, m = len(volume), len(pairs)
    diff = sp.coo_matrix((np.r_[np.ones(m), -np.ones(m)], (np.r_[np.arange(m), np.arange(m)],
                                                           np.r_[pairs[:, 0], pairs[:, 1]])), shape=(m, n))
    jumps = sp.hstack([diff, -sp.eye(m), sp.eye(m)])  # D u - s+ + s- = 0
    objective = np.r_[np.zeros(n), weight, weight]
    guesses = starting_guesses(volume, pairs, weight, centroid, min(n - 1, count + 6))
    modes = [np.ones(n)]
    yield modes[0], 0
    failures = 0
    for guess in guesses[1:]:
        if len(modes) == count:
            break
        basis = np.array(modes)
        c = guess - basis.T @ ((basis @ (volume * guess)) / (basis ** 2 @ volume))  # M-orthogonalise
        c = _rms_normalise(c, volume)
        u = None
        for _ in range(iterations):
            rows = np.vstack([basis * volume, (c * volume)[None]])
            a_eq = sp.vstack([jumps, sp.hstack([sp.csr_matrix(rows), sp.csr_matrix((len(rows), 2 * m))])]).tocsc()
            b_eq = np.r_[np.zeros(m + len(basis)), volume.sum()]
            x = _solve(objective, a_eq, b_eq, n)
            if x is None:
                failures += 1
                break
            u = _rms_normalise(x, volume)
            if float((u - c) ** 2 @ volume) < tolerance * volume.sum():
                break
            c = u
        if u is None:
            log.warning("dropping a starting guess whose first LP failed")
            continue
        modes.append(u)
        yield u, failures
        failures = 0


def fracture_modes(volume: np.ndarray, pairs: np.ndarray, weight: np.ndarray, centroid: np.ndarray, *,
                   count: int = 20, iterations: int = 3, tolerance: float = 1e-6) -> Modes:
    """The first `count` scalar fracture modes of a cell graph.

    volume:   (n,) cell volumes (the diagonal of M)
    pairs:    (m, 2) int, cells sharing a face
    weight:   (m,) shared face areas
    centroid: (n, 3) cell centroids (only for the Laplacian of the starting guesses)
    """
    found = list(iter_modes(volume, pairs, weight, centroid, count=count, iterations=iterations,
                            tolerance=tolerance))
    values = np.array([u for u, _ in found])
    energy = np.abs(values[:, pairs[:, 0]] - values[:, pairs[:, 1]]) @ weight
    return Modes(values, energy, sum(f for _, f in found))


def segment(values: np.ndarray, pairs: np.ndarray, *, threshold: float = 0.1) -> np.ndarray:
    """(n,) int labels: connected components of the cells joined across faces where every row of the (k, n)
    `values` (or the single (n,) field) differs by less than `threshold`. For all modes at once these are the
    atoms: the common refinement of the modes' segmentations, the smallest possible fragments."""
    values = np.atleast_2d(values)
    n = values.shape[1]
    join = (np.abs(values[:, pairs[:, 0]] - values[:, pairs[:, 1]]) < threshold).all(0)
    kept = pairs[join]
    graph = sp.coo_matrix((np.ones(len(kept)), (kept[:, 0], kept[:, 1])), shape=(n, n))
    return connected_components(graph, directed=False)[1]


@dataclass
class PieceGraphModes:
    """Fracture modes of one contact graph (volume (n,), pairs (m, 2), area (m,), centroid (n, 3)), computed one at
    a time and only as far as asked: the atoms of a short prefix of modes are usually enough, and each LP costs
    ~0.1-0.3 s at 256 pieces."""

    volume: np.ndarray
    pairs: np.ndarray
    area: np.ndarray
    centroid: np.ndarray
    count: int = 20
    iterations: int = 2
    _modes: Iterator | None = field(default=None, repr=False)
    _values: list = field(default_factory=list, repr=False)

    def prefix_atoms(self, k: int) -> np.ndarray:
        """(n,) atoms of the shortest prefix of modes giving at least `k` of them (all modes when none does)."""
        n = len(self.volume)
        if n < 3:  # too few cells for a starting guess: every piece is an atom
            return np.arange(n)
        if self._modes is None:
            self._modes = iter_modes(self.volume, self.pairs, self.area, self.centroid, count=self.count,
                                     iterations=self.iterations)
        j = 1
        while True:
            while len(self._values) < j:
                mode = next(self._modes, None)
                if mode is None:
                    return segment(np.array(self._values), self.pairs)
                self._values.append(mode[0])
            atoms = segment(np.array(self._values[:j]), self.pairs)
            if atoms.max() + 1 >= k:
                return atoms
            j += 1
