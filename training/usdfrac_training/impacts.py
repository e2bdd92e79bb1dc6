"""Simulated fractures: impacts on the atoms of the fracture modes, plus the modes themselves.

An impact is a random point on the surface (area-weighted) with a radius and a load on the boundary faces within
that radius. One implicit diffusion step (M + hL) u = f spreads the load through the volume. As in Breaking Good's
runtime, the diffused impact is then projected onto the fracture modes, each weighted by energy^-p (cheap cracks,
i.e. thin necks, dominate; `energy_power`, None keeps the plain diffused field). The result is constant per atom;
scaled to [0, 1], it is cut at every atom adjacency where it jumps by more than a threshold sigma, and the connected
components of the remaining atom graph are the fragments. Cuts only happen between atoms, so fragments always
follow the modes' jumps. (Measured on a dumbbell: with the plain field only 3-38% of accepted impacts cut the neck,
the rest chip the bulbs; with p = 0.5, 87-100%.)

A fracture is kept when it has `min_fragments`..`max_fragments` fragments, was not seen before (up to relabelling),
and, with Breaking Bad's volume rule, its smallest fragment holds at least `min_fragment_fraction * V / n`.
The calibration of the ranges (see training/README.md) spreads fragment counts over 2-20.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu

from usdfrac.cluster import connected_parts
from usdfrac.modes import dual_laplacian, modal_projection, mode_energy, scaled_to_unit, segment
from .tetmesh import TetMesh

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ImpactConfig:
    """Knobs of the impact simulation (stored in the dataset manifest).

    impacts:      impacts drawn per shape
    radius:       (lo, hi) impact radius, uniform, unit-cube units
    steps:        diffusion step sizes h (each impact uses one, drawn uniformly; one factorisation per value)
    sigma:        (lo, hi) cut threshold on the [0, 1]-scaled atom field, log-uniform
    min_fragments, max_fragments: accepted fragment counts
    min_fragment_fraction: Breaking Bad's volume rule (smallest fragment >= fraction * V / n); 0 disables it
    energy_power: p of the energy^-p weights of the modal projection; None: no projection
    max_fractures: at most this many distinct fractures per shape (modes first, then impacts in draw order);
                  later impacts still count towards the multiplicity of those kept
    """

    impacts: int = 3000
    radius: tuple[float, float] = (0.02, 0.12)
    steps: tuple[float, ...] = (0.01, 0.03, 0.1, 0.3)
    sigma: tuple[float, float] = (0.03, 0.8)
    min_fragments: int = 2
    max_fragments: int = 20
    min_fragment_fraction: float = 1 / 50
    max_fractures: int = 200
    energy_power: float | None = 0.5


@dataclass(frozen=True)
class Fractures:
    """Distinct simulated fractures of one tet mesh.

    labels: (f, n) int16 fragment of each tet, canonical (labels numbered by first occurrence)
    source: (f,) int16, -1 for an impact, else the mode whose segmentation this is
    impact: (f, 6) float64 impact point (3), radius, step h, sigma of the first impact giving it (NaN for modes)
    multiplicity: (f,) int32, how many impacts (or modes) gave it: a measure of how likely it is
    drawn: (m, 6) every impact drawn, in draw order (point, radius, step, sigma); None in data made before it was kept
    drawn_fracture: (m,) int32, the fracture each drawn impact gave, -1 where none was kept (fragment count, volume
                  rule, or past max_fractures): what an impact-conditioned network learns from
    """

    labels: np.ndarray
    source: np.ndarray
    impact: np.ndarray
    multiplicity: np.ndarray
    drawn: np.ndarray | None = None
    drawn_fracture: np.ndarray | None = None

    @property
    def fragment_counts(self) -> np.ndarray:
        return self.labels.max(axis=1).astype(np.int64) + 1


def canonical(labels: np.ndarray) -> np.ndarray:
    """Relabel (n,) labels as 0, 1, ... in order of first occurrence, so equal partitions compare equal."""
    _, first, inverse = np.unique(labels, return_index=True, return_inverse=True)
    rank = np.empty(len(first), np.int64)
    rank[np.argsort(first)] = np.arange(len(first))
    return rank[inverse.ravel()]


def simulate(mesh: TetMesh, modes: np.ndarray, atoms: np.ndarray, *, seed: int,
             config: ImpactConfig = ImpactConfig(), mode_threshold: float = 0.1) -> Fractures:
    """Distinct fractures of `mesh`: the segmentations of the (k, n) `modes`, then impacts on the (n,) `atoms`."""
    rng = np.random.default_rng(seed)
    energy = mode_energy(modes, mesh.pairs, mesh.face_area)
    n, volume = len(mesh.tets), mesh.volume
    total = volume.sum()
    seen: dict[bytes, int] = {}
    labels, source, impact, multiplicity = [], [], [], []

    def accept(tet_labels: np.ndarray, src: int, row) -> int:
        """The index of the fracture `tet_labels` gives (a new one or one seen before), -1 when not kept."""
        lab = canonical(tet_labels)
        count = int(lab.max()) + 1
        if not config.min_fragments <= count <= config.max_fragments:
            return -1
        if np.bincount(lab, volume).min() < config.min_fragment_fraction * total / count:
            return -1
        key = lab.astype(np.int16).tobytes()
        if key in seen:
            multiplicity[seen[key]] += 1
            return seen[key]
        if len(labels) >= config.max_fractures:
            return -1
        seen[key] = len(labels)
        labels.append(lab.astype(np.int16))
        source.append(src)
        impact.append(row)
        multiplicity.append(1)
        return seen[key]

    for k in range(1, len(modes)):
        accept(segment(modes[k], mesh.pairs, threshold=mode_threshold), k, np.full(6, np.nan))

    # Atom graph: atoms adjacent when any of their tets share a face.
    atom_count = int(atoms.max()) + 1
    cross = atoms[mesh.pairs[:, 0]] != atoms[mesh.pairs[:, 1]]
    atom_pairs = np.unique(np.sort(atoms[mesh.pairs[cross]], axis=1), axis=0)
    atom_volume = np.bincount(atoms, volume, atom_count)
    to_atoms = sp.csr_matrix((volume, (atoms, np.arange(n))), shape=(atom_count, n))

    # Draw every impact up front so the stream of random numbers does not depend on acceptance.
    count = config.impacts
    b = mesh.vertices[mesh.boundary]  # (b, 3, 3)
    face_area = np.linalg.norm(np.cross(b[:, 1] - b[:, 0], b[:, 2] - b[:, 0]), axis=1) / 2
    face = rng.choice(len(b), size=count, p=face_area / face_area.sum())
    w = rng.dirichlet(np.ones(3), size=count)
    points = np.einsum("ik,ikj->ij", w, b[face])
    radius = rng.uniform(*config.radius, size=count)
    step = np.asarray(config.steps)[rng.integers(len(config.steps), size=count)]
    sigma = np.exp(rng.uniform(*np.log(config.sigma), size=count))

    face_centre = b.mean(1)
    lap = dual_laplacian(volume, mesh.pairs, mesh.face_area, mesh.centroid)
    field = np.empty((atom_count, count))
    for h in config.steps:
        sel = np.flatnonzero(step == h)
        if len(sel) == 0:
            continue
        near = np.linalg.norm(face_centre[:, None, :] - points[None, sel], axis=2) < radius[sel]  # (b, s)
        load = sp.csr_matrix((face_area[:, None] * near)).T @ sp.csr_matrix(
            (np.ones(len(b)), (np.arange(len(b)), mesh.boundary_tet)), shape=(len(b), n))  # (s, n)
        u = splu((sp.diags(volume) + h * lap).tocsc()).solve(np.asarray(load.todense()).T)  # (n, s)
        if config.energy_power is not None:
            u = modal_projection(u, modes, energy, volume, config.energy_power)
        field[:, sel] = (to_atoms @ u) / atom_volume[:, None]
    scaled_to_unit(field)

    jumps = np.abs(field[atom_pairs[:, 0]] - field[atom_pairs[:, 1]])  # (q, count)
    drawn = np.column_stack([points, radius, step, sigma])
    drawn_fracture = np.empty(count, np.int32)
    for i in range(count):
        kept = atom_pairs[jumps[:, i] <= sigma[i]]
        fragments = connected_parts(atom_count, kept[:, 0], kept[:, 1])
        drawn_fracture[i] = accept(fragments[atoms], -1, drawn[i])
    log.debug("%d distinct fractures from %d modes and %d impacts", len(labels), len(modes) - 1, count)
    return Fractures(np.array(labels, np.int16).reshape(-1, n), np.array(source, np.int16),
                     np.array(impact, np.float64).reshape(-1, 6), np.array(multiplicity, np.int32), drawn,
                     drawn_fracture)
