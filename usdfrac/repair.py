"""Repair: an almost-solid triangle surface -> a closed, consistently wound, outward one, with a record.

Real assets are rarely clean solids: split vertices a hair apart, duplicated faces, a few flipped
faces, small holes (scans), several overlapping closed shells (kit-bashed props), shells stacked so they
touch, or shells that share edges (a chess set's rook and pawn). Each step
below fixes one of these when that is safe and says what it did (a `Repair`, reported per prim as
a warning); a problem beyond safe repair raises PrimError with the numbers and a hint.

    weld boundary vertices closer than `near_weld` x size      welded-vertices
    drop duplicate faces, cancel opposite pairs (internal)     dropped-duplicate-faces, dropped-internal-faces
    split edges shared by 4, 6, ... faces (shells sharing      split-non-manifold / non-manifold-edge (error:
      edges) and pinched vertices into separate shells           an odd number of faces, a fin)
    make the winding consistent per shell (fewest flips)       reoriented-faces / non-orientable (error)
    fill holes: any hole up to `max_hole`, a flat one up to     closed-holes / open-boundary (error)
      `max_flat_hole` (x size), by a 2D triangulation of the
      boundary loop projected on its best-fit plane
    drop closed shells that enclose nothing                    dropped-flat-shells
    union shells that overlap or nest (found by comparing      unioned-shells
      their exact manifold3d union with the sum of volumes)
    fuse shells that touch or come within `max_gap` x size     fused-shells
      (flat contacts, a cap inside or matching the other:
      welded, the larger cap triangulated anew around the
      smaller one's rim; any other: a slab across the gap,
      then the union; where no face lies wholly within the
      gap, pillars on the parts of faces that do)
    otherwise turn inside-out top-level shells outward         flipped-shells

Sizes are relative to the object: `size` is its bounding-box diagonal. Corner attributes (UVs,
normals) follow the faces; filled faces take the UVs of the boundary corners and the flat normal
of the fill; faces out of a union, and the band of a weld, are interpolated from the face they came from.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace
from functools import cached_property
from typing import Sequence

import igl
import manifold3d
import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import breadth_first_order, connected_components, shortest_path
from scipy.spatial import ConvexHull, QhullError, cKDTree

from .report import PrimError
from .solid import NotAManifold, corner_fans, manifold_of

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RepairLimits:
    """How far repair may go; lengths are fractions of the object's bounding-box diagonal."""

    near_weld: float = 1e-4  # boundary vertices closer than this are the same vertex
    max_hole: float = 0.1  # any hole whose outline spans up to this is filled
    max_flat_hole: float = 0.5  # a flat hole (e.g. the rim of a pot) is filled up to this
    flatness: float = 0.1  # "flat": out of its best-fit plane by at most this times its span
    max_gap: float = 1e-3  # closed shells whose surfaces come this close (or touch) are fused into one solid
    overlap: float = 1e-5  # how far the slab that fuses them reaches into each shell


@dataclass(frozen=True)
class Repair:
    """One kind of repair done on a prim: a stable code, how many, and a sentence with the numbers."""

    code: str
    count: int
    message: str


@dataclass(frozen=True)
class Surface:
    """A triangle surface on its way to a solid.

    positions: (v, 3) float64
    triangles: (t, 3) int64 into positions
    owner:     (t,) int64 index of the source mesh each face came from (for messages)
    uvs:       (t, 3, 2) float64 per face corner, or None
    normals:   (t, 3, 3) float64 per face corner, or None
    """

    positions: np.ndarray
    triangles: np.ndarray
    owner: np.ndarray
    uvs: np.ndarray | None = None
    normals: np.ndarray | None = None

    def take(self, faces: np.ndarray) -> Surface:
        """The faces selected by a bool mask or an index array, in that order."""
        return replace(self, triangles=self.triangles[faces], owner=self.owner[faces],
                       uvs=None if self.uvs is None else self.uvs[faces],
                       normals=None if self.normals is None else self.normals[faces])

    def flip(self, faces: np.ndarray) -> Surface:
        """Reverse the winding of the faces in the bool mask (corners follow)."""
        order = np.where(faces[:, None], [2, 1, 0], [0, 1, 2])
        rows = np.arange(len(faces))[:, None]
        return replace(self, triangles=self.triangles[rows, order],
                       uvs=None if self.uvs is None else self.uvs[rows, order],
                       normals=None if self.normals is None else self.normals[rows, order])

    def extend(self, triangles: np.ndarray, owner: np.ndarray, uvs: np.ndarray | None,
               normals: np.ndarray | None) -> Surface:
        def join(mine, theirs):
            return None if mine is None else np.concatenate([mine, theirs])

        return replace(self, triangles=np.concatenate([self.triangles, triangles]),
                       owner=np.concatenate([self.owner, owner]), uvs=join(self.uvs, uvs),
                       normals=join(self.normals, normals))


@dataclass(frozen=True)
class EdgeCensus:
    """Every undirected edge of a surface and how its faces use it.

    keys:    (e, 2) int64 sorted vertex pairs
    inverse: (3t,) int64 edge of each directed face edge (face f's edges are rows 3f, 3f+1, 3f+2)
    uses:    (e,) int64 faces using each edge
    forward: (e,) int64 of those, how many traverse it from keys[:, 0] to keys[:, 1]
    """

    keys: np.ndarray
    inverse: np.ndarray
    uses: np.ndarray
    forward: np.ndarray

    @cached_property
    def rows(self) -> np.ndarray:
        """(3t,) the directed face edges grouped by edge, in face order within each group (what
        np.argsort(inverse, kind="stable") gives; one unstable sort of unique keys is faster)."""
        n = len(self.inverse)
        return np.argsort(self.inverse * n + np.arange(n))

    @cached_property
    def starts(self) -> np.ndarray:
        """(e,) where each edge's group begins in `rows`."""
        return np.concatenate([[0], np.cumsum(self.uses)[:-1]])

    @cached_property
    def shells(self) -> tuple[int, np.ndarray]:
        """(count, (t,) label): faces connected through shared edges form one shell."""
        t = len(self.inverse) // 3
        shared = np.flatnonzero(self.uses >= 2)
        f, g = self.rows[self.starts[shared]] // 3, self.rows[self.starts[shared] + 1] // 3
        return connected_components(coo_matrix((np.ones(len(f)), (f, g)), shape=(t, t)), directed=False)


def unique_rows(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """np.unique(rows, axis=0, return_inverse=True, return_counts=True) for (n, k) int rows, by a
    sort of one int64 key per row: several times faster than numpy's row unique on large meshes."""
    if len(rows) == 0:
        return rows.copy(), np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    base = int(rows.max()) + 1
    if base ** rows.shape[1] < 2 ** 63:  # one int64 key per row; the result needs no stable sort
        key = np.zeros(len(rows), dtype=np.int64)
        for column in rows.T:
            key = key * base + column
        order = np.argsort(key)
        starts = np.concatenate([[True], key[order[1:]] != key[order[:-1]]])
    else:
        order = np.lexsort(rows.T[::-1])
        starts = np.concatenate([[True], (np.diff(rows[order], axis=0) != 0).any(axis=1)])
    inverse = np.empty(len(rows), dtype=np.int64)
    inverse[order] = np.cumsum(starts) - 1
    return rows[order[starts]], inverse, np.diff(np.append(np.flatnonzero(starts), len(rows)))


def edge_census(triangles: np.ndarray) -> EdgeCensus:
    start, end = triangles.ravel(), triangles[:, [1, 2, 0]].ravel()
    keys, inverse, uses = unique_rows(np.stack([np.minimum(start, end), np.maximum(start, end)], axis=1))
    forward = np.bincount(inverse, weights=start < end, minlength=len(keys)).astype(np.int64)
    return EdgeCensus(keys, inverse, uses, forward)


def drop_collapsed(surface: Surface) -> tuple[Surface, int]:
    """Drop faces that use a vertex twice (collapsed by welding)."""
    t = surface.triangles
    keep = (t[:, 0] != t[:, 1]) & (t[:, 1] != t[:, 2]) & (t[:, 2] != t[:, 0])
    return surface.take(keep), int((~keep).sum())


def weld_boundary(surface: Surface, tolerance: float, census: EdgeCensus) -> tuple[Surface, int]:
    """Merge open-boundary vertices closer than `tolerance` (cracks between split vertices).

    Returns the surface (positions unchanged; faces re-indexed, collapsed ones dropped) and the
    number of vertices merged away (0: the surface as given)."""
    boundary = np.unique(census.keys[census.uses == 1])
    if len(boundary) < 2:
        return surface, 0
    pairs = cKDTree(surface.positions[boundary]).query_pairs(tolerance, output_type="ndarray")
    if len(pairs) == 0:
        return surface, 0
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(boundary),) * 2)
    count, label = connected_components(graph, directed=False)
    first = np.full(count, len(boundary))
    np.minimum.at(first, label, np.arange(len(boundary)))
    remap = np.arange(len(surface.positions))
    remap[boundary] = boundary[first[label]]
    welded = replace(surface, triangles=remap[surface.triangles])
    welded, _ = drop_collapsed(welded)
    return welded, len(boundary) - count


def drop_duplicate_faces(surface: Surface) -> tuple[Surface, int, int]:
    """Faces on the same three vertices: repeats with the same winding are dropped; pairs with
    opposite winding are internal walls (two shells glued face to face) and both go.

    Returns (surface, repeats dropped, opposite pairs cancelled)."""
    t = surface.triangles
    if len(t) == 0:
        return surface, 0, 0
    _, group, _ = unique_rows(np.sort(t, axis=1))
    # The rotation that starts at the smallest index tells the two windings apart.
    start = np.argmin(t, axis=1)
    rotated = t[np.arange(len(t))[:, None], (start[:, None] + np.arange(3)) % 3]
    positive = rotated[:, 1] < rotated[:, 2]
    order = np.lexsort((np.arange(len(t)), positive, group))
    sizes = np.bincount(group)
    keep = sizes[group] == 1  # the common case, without a Python loop
    order = order[sizes[group[order]] > 1]
    groups = group[order]
    bounds = np.flatnonzero(np.diff(np.concatenate([[-1], groups, [groups.max() + 1 if len(groups) else 0]])))
    repeats = cancelled = 0
    for lo, hi in zip(bounds[:-1], bounds[1:]):
        faces = order[lo:hi]
        ups, downs = faces[positive[faces]], faces[~positive[faces]]
        pairs = min(len(ups), len(downs))
        cancelled += pairs
        rest = ups if len(ups) > len(downs) else downs
        if len(rest) > pairs:
            keep[rest[0]] = True
            repeats += len(rest) - pairs - 1
    return surface.take(keep), repeats, cancelled


def pair_edges(surface: Surface, census: EdgeCensus) -> tuple[np.ndarray, np.ndarray]:
    """Glue the face edges of a surface in pairs: an edge used by two faces is one pair; around an edge used by more
    (shells that share it, like a pawn's head on its body), faces are sorted by angle about the edge and each is
    paired with its neighbour across the solid wedge between them.

    Returns ((p, 2) pairs of directed face edges (3 * face + k: corner k to k + 1), (e,) bool edges that cannot be
    paired that way: an odd number of faces, or as many running one way along the edge as the other)."""
    rows, starts = census.rows, census.starts
    two = np.flatnonzero(census.uses == 2)
    pairs = [np.stack([rows[starts[two]], rows[starts[two] + 1]], axis=1)]
    unpaired = np.zeros(len(census.uses), dtype=bool)
    positions, triangles = surface.positions, surface.triangles
    for e in np.flatnonzero(census.uses > 2):
        edges = rows[starts[e]:starts[e] + census.uses[e]]
        a, b = positions[census.keys[e]]
        axis = _unit((b - a)[None])[0]
        face = edges // 3
        spoke = positions[triangles[face, (edges % 3 + 2) % 3]] - a  # towards each face's third corner
        spoke -= np.outer(spoke @ axis, axis)
        u = _unit(spoke[:1])[0]
        angle = np.arctan2(spoke @ np.cross(axis, u), spoke @ u)
        # +1 where a face's outside looks towards increasing angle; a solid wedge runs from a -1 face to a +1 face.
        toward = np.sign(np.einsum("ij,ij->i", _face_normals(positions, triangles[face]), np.cross(axis, spoke)))
        glued = _pair_around(edges, angle, toward)
        if glued is None:
            unpaired[e] = True
        else:
            pairs.append(glued)
    return np.concatenate(pairs).astype(np.int64), unpaired


def _pair_around(edges: np.ndarray, angle: np.ndarray, toward: np.ndarray) -> np.ndarray | None:
    """(k/2, 2) the face edges around one edge paired across solid wedges, or None when they cannot be.

    Going around the edge, a face whose outside looks back (-1) opens a solid wedge and one looking ahead (+1)
    closes one; pairing them like brackets gives closed shells even where the shells overlap around the edge (the
    union settles that later). At equal angles (coincident faces of two shells) an opening face comes first: the
    two enclose nothing, and become a flat shell that is dropped."""
    if len(edges) % 2 or toward.sum() != 0 or (toward == 0).any():
        return None
    by_angle = np.argsort(angle, kind="stable")
    tied = np.concatenate([[0], np.cumsum(np.diff(angle[by_angle]) > 1e-9)])  # equal but for rounding: one angle
    order = by_angle[np.lexsort((toward[by_angle], tied))]
    edges, opens = edges[order], toward[order] < 0
    depth = np.cumsum(np.where(opens, 1, -1))
    start = (int(np.argmin(depth)) + 1) % len(edges)  # from here on the brackets never close more than they opened
    stack, pairs = [], []
    for k in np.roll(np.arange(len(edges)), -start):
        if opens[k]:
            stack.append(k)
        else:
            pairs.append((edges[stack.pop()], edges[k]))
    return np.array(pairs, dtype=np.int64)


def split_non_manifold(surface: Surface, pairs: np.ndarray, census: EdgeCensus) -> tuple[Surface, int, int]:
    """Give every fan of faces at a vertex, as glued by `pairs` (pair_edges), a vertex of its own: shells that
    shared edges, or met at a point, become separate shells. Returns (surface, edges split, pinched vertices split
    that lie on none of those edges)."""
    if not (census.uses > 2).any() and _no_pinch_possible(surface.triangles, census):
        return surface, 0, 0
    fan, vertex = corner_fans(surface.triangles, pairs)
    crowded = census.uses > 2
    pinched = np.bincount(vertex, minlength=len(surface.positions)) > 1
    pinched[census.keys[crowded].ravel()] = False
    if len(vertex) == np.count_nonzero(np.bincount(surface.triangles.ravel())):  # as many fans as vertices used
        return surface, 0, 0
    split = replace(surface, positions=surface.positions[vertex], triangles=fan.reshape(-1, 3))
    return split, int(crowded.sum()), int(pinched.sum())


def _no_pinch_possible(triangles: np.ndarray, census: EdgeCensus) -> bool:
    """True when counting alone shows that no vertex is pinched: every shell is a closed sphere (Euler
    characteristic V - E + F = 2, which each pinched vertex lowers by one more than its fans) and no vertex is
    shared by two shells. Much cheaper than following the fans around every vertex."""
    count, label = census.shells
    corners, corner_label = triangles.ravel(), np.repeat(label, 3)
    vertex_label = np.full(int(corners.max()) + 1, -1)
    vertex_label[corners] = corner_label
    if (vertex_label[corners] != corner_label).any():
        return False
    vertices = np.bincount(vertex_label[vertex_label >= 0], minlength=count)
    edges = np.bincount(label[census.rows[census.starts] // 3], minlength=count)
    return bool((vertices - edges + np.bincount(label, minlength=count) == 2).all())


def orient_consistently(surface: Surface, census: EdgeCensus) -> tuple[Surface, int, int]:
    """Flip faces so that every manifold edge is traversed once each way, with the fewest flips per
    shell. Returns (surface, faces flipped, edges that no orientation satisfies (non-orientable))."""
    t = len(surface.triangles)
    twice = np.flatnonzero(census.uses == 2)
    if (census.forward[twice] == 1).all():  # already consistent (the common case): the searches would flip nothing
        return surface, 0, 0
    rows, starts = census.rows, census.starts
    first, second = rows[starts[twice]], rows[starts[twice] + 1]
    f, g = first // 3, second // 3
    directed = surface.triangles[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    same = (directed[first] == directed[second]).all(axis=1)  # same direction: one of the two must flip
    graph = coo_matrix((same.astype(np.int8) + 1, (f, g)), shape=(t, t)).tocsr()
    graph = (graph + graph.T).tocsr()
    count, label = connected_components(graph, directed=False)
    flip = np.zeros(t, dtype=bool)
    for face in np.unique(label, return_index=True)[1]:
        order, predecessor = breadth_first_order(graph, face, directed=False, return_predecessors=True)
        if len(order) == 1:
            continue
        relation = np.asarray(graph[predecessor[order[1:]], order[1:]]).ravel() == 2
        # A face flips if its parent in the search tree does, or not, as their shared edge says: level by level
        # (a parent is one level up), each level at once.
        nodes, parents = order[1:], predecessor[order[1:]]
        depth = shortest_path(graph, directed=False, unweighted=True, indices=face)[nodes]
        by_depth = np.argsort(depth, kind="stable")
        nodes, parents, relation, depth = nodes[by_depth], parents[by_depth], relation[by_depth], depth[by_depth]
        bounds = np.flatnonzero(np.diff(np.concatenate([[0], depth, [np.inf]])))
        for lo, hi in zip(bounds[:-1], bounds[1:]):
            flip[nodes[lo:hi]] = flip[parents[lo:hi]] ^ relation[lo:hi]
    # Fewest flips: keep the winding most of a shell's faces were authored with.
    flipped_share = np.bincount(label, weights=flip, minlength=count) / np.bincount(label, minlength=count)
    flip ^= flipped_share[label] > 0.5
    conflicts = int(((flip[f] ^ flip[g]) != same).sum())
    return surface.flip(flip), int(flip.sum()), conflicts


def boundary_loops(triangles: np.ndarray, census: EdgeCensus) -> list[np.ndarray]:
    """Closed loops of open-boundary edges, each an (n,) vertex sequence in the direction the faces
    traverse them (a fill must traverse them the other way)."""
    if not (census.uses == 1).any():  # closed: nothing to gather
        return []
    edges = _open_edges(triangles, census)[0]
    order = np.lexsort((edges[:, 1], edges[:, 0]))
    edges = edges[order]
    starts = {}
    for k, a in enumerate(edges[:, 0].tolist()):
        starts.setdefault(a, []).append(k)
    used = np.zeros(len(edges), dtype=bool)
    loops = []
    for k in range(len(edges)):
        if used[k]:
            continue
        loop, e = [], k
        while not used[e]:
            used[e] = True
            loop.append(int(edges[e, 0]))
            nxt = [j for j in starts.get(int(edges[e, 1]), ()) if not used[j]]
            if not nxt:
                break
            e = nxt[0]
        loops.append(np.array(loop, dtype=np.int64))
    return loops


@dataclass(frozen=True)
class Hole:
    loop: np.ndarray  # (n,) vertices in boundary direction
    span: float  # bounding-box diagonal of the outline / object size
    out_of_plane: float  # largest distance from its best-fit plane / its own span


def measure_hole(positions: np.ndarray, loop: np.ndarray, size: float) -> Hole:
    points = positions[loop]
    extent = float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))
    centred = points - points.mean(axis=0)
    _, _, axes = np.linalg.svd(centred, full_matrices=False)
    normal = axes[-1]
    flat = float(np.abs(centred @ normal).max() / extent) if extent > 0 else 0.0
    return Hole(loop, extent / size, flat)


def triangulate_hole(positions: np.ndarray, hole: Hole) -> np.ndarray | None:
    """(n - 2, 3) triangles closing the hole, traversing its edges opposite to the boundary, or None
    when its outline seen on its best-fit plane folds over itself (no safe flat fill)."""
    loop = hole.loop[::-1]  # the fill's winding
    if len(loop) == 3:
        return loop[None, :].copy()
    points = positions[loop]
    centred = points - points.mean(axis=0)
    _, _, axes = np.linalg.svd(centred, full_matrices=False)
    planar = centred @ axes[:2].T
    x, y = planar[:, 0], planar[:, 1]
    if (x * np.roll(y, -1) - np.roll(x, -1) * y).sum() < 0:  # make the fill counter-clockwise in 2D
        planar[:, 1] = -planar[:, 1]
    try:
        triangles = np.asarray(manifold3d.triangulate([np.ascontiguousarray(planar)]), dtype=np.int64)
    except Exception:  # manifold3d refuses outlines it cannot make sense of
        return None
    if len(triangles) != len(loop) - 2 or len(np.unique(triangles)) != len(loop):
        return None
    a, b, c = (planar[triangles[:, k]] for k in range(3))
    area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    total = abs((x * np.roll(y, -1) - np.roll(x, -1) * y).sum())
    if (area < -1e-9 * total).any() or abs(area.sum() - total) > 1e-6 * total:
        return None  # overlapping fill: the outline is not simple on this plane
    return loop[triangles]


def _first_corner(surface: Surface, vertices: np.ndarray) -> np.ndarray:
    """(n,) flat corner index (3 * face + k) of one face corner at each vertex."""
    flat = surface.triangles.ravel()
    where = np.full(len(surface.positions), -1)
    where[flat[::-1]] = np.arange(len(flat))[::-1]
    return where[vertices]


def fill_holes(surface: Surface, loops: list[np.ndarray], *, size: float,
               limits: RepairLimits) -> tuple[Surface, list[Hole], list[tuple[Hole, str]]]:
    """Close the holes that are safe to close. Returns (surface, closed holes, refused holes with why)."""
    closed, refused, faces, normals = [], [], [], []
    for loop in loops:
        hole = measure_hole(surface.positions, loop, size)
        flat = hole.out_of_plane <= limits.flatness
        if hole.span > limits.max_flat_hole or (hole.span > limits.max_hole and not flat):
            refused.append((hole, "too large"))
            continue
        fill = triangulate_hole(surface.positions, hole)
        if fill is None:
            refused.append((hole, "folded"))
            continue
        closed.append(hole)
        faces.append(fill)
        a, b, c = (surface.positions[fill[:, k]] for k in range(3))
        normal = np.cross(b - a, c - a).sum(axis=0)
        normals.append(np.broadcast_to(normal / (np.linalg.norm(normal) or 1.0), (len(fill), 3, 3)))
    if not faces:
        return surface, closed, refused
    fill = np.concatenate(faces)
    corner = _first_corner(surface, fill.ravel())
    owner = surface.owner[corner[::3] // 3]
    uvs = None if surface.uvs is None else surface.uvs.reshape(-1, 2)[corner].reshape(-1, 3, 2)
    normal = None if surface.normals is None else np.concatenate(normals)
    return surface.extend(fill, owner, uvs, normal), closed, refused


def signed_volumes(positions: np.ndarray, triangles: np.ndarray, label: np.ndarray, count: int) -> np.ndarray:
    a, b, c = (positions[triangles[:, k]] - positions.mean(axis=0) for k in range(3))
    return np.bincount(label, weights=np.einsum("ij,ij->i", a, np.cross(b, c)) / 6.0, minlength=count)


def winding_numbers(points: np.ndarray, positions: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(p,) generalized winding numbers of a triangle surface at points (Jacobson et al. 2013; libigl's fast
    approximation, Barill et al. 2018): 1 inside a closed outward shell, 0 outside, 2 inside two overlapping ones."""
    if len(points) == 0:
        return np.zeros(0)
    return igl.fast_winding_number(np.ascontiguousarray(positions, dtype=np.float64),
                                   np.ascontiguousarray(triangles, dtype=np.int64),
                                   np.ascontiguousarray(points, dtype=np.float64))


def probes_inside(positions: np.ndarray, triangles: np.ndarray, count: int, depth: float) -> np.ndarray:
    """Points `depth` below the centres of `count` faces (largest first, then spread): just inside
    the surface when it is outward."""
    a, b, c = (positions[triangles[:, k]] for k in range(3))
    cross = np.cross(b - a, c - a)
    area2 = np.linalg.norm(cross, axis=1)
    picks = np.argsort(-area2, kind="stable")[: max(1, count // 2)]
    picks = np.unique(np.concatenate([picks, np.linspace(0, len(area2) - 1, max(1, count // 2)).astype(np.int64)]))
    picks = picks[area2[picks] > 0]
    centre = (a[picks] + b[picks] + c[picks]) / 3
    return centre - depth * cross[picks] / area2[picks, None]


@dataclass(frozen=True)
class ShellPlan:
    """What to do with each closed shell, and the united solid when shells overlap, nest or touch.

    flip:     (s,) bool, inside-out shells to turn outward
    drop:     (s,) bool, shells that enclose nothing
    cavity:   (s,) bool, shells wholly inside another and authored inward: hollows, kept
    united:   the union of the outward shells (and of the slabs that bridge touching ones) minus the cavities when
              that differs from the shells as they are, else None
    overlap:  whether shells overlap or nest (their union holds less than the sum of their volumes)
    touching: (k, 2) int64 pairs of shells whose surfaces come within `RepairLimits.max_gap` without overlapping
              much, fused by a weld (`fused`) or a slab across the gap (`united`)
    gap:      the widest gap fused, in the object's units
    fused:    (surface, its edge census): the outward shells with every touching pair welded at its flat contact
              (`weld_flat_contacts`), in place of `united`, or None
    """

    flip: np.ndarray
    drop: np.ndarray
    cavity: np.ndarray
    united: manifold3d.Manifold | None
    overlap: bool = False
    touching: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), dtype=np.int64))
    gap: float = 0.0
    fused: tuple[Surface, EdgeCensus] | None = None


def plan_shells(surface: Surface, label: np.ndarray, count: int, *, prim: str, size: float,
                limits: RepairLimits = RepairLimits()) -> ShellPlan:
    """Decide per shell. Containment comes from winding numbers at probes just inside each shell; overlap from the
    exact union (manifold3d), which probes alone can miss; touching from point-to-surface distances (libigl)."""
    volume = signed_volumes(surface.positions, surface.triangles, label, count)
    flat = np.abs(volume) <= 1e-9 * size ** 3
    drop = flat if not flat.all() else np.zeros(count, dtype=bool)
    if count - drop.sum() <= 1:
        return ShellPlan(volume < 0, drop, np.zeros(count, dtype=bool), None)
    keep = ~drop[label]
    kept_label = label[keep]
    outward = surface.take(keep).flip((volume < 0)[kept_label])
    boxes = _face_boxes(outward)
    lo, hi = _shell_boxes(boxes, kept_label, count)
    kept = np.flatnonzero(~drop)
    # Only a probe within another shell's bounding box can be inside that shell: a shell whose box meets no other's is
    # not probed, and the winding numbers (a tree over every face) are taken at the probes in another's box alone.
    meet = ((lo[kept, None] <= hi[None, kept]) & (lo[None, kept] <= hi[kept, None])).all(axis=2)
    np.fill_diagonal(meet, False)
    per_shell = max(2, min(8, 4096 // count))
    probes, owner = [np.zeros((0, 3))], [np.zeros(0, dtype=np.int64)]
    for s in kept[meet.any(axis=1)]:
        points = probes_inside(outward.positions, outward.triangles[kept_label == s], per_shell, 1e-5 * size)
        probes.append(points)
        owner.append(np.full(len(points), s))
    probes, owner = np.concatenate(probes), np.concatenate(owner)
    # Inside its own outward shell a probe has winding 1; anything above that comes from the others.
    near = np.zeros(len(probes), dtype=bool)
    for s in kept:
        near |= (owner != s) & (probes >= lo[s]).all(axis=1) & (probes <= hi[s]).all(axis=1)
    others = np.zeros(len(probes))
    if near.any():
        others[near] = winding_numbers(probes[near], outward.positions, outward.triangles) - 1
    inside = np.bincount(owner, weights=others > 0.5, minlength=count)
    probed = np.bincount(owner, minlength=count)
    contained = inside >= np.maximum(probed, 1)
    cavity = contained & (volume < 0) & ~drop
    flip = (volume < 0) & ~cavity & ~drop
    sign = np.where(cavity, -1, 1) * ~drop
    built: dict[int, manifold3d.Manifold] = {}
    expected = np.abs(volume[~drop & ~cavity]).sum() - np.abs(volume[cavity]).sum()
    # Shells whose bounding boxes are apart cannot overlap: then the union (and the shells' manifolds, which cost
    # about as much) need not be built to know.
    shell_lo, shell_hi = lo, hi
    lo, hi = lo[sign != 0], hi[sign != 0]
    boxes_meet = ((lo[:, None] < hi[None]) & (lo[None] < hi[:, None])).all(axis=2)
    np.fill_diagonal(boxes_meet, False)
    united, overlap = None, False
    if boxes_meet.any():
        united = unite(surface.positions, surface.triangles, label, sign, prim=prim, built=built)
        overlap = abs(united.volume() - expected) > 1e-9 * max(abs(expected), size ** 3)
    solids = np.flatnonzero(sign > 0)
    # Flat contacts found without distance queries are welded without a boolean; anything else is measured
    # (touching_shells), welded when flat after all, else bridged by slabs and united.
    fused, contacts, touching = None, [], np.zeros((0, 2), dtype=np.int64)
    weldable = not overlap and not cavity.any()
    near = near_pairs(kept_label, solids, shell_lo, shell_hi, limits.max_gap * size)
    flat = flat_contacts(outward, near, boxes, size=size, limits=limits) if weldable else None
    if flat:
        fused = weld_flat_contacts(outward, flat, size=size, limits=limits)
        touching = np.array([c.shells for c in flat], dtype=np.int64).reshape(-1, 2)
    if fused is None and flat != []:
        contacts = touching_shells(outward, near, boxes, size=size, limits=limits)
        planes = [plane_of(outward, kept_label, c, size=size, limits=limits) for c in contacts] if weldable else []
        if contacts and planes and all(p is not None for p in planes):
            fused = weld_flat_contacts(outward, planes, size=size, limits=limits)
        touching = np.array([c.shells for c in contacts], dtype=np.int64).reshape(-1, 2)
    if contacts and fused is None:
        slabs = [c.slab(outward.positions, outward.triangles, limits.overlap * size) for c in contacts]
        valid = [slab is not None and slab.volume() > 0 for slab in slabs]
        contacts = [c for c, ok in zip(contacts, valid) if ok]
        bridged = unite(surface.positions, surface.triangles, label, sign, prim=prim,
                        bridges=[slab for slab, ok in zip(slabs, valid) if ok], built=built)
        apart = len(united.decompose()) if overlap else len(solids)  # without overlap the union is the shells
        if not (contacts and len(bridged.decompose()) < apart):  # the slabs joined nothing the union leaves apart
            contacts = []
        united = bridged if contacts else united
        touching = np.array([c.shells for c in contacts], dtype=np.int64).reshape(-1, 2)
    if fused is not None:
        return ShellPlan(flip, drop, cavity, None, overlap, touching, fused[2], fused[:2])
    if not overlap and not contacts:
        united = None
    return ShellPlan(flip, drop, cavity, united, overlap, touching, max((c.widest for c in contacts), default=0.0))


def _face_boxes(surface: Surface) -> tuple[np.ndarray, np.ndarray]:
    """(t, 3) lower and (t, 3) upper corners of every face's bounding box."""
    a, b, c = (surface.positions[surface.triangles[:, k]] for k in range(3))
    return np.minimum(np.minimum(a, b), c), np.maximum(np.maximum(a, b), c)


def _boxes_meet(lo: np.ndarray, hi: np.ndarray, box_lo: np.ndarray, box_hi: np.ndarray) -> np.ndarray:
    """(n,) bool: the boxes [lo, hi] ((n, 3) each) that meet the box [box_lo, box_hi]."""
    meet = np.ones(len(lo), dtype=bool)
    for k in range(3):  # axis by axis: several times faster than .all(axis=1) over (n, 3) comparisons
        meet &= (hi[:, k] >= box_lo[k]) & (lo[:, k] <= box_hi[k])
    return meet


def _boxes_within(lo: np.ndarray, hi: np.ndarray, box_lo: np.ndarray, box_hi: np.ndarray) -> np.ndarray:
    """(n,) bool: the boxes [lo, hi] ((n, 3) each) that lie within the box [box_lo, box_hi]."""
    within = np.ones(len(lo), dtype=bool)
    for k in range(3):
        within &= (lo[:, k] >= box_lo[k]) & (hi[:, k] <= box_hi[k])
    return within


def _shell_boxes(boxes: tuple[np.ndarray, np.ndarray], label: np.ndarray, count: int) -> tuple[np.ndarray, np.ndarray]:
    """(count, 3) lower and upper corners of each shell's bounding box, from its faces' (`_face_boxes`)."""
    lo, hi = np.full((count, 3), np.inf), np.full((count, 3), -np.inf)
    order = np.argsort(label, kind="stable")
    ordered = label[order]
    starts = np.flatnonzero(np.concatenate([[True], ordered[1:] != ordered[:-1]]))
    lo[ordered[starts]] = np.minimum.reduceat(boxes[0][order], starts)
    hi[ordered[starts]] = np.maximum.reduceat(boxes[1][order], starts)
    return lo, hi


@dataclass(frozen=True)
class Contact:
    """Two outward shells whose surfaces come within the fusing tolerance of each other.

    shells:   (own, other)
    facing:   the faces of `own` that face `other` across the gap (the side with more facing area)
    distance: (v,) for each side, own's vertices near the contact, then other's: their distance to the other
              shell's faces (NaN where not measured)
    widest:   the widest gap across the facing faces
    pillars:  where no face lies wholly within the gap (a motor's long sides in its mount): the solid that bridges
              it, one prism across the gap per face on the part of it that lies within (`_pillars`); else None
    """

    shells: tuple[int, int]
    facing: np.ndarray
    distance: tuple[np.ndarray, np.ndarray]
    widest: float
    pillars: manifold3d.Manifold | None = None

    def slab(self, positions: np.ndarray, triangles: np.ndarray, overlap: float) -> manifold3d.Manifold | None:
        """The solid that bridges the gap: the facing faces' `_slab`, or the pillars."""
        if self.pillars is not None:
            return self.pillars
        return _slab(positions, triangles[self.facing], self.facing, self.distance[0], overlap)


@dataclass(frozen=True)
class NearPairs:
    """Outward shells whose bounding boxes come within the fusing tolerance of each other: `pairs` (i, j) of
    positions in `shells` (their ids), and each shell's `faces` and box corners `lo`, `hi` ((len(shells), 3)). What
    `flat_contacts` and `touching_shells` examine."""

    shells: np.ndarray
    pairs: list[tuple[int, int]]
    faces: list[np.ndarray]
    lo: np.ndarray
    hi: np.ndarray


def near_pairs(label: np.ndarray, shells: np.ndarray, shell_lo: np.ndarray, shell_hi: np.ndarray,
               tolerance: float) -> NearPairs:
    """The NearPairs of `shells` (ids; `label` gives each face's), from every shell's box (`_shell_boxes`)."""
    lo, hi = shell_lo[shells], shell_hi[shells]
    pairs = [(int(i), int(j)) for i, j in zip(*np.triu_indices(len(shells), 1))
             if not ((lo[i] > hi[j] + tolerance).any() or (lo[j] > hi[i] + tolerance).any())]
    return NearPairs(shells, pairs, [np.flatnonzero(label == s) for s in shells], lo, hi)


def touching_shells(outward: Surface, near: NearPairs, boxes: tuple[np.ndarray, np.ndarray], *, size: float,
                    limits: RepairLimits) -> list[Contact]:
    """The pairs of outward shells whose surfaces come within `limits.max_gap` x size of each other (stacked parts
    that touch without overlapping: a rook's rings), each with the faces of one side that face the other: from the
    side whose faces cover more of the contact (a cap fanned from its rim has no corner inside the contact, the
    other side's faces do). `boxes`: `_face_boxes(outward)`."""
    tolerance = limits.max_gap * size
    shells, faces, lo, hi = near.shells, near.faces, near.lo, near.hi
    contacts = []
    for i, j in near.pairs:
        sides = [_facing_faces(outward, boxes, faces[a], (lo[a], hi[a]), faces[b], tolerance)
                 for a, b in ((i, j), (j, i))]
        area = [np.linalg.norm(_face_normals(outward.positions, outward.triangles[f]), axis=1).sum()
                for f, _ in sides]
        side = int(np.argmax(area))
        facing = sides[side][0]
        own, other = (shells[i], shells[j]) if side == 0 else (shells[j], shells[i])
        distance = (sides[side][1], sides[1 - side][1])
        if len(facing):
            widest = float(distance[0][np.unique(outward.triangles[facing])].max())
            contacts.append(Contact((int(own), int(other)), facing, distance, widest))
            continue
        found = [_pillars(outward, boxes, faces[a], (lo[a], hi[a]), faces[b], tolerance)
                 for a, b in ((i, j), (j, i))]
        side = int(np.argmax([0.0 if f is None else f[0].volume() for f in found]))
        if found[side] is not None:
            pillars, parents, widest = found[side]
            own, other = (shells[i], shells[j]) if side == 0 else (shells[j], shells[i])
            contacts.append(Contact((int(own), int(other)), parents, distance, widest, pillars))
    return contacts


def _facing_faces(outward: Surface, boxes: tuple[np.ndarray, np.ndarray], own: np.ndarray,
                  own_box: tuple[np.ndarray, np.ndarray], other: np.ndarray,
                  tolerance: float) -> tuple[np.ndarray, np.ndarray]:
    """Faces `own` whose corners all lie within `tolerance` of the faces `other` and whose normal opposes theirs at
    the nearest points, and (v,) each vertex's distance to theirs (NaN where not measured). `boxes`: (t, 3) lower
    and upper corners of every face's bounding box; `own_box`: that of all of `own`."""
    positions = outward.positions
    face_lo, face_hi = boxes
    gap = np.full(len(positions), np.nan)
    # Only what lies within the other's bounding box (grown by the tolerance) can be near: a stack's shells meet in
    # a thin layer, so this keeps the distance queries to the contact.
    mine_lo, mine_hi = own_box[0] - tolerance, own_box[1] + tolerance
    other = other[_boxes_meet(face_lo[other], face_hi[other], mine_lo, mine_hi)]
    if len(other) == 0:
        return own[:0], gap
    their_lo, their_hi = face_lo[other].min(axis=0) - tolerance, face_hi[other].max(axis=0) + tolerance
    own = own[_boxes_within(face_lo[own], face_hi[own], their_lo, their_hi)]
    other = outward.triangles[other]
    if len(own) == 0:
        return own, gap
    used = np.zeros(len(positions), dtype=bool)  # the vertices of own, in order (np.unique without a sort)
    used[outward.triangles[own].ravel()] = True
    used = np.flatnonzero(used)
    squared, nearest, _ = igl.point_mesh_squared_distance(positions[used], positions, other)
    gap[used] = np.sqrt(squared)
    near = np.zeros(len(positions), dtype=bool)
    near[used[gap[used] <= tolerance]] = True
    faces = own[near[outward.triangles[own]].all(axis=1)]
    nearest_face = np.zeros(len(positions), dtype=np.int64)
    nearest_face[used] = nearest
    normal = _unit(_face_normals(positions, outward.triangles[faces]))
    their_normal = _unit(_face_normals(positions, other[nearest_face[outward.triangles[faces]].ravel()]))
    opposed = np.einsum("kj,kcj->kc", normal, their_normal.reshape(-1, 3, 3)).max(axis=1) < -0.5
    # A corner on the rim of a flush contact (equal caps) is as near the other's wall as its cap, and may name the
    # wall: such a face is judged by its centre instead.
    doubtful = np.flatnonzero(~opposed)
    if len(doubtful):
        centres = positions[outward.triangles[faces[doubtful]]].mean(axis=1)
        _, nearest, _ = igl.point_mesh_squared_distance(centres, positions, other)
        their = _unit(_face_normals(positions, other[nearest]))
        opposed[doubtful] = np.einsum("kj,kj->k", normal[doubtful], their) < -0.5
    return faces[opposed], gap


# Midpoint subdivisions of the faces near another shell where none lies wholly within the gap: down to 1/64 of a
# face, so that a contact band an eighth of a face long holds whole parts. At most _REFINED_FACES parts at a level.
_CONTACT_LEVELS = 3
_REFINED_FACES = 200_000
# A pillar's outline: the hull of a face's parts within the gap, shrunk about its centre, so that it stays off the
# face's edges (where its walls would cut the faces beside it a rounding error apart: triangles float32 flattens).
_PILLAR_SHRINK = 0.8


def _pillars(outward: Surface, boxes: tuple[np.ndarray, np.ndarray], own: np.ndarray,
             own_box: tuple[np.ndarray, np.ndarray], other: np.ndarray,
             tolerance: float) -> tuple[manifold3d.Manifold, np.ndarray, float] | None:
    """For a contact that covers only part of each face near it (a cylinder in a sleeve of long side faces), where
    `_facing_faces` finds no face: the faces of `own` subdivided near `other` (`_split`) and, per face, the hull of
    its parts that lie within `tolerance` of `other` and face it, as a prism along the face's normal reaching half the
    widest gap into either shell (so that its caps lie well inside them and only its walls cross their surfaces).
    (the prisms' union, face IDs their faces; the faces; the widest gap), or None."""
    positions, triangles = outward.positions, outward.triangles
    face_lo, face_hi = boxes
    other = other[_boxes_meet(face_lo[other], face_hi[other], own_box[0] - tolerance, own_box[1] + tolerance)]
    if len(other) == 0:
        return None
    own = own[_boxes_meet(face_lo[own], face_hi[own], face_lo[other].min(axis=0) - tolerance,
                          face_hi[other].max(axis=0) + tolerance)]
    if len(own) == 0:
        return None
    their = np.ascontiguousarray(triangles[other])
    corners, parent = positions[triangles[own]], np.arange(len(own))
    # A triangle can come within the tolerance only if its centre does within the tolerance and its reach: each level
    # keeps those and splits them in four at their edge midpoints, so only the faces' parts near the contact multiply.
    for level in range(_CONTACT_LEVELS + 1):
        centre = corners.mean(axis=1)
        reach = np.linalg.norm(corners - centre[:, None], axis=2).max(axis=1)
        close = np.sqrt(igl.point_mesh_squared_distance(centre, positions, their)[0]) <= tolerance + reach
        corners, parent = corners[close], parent[close]
        if len(corners) == 0 or level == _CONTACT_LEVELS or 4 * len(corners) > _REFINED_FACES:
            break
        corners, parent = _split(corners), np.tile(parent, 4)
    if len(corners) == 0:
        return None
    squared, nearest, _ = igl.point_mesh_squared_distance(corners.reshape(-1, 3), positions, their)
    gap, nearest = np.sqrt(squared).reshape(-1, 3), nearest.reshape(-1, 3)
    normal = _unit(_face_normals(positions, triangles[own]))
    their_normal = _unit(_face_normals(positions, their))
    near = (gap <= tolerance).all(axis=1)
    near &= np.einsum("kj,kcj->kc", normal[parent], their_normal[nearest]).max(axis=1) < -0.5
    if not near.any():
        return None
    corners, parent = corners[near], parent[near]
    widest = float(gap[near].max())
    order = np.argsort(parent, kind="stable")
    faces, starts = np.unique(parent[order], return_index=True)
    pillars = [(_pillar(np.unique(on_face.reshape(-1, 3), axis=0), normal[f], widest, own[f]), own[f])
               for f, on_face in zip(faces, np.split(corners[order], starts[1:]))]
    pillars = [(pillar, face) for pillar, face in pillars if pillar is not None]
    if not pillars:
        return None
    union = manifold3d.Manifold.batch_boolean([pillar for pillar, _ in pillars], manifold3d.OpType.Add)
    return union, np.array([face for _, face in pillars]), widest


def _pillar(points: np.ndarray, normal: np.ndarray, gap: float, face: int) -> manifold3d.Manifold | None:
    """The prism on the hull of `points` (on one face, whose unit normal is `normal`), shrunk by `_PILLAR_SHRINK`
    about its centre, from half the gap inside the face to half the gap past the gap; face ID `face`. None where
    the points span no area."""
    u = _unit(np.cross(normal, np.eye(3)[np.argmin(np.abs(normal))])[None])[0]
    v = np.cross(normal, u)  # (u, v, normal) right-handed: the hull runs counter-clockwise seen from outside
    origin = points.mean(axis=0)
    flat = np.stack([(points - origin) @ u, (points - origin) @ v], axis=1)
    try:
        loop = flat[ConvexHull(flat).vertices]
    except QhullError:
        return None
    loop = loop.mean(axis=0) + _PILLAR_SHRINK * (loop - loop.mean(axis=0))
    base = origin + loop[:, :1] * u + loop[:, 1:] * v
    n = len(loop)
    caps = np.stack([np.zeros(n - 2, dtype=np.int64), np.arange(1, n - 1), np.arange(2, n)], axis=1)
    rim = np.stack([np.arange(n), np.roll(np.arange(n), -1)], axis=1)
    return _extrusion(base - normal * gap / 2, base + normal * gap * 1.5, caps, rim,
                      np.full(2 * len(caps), face), np.full(n, face))


def _split(corners: np.ndarray) -> np.ndarray:
    """(4k, 3, 3) the triangles (k, 3, 3) split in four at their edge midpoints, each kind of child in a block."""
    a, b, c = corners[:, 0], corners[:, 1], corners[:, 2]
    ab, bc, ca = (a + b) / 2, (b + c) / 2, (c + a) / 2
    return np.concatenate([np.stack(t, axis=1) for t in ((a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca))])


@dataclass(frozen=True)
class FlatContact:
    """Two touching shells whose contact is flat: `shells[0]`'s cap lies on the plane {p: p @ axis = level}, its
    outward normal `axis` pointing at `shells[1]`, whose cap faces it across the gap. `caps`: the faces of each
    shell's cap that can reach the other (its faces near the other on the plane, or the gap above it)."""

    shells: tuple[int, int]
    axis: np.ndarray
    level: float
    caps: tuple[np.ndarray, np.ndarray]


def flat_contacts(outward: Surface, near: NearPairs, boxes: tuple[np.ndarray, np.ndarray], *, size: float,
                  limits: RepairLimits) -> list[FlatContact] | None:
    """The contacts between outward shells whose boxes come within `limits.max_gap` x size, when every one of them
    is a clean flat contact (caps on caps, as stacked parts meet) found from the faces near it without measuring
    distances over the caps; None when any pair is anything else (curved, interlocking, or near in more than one
    place): `touching_shells` measures those. `boxes`: `_face_boxes(outward)`."""
    tolerance, flat = limits.max_gap * size, limits.overlap * size / 4
    faces, lo, hi = near.faces, near.lo, near.hi
    contacts = []
    for i, j in near.pairs:
        close = [f[_boxes_meet(boxes[0][f], boxes[1][f], lo[k] - tolerance, hi[k] + tolerance)]
                 for f, k in ((faces[i], j), (faces[j], i))]
        found = _flat_contact_plane(outward, close[0], close[1], tolerance, flat)
        if found is None:
            return None
        contacts.append(FlatContact((int(near.shells[i]), int(near.shells[j])), *found))
    return contacts


def _flat_contact_plane(outward: Surface, near_i: np.ndarray, near_j: np.ndarray, tolerance: float,
                        flat: float) -> tuple[np.ndarray, float, tuple[np.ndarray, np.ndarray]] | None:
    """(axis, level, caps) of the flat contact between the faces `near_i` of one shell and `near_j` of the other
    (each shell's faces whose boxes meet the other's), or None unless: i's largest flat patch of one direction faces a
    flat patch of j within the tolerance, both shells lie on their own side of it, and nothing else of either comes
    within the tolerance of the plane or of the other shell."""
    positions, triangles = outward.positions, outward.triangles
    if len(near_i) == 0 or len(near_j) == 0:
        return None
    normal = _face_normals(positions, triangles[near_i])
    length = np.linalg.norm(normal, axis=1)
    # Faces grouped by direction (to 1e-6; one sorted int64 key per face), the largest group by area.
    direction = np.round(normal / np.maximum(length, 1e-300)[:, None] * 1e6).astype(np.int64) + 1_000_000
    _, group, _ = unique_rows(direction)
    largest = group == np.argmax(np.bincount(group, weights=length))
    axis = _unit(normal[largest].sum(axis=0, keepdims=True))[0]
    height_i = positions[triangles[near_i]] @ axis
    level = float(np.median(height_i[largest]))
    height_i, height_j = height_i - level, positions[triangles[near_j]] @ axis - level
    cap_i = largest & (np.abs(height_i) <= flat).all(axis=1)
    normal_j = _face_normals(positions, triangles[near_j])
    cap_j = ((normal_j @ axis < -0.5 * np.linalg.norm(normal_j, axis=1)) & (height_j >= -flat).all(axis=1)
             & (height_j <= tolerance + flat).all(axis=1))
    if not cap_i.any() or not cap_j.any() or np.ptp(height_j[cap_j]) > flat:
        return None
    gap = float(height_j[cap_j].mean())
    if height_i.max() > flat or height_j.min() < gap - flat:
        return None  # one pokes past the other's cap
    # Off the caps, each shell keeps clear of the contact layer and of the other shell.
    off_i, off_j = _off_cap(triangles, near_i, cap_i, len(positions)), _off_cap(triangles, near_j, cap_j, len(positions))
    if (positions[off_i] @ axis - level > -tolerance).any() or (positions[off_j] @ axis - level < gap + tolerance).any():
        return None
    for points, others in ((off_i, near_j[~cap_j]), (off_j, near_i[~cap_i])):
        if len(points) and len(others):
            squared, _, _ = igl.point_mesh_squared_distance(positions[points], positions,
                                                            np.ascontiguousarray(triangles[others]))
            if squared.min() <= tolerance ** 2:
                return None
    return axis, level, (near_i[cap_i], near_j[cap_j])


def _off_cap(triangles: np.ndarray, faces: np.ndarray, cap: np.ndarray, count: int) -> np.ndarray:
    """The vertices of `faces` that no face of the cap (a bool mask over them) uses."""
    used, on_cap = np.zeros(count, dtype=bool), np.zeros(count, dtype=bool)
    used[triangles[faces].ravel()] = True
    on_cap[triangles[faces[cap]].ravel()] = True
    return np.flatnonzero(used & ~on_cap)


def plane_of(outward: Surface, label: np.ndarray, contact: Contact, *, size: float,
             limits: RepairLimits) -> FlatContact | None:
    """The flat contact a measured contact is, when its facing faces lie on one plane: the caps are each shell's
    faces that face the other on that plane (the other's within the gap of it)."""
    if contact.pillars is not None:
        return None  # the contact covers parts of faces: no cap of whole faces to weld
    positions, triangles = outward.positions, outward.triangles
    flat = limits.overlap * size / 4
    patch = triangles[contact.facing]
    axis = _unit(_face_normals(positions, patch).sum(axis=0, keepdims=True))[0]
    height = positions[np.unique(patch)] @ axis
    if not axis.any() or np.ptp(height) > flat:
        return None
    level = float(height.mean())
    vertex_height = positions @ axis - level  # per vertex: cheaper than per corner
    caps = []
    for shell, toward, reach in ((contact.shells[0], 1.0, flat), (contact.shells[1], -1.0, limits.max_gap * size
                                                                  + flat)):
        faces = np.flatnonzero(label == shell)
        height = vertex_height[triangles[faces]]
        faces = faces[(height >= -flat).all(axis=1) & (height <= reach).all(axis=1)]
        normal = _face_normals(positions, triangles[faces])
        cap = faces[toward * (normal @ axis) > 0.5 * np.linalg.norm(normal, axis=1)]
        if len(cap) == 0 or np.ptp(vertex_height[triangles[cap]]) > flat:
            return None
        caps.append(cap)
    return FlatContact(contact.shells, axis, level, (caps[0], caps[1]))


def weld_flat_contacts(outward: Surface, contacts: list[FlatContact], *, size: float,
                       limits: RepairLimits) -> tuple[Surface, EdgeCensus, float] | None:
    """Touching outward shells fused without a boolean, where every contact is flat and one cap lies inside the
    other (stacked parts: a rook's rings on its tower; legs under a table top) or both outlines match vertex for
    vertex (stacked equal crates). The larger cap keeps the faces that stay clear of the smaller caps' outlines;
    the band between them and those outlines is triangulated from their edges (manifold3d.triangulate), the smaller
    caps are dropped and their rims moved onto the larger cap's plane (by the gap). Matching outlines are merged:
    both caps go, the rims become one. The band's corner attributes are interpolated on the larger cap's faces.

    Returns the fused surface, its edge census and the widest gap, or None when a contact is not like that or the
    result is not closed and manifold: the slab union fuses those."""
    flat = limits.overlap * size / 4
    moved, keep = outward.positions.copy(), np.ones(len(outward.triangles), dtype=bool)
    remap = np.arange(len(moved))
    bands, sources, gaps = [], [], []
    for big, smalls, normal in _caps_on_planes(outward, contacts, flat):  # each reads the faces as authored
        welded = _weld_nested_caps(outward, big, smalls, normal, flat, limits.max_gap * size, moved, keep, remap)
        if welded is None:
            return None
        bands.append(welded[0])
        sources.append(welded[1])
        gaps.append(welded[2])
    band, source = np.concatenate(bands), np.concatenate(sources)
    points = moved[band].reshape(-1, 1, 3)
    uvs = _interpolate(outward, outward.uvs, source.ravel(), points)
    normals = _interpolate(outward, outward.normals, source.ravel(), points)
    fused = replace(outward, positions=moved, triangles=remap[outward.triangles]).take(keep).extend(
        band, outward.owner[source[:, 0]], None if uvs is None else uvs.reshape(-1, 3, 2),
        None if normals is None else _unit(normals.reshape(-1, 3)).reshape(-1, 3, 3))
    census = edge_census(fused.triangles)
    if (census.uses != 2).any() or (census.forward != 1).any():
        log.debug("welding %d flat contacts left open or non-manifold edges: the slab union fuses them", len(contacts))
        return None
    return fused, census, max(gaps)


def _caps_on_planes(outward: Surface, contacts: list[FlatContact],
                    flat: float) -> list[tuple[np.ndarray, list[np.ndarray], np.ndarray]]:
    """The contacts' caps as (larger cap, the smaller caps on it, its outward normal): contacts whose larger caps
    lie on one plane of one shell (parts standing on one top) share that cap, the union of their faces of it. Of
    two nested caps the one holding the other has more area."""
    positions, triangles = outward.positions, outward.triangles
    groups: list[tuple[int, np.ndarray, float, list[np.ndarray], list[np.ndarray]]] = []
    for contact in contacts:
        areas = [np.linalg.norm(_face_normals(positions, triangles[cap]), axis=1).sum() for cap in contact.caps]
        big = int(np.argmax(areas))
        normal = contact.axis if big == 0 else -contact.axis
        level = float(np.mean(positions[triangles[contact.caps[big]]] @ normal))
        for shell, axis, at, bigs, smalls in groups:
            if shell == contact.shells[big] and axis @ normal > 1 - 1e-9 and abs(at - level) <= flat:
                bigs.append(contact.caps[big])
                smalls.append(contact.caps[1 - big])
                break
        else:
            groups.append((contact.shells[big], normal, level, [contact.caps[big]], [contact.caps[1 - big]]))
    return [(np.unique(np.concatenate(bigs)), smalls, axis) for _, axis, _, bigs, smalls in groups]


def _weld_nested_caps(outward: Surface, big: np.ndarray, smalls: list[np.ndarray], normal: np.ndarray, flat: float,
                      tolerance: float, moved: np.ndarray, keep: np.ndarray,
                      remap: np.ndarray) -> tuple[np.ndarray, np.ndarray, float] | None:
    """Weld the caps `smalls` (faces each) onto the cap `big` (faces, facing along `normal`) when their outlines lie
    inside it, apart from each other, or one matches big's vertex for vertex, as `weld_flat_contacts` says: clears
    the faces it drops in `keep`, moves the small rims onto big's plane in `moved` (or merges a matching one in
    `remap`), and returns the band (b, 3), per corner the big-cap face to interpolate its attributes on (b, 3), and
    the widest gap. All tests are in the plane."""
    positions, triangles = outward.positions, outward.triangles
    big_level = float(np.mean(positions[triangles[big]] @ normal))
    small_edges = [_open_edges(triangles[small])[0] for small in smalls]
    each_loops = [_simple_loops(edges) for edges in small_edges]
    if any(loops is None for loops in each_loops) or not keep[big].all() or \
            not all(keep[small].all() for small in smalls):
        return None  # loops that touch, or a cap another contact already welded
    small_loops = [loop for loops in each_loops for loop in loops]
    rims = [np.concatenate(loops) for loops in each_loops]
    rim = np.concatenate(rims)
    gap = max(abs(float(np.mean(positions[r] @ normal) - big_level)) for r in rims)
    big_census = edge_census(triangles[big])  # the cap's own edges: its outline, and its regions below
    big_edges = _open_edges(triangles[big], big_census)[0]
    if len(smalls) == 1 and _merge_equal_outlines(positions, big, smalls[0], big_edges, small_edges[0], rim, normal,
                                                  tolerance, keep, remap):
        return np.zeros((0, 3), dtype=np.int64), np.zeros((0, 3), dtype=np.int64), gap
    u = _unit(np.cross(normal, np.eye(3)[np.argmin(np.abs(normal))])[None])[0]
    frame = np.stack([u, np.cross(normal, u)], axis=1)  # right-handed about normal
    margin = 4 * flat
    big_loops = _simple_loops(big_edges)
    # The small outlines lie inside the big cap, clear of its outline and of each other.
    if big_loops is None or not _placed(positions[rim] @ frame, positions, big_loops, frame, margin, inside=True):
        return None
    for k, own in enumerate(rims):
        others = [loop for j, loops in enumerate(each_loops) if j != k for loop in loops]
        if others and not _placed(positions[own] @ frame, positions, others, frame, margin, inside=False):
            return None
    # A big-cap face is kept when it cannot reach the small outline and lies outside it: its box misses the
    # outline's, or each corner lies farther from the outline than the face's longest edge and the faces so far
    # from it that it meets (a region the outline does not cross) lie outside.
    corners = positions[triangles[big]]
    grow = gap + margin  # across the gap too: the outlines lie the gap off the big cap's plane
    lo, hi = positions[rim].min(axis=0) - grow, positions[rim].max(axis=0) + grow
    apart = (corners.min(axis=1) > hi).any(axis=1) | (corners.max(axis=1) < lo).any(axis=1)
    vertices = np.unique(triangles[big[~apart]])
    longest = np.linalg.norm(corners - corners[:, [1, 2, 0]], axis=2).max(axis=1)
    reach = np.full(len(positions), -np.inf)
    reach[vertices] = _outline_distance(positions[vertices] @ frame, positions, small_loops, frame,
                                        beyond=float(longest.max()) + margin)
    far = ~apart & (reach[triangles[big]] >= (longest + margin)[:, None]).all(axis=1)
    removed = ~apart & ~far
    near_outline = big[removed]
    if far.any():
        _, first, region = np.unique(_face_regions(big_census, far)[far], return_index=True, return_inverse=True)
        inside = _inside(positions[triangles[big[far]][first, 0]] @ frame, positions, small_loops, frame)
        removed[far] = inside[region.ravel()]
    # The removed faces' outline: their edges that no other removed face shares.
    removed_uses = np.bincount(big_census.inverse, weights=np.repeat(removed, 3), minlength=len(big_census.uses))
    directed = triangles[big][:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    outer_edges = directed[np.repeat(removed, 3) & (removed_uses[big_census.inverse] == 1)]
    removed = big[removed]
    outer_loops = _simple_loops(outer_edges) if len(removed) else None
    if outer_loops is None:
        return None
    loops = outer_loops + small_loops  # the outer loops run counter-clockwise about normal, the small rim clockwise
    order = np.concatenate(loops)
    band = np.asarray(manifold3d.triangulate([np.ascontiguousarray(positions[loop] @ frame) for loop in loops]),
                      dtype=np.int64)
    flat_points = positions[order] @ frame
    a, b, c = (flat_points[band[:, k]] for k in range(3)) if len(band) else (np.zeros((0, 2)),) * 3
    area = (b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0]
    outline = 2 * sum(_polygon_area(positions[loop] @ frame, flat_points[0]) for loop in loops)
    if len(band) == 0 or (area <= 0).any() or abs(area.sum() - outline) > 1e-9 * abs(outline):
        return None  # the outlines cross or touch: the triangulation overlaps itself
    band = order[band]
    moved[rim] -= np.outer(positions[rim] @ normal - big_level, normal)
    keep[removed] = False
    for small in smalls:
        keep[small] = False
    # Corner attributes from the big cap: a removed face at each of its vertices, at the rim's the nearest of those
    # near the outline.
    source = np.zeros(len(positions), dtype=np.int64)
    source[triangles[removed].ravel()] = np.repeat(removed, 3)
    nearest = cKDTree(positions[triangles[near_outline]].mean(axis=1)).query(positions[rim])[1]
    source[rim] = near_outline[nearest]
    return band, source[band], gap


def _placed(points: np.ndarray, positions: np.ndarray, loops: list[np.ndarray], frame: np.ndarray, margin: float,
            *, inside: bool) -> bool:
    """Whether every 2D point lies inside (or, `inside=False`, outside) the loops and farther than `margin` from
    their edges."""
    return bool((_inside(points, positions, loops, frame) == inside).all() and
                (_outline_distance(points, positions, loops, frame, exact=margin) > margin).all())


def _inside(points: np.ndarray, positions: np.ndarray, loops: list[np.ndarray], frame: np.ndarray) -> np.ndarray:
    """(p,) bool: 2D points inside the region the closed loops bound (even-odd rule), in the plane `frame`."""
    start = np.concatenate([positions[loop] @ frame for loop in loops])
    end = np.concatenate([positions[np.roll(loop, -1)] @ frame for loop in loops])
    inside = np.zeros(len(points), dtype=bool)
    step = max(1, 2 ** 22 // len(start))  # points per block: a few million point-edge pairs at a time
    for first in range(0, len(points), step):
        x, y = points[first:first + step, :1], points[first:first + step, 1:]
        spans = (start[None, :, 1] > y) != (end[None, :, 1] > y)
        rise = np.where(spans, end[None, :, 1] - start[None, :, 1], 1.0)
        crossing = start[None, :, 0] + (y - start[None, :, 1]) * (end[None, :, 0] - start[None, :, 0]) / rise
        inside[first:first + step] = (spans & (x < crossing)).sum(axis=1) % 2 == 1
    return inside


def _outline_distance(points: np.ndarray, positions: np.ndarray, loops: list[np.ndarray], frame: np.ndarray,
                      exact: float | None = None, beyond: float = np.inf) -> np.ndarray:
    """(p,) a lower bound on each 2D point's distance to the loops' edges: to their nearest vertex less half the
    longest edge (a k-d tree query, where exact distances would pair every point with every edge); inf for points
    farther than `beyond` (the query stops there). With `exact`, the points whose bound is not above it get their
    exact distance (when there are not too many of them)."""
    start = np.concatenate([positions[loop] @ frame for loop in loops])
    edge = np.concatenate([positions[np.roll(loop, -1)] @ frame for loop in loops]) - start
    half = float(np.linalg.norm(edge, axis=1).max()) / 2
    bound = cKDTree(start).query(points, distance_upper_bound=beyond + half)[0] - half
    doubtful = np.flatnonzero(bound <= exact) if exact is not None else np.zeros(0, dtype=np.int64)
    for k in doubtful if len(doubtful) * len(edge) <= 2 ** 22 else ():
        along = np.clip(np.einsum("ej,ej->e", points[k] - start, edge) / np.maximum((edge ** 2).sum(axis=1), 1e-300),
                        0.0, 1.0)
        bound[k] = np.linalg.norm(start + along[:, None] * edge - points[k], axis=1).min()
    return bound


def _face_regions(census: EdgeCensus, faces: np.ndarray) -> np.ndarray:
    """(t,) the connected region of each face of a patch (its `census`) through edges shared by two of the faces
    in the bool mask `faces`, numbered 0.."""
    shared = np.flatnonzero(census.uses == 2)
    f, g = census.rows[census.starts[shared]] // 3, census.rows[census.starts[shared] + 1] // 3
    both = faces[f] & faces[g]
    return connected_components(coo_matrix((np.ones(both.sum()), (f[both], g[both])), shape=(len(faces),) * 2),
                                directed=False)[1]


def _merge_equal_outlines(positions: np.ndarray, big: np.ndarray, small: np.ndarray, big_edges: np.ndarray,
                          small_edges: np.ndarray, rim: np.ndarray, normal: np.ndarray, tolerance: float,
                          keep: np.ndarray, remap: np.ndarray) -> bool:
    """When the two caps' outlines match (each small-rim vertex within `tolerance` of its own big-rim vertex in the
    plane, edge for edge), drop both caps and send the small rim's vertices to the big rim's in `remap`: the two
    shells' walls then share the rim's edges. False (nothing done) otherwise."""
    if len(big_edges) != len(small_edges):
        return False
    big_rim = np.unique(big_edges)
    if len(big_rim) != len(rim):
        return False
    flat_big = positions[big_rim] - np.outer(positions[big_rim] @ normal, normal)
    flat_small = positions[rim] - np.outer(positions[rim] @ normal, normal)
    apart, match = cKDTree(flat_big).query(flat_small)
    if (apart > tolerance).any() or len(np.unique(match)) != len(rim):
        return False
    to_big = dict(zip(rim.tolist(), big_rim[match].tolist()))
    merged = {(to_big[b], to_big[a]) for a, b in small_edges.tolist()}  # the caps face each other: edges reverse
    if merged != set(map(tuple, big_edges.tolist())):
        return False
    remap[rim] = big_rim[match]
    keep[big] = keep[small] = False
    return True


def _open_edges(triangles: np.ndarray, census: EdgeCensus | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(e, 2) the directed edges of a patch of faces that no other face of the patch shares, as its faces run, and
    (e,) the face each lies on. `census`: the patch's `edge_census`, when at hand."""
    census = edge_census(triangles) if census is None else census
    rows = np.flatnonzero(census.uses[census.inverse] == 1)
    return triangles[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)[rows], rows // 3


def _simple_loops(edges: np.ndarray) -> list[np.ndarray] | None:
    """The directed edges (e, 2) chained into closed loops of vertices, or None when a vertex starts two edges
    (loops that touch) or an edge leads nowhere."""
    following = dict(zip(edges[:, 0].tolist(), edges[:, 1].tolist()))
    if len(following) != len(edges) or not set(following.values()) <= following.keys():
        return None
    loops, seen = [], set()
    for start in edges[:, 0].tolist():
        loop = []
        while start not in seen:
            seen.add(start)
            loop.append(start)
            start = following[start]
        if loop:
            loops.append(np.array(loop, dtype=np.int64))
    return loops


def _polygon_area(points: np.ndarray, origin: np.ndarray) -> float:
    """Signed area of a closed 2D polygon (positive counter-clockwise), its points taken from `origin`: far from
    (0, 0) the shoelace's products would cancel away the digits."""
    x, y = (points - origin).T
    return float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y)) / 2


def _slab(positions: np.ndarray, patch: np.ndarray, faces: np.ndarray, gap: np.ndarray,
          overlap: float) -> manifold3d.Manifold | None:
    """The patch of faces (k, 3) extruded along its vertex normals from `overlap` inside to `overlap` past the gap
    at each vertex, closed by walls along its rim; face IDs are the patch faces it comes from, so the union carries
    their attributes. A flat patch (stacked parts: caps on caps) becomes a prism on its outline instead, with a few
    triangles per cap rather than a copy of its tessellation: the union's cost grows with its input. None where
    manifold3d rejects the slab (a patch folded over itself)."""
    vertices, local = np.unique(patch, return_inverse=True)
    local = local.reshape(-1, 3)
    normal = _face_normals(positions, patch)
    rim, rim_face = _open_edges(local)  # the rim runs as its faces do
    rim_face = faces[rim_face]
    gap = gap[vertices]
    prism = _flat_patch_prism(positions[vertices], local, normal, rim, rim_face, faces, float(gap.max()), overlap)
    if prism is not None:
        return prism
    vertex_normal = np.zeros((len(vertices), 3))
    for k in range(3):
        np.add.at(vertex_normal, local[:, k], normal)
    vertex_normal = _unit(vertex_normal)
    inner = positions[vertices] - vertex_normal * overlap
    outer = positions[vertices] + vertex_normal * (gap + overlap)[:, None]
    return _extrusion(inner, outer, local, rim, np.tile(faces, 2), rim_face)


def _flat_patch_prism(points: np.ndarray, local: np.ndarray, normal: np.ndarray, rim: np.ndarray,
                      rim_face: np.ndarray, faces: np.ndarray, gap: float,
                      overlap: float) -> manifold3d.Manifold | None:
    """The slab of a flat patch (faces `local` on `points`, all within overlap / 4 of one plane) as a prism on its
    outline: the rim loops triangulated in the plane (manifold3d.triangulate), from `overlap` below the plane to
    `gap` + `overlap` above it. None when the patch is not flat or its rim does not run in simple loops. A cap
    triangle takes the face ID of the patch face nearest its centre."""
    axis = _unit(normal.sum(axis=0, keepdims=True))[0]
    height = points @ axis
    if not axis.any() or np.ptp(height) > overlap / 4:
        return None
    on_rim, rim = np.unique(rim, return_inverse=True)  # the rim's own vertices, numbered 0..
    rim = rim.reshape(-1, 2)
    loops = _simple_loops(rim[np.argsort(rim[:, 0], kind="stable")])  # each loop from its lowest vertex
    if loops is None:
        return None  # a rim vertex with two outgoing rim edges (loops that touch): the general slab handles it
    u = _unit(np.cross(axis, np.eye(3)[np.argmin(np.abs(axis))])[None])[0]
    flat = np.stack([points[on_rim] @ u, points[on_rim] @ np.cross(axis, u)], axis=1)  # right-handed about axis
    caps = np.asarray(manifold3d.triangulate([np.ascontiguousarray(flat[loop]) for loop in loops]), dtype=np.int64)
    if len(caps) == 0:
        return None
    caps = np.concatenate(loops)[caps]
    base = points[on_rim] - np.outer(height[on_rim] - height.mean(), axis)  # on the plane
    nearest = cKDTree(points[local].mean(axis=1)).query(base[caps].mean(axis=1))[1]
    return _extrusion(base - overlap * axis, base + (gap + overlap) * axis, caps, rim, np.tile(faces[nearest], 2),
                      rim_face)


def _extrusion(inner: np.ndarray, outer: np.ndarray, caps: np.ndarray, rim: np.ndarray, cap_face: np.ndarray,
               rim_face: np.ndarray) -> manifold3d.Manifold | None:
    """A closed solid between the same triangles `caps` on vertices `inner` and `outer` (outer as they run, inner
    reversed), walled along the `rim` edges; face IDs `cap_face` (outer caps, then inner), then `rim_face` (each
    wall's two triangles). None where manifold3d rejects it (a prism that fails falls back to the general slab)."""
    n = len(inner)
    triangles = np.concatenate([caps + n, caps[:, ::-1],
                                np.stack([rim[:, 0], rim[:, 1], rim[:, 1] + n], 1),
                                np.stack([rim[:, 0], rim[:, 1] + n, rim[:, 0] + n], 1)])
    try:
        return manifold_of(manifold3d.Mesh64(np.ascontiguousarray(np.vstack([inner, outer])),
                                             np.ascontiguousarray(triangles, dtype=np.uint64),
                                             face_id=np.concatenate([cap_face, rim_face, rim_face]).astype(np.uint64)))
    except NotAManifold:
        return None


def _face_normals(positions: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(t, 3) area-weighted normals (twice the area long)."""
    a, b, c = (positions[triangles[:, k]] for k in range(3))
    return np.cross(b - a, c - a)


def _unit(vectors: np.ndarray) -> np.ndarray:
    length = np.linalg.norm(vectors, axis=1, keepdims=True)
    return np.divide(vectors, length, out=np.zeros_like(vectors), where=length > 0)


def unite(positions: np.ndarray, triangles: np.ndarray, label: np.ndarray, sign: np.ndarray, *,
          prim: str, bridges: Sequence[manifold3d.Manifold] = (),
          built: dict[int, manifold3d.Manifold] | None = None) -> manifold3d.Manifold:
    """The union of the shells with sign +1 (and of `bridges`) minus the union of those with sign -1 (0: left out),
    each taken outward whatever its winding; every face keeps its index as manifold3d face ID. `built` keeps the
    shells' manifolds between calls on the same surface."""
    solids, hollows = list(bridges), []
    built = {} if built is None else built
    for s in np.flatnonzero(sign):
        if s in built:
            (solids if sign[s] > 0 else hollows).append(built[s])
            continue
        faces = np.flatnonzero(label == s)
        used, local = np.unique(triangles[faces], return_inverse=True)
        local, points = local.reshape(-1, 3), np.ascontiguousarray(positions[used])
        a, b, c = (points[local[:, k]] for k in range(3))
        if np.einsum("ij,ij->i", a, np.cross(b, c)).sum() < 0:
            local = local[:, ::-1]
        try:
            manifold = manifold_of(manifold3d.Mesh64(points, np.ascontiguousarray(local, dtype=np.uint64),
                                                     face_id=faces.astype(np.uint64)))
        except NotAManifold as error:
            raise PrimError("not-manifold", prim, f"a closed shell of {len(faces)} faces is not a valid manifold "
                            f"for manifold3d ({error}), so overlapping shells cannot be checked or united; union the "
                            "shells in the DCC") from None
        built[s] = manifold
        (solids if sign[s] > 0 else hollows).append(manifold)
    result = manifold3d.Manifold.batch_boolean(solids, manifold3d.OpType.Add)
    if hollows:
        result = result - manifold3d.Manifold.batch_boolean(hollows, manifold3d.OpType.Add)
    return result


def united_surface(surface: Surface, united: manifold3d.Manifold) -> Surface:
    """The manifold3d union as a Surface; UVs and normals interpolated on the faces they came from."""
    out = united.to_mesh64()
    positions = np.asarray(out.vert_properties, dtype=np.float64)[:, :3].copy()
    triangles = np.asarray(out.tri_verts, dtype=np.int64).reshape(-1, 3)
    source = np.asarray(out.face_id, dtype=np.int64)
    # Weights come from positions on the source face as authored, so reversed shells need nothing.
    uvs = _interpolate(surface, surface.uvs, source, positions[triangles])
    normals = _interpolate(surface, surface.normals, source, positions[triangles])
    if normals is not None:
        length = np.linalg.norm(normals, axis=2, keepdims=True)
        normals = np.divide(normals, length, out=np.zeros_like(normals), where=length > 0)
    return Surface(positions, triangles, surface.owner[source], uvs, normals)


def _interpolate(surface: Surface, values: np.ndarray | None, source: np.ndarray,
                 corners: np.ndarray) -> np.ndarray | None:
    """Corner values at `corners` (t, 3, 3) by barycentric interpolation on their source faces."""
    if values is None:
        return None
    a, b, c = (surface.positions[surface.triangles[source, k]] for k in range(3))
    e1, e2 = b - a, c - a
    d = corners - a[:, None]
    g11, g12, g22 = (np.einsum("ij,ij->i", u, v) for u, v in ((e1, e1), (e1, e2), (e2, e2)))
    det = g11 * g22 - g12 ** 2
    det = np.where(np.abs(det) > 0, det, 1.0)
    r1, r2 = np.einsum("ikj,ij->ik", d, e1), np.einsum("ikj,ij->ik", d, e2)
    v = (g22[:, None] * r1 - g12[:, None] * r2) / det[:, None]
    w = (g11[:, None] * r2 - g12[:, None] * r1) / det[:, None]
    weights = np.stack([1 - v - w, v, w], axis=2)  # (t, 3 corners, 3 source corners)
    return np.einsum("ikj,ijw->ikw", weights, values[source])


def _n(count: int, singular: str, plural: str | None = None) -> str:
    return f"{count} {singular if count == 1 else plural or singular + 's'}"


def _near(point: np.ndarray) -> str:
    return f"({point[0]:.4g}, {point[1]:.4g}, {point[2]:.4g})"


def _culprits(surface: Surface, faces: np.ndarray, mesh_paths) -> str:
    return ", ".join(sorted({mesh_paths[i] for i in np.unique(surface.owner[faces])}))


def repair_surface(surface: Surface, *, prim: str, mesh_paths, size: float,
                   limits: RepairLimits = RepairLimits()) -> tuple[Surface, list[Repair], EdgeCensus]:
    """Make a welded surface (no collapsed faces) closed, consistently wound, outward and free of
    overlapping shells, or raise PrimError saying why that is not safe. Returns the repaired
    surface, what was done, in order, and the surface's edge census.

    A census sorts every face edge, so it is taken again only when a step changed the faces."""
    repairs = []
    names = ", ".join(mesh_paths)
    tolerance = limits.near_weld * size
    census = edge_census(surface.triangles)
    surface, merged = weld_boundary(surface, tolerance, census)
    if merged:
        welded = _n(merged, "open-boundary vertex", "open-boundary vertices")
        repairs.append(Repair("welded-vertices", merged, f"welded {welded} lying within {tolerance:.3g} "
                              f"({limits.near_weld:g} of the object's size) of another"))
    surface, repeats, cancelled = drop_duplicate_faces(surface)
    if repeats:
        repairs.append(Repair("dropped-duplicate-faces", repeats, f"dropped {_n(repeats, 'repeated face')}"))
    if cancelled:
        repairs.append(Repair("dropped-internal-faces", 2 * cancelled, f"dropped {_n(cancelled, 'pair')} of "
                              "back-to-back faces (internal walls between shells)"))
    if len(surface.triangles) == 0:
        raise PrimError("empty-mesh", prim, f"nothing of {names} is left after dropping degenerate faces")
    if merged or repeats or cancelled:
        census = edge_census(surface.triangles)
    pairs, unpaired = pair_edges(surface, census)
    if unpaired.any():
        bad = np.flatnonzero(unpaired)
        faces = np.flatnonzero(np.isin(census.inverse, bad)) // 3
        odd = int((census.uses[bad] % 2 == 1).sum())
        raise PrimError("non-manifold-edge", prim, f"{len(bad)} non-manifold edges (shared by more than two "
                        f"faces; {odd} by an odd number, like a fin or a wall inside a solid) in "
                        f"{_culprits(surface, faces, mesh_paths)} (first near "
                        f"{_near(surface.positions[census.keys[bad[0]]].mean(axis=0))}); not repaired "
                        "automatically: only shells that share edges (as many faces running one way along the edge "
                        "as the other) are split apart; separate the touching shells or remove internal faces in "
                        "the DCC")
    surface, crowded, pinched = split_non_manifold(surface, pairs, census)
    if crowded or pinched:
        what = [f"{_n(crowded, 'non-manifold edge')} (shared by more than two faces: shells sharing edges)"] * bool(
            crowded) + [f"{_n(pinched, 'vertex', 'vertices')} where the surface pinches"] * bool(pinched)
        repairs.append(Repair("split-non-manifold", crowded + pinched, f"split {' and '.join(what)}, so that "
                              "each shell is a closed manifold on its own"))
        census = edge_census(surface.triangles)
    surface, flipped, conflicts = orient_consistently(surface, census)
    if conflicts:
        raise PrimError("non-orientable", prim, f"{names} cannot be wound consistently ({conflicts} edges "
                        "conflict whatever faces are flipped): a one-sided surface has no inside; rebuild it "
                        "as a closed solid in the DCC")
    if flipped:
        repairs.append(Repair("reoriented-faces", flipped, f"flipped {flipped} of {len(surface.triangles)} faces "
                              "so that neighbouring faces agree on the winding"))
        census = edge_census(surface.triangles)
    loops = boundary_loops(surface.triangles, census)
    if loops:
        surface, closed, refused = fill_holes(surface, loops, size=size, limits=limits)
        if refused:
            raise PrimError("open-boundary", prim, _refusal(surface, loops, refused, mesh_paths, limits))
        largest = max(closed, key=lambda hole: hole.span)
        at = surface.positions[largest.loop].mean(axis=0)
        repairs.append(Repair("closed-holes", len(closed), f"closed {_n(len(closed), 'hole')} "
                              f"({sum(len(h.loop) for h in closed)} boundary edges, "
                              f"{sum(len(h.loop) - 2 for h in closed)} new faces); the largest spanned "
                              f"{largest.span:.1%} of the object's size, {largest.out_of_plane:.1%} out of plane, "
                              f"near {_near(at)}"))
        census = edge_census(surface.triangles)
        if (census.uses != 2).any() or (census.forward != 1).any():
            raise PrimError("open-boundary", prim, f"closing the holes of {names} did not give a closed surface "
                            "(a hole's outline touches itself); close them in the DCC")
    count, label = census.shells
    plan = plan_shells(surface, label, count, prim=prim, size=size, limits=limits)
    if plan.drop.any():
        flat = _n(int(plan.drop.sum()), "closed shell")
        repairs.append(Repair("dropped-flat-shells", int(plan.drop.sum()), f"dropped {flat} enclosing no volume "
                              "(double-sided sheets)"))
    if plan.united is not None or plan.fused is not None:
        # Overlapping, nested or touching shells: the union settles winding and cavities too; flat contacts alone
        # are welded without it.
        n = int((~plan.drop).sum())
        if plan.overlap:
            repairs.append(Repair("unioned-shells", n, f"united {n} closed shells that overlap or nest into one "
                                  "solid with manifold3d"))
        if plan.fused is not None:
            surface, census = plan.fused
        else:
            surface = united_surface(surface, plan.united)
            census = edge_census(surface.triangles)
        if len(plan.touching):
            fused = len(np.unique(plan.touching))
            after, _ = census.shells
            how = ("welded at their flat contacts (the caps removed, the larger one's rest joined to the smaller "
                   "one's rim)" if plan.fused is not None else "by slabs across the gaps")
            repairs.append(Repair("fused-shells", fused, f"fused {fused} closed shells that touch or nearly touch "
                                  f"({_n(len(plan.touching), 'contact')}, gaps up to {plan.gap:.3g}, within "
                                  f"{limits.max_gap:g} of the object's size) {how}: {n} shells became {after}, so "
                                  "the fracture cuts across the seams"))
    else:
        keep = ~plan.drop[label]
        surface, label = surface.take(keep), label[keep]
        if plan.flip.any():
            surface = surface.flip(plan.flip[label])
            n = int(plan.flip.sum())
            repairs.append(Repair("flipped-shells", n, f"turned {n} inside-out shell{'s' if n > 1 else ''} "
                                  "outward (its faces pointed inward)"))
        if plan.drop.any() or plan.flip.any():
            census = edge_census(surface.triangles)
    for repair in repairs:
        log.info("%s: %s", prim, repair.message)
    return surface, repairs, census


def _refusal(surface: Surface, loops, refused, mesh_paths, limits: RepairLimits) -> str:
    edges = sum(len(loop) for loop in loops)
    worst = max(refused, key=lambda item: item[0].span)[0]
    faces = np.flatnonzero(np.isin(surface.triangles, np.concatenate([h.loop for h, _ in refused])).any(axis=1))
    folded = sum(why == "folded" for _, why in refused)
    detail = (f"the largest spans {worst.span:.0%} of the object's size and is {worst.out_of_plane:.0%} out of "
              f"plane (holes up to {limits.max_hole:.0%} are closed, flat ones, within {limits.flatness:.0%} of a "
              f"plane, up to {limits.max_flat_hole:.0%})")
    if folded:
        detail += f"; {folded} fold over themselves seen from their best-fit plane"
    return (f"{edges} open boundary edges ({len(loops)} holes) in {_culprits(surface, faces, mesh_paths)}; "
            f"{len(refused)} of the holes {'is' if len(refused) == 1 else 'are'} beyond safe repair: {detail}; "
            "first near "
            f"{_near(surface.positions[worst.loop].mean(axis=0))}. Close them in the DCC, or give meshes that "
            "are not part of the solid (decals, cards) purpose guide so they are not fractured")
