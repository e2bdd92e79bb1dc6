"""Voronoi fracture: a closed solid and a set of sites → pieces, their contact graph, and group merges.

Public API::

    sites = sample_sites(solid, 256, seed=0)     # (c, 3) sites inside the solid
    result = fracture(solid, sites)              # Fracture(sites, pieces, contacts)
    fragment = result.merge([0, 3, 4])           # the paper's post-processing: one closed Piece for a group
    piece_to_manifold(fragment).genus()          # manifold3d view of a piece, for checks

How it works (all in double precision):

1. Cells. scipy's Voronoi of the sites plus their mirror images over the faces of the padded bounding box gives one
   bounded convex cell per site (only sites whose cells reach a face need mirroring over it). Every ridge (the face
   two cells share) is fan-triangulated once and used, with opposite orientations, by both of its cells. Every cell
   triangle carries its own manifold3d face ID; face IDs survive booleans, so each cut triangle of an output names
   the cell triangle it lies on, hence its cell and its ridge (bisector plane).
2. Batches. A manifold3d boolean costs about the size of the whole solid however small the cutter, so the cells are
   graph-coloured (two cells of a colour share no Voronoi vertex, hence no face, edge or vertex) and the solid is
   intersected once per colour with the compound of that colour's cells: about 8 booleans for 1,024 sites.
3. Pieces. Each connected component (island) of a batch's output is one piece, so a cell cut into several islands
   gives several pieces. Its cell is read from the face IDs of its cut triangles (for an island without any, from the
   nearest site). Triangles that come from the solid are exterior. Attributes stay out of manifold3d (no vertex
   properties, so no seams to merge): each solid triangle's face ID is its index, so an exterior output triangle
   names its source triangle and interpolates that triangle's UVs and normals. Interior triangles get the flat
   bisector normal and a planar UV projection on the bisector plane, in units of the solid's size.
4. Contacts. Each cut triangle's partner is the piece on the other side of its ridge: the only one there, or, where
   that side holds several islands of its cell, the one whose triangle covers the cut triangle's centroid. Contacts
   sum the cut areas per pair of partners.

Merging (``Fracture.merge``): the pieces are glued, not recomputed. Since both cells of a ridge share its triangles
bit for bit and manifold3d never re-triangulates them (each has its own face ID), the cut faces on the two sides of a
ridge come out of their two batches with the same vertices, bit for bit for random sites and to rounding for
degenerate ones such as grids. A group's pieces are merged by dropping the cut faces between them and welding, pair
of pieces by pair, the vertices of the dropped faces; manifold3d then checks the result. (A boolean union of the
group's cells, intersected with the solid, is no alternative: manifold3d left some coincident triangle pairs of the
union as internal sheets.)
"""
from __future__ import annotations

import heapq
import logging
from dataclasses import dataclass, field, replace
from typing import Sequence

import manifold3d
import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import QhullError, Voronoi, cKDTree

from usdfrac.solid import AUTHORED_STEPS, NotAManifold, Solid, authored_step, manifold_of, triangle_heights

log = logging.getLogger(__name__)

# Voronoi vertices closer than this (times the solid's size) are one vertex: qhull returns such near-duplicates for
# degenerate (e.g. grid-like) sites, and cells touching at either of them must count as touching.
_VERTEX_MERGE_TOLERANCE = 1e-9
# Sites closer than this (times the solid's size) are duplicates: qhull gives one of them no cell.
_SITE_DUPLICATE_TOLERANCE = 1e-9
# Contacts whose shared area is below this (times the solid's size squared) are floating-point noise.
_CONTACT_AREA_TOLERANCE = 1e-12
# Vertices of two pieces' shared faces closer than this (times the group's extent) are one vertex when merging.
_WELD_TOLERANCE = 1e-9
# Islands of less volume than this (times the solid's size cubed) are numerical debris, not pieces.
_MIN_VOLUME = 1e-12
# A cut triangle farther than this (times the solid's size) from every face of the piece across its ridge faces none.
_PARTNER_TOLERANCE = 1e-6
_MAX_SAMPLING_ROUNDS = 64
# More flat triangles than this in one piece are not fixed one by one (a mesh far from its origin, where float32
# holds no detail): the validation before authoring reports them with a hint instead.
_MAX_AUTHORED_FIXES = 2000


@dataclass(frozen=True)
class Piece:
    """One closed piece of a fractured solid (or a merge of several).

    positions:      (v, 3) float64, in the solid's frame and units
    triangles:      (t, 3) int64 into positions, counter-clockwise seen from outside
    interior:       (t,) bool, True for cut faces (faces that lie on a Voronoi bisector plane)
    corner_uvs:     (t, 3, 2) float64 or None (None when the solid has none): the solid's UVs on exterior faces,
                    a planar projection on the cut plane (in units of the solid's size) on interior faces
    corner_normals: (t, 3, 3) float64 or None (None when the solid has none): the solid's normals on exterior
                    faces, the flat outward cut-plane normal on interior faces
    cell:           index of the Voronoi site whose cell the piece lies in; -1 for a merge of several pieces
    volume:         volume of the piece as cut, in the solid's units cubed (its mesh, `authorable`, encloses it to
                    within float32 rounding)
    centroid:       (3,) float64 center of mass at uniform density, of the piece as cut
    """

    positions: np.ndarray
    triangles: np.ndarray
    interior: np.ndarray
    corner_uvs: np.ndarray | None
    corner_normals: np.ndarray | None
    cell: int
    volume: float
    centroid: np.ndarray


@dataclass(frozen=True)
class Contacts:
    """The contact graph: one row per unordered pair of pieces that share cut-face area.

    pairs:    (e, 2) int64 piece indices, pairs[:, 0] < pairs[:, 1], rows sorted lexicographically
    area:     (e,) float64 shared cut-face area, in the solid's units squared
    centroid: (e, 3) float64 area-weighted centroid of the shared face
    normal:   (e, 3) float64 unit normal of the shared face, pointing from piece pairs[:, 0] to piece pairs[:, 1]
    """

    pairs: np.ndarray
    area: np.ndarray
    centroid: np.ndarray
    normal: np.ndarray


@dataclass(frozen=True)
class Fracture:
    """The result of `fracture`.

    sites:    (c, 3) float64, the Voronoi sites as given
    pieces:   the pieces, ordered by cell, then by centroid (x, then y, then z) among the islands of a cell, each
              `authorable` (no triangle that float32 points would flatten)
    contacts: the contact graph between the pieces

    solid:    the solid that was cut (the `volume-impacts` clustering meshes it); None for a Fracture made otherwise

    _cut and _partners are what `merge` needs: the pieces as cut (their shared faces match bit for bit, which
    `authorable` would spoil) and, per piece, (t,) int64 the piece across each of their triangles (-1 for exterior).
    """

    sites: np.ndarray
    pieces: list[Piece]
    contacts: Contacts
    _cut: list[Piece] = field(repr=False, compare=False)
    _partners: list[np.ndarray] = field(repr=False, compare=False)
    solid: Solid | None = field(default=None, repr=False, compare=False)

    def merge(self, piece_indices: Sequence[int]) -> Piece:
        """Merge pieces that share faces into one closed manifold piece without the shared internal faces.

        piece_indices: indices into `pieces`; the pieces must be connected through `contacts`.
        Returns a Piece with cell = -1 (the piece itself for a single index) whose volume is the sum of the pieces'
        volumes; exterior faces keep their UVs and normals, interior faces are the cuts to pieces outside the group.
        It is `authorable`: no triangle that float32 points would flatten.
        Raises ValueError for empty, out-of-range or unconnected indices.
        """
        indices = np.unique(np.asarray(piece_indices, dtype=np.int64))
        if len(indices) == 0 or indices[0] < 0 or indices[-1] >= len(self.pieces):
            raise ValueError(f"piece indices must be a non-empty subset of 0..{len(self.pieces) - 1}")
        if len(indices) == 1:
            return self.pieces[int(indices[0])]
        _check_connected(indices, self.contacts.pairs)
        return _merge([self._cut[i] for i in indices], [self._partners[i] for i in indices], indices)


def concatenate_pieces(pieces) -> tuple[np.ndarray, np.ndarray]:
    """Positions and triangles of several closed pieces as one (closed, possibly disconnected) mesh."""
    offsets = np.cumsum([0] + [len(p.positions) for p in pieces])
    return (np.concatenate([p.positions for p in pieces]).reshape(-1, 3),
            np.concatenate([p.triangles + o for p, o in zip(pieces, offsets)]).reshape(-1, 3))


def piece_to_manifold(piece: Piece | Solid) -> manifold3d.Manifold:
    """A manifold3d view of a piece's (or a solid's) positions and triangles, without attributes, for `.genus()`,
    `.volume()`, ...; NotAManifold where it is not a valid closed manifold."""
    mesh = manifold3d.Mesh64(np.array(piece.positions, dtype=np.float64),
                             np.array(piece.triangles, dtype=np.uint64))
    return manifold_of(mesh)


# --------------------------------------------------------------------------------------------------------------------
# Sites


def sample_sites(solid: Solid, count: int, *, seed: int, min_spacing: float = 0.1) -> np.ndarray:
    """(count, 3) float64 sites drawn uniformly inside the solid, deterministic from `seed`.

    Rejection sampling in the bounding box with a point-in-solid test (ray parity, majority of three axis rays).
    A candidate closer than `min_spacing` times the mean site spacing, (volume / count) ** (1/3), to an earlier one is
    dropped too: near-duplicate sites make sliver pieces.
    """
    if count < 1:
        raise ValueError(f"count must be at least 1, got {count}")
    rng = np.random.default_rng(seed)
    lo, hi = solid.bounds
    manifold = solid.manifold
    min_distance = min_spacing * (abs(solid.volume) / count) ** (1.0 / 3.0)
    sites = np.empty((0, 3))
    batch = 2 * count + 16
    for _ in range(_MAX_SAMPLING_ROUNDS):
        candidates = rng.uniform(lo, hi, size=(batch, 3))
        candidates = candidates[_contains(manifold, candidates, hi + solid.size)]
        candidates = _drop_crowded(candidates, sites, min_distance)
        sites = np.vstack([sites, candidates[:count - len(sites)]])
        if len(sites) == count:
            return sites
        # Thin solids fill little of their box: grow the batch instead of looping many times.
        batch = min(4 * batch, 1 << 20)
    raise ValueError(f"could place only {len(sites)} of {count} sites inside the solid; is it closed and non-empty?")


def _contains(manifold: manifold3d.Manifold, points: np.ndarray, beyond: np.ndarray) -> np.ndarray:
    """(n,) bool: points inside `manifold` by the parity of ray crossings, majority of +x, +y and +z rays.

    Axis-aligned segments because manifold3d's ray cast is far faster for them (thin segment bounding boxes).
    `beyond` is a point past the bounding box's max corner, where each ray ends.
    """
    votes = np.zeros(len(points), dtype=np.int64)
    for axis in range(3):
        ends = points.copy()
        ends[:, axis] = beyond[axis]
        votes += np.fromiter((len(manifold.ray_cast(p, e)) % 2 for p, e in zip(points, ends)),
                             dtype=np.int64, count=len(points))
    return votes >= 2


def _drop_crowded(candidates: np.ndarray, sites: np.ndarray, min_distance: float) -> np.ndarray:
    """Candidates farther than min_distance from every site and from every earlier candidate."""
    if min_distance <= 0 or len(candidates) == 0:
        return candidates
    keep = np.ones(len(candidates), dtype=bool)
    if len(sites):
        distance, _ = cKDTree(sites).query(candidates)
        keep &= distance >= min_distance
    pairs = cKDTree(candidates).query_pairs(min_distance, output_type="ndarray")
    keep[pairs[:, 1]] = False  # pairs are (i, j) with i < j: the later one goes
    return candidates[keep]


# --------------------------------------------------------------------------------------------------------------------
# Fracture


def fracture(solid: Solid, sites: np.ndarray, *, padding: float = 0.05) -> Fracture:
    """Cut a closed solid into the pieces of the Voronoi cells of `sites`.

    solid:   a valid closed solid (validated by `extract`)
    sites:   (c, 3) float64 Voronoi sites, distinct, within the bounding box grown by `padding` (c >= 1)
    padding: margin of the box that bounds the outer cells, as a fraction of the solid's size (bounding-box diagonal)
    Returns the pieces, ordered by cell then by centroid, and their contact graph.
    Raises ValueError for bad sites or padding.
    """
    if not padding > 0:
        raise ValueError(f"padding must be positive, got {padding}")
    lo, hi = solid.bounds
    margin = padding * solid.size
    sites = _checked_sites(sites, lo - margin, hi + margin, solid.size)
    cells = _voronoi_cells(sites, lo - margin, hi + margin, _VERTEX_MERGE_TOLERANCE * solid.size)
    solid_manifold = _SolidManifold.build(solid)

    parts: list[Piece] = []
    cut_faces: list[_CutFaces] = []
    offsets: list[int] = []
    for colour in range(cells.colour.max() + 1):
        cell_ids = np.flatnonzero(cells.colour == colour)
        output = solid_manifold.manifold ^ _cells_manifold(cells, cell_ids)
        if output.is_empty():
            continue
        soup = _Soup.read(output, solid_manifold, cells)
        labels, count = _islands(soup)
        island_cell = _island_cells(soup, labels, count, cells, cell_ids)
        pieces, cuts = _pieces_from_soup(soup, labels, island_cell, cells, solid_manifold)
        cut_faces.append(cuts)
        offsets.append(len(parts))
        parts.extend(pieces)
    log.debug("fractured %d triangles with %d sites in %d batches into %d pieces",
              len(solid.triangles), len(sites), cells.colour.max() + 1, len(parts))

    # Deterministic order, whatever the batches: by cell, then by centroid among the islands of a cell.
    keys = np.array([[p.centroid[2], p.centroid[1], p.centroid[0], p.cell] for p in parts]).reshape(-1, 4)
    order = np.lexsort(keys.T)
    rank = np.empty(len(parts), dtype=np.int64)
    rank[order] = np.arange(len(parts))
    pieces = [parts[i] for i in order]
    cuts = _CutFaces.concatenate(cut_faces, offsets)
    cuts = replace(cuts, piece=rank[cuts.piece])
    partner = _partners(cuts, cells, solid.size)
    return Fracture(sites=sites, pieces=[authorable(p) for p in pieces],
                    contacts=_contacts(cuts, partner, cells, solid.size), _cut=pieces,
                    _partners=_per_piece(pieces, cuts, partner), solid=solid)


def _checked_sites(sites: np.ndarray, lo: np.ndarray, hi: np.ndarray, size: float) -> np.ndarray:
    """(c, 3) float64 copy of the sites, or ValueError saying what is wrong with them."""
    sites = np.array(sites, dtype=np.float64)
    if sites.ndim != 2 or sites.shape[1] != 3 or len(sites) < 1:
        raise ValueError(f"sites must be a (c, 3) array with c >= 1, got shape {sites.shape}")
    if not np.isfinite(sites).all():
        raise ValueError(f"sites must be finite; rows {np.flatnonzero(~np.isfinite(sites).all(axis=1))[:5]} are not")
    outside = np.flatnonzero(((sites <= lo) | (sites >= hi)).any(axis=1))
    if len(outside):
        raise ValueError(f"{len(outside)} sites lie outside the solid's padded bounding box {lo} .. {hi}, "
                         f"for example site {outside[0]} at {sites[outside[0]]}")
    pairs = cKDTree(sites).query_pairs(_SITE_DUPLICATE_TOLERANCE * size, output_type="ndarray")
    if len(pairs):
        raise ValueError(f"{len(pairs)} pairs of sites coincide, for example sites {pairs[0, 0]} and {pairs[0, 1]}")
    return sites


# --------------------------------------------------------------------------------------------------------------------
# Cells


@dataclass(frozen=True)
class _Cells:
    """Bounded Voronoi cells as triangles over shared vertices.

    sites:          (c, 3) the sites
    vertices:       (w, 3) Voronoi vertices (near-duplicates merged)
    ridge_sites:    (r, 2) int64 sites on either side of each ridge; -1 for a mirror site (a padded-box face)
    ridge_normal:   (r, 3) unit normal pointing from side 0 to side 1
    ridge_tangents: (r, 2, 3) orthonormal basis of the ridge plane, counter-clockwise about ridge_normal
    triangles:      (k, 3) int64 into vertices, oriented outward of their cell
    ridge_side:     (k,) int64 2 * ridge + side, side being the cell's side of the ridge
    owner:          (k,) int64 the cell each triangle bounds
    colour:         (c,) int64 batch of each cell; cells of one colour share no vertex
    """

    sites: np.ndarray
    vertices: np.ndarray
    ridge_sites: np.ndarray
    ridge_normal: np.ndarray
    ridge_tangents: np.ndarray
    triangles: np.ndarray
    ridge_side: np.ndarray
    owner: np.ndarray
    colour: np.ndarray


def _voronoi_cells(sites: np.ndarray, lo: np.ndarray, hi: np.ndarray, tolerance: float) -> _Cells:
    """The Voronoi cells of `sites`, bounded by the box lo..hi through mirrored sites."""
    n = len(sites)
    voronoi, points = _bounded_voronoi(sites, lo, hi, tolerance)
    kept = np.flatnonzero((voronoi.ridge_points < n).any(axis=1))
    ridge_points = voronoi.ridge_points[kept]
    normal = points[ridge_points[:, 1]] - points[ridge_points[:, 0]]
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    tangents = _plane_bases(normal)
    ridge_sites = np.where(ridge_points < n, ridge_points, -1).astype(np.int64)

    vertex_id, vertices = _merge_close(voronoi.vertices, tolerance)
    lengths = np.fromiter((len(voronoi.ridge_vertices[r]) for r in kept), dtype=np.int64, count=len(kept))
    flat = np.concatenate([voronoi.ridge_vertices[r] for r in kept]).astype(np.int64)
    if (flat < 0).any():
        raise RuntimeError("a bounded Voronoi cell has a vertex at infinity")
    polygon_triangles, polygon_ridge = _fan_triangulate(np.repeat(np.arange(len(kept)), lengths), vertex_id[flat],
                                                        vertices, tangents)
    triangles, ridge_side, owner = [], [], []
    for side in (0, 1):
        owners = ridge_sites[polygon_ridge, side]
        real = owners >= 0
        # Fan triangles face along the ridge normal, i.e. out of the side-0 cell; side 1 uses them reversed.
        oriented = polygon_triangles[real] if side == 0 else polygon_triangles[real][:, ::-1]
        triangles.append(oriented)
        ridge_side.append(2 * polygon_ridge[real] + side)
        owner.append(owners[real])
    triangles, ridge_side, owner = (np.concatenate(a) for a in (triangles, ridge_side, owner))
    colour = _colour(_touching(owner, triangles, n, len(vertices)))
    log.debug("%d cells, %d ridges, %d colours", n, len(kept), colour.max() + 1)
    return _Cells(sites, vertices, ridge_sites, normal, tangents, triangles, ridge_side, owner, colour)


def _bounded_voronoi(sites: np.ndarray, lo: np.ndarray, hi: np.ndarray, tolerance: float) -> tuple[Voronoi, np.ndarray]:
    """The Voronoi diagram of the sites and of mirror images of them over the faces of the box lo..hi, whose cells
    of the sites are their Voronoi cells clipped to the box; and its points (the sites first).

    Inside the box a mirror image never beats its own site, so only the cells that reach a face need their site
    mirrored. Mirroring just the sites near a face keeps qhull's input small; the sites whose cells still leave the
    box are then mirrored over all six faces, which bounds their cells by the box (more points only shrink cells).
    """
    spacing = (np.prod(hi - lo) / len(sites)) ** (1.0 / 3.0)
    centre, half = (lo + hi) / 2, (hi - lo) / 2
    faces = [(axis, plane) for axis in range(3) for plane in (lo[axis], hi[axis])]
    mirrored = [np.abs(sites[:, axis] - plane) < 2 * spacing for axis, plane in faces]
    for _ in range(2):
        points = np.vstack([sites] + [_mirror(sites[m], axis, plane) for m, (axis, plane) in zip(mirrored, faces)])
        try:
            # About the box's centre: far from the origin qhull loses the digits the cells are made of.
            voronoi = Voronoi(points - centre)
        except QhullError:  # too few or flat points: mirror everything
            leaking = np.ones(len(sites), dtype=bool)
        else:
            leaking = np.array([min(region, default=-1) < 0 or
                                (np.abs(voronoi.vertices[region]) > half + tolerance).any()
                                for region in (voronoi.regions[r] for r in voronoi.point_region[:len(sites)])])
            if not leaking.any():
                voronoi.vertices += centre
                return voronoi, points
        mirrored = [m | leaking for m in mirrored]
    raise RuntimeError("could not bound the Voronoi cells of the sites by their box")


def _mirror(points: np.ndarray, axis: int, plane: float) -> np.ndarray:
    """Mirror images of (n, 3) points over the plane `axis` = `plane`."""
    image = points.copy()
    image[:, axis] = 2 * plane - image[:, axis]
    return image


def _plane_bases(normal: np.ndarray) -> np.ndarray:
    """(r, 2, 3) orthonormal tangents t1, t2 for unit normals (r, 3), with t1 x t2 = normal."""
    axis = np.eye(3)[np.argmin(np.abs(normal), axis=1)]
    t1 = np.cross(normal, axis)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    return np.stack([t1, np.cross(normal, t1)], axis=1)


def _merge_close(points: np.ndarray, tolerance: float) -> tuple[np.ndarray, np.ndarray]:
    """Cluster points closer than tolerance: (n,) cluster id per point and (m, 3) position of each cluster."""
    pairs = cKDTree(points).query_pairs(tolerance, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(points), len(points)))
    _, cluster = connected_components(graph, directed=False)
    _, first = np.unique(cluster, return_index=True)
    return cluster.astype(np.int64), points[first]


def _fan_triangulate(ridge: np.ndarray, vertex: np.ndarray, vertices: np.ndarray,
                     tangents: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Fan-triangulate convex ridge polygons given as (ridge, vertex) rows in any order.

    Vertices are sorted by angle about the polygon's mean, counter-clockwise about the ridge normal, so every
    triangle faces along it. Repeated vertices are dropped; polygons left with fewer than three vanish.
    Returns (k, 3) triangles and (k,) their ridge.
    """
    key = np.unique(ridge * len(vertices) + vertex)
    ridge, vertex = key // len(vertices), key % len(vertices)
    count = np.bincount(ridge, minlength=len(tangents))
    centre = np.stack([np.bincount(ridge, vertices[vertex, k], len(tangents)) for k in range(3)], axis=1)
    centre /= np.maximum(count, 1)[:, None]
    offset = vertices[vertex] - centre[ridge]
    angle = np.arctan2(np.einsum("ij,ij->i", offset, tangents[ridge, 1]),
                       np.einsum("ij,ij->i", offset, tangents[ridge, 0]))
    order = np.lexsort((angle, ridge))
    vertex = vertex[order]
    start = np.concatenate([[0], np.cumsum(count)[:-1]])
    fans = np.maximum(count - 2, 0)
    tri_ridge = np.repeat(np.arange(len(count)), fans)
    step = np.arange(len(tri_ridge)) - np.repeat(np.cumsum(fans) - fans, fans) + 1
    first = start[tri_ridge]
    triangles = np.stack([vertex[first], vertex[first + step], vertex[first + step + 1]], axis=1)
    return triangles, tri_ridge


def _touching(owner: np.ndarray, triangles: np.ndarray, cell_count: int, vertex_count: int):
    """(c, c) sparse matrix, nonzero where two distinct cells share a vertex (so a face, an edge or a vertex)."""
    incidence = coo_matrix((np.ones(triangles.size), (np.repeat(owner, 3), triangles.ravel())),
                           shape=(cell_count, vertex_count)).tocsr()
    incidence.data[:] = 1
    touching = (incidence @ incidence.T).tocsr()
    touching.setdiag(0)
    touching.eliminate_zeros()
    return touching


def _colour(touching) -> np.ndarray:
    """(c,) int64 DSATUR graph colouring: next the cell whose neighbours already use the most colours (then the most
    connected, then the lowest index), with the smallest colour they leave free. Fewer colours, fewer booleans:
    about 8 for 1,024 random sites, where largest-first greedy needs 10."""
    indptr, indices = touching.indptr.tolist(), touching.indices.tolist()  # plain lists: this loop is scalar work
    degree = [indptr[k + 1] - indptr[k] for k in range(len(indptr) - 1)]
    colour = [-1] * len(degree)
    seen: list[set[int]] = [set() for _ in degree]  # colours among each cell's neighbours
    heap = [(0, -d, cell) for cell, d in enumerate(degree)]
    heapq.heapify(heap)
    while heap:
        _, _, cell = heapq.heappop(heap)
        if colour[cell] >= 0:
            continue  # a stale entry: the cell was pushed again with a higher saturation
        free = 0
        while free in seen[cell]:
            free += 1
        colour[cell] = free
        for other in indices[indptr[cell]:indptr[cell + 1]]:
            if colour[other] < 0 and free not in seen[other]:
                seen[other].add(free)
                heapq.heappush(heap, (-len(seen[other]), -degree[other], other))
    return np.array(colour, dtype=np.int64)


def _cells_manifold(cells: _Cells, cell_ids: Sequence[int]) -> manifold3d.Manifold:
    """One manifold holding the given cells, which must not touch; each triangle's face ID is its index in
    cells.triangles."""
    mask = np.isin(cells.owner, cell_ids)
    used, triangles = np.unique(cells.triangles[mask], return_inverse=True)
    mesh = manifold3d.Mesh64(np.ascontiguousarray(cells.vertices[used]),
                             triangles.reshape(-1, 3).astype(np.uint64),
                             face_id=np.flatnonzero(mask).astype(np.uint64))
    try:
        return manifold_of(mesh)
    except NotAManifold as error:
        raise RuntimeError(f"Voronoi cells {list(cell_ids)[:8]} do not form a manifold: {error}") from None


# --------------------------------------------------------------------------------------------------------------------
# The solid and boolean outputs as arrays


@dataclass(frozen=True)
class _SolidManifold:
    """The solid as a manifold3d Manifold, plus what carries its attributes through booleans.

    Attributes stay out of manifold3d: every solid triangle has its own index as face ID, which booleans keep, so an
    exterior output triangle names its source triangle, and its corners' attributes are interpolated linearly on it:
    attribute(p) = base + ((p - corner) @ inverse.T) @ slope, with per source triangle (t, ...):

    manifold:    the solid, face ID = triangle index
    original_id: manifold3d run ID of the solid's triangles: output triangles with it are exterior
    corner:      (t, 3) first corner
    inverse:     (t, 2, 3) pseudo-inverse of the edge matrix [b - a, c - a]: barycentric (v, w) of p - corner
    base:        (t, k) the attributes (u, v if has_uvs, then nx, ny, nz if has_normals) at the first corner
    slope:       (t, 2, k) their change along the two edges
    size:        the solid's bounding-box diagonal (the scale of generated UVs)
    """

    manifold: manifold3d.Manifold
    original_id: int
    corner: np.ndarray
    inverse: np.ndarray
    base: np.ndarray
    slope: np.ndarray
    has_uvs: bool
    has_normals: bool
    size: float

    @classmethod
    def build(cls, solid: Solid) -> _SolidManifold:
        try:
            manifold, original_id = solid.manifold, solid.manifold_id
        except NotAManifold as error:
            raise ValueError(f"the solid is not a closed manifold: {error}") from None
        corners = solid.positions[solid.triangles]
        edges = np.stack([corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]], axis=2)  # (t, 3, 2)
        attributes = np.concatenate([a for a in (solid.corner_uvs, solid.corner_normals) if a is not None]
                                    + [np.empty((len(corners), 3, 0))], axis=2)
        return cls(manifold, original_id, corners[:, 0], _pseudo_inverse(edges), attributes[:, 0],
                   attributes[:, 1:] - attributes[:, :1], solid.corner_uvs is not None,
                   solid.corner_normals is not None, solid.size)

    def interpolate(self, source: np.ndarray, points: np.ndarray) -> np.ndarray:
        """(t, 3, k) attributes at points (t, 3, 3) on the source triangles (t,)."""
        weights = (points - self.corner[source][:, None]) @ self.inverse[source].transpose(0, 2, 1)  # (t, 3, 2)
        return self.base[source][:, None] + weights @ self.slope[source]


def _pseudo_inverse(edges: np.ndarray) -> np.ndarray:
    """(t, 2, 3) pseudo-inverses (E^T E)^-1 E^T of (t, 3, 2) edge matrices; zero for degenerate triangles."""
    gram = edges.transpose(0, 2, 1) @ edges  # (t, 2, 2)
    det = gram[:, 0, 0] * gram[:, 1, 1] - gram[:, 0, 1] * gram[:, 1, 0]
    adjugate = np.stack([np.stack([gram[:, 1, 1], -gram[:, 0, 1]], 1), np.stack([-gram[:, 1, 0], gram[:, 0, 0]], 1)], 1)
    scale = np.divide(1.0, det, out=np.zeros_like(det), where=det > 0)
    return scale[:, None, None] * adjugate @ edges.transpose(0, 2, 1)


@dataclass(frozen=True)
class _Soup:
    """A manifold3d output as arrays.

    positions:  (v, 3) float64
    triangles:  (t, 3) int64 into positions
    exterior:   (t,) bool, True for triangles from the solid
    face_id:    (t,) int64 manifold3d face ID: the source triangle (exterior) or cell triangle (interior)
    ridge_side: (t,) int64 2 * ridge + side of the cell triangle an interior triangle lies on; -1 on exterior ones
    """

    positions: np.ndarray
    triangles: np.ndarray
    exterior: np.ndarray
    face_id: np.ndarray
    ridge_side: np.ndarray

    @classmethod
    def read(cls, manifold: manifold3d.Manifold, solid: _SolidManifold, cells: _Cells) -> _Soup:
        mesh = manifold.to_mesh64()
        run_length = np.diff(np.asarray(mesh.run_index, dtype=np.int64)) // 3
        exterior = np.repeat(np.asarray(mesh.run_original_id) == solid.original_id, run_length)
        face_id = np.asarray(mesh.face_id, dtype=np.int64)
        ridge_side = np.where(exterior, -1, cells.ridge_side[np.where(exterior, 0, face_id)])
        return cls(np.asarray(mesh.vert_properties)[:, :3], np.asarray(mesh.tri_verts, dtype=np.int64), exterior,
                   face_id, ridge_side)

    def corners(self) -> np.ndarray:
        """(t, 3, 3) corner positions."""
        return self.positions[self.triangles]


def _islands(soup: _Soup) -> tuple[np.ndarray, int]:
    """(t,) connected-component label of each triangle, numbered in order of first triangle, and their count."""
    edges = np.concatenate([soup.triangles[:, [0, 1]], soup.triangles[:, [1, 2]]])
    n = len(soup.positions)
    graph = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
    _, vertex_label = connected_components(graph, directed=False)
    _, first, label = np.unique(vertex_label[soup.triangles[:, 0]], return_index=True, return_inverse=True)
    rank = np.empty(len(first), dtype=np.int64)
    rank[np.argsort(first)] = np.arange(len(first))
    return rank[label.ravel()], len(first)


def _island_cells(soup: _Soup, labels: np.ndarray, count: int, cells: _Cells, cell_ids: np.ndarray) -> np.ndarray:
    """(count,) cell of each island of one batch: from its cut triangles, or the nearest site when it has none."""
    cut = ~soup.exterior
    owner = cells.ridge_sites[soup.ridge_side[cut] // 2, soup.ridge_side[cut] % 2]
    low = np.full(count, np.iinfo(np.int64).max)
    high = np.full(count, -1)
    np.minimum.at(low, labels[cut], owner)
    np.maximum.at(high, labels[cut], owner)
    has_cut = high >= 0
    if (low[has_cut] != high[has_cut]).any():
        raise RuntimeError("an island of one batch touches two cells; the cell colouring is wrong")
    island_cell = high
    if not has_cut.all():
        first_triangle = np.unique(labels, return_index=True)[1][~has_cut]
        points = soup.positions[soup.triangles[first_triangle, 0]]
        island_cell[~has_cut] = cell_ids[cKDTree(cells.sites[cell_ids]).query(points)[1]]
    return island_cell


@dataclass(frozen=True)
class _CutFaces:
    """Interior triangles of pieces: piece (t,), triangle (t,) index in the piece, ridge_side (t,) 2 * ridge + side,
    area (t,), corners (t, 3, 3)."""

    piece: np.ndarray
    triangle: np.ndarray
    ridge_side: np.ndarray
    area: np.ndarray
    corners: np.ndarray

    @classmethod
    def concatenate(cls, parts: Sequence[_CutFaces], offsets: Sequence[int]) -> _CutFaces:
        """All parts in one, piece indices of part k shifted by offsets[k]."""
        if not parts:
            return cls(np.empty(0, np.int64), np.empty(0, np.int64), np.empty(0, np.int64), np.empty(0),
                       np.empty((0, 3, 3)))
        return cls(np.concatenate([p.piece + o for p, o in zip(parts, offsets)]),
                   *(np.concatenate([getattr(p, name) for p in parts])
                     for name in ("triangle", "ridge_side", "area", "corners")))


def _pieces_from_soup(soup: _Soup, labels: np.ndarray, island_cell: np.ndarray, cells: _Cells,
                      solid: _SolidManifold) -> tuple[list[Piece], _CutFaces]:
    """Cut a boolean output into one Piece per island, in label order, and list the interior triangles.

    Islands without volume are dropped: where a bisector plane coincides with a flat face of the solid, manifold3d
    can return flat double-sided sheets there.
    """
    count = len(island_cell)
    corners = soup.corners()
    interior = ~soup.exterior
    uvs, normals = _corner_attributes(soup, corners, cells, solid)
    volume, centroid = _volumes(corners, labels, count)
    solid_islands = volume > _MIN_VOLUME * solid.size ** 3
    if not solid_islands.all():
        log.debug("dropped %d flat islands", (~solid_islands).sum())

    # Group vertices and triangles by island with stable sorts; `local` is each vertex's index within its island.
    vertex_label = np.full(len(soup.positions), count)  # `count` marks unused vertices, which sort last
    vertex_label[soup.triangles] = labels[:, None]
    vertex_order = np.argsort(vertex_label, kind="stable")
    vertex_start = np.concatenate([[0], np.cumsum(np.bincount(vertex_label, minlength=count + 1))])
    local = np.empty(len(soup.positions), dtype=np.int64)
    local[vertex_order] = np.arange(len(vertex_order)) - vertex_start[vertex_label[vertex_order]]
    triangle_order = np.argsort(labels, kind="stable")
    triangle_start = np.concatenate([[0], np.cumsum(np.bincount(labels, minlength=count))])
    triangle_local = np.empty(len(labels), dtype=np.int64)
    triangle_local[triangle_order] = np.arange(len(labels)) - triangle_start[labels[triangle_order]]

    pieces = []
    for k in np.flatnonzero(solid_islands):
        tri = triangle_order[triangle_start[k]:triangle_start[k + 1]]
        pieces.append(Piece(
            positions=soup.positions[vertex_order[vertex_start[k]:vertex_start[k + 1]]],
            triangles=local[soup.triangles[tri]],
            interior=interior[tri],
            corner_uvs=None if uvs is None else uvs[tri],
            corner_normals=None if normals is None else normals[tri],
            cell=int(island_cell[k]), volume=float(volume[k]), centroid=centroid[k]))
    area = 0.5 * np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)
    cut = interior & solid_islands[labels]
    piece = np.cumsum(solid_islands) - 1
    cuts = _CutFaces(piece[labels[cut]], triangle_local[cut], soup.ridge_side[cut], area[cut], corners[cut])
    return pieces, cuts


def _corner_attributes(soup: _Soup, corners: np.ndarray, cells: _Cells,
                       solid: _SolidManifold) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(t, 3, 2) UVs and (t, 3, 3) normals per corner, None where the solid has none.

    Exterior corners interpolate the source triangle's attributes; interior corners get the bisector plane's normal,
    oriented like the triangle, and their planar projection on it scaled by the solid's size.
    """
    outside, inside = soup.exterior, ~soup.exterior
    carried = solid.interpolate(soup.face_id[outside], corners[outside])
    ridge = soup.ridge_side[inside] // 2
    uvs = normals = None
    if solid.has_uvs:
        uvs = np.empty((len(corners), 3, 2))
        uvs[outside] = carried[..., :2]
        uvs[inside] = np.einsum("tcj,tkj->tck", corners[inside], cells.ridge_tangents[ridge]) / solid.size
    if solid.has_normals:
        normals = np.empty((len(corners), 3, 3))
        carried = carried[..., -3:]
        length = np.linalg.norm(carried, axis=2, keepdims=True)
        normals[outside] = carried / np.where(length > 0, length, 1.0)
        plane = cells.ridge_normal[ridge]
        c = corners[inside]
        facing = np.einsum("ij,ij->i", np.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0]), plane)
        normals[inside] = np.where(facing < 0, -1.0, 1.0)[:, None, None] * plane[:, None, :]
    return uvs, normals


def _volumes(corners: np.ndarray, labels: np.ndarray, count: int) -> tuple[np.ndarray, np.ndarray]:
    """(count,) volume and (count, 3) center of mass of each closed island (triangle corners (t, 3, 3), labels (t,)
    in 0..count-1), by signed tetrahedra from a corner of the island, which keeps rounding relative to its size.
    The center of a flat island is its first corner."""
    first = np.empty(count, dtype=np.int64)
    first[labels[::-1]] = np.arange(len(labels))[::-1]
    origin = corners[first, 0]
    a, b, c = (corners[:, k] - origin[labels] for k in range(3))
    tetra = np.einsum("ij,ij->i", a, np.cross(b, c)) / 6.0
    volume = np.bincount(labels, tetra, minlength=count)
    moment = np.stack([np.bincount(labels, tetra * (a + b + c)[:, k] / 4.0, minlength=count) for k in range(3)], 1)
    return volume, np.divide(moment, volume[:, None], out=np.zeros_like(moment), where=volume[:, None] != 0) + origin


# --------------------------------------------------------------------------------------------------------------------
# Contacts


def _partners(cuts: _CutFaces, cells: _Cells, size: float) -> np.ndarray:
    """(t,) int64 the piece across each cut triangle, -1 where the other side of its ridge holds none near it.

    The other side's only piece; where it holds several islands, the one whose triangle (most nearly) contains the
    cut triangle's centroid in the ridge plane. A triangle whose centroid lies farther than the tolerance from every
    face of the piece so found faces none: where a ridge meets the surface manifold3d can leave a sliver on one side
    only (1e-13 of the area of NVIDIA Newton's crazyflie drone), and pairing it would make a merge drop it with
    nothing to weld to, leaving a hole.
    """
    ridge, side = cuts.ridge_side // 2, cuts.ridge_side % 2
    count = cuts.piece.max() + 1 if len(cuts.piece) else 1
    # The distinct (ridge, side, piece), and each triangle's.
    key, key_of = np.unique(cuts.ridge_side * count + cuts.piece, return_inverse=True)
    key_ridge, key_side, key_piece = key // count // 2, key // count % 2, key % count
    pieces_on = np.zeros((len(cells.ridge_sites), 2), dtype=np.int64)
    np.add.at(pieces_on, (key_ridge, key_side), 1)
    lone = np.full((len(cells.ridge_sites), 2), -1)
    lone[key_ridge, key_side] = key_piece
    across = pieces_on[ridge, 1 - side]
    partner = np.where(across == 1, lone[ridge, 1 - side], -1)
    for code in np.unique(cuts.ridge_side[across > 1]):
        r, s = code // 2, code % 2
        mine, theirs = (ridge == r) & (side == s), (ridge == r) & (side == 1 - s)
        flat_mine, flat_theirs = (np.einsum("tcj,kj->tck", cuts.corners[m], cells.ridge_tangents[r])
                                  for m in (mine, theirs))
        partner[mine] = cuts.piece[theirs][_covering(flat_mine.mean(axis=1), flat_theirs)]
    paired = np.flatnonzero(partner >= 0)
    facing = np.searchsorted(key, (cuts.ridge_side[paired] ^ 1) * count + partner[paired])
    # Both sides of a ridge are nearly always triangulated alike: a triangle with a twin across (the same centroid,
    # found with each group lifted apart along a fourth axis) faces it; only the others are measured.
    centroid, lift = cuts.corners.mean(axis=1), 4 * size
    twin = np.isfinite(cKDTree(np.column_stack([centroid, lift * key_of])).query(
        np.column_stack([centroid[paired], lift * facing]), distance_upper_bound=_WELD_TOLERANCE * size)[0])
    unsure = paired[~twin]
    far = _distance_to_faces(cuts, cells, unsure, key_of, facing[~twin]) > _PARTNER_TOLERANCE * size
    partner[unsure[far]] = -1
    return partner


def _distance_to_faces(cuts: _CutFaces, cells: _Cells, queries: np.ndarray, key_of: np.ndarray, facing: np.ndarray,
                       chunk: int = 1 << 20) -> np.ndarray:
    """(q,) distance in its ridge plane from the centroid of each cut triangle `queries` (q,) to the nearest triangle
    of the group `facing` (q,) (groups as numbered by `key_of` (t,)); in chunks of about `chunk` point-triangle
    tests."""
    order = np.argsort(key_of, kind="stable")
    group_size = np.bincount(key_of)
    group_start = np.concatenate([[0], np.cumsum(group_size)[:-1]])
    tests = group_size[facing]
    distance = np.empty(len(queries))
    bounds = np.searchsorted(np.cumsum(tests), np.arange(chunk, tests.sum() + chunk, chunk), side="right")
    for begin, end in zip(np.concatenate([[0], bounds[:-1]]), bounds):
        n = tests[begin:end]
        if not len(n):
            continue
        first = np.cumsum(n) - n
        query = np.repeat(queries[begin:end], n)
        other = order[np.repeat(group_start[facing[begin:end]] - first, n) + np.arange(n.sum())]
        tangents = cells.ridge_tangents[cuts.ridge_side[query] // 2]
        point = np.einsum("pj,pkj->pk", cuts.corners[query].mean(axis=1), tangents)
        triangle = np.einsum("pcj,pkj->pck", cuts.corners[other], tangents)
        distance[begin:end] = np.minimum.reduceat(_distance_2d(point, triangle), first)
    return distance


def _distance_2d(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(m,) distance of each 2D point (m, 2) from its triangle (m, 3, 2): 0 inside."""
    edges = [(triangles[:, k], triangles[:, (k + 1) % 3]) for k in range(3)]
    nearest = np.full(len(points), np.inf)
    crossings = np.zeros(len(points), dtype=np.int64)
    for a, b in edges:
        ab, ap = b - a, points - a
        t = np.clip(np.einsum("ij,ij->i", ap, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), np.finfo(float).tiny),
                    0.0, 1.0)
        nearest = np.minimum(nearest, np.linalg.norm(ap - t[:, None] * ab, axis=1))
        cross = ab[:, 0] * ap[:, 1] - ab[:, 1] * ap[:, 0]
        crossings += np.sign(cross).astype(np.int64)
    return np.where(np.abs(crossings) == 3, 0.0, nearest)  # same side of all three edges: inside


def _contacts(cuts: _CutFaces, partner: np.ndarray, cells: _Cells, size: float) -> Contacts:
    """The contact graph: cut areas summed per pair of partners (each shared face is counted from both sides)."""
    valid = partner >= 0
    if not valid.any():
        return Contacts(np.empty((0, 2), np.int64), np.empty(0), np.empty((0, 3)), np.empty((0, 3)))
    piece, other, area = cuts.piece[valid], partner[valid], cuts.area[valid]
    ridge, side = cuts.ridge_side[valid] // 2, cuts.ridge_side[valid] % 2
    count = max(piece.max(), other.max()) + 1
    key, group = np.unique(np.minimum(piece, other) * count + np.maximum(piece, other), return_inverse=True)
    pairs = np.stack([key // count, key % count], axis=1)
    total = np.bincount(group, area, minlength=len(pairs))
    moment = cuts.corners[valid].mean(axis=1) * area[:, None]
    centroid = np.stack([np.bincount(group, moment[:, k], minlength=len(pairs)) for k in range(3)], axis=1)
    centroid /= np.maximum(total, np.finfo(float).tiny)[:, None]
    # A ridge normal points from side 0 to side 1; a pair's normal points from its lower to its higher piece.
    flip = (piece < other) != (side == 0)
    normal = np.where(flip[:, None], -1.0, 1.0) * cells.ridge_normal[ridge]
    normal = normal[np.unique(group, return_index=True)[1]]
    real = total / 2 > _CONTACT_AREA_TOLERANCE * size ** 2
    return Contacts(pairs[real], total[real] / 2, centroid[real], normal[real])


def _per_piece(pieces: Sequence[Piece], cuts: _CutFaces, partner: np.ndarray) -> list[np.ndarray]:
    """Per piece, (t,) int64 the partner of each triangle, -1 for exterior ones."""
    start = np.concatenate([[0], np.cumsum([len(p.triangles) for p in pieces])])
    flat = np.full(start[-1], -1, dtype=np.int64)
    flat[start[cuts.piece] + cuts.triangle] = partner
    return np.split(flat, start[1:-1])


def _covering(points: np.ndarray, triangles: np.ndarray, chunk: int = 1 << 20) -> np.ndarray:
    """(m,) index of the triangle (k, 3, 2) that contains each 2D point (m, 2), or comes nearest to containing it
    (largest smallest barycentric coordinate); in chunks of about `chunk` point-triangle tests."""
    a, v0, v1 = triangles[:, 0], triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0]
    det = v0[:, 0] * v1[:, 1] - v0[:, 1] * v1[:, 0]
    det = np.where(det == 0, np.finfo(float).tiny, det)
    host = np.empty(len(points), dtype=np.int64)
    step = max(1, chunk // len(triangles))
    for start in range(0, len(points), step):
        d = points[start:start + step, None, :] - a[None]
        u = (d[..., 0] * v1[:, 1] - d[..., 1] * v1[:, 0]) / det
        v = (v0[:, 0] * d[..., 1] - v0[:, 1] * d[..., 0]) / det
        host[start:start + step] = np.argmax(np.minimum(np.minimum(u, v), 1 - u - v), axis=1)
    return host


def _check_connected(indices: np.ndarray, pairs: np.ndarray) -> None:
    """ValueError unless the pieces are connected through the contact graph."""
    inside = np.isin(pairs, indices).all(axis=1)
    position = np.searchsorted(indices, pairs[inside])
    graph = coo_matrix((np.ones(len(position)), (position[:, 0], position[:, 1])), shape=(len(indices),) * 2)
    count, _ = connected_components(graph, directed=False)
    if count > 1:
        raise ValueError(f"pieces {indices.tolist()[:8]} form {count} unconnected parts; merge each part separately")


# --------------------------------------------------------------------------------------------------------------------
# Merging


def _merge(pieces: Sequence[Piece], partners: Sequence[np.ndarray], indices: np.ndarray) -> Piece:
    """One piece from `pieces` (those at `indices`): the cut faces between them are dropped and, per pair of pieces,
    the vertices of their dropped faces are welded to the other piece's: the two sides agree bit for bit (to
    rounding for degenerate sites such as grids). RuntimeError if they do not, which near-degenerate sites (a grid
    jittered by far less than the weld tolerance) can cause. The result is made authorable (`authorable`)."""
    start = np.concatenate([[0], np.cumsum([len(p.positions) for p in pieces])])
    positions = np.vstack([p.positions for p in pieces])
    triangles = np.vstack([p.triangles + s for p, s in zip(pieces, start)])
    piece = np.repeat(indices, [len(p.triangles) for p in pieces])
    partner = np.concatenate(partners)
    shared = np.isin(partner, indices)
    vertex = _weld(positions, triangles[shared], piece[shared], partner[shared])

    kept = ~shared
    used, welded = np.unique(vertex[triangles[kept]], return_inverse=True)
    positions = positions[used]
    triangles = welded.reshape(-1, 3)
    try:
        manifold_of(manifold3d.Mesh64(np.ascontiguousarray(positions), triangles.astype(np.uint64)))
    except NotAManifold as error:
        raise RuntimeError(f"the shared faces of pieces {indices.tolist()[:8]} do not match ({error}); "
                           "near-degenerate sites cause this: use random sites or jitter them by more than "
                           f"{_WELD_TOLERANCE:g} of their extent")
    attributes = {name: None if getattr(pieces[0], name) is None
                  else np.concatenate([getattr(p, name) for p in pieces])[kept]
                  for name in ("corner_uvs", "corner_normals")}
    volume, centroid = _volumes(positions[triangles], np.zeros(len(triangles), dtype=np.int64), 1)
    merged = Piece(positions=positions, triangles=triangles, interior=np.concatenate([p.interior for p in pieces])[kept],
                   cell=-1, volume=float(volume[0]), centroid=centroid[0], **attributes)
    return authorable(merged)


def _weld(positions: np.ndarray, triangles: np.ndarray, piece: np.ndarray, partner: np.ndarray) -> np.ndarray:
    """(v,) the vertex each vertex becomes when the corners of the dropped `triangles` (k, 3), each of `piece` (k,)
    facing `partner` (k,), are welded within a tolerance to the corners of the partner's faces facing the piece.

    Welding per pair keeps apart pieces that merely touch at an edge or vertex, and welding only across the pair
    keeps apart two vertices of one piece, however close (a cut passing a hair from a vertex leaves such edges;
    welding them collapsed faces and left the fragment open). Welds chain across pairs, so the vertices on an edge
    shared by three pieces become one.
    """
    _, pair_rank = np.unique(np.sort(np.stack([piece, partner], axis=1), axis=1), axis=0, return_inverse=True)
    # Each vertex once per pair it faces: (vertex, pair, its piece).
    rows = np.unique(np.stack([triangles.ravel(), np.repeat(pair_rank.ravel(), 3), np.repeat(piece, 3)], axis=1),
                     axis=0)
    corner, owner = rows[:, 0], rows[:, 2]
    span = np.ptp(positions, axis=0).max()
    # Each pair's corners are shifted far apart along a fourth axis, so one neighbour search welds within pairs only;
    # each corner links to its nearest corner of the other piece only, so two close vertices of one piece never
    # chain into one through the other side.
    points = np.column_stack([positions[corner], 4 * span * rows[:, 1]])
    k = min(8, len(points))
    _, near = cKDTree(points).query(points, k=k, distance_upper_bound=_WELD_TOLERANCE * span)
    near = near.reshape(len(points), k)
    across = (near < len(points)) & (owner[np.minimum(near, len(points) - 1)] != owner[:, None])
    found = across.any(axis=1)
    links = np.stack([corner[found], corner[near[found, np.argmax(across[found], axis=1)]]], axis=1)
    graph = coo_matrix((np.ones(len(links)), (links[:, 0], links[:, 1])), shape=(len(positions),) * 2)
    _, vertex = connected_components(graph, directed=False)
    # Name each welded vertex by its first member, so positions come from the pieces unchanged.
    return np.unique(vertex, return_index=True)[1][vertex]


# --------------------------------------------------------------------------------------------------------------------
# Authorable meshes: what USD stores (float32 points) must still be a closed manifold without degenerate faces


def authorable(piece: Piece) -> Piece:
    """The piece without triangles that float32 points would flatten: edges shorter than `AUTHORED_STEPS` float32
    steps of its largest coordinate are collapsed, and triangles flatter than that across a longer edge get that edge
    flipped. Both keep the surface closed and manifold and move it by less than the tolerance; collapses that would
    pinch it (the link condition) or turn a face over are skipped, and `usdfrac.solid.mesh_defects` then names what
    is left. The piece itself when nothing is that small (the common case)."""
    positions = piece.positions
    tolerance = AUTHORED_STEPS * authored_step(positions)
    flat = int((triangle_heights(positions, piece.triangles) < tolerance).sum())
    if flat == 0 or flat > _MAX_AUTHORED_FIXES:  # too many to fix one by one: mesh_defects reports them
        return piece
    mesh = _EditableMesh(positions, piece.triangles.copy(), piece)
    for _ in range(4):  # a fix can leave a neighbour flat: a few rounds settle it
        flat = np.flatnonzero(mesh.alive & (triangle_heights(positions, mesh.triangles) < tolerance))
        if not flat.size or not sum(mesh.fix(f, tolerance) for f in flat.tolist()):
            break
    alive = mesh.alive
    used, triangles = np.unique(mesh.triangles[alive], return_inverse=True)
    log.debug("made a piece authorable: %d of %d triangles dropped", int((~alive).sum()), len(alive))
    # Volume and centroid stay those of the piece as cut, so the pieces still sum to the solid exactly.
    return replace(piece, positions=positions[used], triangles=triangles.reshape(-1, 3), interior=mesh.interior[alive],
                   corner_uvs=None if mesh.uvs is None else mesh.uvs[alive],
                   corner_normals=None if mesh.normals is None else mesh.normals[alive])


class _EditableMesh:
    """Triangles under edge collapses and flips; only the few faces near flat triangles are ever touched, so the
    vertex-to-faces map is built from one sort and patched as faces change."""

    def __init__(self, positions: np.ndarray, triangles: np.ndarray, piece: Piece):
        self.positions, self.triangles = positions, triangles
        self.alive = np.ones(len(triangles), dtype=bool)
        self.interior = piece.interior.copy()
        self.uvs = None if piece.corner_uvs is None else piece.corner_uvs.copy()
        self.normals = None if piece.corner_normals is None else piece.corner_normals.copy()
        flat = triangles.ravel()
        order = np.argsort(flat, kind="stable")
        self._order = order // 3
        self._start = np.searchsorted(flat[order], np.arange(len(positions) + 1))
        self._added: dict[int, set[int]] = {}

    def faces(self, v: int) -> set[int]:
        found = set(self._order[self._start[v]:self._start[v + 1]].tolist()) | self._added.get(v, set())
        return {f for f in found if self.alive[f] and v in self.triangles[f]}

    def ring(self, v: int) -> set[int]:
        return {int(u) for f in self.faces(v) for u in self.triangles[f]} - {v}

    def normal(self, triangle) -> np.ndarray:
        a, b, c = self.positions[np.asarray(triangle)]
        return np.cross(b - a, c - a)

    def fix(self, f: int, tolerance: float) -> bool:
        """Collapse the shortest edge of flat triangle f if it is short, else flip its longest; True if done."""
        if not self.alive[f]:
            return False
        corners = self.positions[self.triangles[f]]
        lengths = np.linalg.norm(corners[[1, 2, 0]] - corners, axis=1)
        k = int(np.argmin(lengths))
        a, b = int(self.triangles[f, k]), int(self.triangles[f, (k + 1) % 3])
        if lengths[k] < tolerance:
            return self.collapse(min(a, b), max(a, b))
        k = int(np.argmax(lengths))
        return self.flip(f, k)

    def collapse(self, keep: int, drop: int) -> bool:
        """Move vertex `drop` onto `keep`, removing the two faces on their edge."""
        around_drop, around_keep = self.faces(drop), self.faces(keep)
        on_edge = around_drop & around_keep
        if len(on_edge) != 2:
            return False
        opposite = {int(u) for f in on_edge for u in self.triangles[f]} - {keep, drop}
        if self.ring(drop) & self.ring(keep) != opposite:  # the link condition: anything else would pinch
            return False
        moved = around_drop - on_edge
        for f in moved:
            after = np.where(self.triangles[f] == drop, keep, self.triangles[f])
            if np.dot(self.normal(after), self.normal(self.triangles[f])) <= 0:
                return False  # the face would turn over
        for f in moved:
            self.triangles[f][self.triangles[f] == drop] = keep
        self.alive[list(on_edge)] = False
        self._added.setdefault(keep, set()).update(moved)
        return True

    def flip(self, f: int, k: int) -> bool:
        """Flip edge k (corner k to k + 1) of flat face f with the face across it, when both have the same material
        and the new faces keep the orientation."""
        t = np.roll(self.triangles[f], -k)
        a, b, c = (int(x) for x in t)
        across = (self.faces(a) & self.faces(b)) - {f}
        if len(across) != 1:
            return False
        g = across.pop()
        u = np.roll(self.triangles[g], -int(np.flatnonzero(self.triangles[g] == b)[0]))  # (b, a, d)
        d = int(u[2])
        if self.interior[f] != self.interior[g] or int(u[1]) != a or d in self.ring(c):
            return False
        new_f, new_g = np.array([c, a, d]), np.array([c, d, b])
        old = self.normal(t)
        if np.dot(self.normal(new_f), old) <= 0 or np.dot(self.normal(new_g), old) <= 0:
            return False
        corner_f = {int(v): i for i, v in enumerate(self.triangles[f])}
        corner_g = {int(v): i for i, v in enumerate(self.triangles[g])}
        for values in (self.uvs, self.normals):
            if values is None:
                continue
            at_a, at_b, at_d = values[g, corner_g[a]], values[g, corner_g[b]], values[g, corner_g[d]]
            if np.allclose(values[f, corner_f[a]], at_a) and np.allclose(values[f, corner_f[b]], at_b):
                at_c, at_a = values[f, corner_f[c]], values[f, corner_f[a]]
            else:
                # A seam along the edge (a crease's normals, a UV cut): f, flat, vanishes, and the new faces lie in
                # g's plane, so c takes g's values at its place along a-b.
                ab = self.positions[b] - self.positions[a]
                along = np.clip(np.dot(self.positions[c] - self.positions[a], ab) / np.dot(ab, ab), 0.0, 1.0)
                at_c = (1 - along) * at_a + along * at_b
                if values is self.normals:
                    at_c = at_c / max(np.linalg.norm(at_c), np.finfo(float).tiny)
            values[f], values[g] = np.stack([at_c, at_a, at_d]), np.stack([at_c, at_d, at_b])
        self.triangles[f], self.triangles[g] = new_f, new_g
        for v, face in ((d, f), (c, g)):
            self._added.setdefault(v, set()).add(face)
        return True
