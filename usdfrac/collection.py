"""Collection: pieces + group labels -> an engine-neutral geometry collection.

Level 0 is the object, level 1 one fragment per group (its pieces merged into one closed mesh),
level 2 optionally the fine pieces. Mass properties come from the closed meshes (divergence
theorem) with density converted by the stage's metersPerUnit and kilogramsPerUnit; bonds are the
contact graph summed between groups.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .fracture import Contacts, Fracture, Piece


@dataclass(frozen=True)
class MassProperties:
    mass: float  # in the stage's mass unit (kilogramsPerUnit)
    center_of_mass: np.ndarray  # (3,) in the tagged prim's frame
    diagonal_inertia: np.ndarray  # (3,) principal moments, mass unit x distance unit^2
    principal_axes: np.ndarray  # (4,) unit quaternion (w, x, y, z) of the principal frame


@dataclass(frozen=True)
class Group:
    pieces: np.ndarray  # (m,) int piece indices, ascending
    mesh: Piece | None  # the pieces merged into one closed mesh (the paper's output); None at levels = 2
    mass: MassProperties


@dataclass(frozen=True)
class GeometryCollection:
    seed: int
    groups: list[Group]
    group_bonds: Contacts  # contact between groups: summed area, area-weighted centroid and normal
    piece_group: np.ndarray  # (n,) group index of every piece
    levels: int


def mass_properties(positions: np.ndarray, triangles: np.ndarray, *, density: float) -> MassProperties:
    """Mass, center of mass and inertia of a closed outward mesh of uniform `density`
    (mass per distance unit cubed), by summing signed tetrahedra from the origin."""
    a, b, c = (positions[triangles[:, k]] for k in range(3))
    six_volume = np.einsum("ij,ij->i", a, np.cross(b, c))  # (t,) 6 x signed tet volume
    volume = six_volume.sum() / 6
    com = (six_volume[:, None] * (a + b + c)).sum(axis=0) / (24 * volume)
    # Second moments of each tet (origin, a, b, c): sum over vertex pairs, see Tonon 2004.
    s = a + b + c
    second = (np.einsum("ti,tj->tij", a, a) + np.einsum("ti,tj->tij", b, b) + np.einsum("ti,tj->tij", c, c)
              + np.einsum("ti,tj->tij", s, s)) / 120.0
    covariance = density * np.einsum("t,tij->ij", six_volume, second)
    mass = density * volume
    covariance -= mass * np.outer(com, com)  # about the center of mass
    inertia = np.trace(covariance) * np.eye(3) - covariance
    moments, axes = np.linalg.eigh(inertia)
    if np.linalg.det(axes) < 0:
        axes[:, 2] *= -1
    return MassProperties(float(mass), com, moments, _quaternion(axes))


def _quaternion(rotation: np.ndarray) -> np.ndarray:
    """(3, 3) rotation with the principal axes as columns -> unit quaternion (w, x, y, z)."""
    m = rotation
    w = np.sqrt(max(0.0, 1 + m[0, 0] + m[1, 1] + m[2, 2])) / 2
    x = np.copysign(np.sqrt(max(0.0, 1 + m[0, 0] - m[1, 1] - m[2, 2])) / 2, m[2, 1] - m[1, 2])
    y = np.copysign(np.sqrt(max(0.0, 1 - m[0, 0] + m[1, 1] - m[2, 2])) / 2, m[0, 2] - m[2, 0])
    z = np.copysign(np.sqrt(max(0.0, 1 - m[0, 0] - m[1, 1] + m[2, 2])) / 2, m[1, 0] - m[0, 1])
    q = np.array([w, x, y, z])
    return q / np.linalg.norm(q)


def group_bonds(contacts: Contacts, labels: np.ndarray) -> Contacts:
    """Sum the piece contacts between every pair of groups (normals point from lower to higher)."""
    pairs = contacts.pairs.reshape(-1, 2)
    ga, gb = labels[pairs[:, 0]], labels[pairs[:, 1]]
    across = ga != gb
    ga, gb = ga[across], gb[across]
    area, centroid, normal = contacts.area[across], contacts.centroid[across], contacts.normal[across]
    flip = ga > gb
    normal = np.where(flip[:, None], -normal, normal)
    pairs = np.stack([np.minimum(ga, gb), np.maximum(ga, gb)], axis=1)
    keys, inverse = np.unique(pairs, axis=0, return_inverse=True)
    inverse = inverse.ravel()
    total = np.bincount(inverse, weights=area, minlength=len(keys))

    def weighted(values):
        return np.stack([np.bincount(inverse, weights=area * values[:, d], minlength=len(keys))
                         for d in range(3)], axis=1).reshape(-1, 3)

    mean_normal = weighted(normal)
    length = np.linalg.norm(mean_normal, axis=1, keepdims=True)
    return Contacts(
        pairs=keys.reshape(-1, 2).astype(np.int64),
        area=total,
        centroid=weighted(centroid) / np.maximum(total, 1e-300)[:, None],
        normal=np.divide(mean_normal, length, out=np.zeros(mean_normal.shape), where=length > 0),  # float when empty
    )


def build_collection(fracture: Fracture, labels: np.ndarray, *, seed: int, density: float,
                     meters_per_unit: float = 1.0, kilograms_per_unit: float = 1.0,
                     levels: int = 1) -> GeometryCollection:
    """`density` in kg/m^3; masses come out in the stage's units (mass / kilogramsPerUnit)."""
    stage_density = density * meters_per_unit ** 3 / kilograms_per_unit
    groups = []
    for g in range(labels.max() + 1):
        members = np.flatnonzero(labels == g)
        if levels == 1:
            mesh = fracture.merge(members)
            positions, triangles = mesh.positions, mesh.triangles
        else:  # the pieces are authored themselves; their closed meshes together give the mass
            mesh = None
            pieces = [fracture.pieces[i] for i in members]
            offsets = np.cumsum([0] + [len(p.positions) for p in pieces])
            positions = np.concatenate([p.positions for p in pieces])
            triangles = np.concatenate([p.triangles + o for p, o in zip(pieces, offsets)])
        groups.append(Group(members, mesh, mass_properties(positions, triangles, density=stage_density)))
    return GeometryCollection(seed, groups, group_bonds(fracture.contacts, labels), labels, levels)
