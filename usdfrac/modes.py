"""Scalar fracture modes (Breaking Good, Sellán et al. 2023) as linear programs, and the atoms they define.

Cells (tets, voxels, or Voronoi pieces for the piece-graph baseline) carry one value each, so the field may jump across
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
The runtime's `impacts` clustering runs the ground truth's impacts on those piece-graph modes (`CellImpacts`),
sharing the projection with usdfrac_training.impacts; `volume-impacts` runs them on the modes of adaptive voxel
cells of the object (usdfrac.voxels), as the ground truth does on tets.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import highspy
import numpy as np
import scipy.sparse as sp
from scipy.optimize import linprog
from scipy.sparse.csgraph import connected_components
from scipy.sparse.linalg import eigsh, splu
from scipy.spatial import cKDTree

from . import cache
from .cluster import connected_parts  # numpy: a scipy sparse matrix per impact costs more than the search
from .features import face_weights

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


class _ModeProgram:
    """The LP of one mode sequence, kept in one HiGHS instance so that each solve starts from the last one's optimal
    basis: one row per mode found (u^T M u_j = 0) is added and the normalisation row (u^T M c = sum M) replaced
    between solves, the rest stays. `iter_modes` takes 1.5-4.7x less time than with a fresh LP per solve; where the
    optimum is unique its modes are those within 1e-9, where it is not (a symmetric prop) another optimal vertex may
    come out (benchmarks/modes.py). Columns: u (n, free), s+ and s- (m each, >= 0); rows: the m jumps
    D u - s+ + s- = 0, then the orthogonality rows, then the normalisation row."""

    def __init__(self, volume: np.ndarray, pairs: np.ndarray, weight: np.ndarray):
        n, m = len(volume), len(pairs)
        self.volume, self.n = volume, n
        self.highs = highs = highspy.Highs()
        for option, value in (("output_flag", False), ("threads", 1), ("solver", "simplex"),
                              ("simplex_strategy", 1)):  # serial dual simplex: a vertex, and deterministic
            highs.setOptionValue(option, value)
        inf = highspy.kHighsInf
        highs.addVars(n + 2 * m, np.r_[np.full(n, -inf), np.zeros(2 * m)], np.full(n + 2 * m, inf))
        highs.changeColsCost(n + 2 * m, np.arange(n + 2 * m, dtype=np.int32), np.r_[np.zeros(n), weight, weight])
        jumps = _jump_rows(pairs, n)
        highs.addRows(m, np.zeros(m), np.zeros(m), jumps.nnz, jumps.indptr[:-1].astype(np.int32),
                      jumps.indices.astype(np.int32), jumps.data)
        self._columns = np.arange(n, dtype=np.int32)
        self._normalised = False

    def _add_row(self, coefficients: np.ndarray, value: float) -> None:
        self.highs.addRow(value, value, self.n, self._columns, coefficients)

    def _drop_normalisation(self) -> None:
        if self._normalised:
            self.highs.deleteRows(1, np.array([self.highs.getNumRow() - 1], np.int32))
            self._normalised = False

    def add_mode(self, mode: np.ndarray) -> None:
        """Later solves are M-orthogonal to `mode`."""
        self._drop_normalisation()
        self._add_row(mode * self.volume, 0.0)

    def solve(self, guess: np.ndarray) -> np.ndarray | None:
        """(n,) the field of least energy with u^T M guess = sum M, orthogonal to the modes added; None when HiGHS
        finds no optimum."""
        self._drop_normalisation()
        self._add_row(guess * self.volume, float(self.volume.sum()))
        self._normalised = True
        self.highs.run()
        status = self.highs.getModelStatus()
        if status != highspy.HighsModelStatus.kOptimal:
            log.debug("fracture-mode LP: HiGHS' dual simplex ended with %s", self.highs.modelStatusToString(status))
            return None
        return np.array(self.highs.getSolution().col_value[:self.n])


def iter_modes(volume: np.ndarray, pairs: np.ndarray, weight: np.ndarray, centroid: np.ndarray, *,
               count: int = 20, iterations: int = 3, tolerance: float = 1e-6) -> Iterator[tuple[np.ndarray, int]]:
    """The scalar fracture modes of a cell graph one at a time, as (mode (n,), LP failures while computing it),
    the constant first; at most `count` (fewer when starting guesses run out). Arguments as `fracture_modes`."""
    n = len(volume)
    program = _ModeProgram(volume, pairs, weight)
    guesses = starting_guesses(volume, pairs, weight, centroid, min(n - 1, count + 6))
    modes = [np.ones(n)]
    program.add_mode(modes[0])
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
            x = program.solve(c)
            if x is None:
                x = _solve_cold(program, basis, c, pairs, weight)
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
        program.add_mode(u)
        yield u, failures
        failures = 0


def _jump_rows(pairs: np.ndarray, n: int) -> sp.csr_matrix:
    """(m, n + 2m) the rows D u - s+ + s- = 0 over [u, s+, s-]: u's jump across each shared face, split in two."""
    m, rows = len(pairs), np.arange(len(pairs))
    return sp.csr_matrix((np.r_[np.ones(m), -np.ones(m), -np.ones(m), np.ones(m)],
                          (np.tile(rows, 4), np.r_[pairs[:, 0], pairs[:, 1], n + rows, n + m + rows])),
                         shape=(m, n + 2 * m))


def mode_lp(volume: np.ndarray, pairs: np.ndarray, weight: np.ndarray, basis: np.ndarray, guess: np.ndarray):
    """One mode solve as a standalone LP for `scipy.optimize.linprog`: (objective, A_eq, b_eq, bounds) over
    [u, s+, s-], the fields M-orthogonal to the rows of `basis` with u^T M guess = sum M."""
    n, m = len(volume), len(pairs)
    rows = np.vstack([basis * volume, (guess * volume)[None]])
    a_eq = sp.vstack([_jump_rows(pairs, n),
                      sp.hstack([sp.csr_matrix(rows), sp.csr_matrix((len(rows), 2 * m))])]).tocsc()
    b_eq = np.r_[np.zeros(m + len(basis)), volume.sum()]
    return np.r_[np.zeros(n), weight, weight], a_eq, b_eq, [(None, None)] * n + [(0, None)] * (2 * m)


def _solve_cold(program: _ModeProgram, basis: np.ndarray, guess: np.ndarray, pairs: np.ndarray,
                weight: np.ndarray) -> np.ndarray | None:
    """The LP of `_ModeProgram.solve` by interior point from scratch, for the rare solve the warm dual simplex
    fails (not the user's business); None when that fails too (the caller keeps the previous iterate or drops the
    guess)."""
    objective, a_eq, b_eq, bounds = mode_lp(program.volume, pairs, weight, basis, guess)
    res = linprog(objective, A_eq=a_eq, b_eq=b_eq, bounds=bounds, method="highs-ipm")
    if res.status == 0:
        return res.x[:program.n]
    log.warning("fracture-mode LP failed with dual simplex and interior point (status %d: %s)", res.status,
                res.message)
    return None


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
    _file: Path | None = field(default=None, repr=False)  # in the modes cache (None: no cache)
    _complete: bool = field(default=False, repr=False)  # every mode is in _values

    def leading(self, count: int) -> np.ndarray:
        """(<= count, n) the first `count` modes, the constant first (fewer when the starting guesses run out).
        Inside `usdfrac.cache.modes_cache_in`, a graph's whole set of modes is read from the cache when there,
        and stored once computed (a prefix is not: modes computed on from a cached prefix would start from
        another basis than a fresh run's, and could differ from them)."""
        if len(self.volume) < 3:  # too few cells for a starting guess
            return np.ones((1, len(self.volume)))
        if self._modes is None:
            self._file = cache.modes_file((self.volume, self.pairs, self.area, self.centroid),
                                          {"count": self.count, "iterations": self.iterations})
            stored = cache.load_modes(self._file, len(self.volume))
            if stored is not None:
                self._values, self._complete = list(stored), True
            self._modes = iter_modes(self.volume, self.pairs, self.area, self.centroid, count=self.count,
                                     iterations=self.iterations)  # a generator: nothing solved until asked
        while len(self._values) < count and not self._complete:
            mode = next(self._modes, None)
            if mode is not None:
                self._values.append(mode[0])
            if mode is None or len(self._values) == self.count:  # the whole set: worth keeping
                self._complete = True
                cache.store_modes(self._file, np.array(self._values))
        return np.array(self._values[:count])

    def prefix_atoms(self, k: int) -> np.ndarray:
        """(n,) atoms of the shortest prefix of modes giving at least `k` of them (all modes when none does)."""
        n = len(self.volume)
        if n < 3:  # every piece is an atom
            return np.arange(n)
        j = 1
        while True:
            modes = self.leading(j)
            atoms = segment(modes, self.pairs)
            if atoms.max() + 1 >= k or len(modes) < j:
                return atoms
            j += 1


# ------------------------------------------------------------------------------------------------ impacts

@dataclass(frozen=True)
class ImpactKnobs:
    """The ground truth's impact simulation (usdfrac_training.impacts.ImpactConfig's defaults, which dataset v1 and
    every later set were made with; a training test holds the two equal). Lengths in the unit-cube frame (the
    object's longest side is 1).

    radius: (lo, hi) impact radius, uniform;  steps: diffusion step sizes h, one drawn per impact
    sigma: (lo, hi) cut threshold on the [0, 1]-scaled field, log-uniform;  energy_power: p of the energy^-p weights
    min_fragments, max_fragments, min_fragment_fraction: which fractures count (Breaking Bad's volume rule)"""

    radius: tuple[float, float] = (0.02, 0.12)
    steps: tuple[float, ...] = (0.01, 0.03, 0.1, 0.3)
    sigma: tuple[float, float] = (0.03, 0.8)
    energy_power: float = 0.5
    min_fragments: int = 2
    max_fragments: int = 20
    min_fragment_fraction: float = 1 / 50


def mode_energy(modes: np.ndarray, pairs: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """(k,) E(u) of each mode, floored at 1e-9 of the largest (the constant mode has none), for energy^-p weights;
    all 1 when every mode is free (each one the indicator of a separate part)."""
    energy = np.abs(modes[:, pairs[:, 0]] - modes[:, pairs[:, 1]]) @ weight
    return np.maximum(energy, 1e-9 * energy.max()) if energy.max() > 0 else np.ones_like(energy)


def modal_projection(field_: np.ndarray, modes: np.ndarray, energy: np.ndarray, volume: np.ndarray,
                     power: float) -> np.ndarray:
    """(n, s) diffused impact fields -> their M-projections on the non-constant unit-RMS modes, each weighted by
    energy^-power, as Breaking Good's runtime does: cheap cracks (thin necks) dominate."""
    coef = (modes[1:] * volume) @ field_ / volume.sum()  # (k - 1, s)
    return modes[1:].T @ (coef * energy[1:, None] ** -power)


def scaled_to_unit(field_: np.ndarray) -> np.ndarray:
    """(a, s) fields, each column scaled to [0, 1] (in place)."""
    field_ -= field_.min(axis=0, keepdims=True)
    field_ /= np.maximum(field_.max(axis=0, keepdims=True), 1e-300)
    return field_


@dataclass
class CellImpacts:
    """The ground truth's impact simulation (usdfrac_training.impacts.simulate) on any cells: the Voronoi pieces
    (`impacts`) or the cells of a volume mesh (`volume-impacts`). An impact is a point on the object's surface with a
    radius; its load on the surface within the radius diffuses through the cells ((M + hL) u = f), is projected on
    their fracture modes and cut where the field, constant per atom, jumps by more than sigma. Not learned; it needs
    every mode (20), where `modes` needs a prefix.

    graph: the cells' fracture modes;  surface: (t, 3, 3) the object's surface triangles;  owner: (t,) their cells
    All lengths are scaled to the unit-cube frame first, where the knobs hold."""

    graph: PieceGraphModes
    surface: np.ndarray
    owner: np.ndarray
    knobs: ImpactKnobs = ImpactKnobs()
    mode_count: int = 20

    def __post_init__(self) -> None:
        g = self.graph
        lo, hi = self.surface.reshape(-1, 3).min(0), self.surface.reshape(-1, 3).max(0)
        scale = 1.0 / max(float((hi - lo).max()), 1e-300)
        self.volume, self.area = g.volume * scale ** 3, g.area * scale ** 2
        self.modes = g.leading(self.mode_count)
        self.energy = mode_energy(self.modes, g.pairs, self.area)
        self.atoms = segment(self.modes, g.pairs)
        cross = self.atoms[g.pairs[:, 0]] != self.atoms[g.pairs[:, 1]]
        self.atom_pairs = np.unique(np.sort(self.atoms[g.pairs[cross]], axis=1), axis=0).reshape(-1, 2)
        n, atom_count = len(g.volume), int(self.atoms.max()) + 1
        self.to_atoms = sp.csr_matrix((self.volume / np.bincount(self.atoms, self.volume, atom_count)[self.atoms],
                                       (self.atoms, np.arange(n))), shape=(atom_count, n))  # volume-weighted means
        self.triangles = (self.surface - lo) * scale
        self.triangle_area = face_weights(self.triangles) / 2
        self._centres = cKDTree(self.triangles.mean(axis=1))
        self.load_of = sp.csr_matrix((self.triangle_area, (self.owner, np.arange(len(self.owner)))),
                                     shape=(n, len(self.owner)))  # triangle loads -> piece loads
        lap = dual_laplacian(self.volume, g.pairs, self.area, (g.centroid - lo) * scale)
        self._solvers = {h: splu((sp.diags(self.volume) + h * lap).tocsc()) for h in self.knobs.steps}

    def fields(self, rng: np.random.Generator, count: int) -> tuple[np.ndarray, np.ndarray]:
        """`count` impacts drawn from `rng`: (atoms, count) their projected fields, each scaled to [0, 1], and
        (count,) their cut thresholds sigma."""
        knobs = self.knobs
        face = rng.choice(len(self.triangle_area), size=count, p=self.triangle_area / self.triangle_area.sum())
        points = np.einsum("ik,ikj->ij", rng.dirichlet(np.ones(3), size=count), self.triangles[face])
        radius = rng.uniform(*knobs.radius, size=count)
        step = np.asarray(knobs.steps)[rng.integers(len(knobs.steps), size=count)]
        sigma = np.exp(rng.uniform(*np.log(knobs.sigma), size=count))
        hits = self._centres.query_ball_point(points, radius)
        rows = np.concatenate([np.asarray(h, dtype=np.int64) for h in hits] + [face])  # the struck one, however large
        cols = np.concatenate([np.full(len(h), i) for i, h in enumerate(hits)] + [np.arange(count)])
        near = sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(len(self.owner), count))
        near.data[:] = 1.0  # a triangle found twice loads once
        load = (self.load_of @ near).toarray()  # (n, count)
        projected = np.empty((len(self.volume), count))
        for h, solver in self._solvers.items():
            chosen = np.flatnonzero(step == h)
            if len(chosen):
                projected[:, chosen] = modal_projection(solver.solve(load[:, chosen]), self.modes, self.energy,
                                                        self.volume, knobs.energy_power)
        return scaled_to_unit(self.to_atoms @ projected), sigma

    def fracture(self, atom_field: np.ndarray, sigma: float) -> np.ndarray | None:
        """(n,) the fragments of one impact's (atoms,) field cut at `sigma`, or None when the ground truth would not
        keep it (fragment count or volume rule)."""
        kept = self.atom_pairs[np.abs(atom_field[self.atom_pairs[:, 0]] - atom_field[self.atom_pairs[:, 1]]) <= sigma]
        fragments = connected_parts(len(atom_field), kept[:, 0], kept[:, 1])[self.atoms]
        count = int(fragments.max()) + 1
        knobs = self.knobs
        if not knobs.min_fragments <= count <= knobs.max_fragments:
            return None
        if np.bincount(fragments, self.volume).min() < knobs.min_fragment_fraction * self.volume.sum() / count:
            return None
        return fragments
