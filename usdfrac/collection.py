"""Collection: pieces + group labels -> an engine-neutral, simulation-ready geometry collection.

Level 0 is the object, level 1 one fragment per group (its pieces merged into one closed mesh),
level 2 optionally the fine pieces. Mass properties come from the closed meshes (divergence
theorem) with density converted by the stage's metersPerUnit and kilogramsPerUnit; bonds are the
contact graph summed between groups.

Physics on top of that:
- Colliders: one convex hull per fine piece (`piece_colliders`). A piece is its Voronoi cell (convex)
  intersected with the solid, so its hull stays inside its cell and cannot reach into another cell's
  pieces; a piece far from convex (cut from a concave or hollow surface) is split by planes until each
  part's hull is within `max_excess` of the part's volume, so the hulls follow the real shape.
- Joints: the group bonds of at least `bond_area_floor` (smaller ones are dust, dropped and counted) are
  authored along a maximum spanning tree (`joint_tree`), each joint holding every bond across the cut it
  opens, with limits from the material strength (`cut_joints`, `break_limits`); the bonds that close
  cycles are folded into those cuts (counted).
- No dust fragments: a group under the minimum fragment size is merged into the neighbour it shares
  the most contact area with (`merge_small_groups`), before anything is built.
"""
from __future__ import annotations

from dataclasses import dataclass

import manifold3d
import numpy as np

from .cluster import connected_parts, merge_small_groups as merge_by_weight, renumber
from .fracture import Contacts, Fracture, Piece, concatenate_pieces, piece_to_manifold
from .solid import AUTHORED_STEPS, authored_step, mesh_arrays, triangle_heights

# A group bond smaller than this times the object's volume^(2/3) (its size squared) is dust, not a
# bond: 1e-4 is a 1 % x 1 % patch of a cube's face. Such slivers come from cells that graze each other
# at an edge or a corner; authored as joints they would hold nothing and break at once.
BOND_AREA_FLOOR = 1e-4


@dataclass(frozen=True)
class MassProperties:
    mass: float  # in the stage's mass unit (kilogramsPerUnit)
    center_of_mass: np.ndarray  # (3,) in the tagged prim's frame
    diagonal_inertia: np.ndarray  # (3,) principal moments, mass unit x distance unit^2
    principal_axes: np.ndarray  # (4,) unit quaternion (w, x, y, z) of the principal frame


@dataclass(frozen=True)
class Hull:
    """A convex collider: a closed convex triangle mesh covering (part of) one fine piece."""

    piece: int  # the fine piece it covers
    positions: np.ndarray  # (v, 3) float64, in the solid's frame
    triangles: np.ndarray  # (t, 3) int64, counter-clockwise seen from outside
    volume: float


@dataclass(frozen=True)
class Group:
    pieces: np.ndarray  # (m,) int piece indices, ascending
    mesh: Piece | None  # the pieces merged into one closed mesh (the paper's output); None at levels = 2
    mass: MassProperties
    colliders: list[Hull]  # the hulls of its pieces, in piece order


@dataclass(frozen=True)
class Joints:
    """The breakable fixed joints: one per bond of a maximum spanning tree of the group bonds (`joint_tree`), each
    holding the whole cut its removal opens."""

    bonds: Contacts  # per joint: its group pair (a < b), its own bond's centroid (its anchor), its cut's area, normal
    rows: np.ndarray  # (j,) the joint's own bond: its row in the group bonds
    cuts: list[np.ndarray]  # per joint, the rows of the group bonds across its cut (its own row included)
    break_force: np.ndarray  # (j,) in the stage's force unit
    break_torque: np.ndarray  # (j,) in the stage's torque unit


@dataclass(frozen=True)
class GeometryCollection:
    seed: int
    groups: list[Group]
    group_bonds: Contacts  # contact between groups: summed area, area-weighted centroid and normal
    piece_group: np.ndarray  # (n,) group index of every piece
    levels: int
    joints: Joints
    merged_groups: int = 0  # groups under the minimum fragment size merged here into a neighbour
    dropped_bonds: int = 0  # group bonds under the area floor: dust, held by no joint
    folded_bonds: int = 0  # group bonds closing a cycle: no joint of their own, held by the tree's joints' cuts


@dataclass(frozen=True)
class IntactBody:
    """The unbroken object as one rigid body: the whole solid's mass and every piece's hulls."""

    mass: MassProperties
    colliders: list[Hull]


def mass_properties(positions: np.ndarray, triangles: np.ndarray, *, density: float) -> MassProperties:
    """Mass, center of mass and inertia of a closed outward mesh of uniform `density`
    (mass per distance unit cubed), by summing signed tetrahedra from a point of the mesh's box: from the stage
    origin, a small prop far out (3e6 units) would lose every digit of its volume to cancellation."""
    reference = (positions.min(axis=0) + positions.max(axis=0)) / 2 if len(positions) else np.zeros(3)
    a, b, c = (positions[triangles[:, k]] - reference for k in range(3))
    six_volume = np.einsum("ij,ij->i", a, np.cross(b, c))  # (t,) 6 x signed tet volume
    volume = six_volume.sum() / 6
    if not (np.isfinite(volume) and volume > 0):  # a mesh float32 flattened: check_fragments refuses it
        return MassProperties(0.0, reference, np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]))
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
    return MassProperties(float(mass), com + reference, moments, _quaternion(axes))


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
                     meters_per_unit: float = 1.0, kilograms_per_unit: float = 1.0, levels: int = 1,
                     strength: float = 1.0e6, min_fragment_size: float = 0.0,
                     colliders: list[list[Hull]] | None = None) -> GeometryCollection:
    """`density` in kg/m^3 and `strength` in Pa; masses and break limits come out in the stage's units.

    `colliders`: per piece, its hulls from `piece_colliders` (computed here when not given; pass them
    to share them between seeds). Groups under `min_fragment_size` (a fraction of the object's volume)
    are merged into a neighbour first.
    """
    colliders = piece_colliders(fracture) if colliders is None else colliders
    labels, merged = merge_small_groups(fracture, labels, min_fragment_size)
    stage_density = density * meters_per_unit ** 3 / kilograms_per_unit
    groups = []
    for g in range(labels.max() + 1):
        members = np.flatnonzero(labels == g)
        if levels == 1:
            mesh = fracture.merge(members)
            positions, triangles = mesh.positions, mesh.triangles
        else:  # the pieces are authored themselves; their closed meshes together give the mass
            mesh = None
            positions, triangles = concatenate_pieces([fracture.pieces[i] for i in members])
        groups.append(Group(members, mesh, mass_properties(positions, triangles, density=stage_density),
                            [hull for i in members for hull in colliders[i]]))
    bonds = group_bonds(fracture.contacts, labels)
    kept = np.flatnonzero(bonds.area >= bond_area_floor(fracture))
    tree, sides = joint_tree(bonds.pairs[kept], bonds.area[kept])
    joints = cut_joints(bonds, kept, tree, sides, strength=strength, meters_per_unit=meters_per_unit,
                        kilograms_per_unit=kilograms_per_unit)
    return GeometryCollection(seed, groups, bonds, labels, levels, joints, merged_groups=merged,
                              dropped_bonds=len(bonds.area) - len(kept), folded_bonds=len(kept) - len(tree))


def intact_body(fracture: Fracture, colliders: list[list[Hull]], *, density: float,
                meters_per_unit: float = 1.0, kilograms_per_unit: float = 1.0) -> IntactBody:
    """The whole object as one body: the mass of all pieces together (the solid) and all their hulls."""
    positions, triangles = concatenate_pieces(fracture.pieces)
    stage_density = density * meters_per_unit ** 3 / kilograms_per_unit
    return IntactBody(mass_properties(positions, triangles, density=stage_density),
                      [hull for hulls in colliders for hull in hulls])


# --------------------------------------------------------------------------------------------------------------------
# Bonds as joints


def object_volume(fracture: Fracture) -> float:
    return float(sum(piece.volume for piece in fracture.pieces))


def joint_tree(pairs: np.ndarray, area: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
    """The bonds to author as joints, a maximum spanning forest of the bond graph by area, and per such bond which
    groups lie on its first group's side: removing it from its tree splits the tree in two, and every bond between
    the two sides crosses its cut.

    Why a tree: engines that solve joints by Jacobi iteration (Newton's XPBD) sum each fragment's joint
    corrections, and with cycles those overshoot and explode at the engine's default settings (the sample
    hourglass, mug and creature did); and an engine gives every fixed joint the same stiffness whatever its
    area, so in a cycle a small bond takes the strain of a large one and breaks at rest. A tree joint holding its
    whole cut keeps what it takes to separate the two sides: all the area across it."""
    order = np.lexsort((np.arange(len(area)), -area))  # widest first, ties by index: deterministic
    count = int(pairs.max()) + 1 if len(pairs) else 0
    parent = list(range(count))

    def root(x: int) -> int:
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    tree = []
    for e in order:
        ra, rb = root(int(pairs[e, 0])), root(int(pairs[e, 1]))
        if ra != rb:
            parent[ra] = rb
            tree.append(int(e))
    tree = np.array(sorted(tree), dtype=np.int64)
    sides = []
    for k, e in enumerate(tree):
        rest = pairs[np.delete(tree, k)].reshape(-1, 2)
        parts = connected_parts(count, rest[:, 0], rest[:, 1])
        sides.append(parts == parts[pairs[e, 0]])
    return tree, sides


def cut_joints(bonds: Contacts, kept: np.ndarray, tree: np.ndarray, sides: list[np.ndarray], *, strength: float,
               meters_per_unit: float = 1.0, kilograms_per_unit: float = 1.0) -> Joints:
    """The joints of `joint_tree` over the bonds `kept` (rows of `bonds`; `tree` indexes `kept`): each at its own
    bond's centroid, where its two fragments touch, with the summed area of the bonds across its cut and the break
    limits of the whole cut as one section (`break_limits` with `cut_lever`). Normals point from the side of the
    joint's lower group to the other.

    Not at the cut's centroid: that can lie far from both fragments (a ring cut in two places has it in the hole),
    and a fixed joint anchored far away turns each correction into a long lever; Newton's XPBD at its default
    relaxation then overshoots on light fragments (a `neural` mug's 3.6 g fragment flew off at rest)."""
    pairs = bonds.pairs[kept]
    area, normal, lever, cuts = [], [], [], []
    for own, side in zip(tree, sides):
        cut = np.flatnonzero(side[pairs[:, 0]] != side[pairs[:, 1]])
        a, at = bonds.area[kept[cut]], bonds.centroid[kept[cut]]
        toward = np.where(side[pairs[cut, 0]], 1.0, -1.0)  # a bond whose lower group is across faces back
        direction = (a[:, None] * toward[:, None] * bonds.normal[kept[cut]]).sum(axis=0)
        area.append(a.sum())
        normal.append(direction / max(float(np.linalg.norm(direction)), 1e-300))
        # the section bends about its own centroid, wherever the joint reports its torque
        lever.append(cut_lever(a, at - (a[:, None] * at).sum(axis=0) / a.sum()))
        cuts.append(kept[cut])
    rows = kept[tree]
    joint_bonds = Contacts(bonds.pairs[rows].reshape(-1, 2), np.array(area, dtype=np.float64),
                           bonds.centroid[rows].reshape(-1, 3), np.array(normal, dtype=np.float64).reshape(-1, 3))
    force, torque = break_limits(joint_bonds.area, strength=strength, meters_per_unit=meters_per_unit,
                                 kilograms_per_unit=kilograms_per_unit, lever=np.array(lever, dtype=np.float64))
    return Joints(joint_bonds, rows, cuts, force, torque)


def cut_lever(area: np.ndarray, offset: np.ndarray) -> float:
    """The lever (break torque / break force) of a cut made of bonds of `area` at `offset` from its centroid, each
    bond a disc: the section's elastic bending limit sigma x I / c over sigma x area, I the second moment of area
    about the weakest axis through the centroid (the discs' own A r^2 / 4 plus the parallel-axis terms A d^2) and
    c the farthest fibre (|d| + r). One bond gives sqrt(area / pi) / 4, `break_limits`' own lever."""
    radius = np.sqrt(area / np.pi)
    spread = (area[:, None, None] * offset[:, :, None] * offset[:, None, :]).sum(axis=0)
    # about an axis u the parallel-axis term is sum A |d|^2 - (d.u)^2: weakest along spread's largest eigenvector
    second_moment = np.trace(spread) - np.linalg.eigvalsh(spread)[-1] + (area * radius**2 / 4).sum()
    farthest = (np.linalg.norm(offset, axis=1) + radius).max()
    return float(second_moment / farthest / area.sum())


def bond_area_floor(fracture: Fracture) -> float:
    """The smallest group bond authored as a joint, in the solid's units squared."""
    return BOND_AREA_FLOOR * object_volume(fracture) ** (2 / 3)


def break_limits(area: np.ndarray, *, strength: float, meters_per_unit: float = 1.0,
                 kilograms_per_unit: float = 1.0, lever: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Break force and torque of bonds of `area` (stage units squared) for a material of `strength` (Pa).

    force  = strength x area: the bond fails when the mean stress over its face reaches the strength.
    torque = force x lever, the lever sqrt(area / pi) / 4 by default: the bending moment at which a circular
             section of the same area reaches the strength at its rim (sigma x pi r^3 / 4 with r = sqrt(area / pi)).
             A cut of several bonds (`cut_joints`) passes the lever of the whole section (`cut_lever`).
    In stage units a force unit is kilogramsPerUnit kg x metersPerUnit m / s^2 and a torque unit
    kilogramsPerUnit kg x metersPerUnit^2 m^2 / s^2, so force = strength x area x metersPerUnit /
    kilogramsPerUnit (area in stage units squared) and torque = force x lever (lever in stage units).
    """
    area = np.asarray(area, dtype=np.float64)
    force = strength * area * meters_per_unit / kilograms_per_unit
    return force, force * (np.sqrt(area / np.pi) / 4 if lever is None else np.asarray(lever, dtype=np.float64))


# --------------------------------------------------------------------------------------------------------------------
# No dust


def merge_small_groups(fracture: Fracture, labels: np.ndarray, min_fraction: float) -> tuple[np.ndarray, int]:
    """Merge every group under `min_fraction` of the object's volume into the neighbour it shares the
    most contact area with, smallest first, until none is left (a group without neighbours stays):
    the clustering's own rule (usdfrac.cluster.merge_small_groups), for labels from anywhere.
    Returns the labels, renumbered by lowest piece, and how many groups were merged."""
    volumes = np.array([piece.volume for piece in fracture.pieces])
    merged, count = merge_by_weight(renumber(np.asarray(labels)), fracture.contacts.pairs.reshape(-1, 2),
                                    fracture.contacts.area, volumes, min_fraction * volumes.sum())
    return renumber(merged), count


# --------------------------------------------------------------------------------------------------------------------
# Colliders


# Omniverse PhysX cooks convex hulls with at most 64 vertices by default (physxConvexHullCollision:
# hullVertexLimit) and reworks a larger hull to fit; usdfrac authors hulls within it (see piece_colliders).
MAX_HULL_VERTICES = 64


def piece_colliders(fracture: Fracture, *, max_excess: float = 0.1, max_vertices: int = MAX_HULL_VERTICES,
                    max_depth: int = 4) -> list[list[Hull]]:
    """Per fine piece, the convex hulls that cover it.

    A piece whose hull exceeds its volume by more than `max_excess` (a share of its volume) is split in
    two by a plane, and each part is treated the same way, up to `max_depth` splits deep (at most
    2^max_depth hulls per piece). Of the planes through the middle of the part, normal to each of its
    principal axes, the one whose parts' hulls are smallest is taken: on a curved wall that cuts across
    the curve, which shortens the chord the hull spans. A hull of more than `max_vertices` vertices
    becomes the hull of that many of them, spread by farthest-point sampling: it lies inside the full
    hull, so it can only shrink (by 0.03 % of the volume at most on the sample props), never reach further.
    """
    return [[Hull(index, *mesh_arrays(hull), hull.volume())
             for hull in (_without_slivers(_fewer_vertices(h, max_vertices))
                          for h in _convex_parts(piece_to_manifold(piece), max_excess, max_depth))]
            for index, piece in enumerate(fracture.pieces)]


def _without_slivers(hull: manifold3d.Manifold, rounds: int = 8) -> manifold3d.Manifold:
    """The hull without the vertices that lie on one of its edges, or on another vertex, to within `AUTHORED_STEPS`
    float32 steps: their triangles have no area once USD stores them (omniverse-asset-validator's
    ZeroAreaFaceChecker named 20 of the crazyflie's hulls). Each round drops the vertex opposite the longest edge
    of every such triangle and takes the hull of the rest, which moves it by less than that tolerance."""
    points, triangles = mesh_arrays(hull)
    for _ in range(rounds):
        stored = points.astype(np.float32).astype(np.float64)
        flat = np.flatnonzero(triangle_heights(stored, triangles) < AUTHORED_STEPS * authored_step(stored))
        if len(flat) == 0:
            break
        corners = stored[triangles[flat]]
        longest = np.linalg.norm(corners[:, [1, 2, 0]] - corners, axis=2).argmax(axis=1)  # edge k: corner k to k+1
        keep = np.ones(len(points), dtype=bool)
        keep[triangles[flat, (longest + 2) % 3]] = False
        if keep.sum() < 4:
            break
        hull = manifold3d.Manifold.hull_points(points[keep])
        points, triangles = mesh_arrays(hull)
    return hull


def _fewer_vertices(hull: manifold3d.Manifold, count: int) -> manifold3d.Manifold:
    if hull.num_vert() <= count:
        return hull
    points = mesh_arrays(hull)[0]
    chosen = [int(np.argmax(np.sum((points - points.mean(axis=0)) ** 2, axis=1)))]
    distance = np.sum((points - points[chosen[0]]) ** 2, axis=1)
    while len(chosen) < count:
        chosen.append(int(np.argmax(distance)))
        distance = np.minimum(distance, np.sum((points - points[chosen[-1]]) ** 2, axis=1))
    return manifold3d.Manifold.hull_points(points[chosen])


def _convex_parts(part: manifold3d.Manifold, max_excess: float, depth: int) -> list[manifold3d.Manifold]:
    hull, volume = part.hull(), part.volume()
    if depth == 0 or hull.volume() <= (1 + max_excess) * volume:
        return [hull]
    positions = mesh_arrays(part)[0]
    axes = np.linalg.svd(positions - positions.mean(axis=0), full_matrices=False)[2]
    axes *= np.where(axes[np.arange(3), np.abs(axes).argmax(axis=1)] < 0, -1.0, 1.0)[:, None]  # sign-free
    best, best_volume = None, np.inf
    for axis in axes:
        along = positions @ axis
        halves = part.split_by_plane(axis.tolist(), float(along.min() + along.max()) / 2)
        parts = [p for half in halves for p in half.decompose() if p.volume() > 1e-9 * volume]
        hull_volume = sum(p.hull().volume() for p in parts)
        if len(parts) > 1 and hull_volume < best_volume:
            best, best_volume = parts, hull_volume
    if best is None:
        return [hull]
    return [h for p in best for h in _convex_parts(p, max_excess, depth - 1)]


