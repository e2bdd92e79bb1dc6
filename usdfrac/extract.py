"""Extract: the source meshes of one tagged prim -> one closed, outward, manifold `Solid`.

Plain arrays in, plain arrays out (no pxr): triangulate n-gons, honour leftHanded winding, weld
duplicate vertices with a tolerance relative to the object's size, repair what is safe to repair
(`usdfrac.repair`, unless strict), then require a closed manifold solid. Each problem raises a
PrimError naming the mesh and the numbers, so an artist knows what to fix.
"""
from __future__ import annotations

import logging
from dataclasses import replace
from typing import Sequence

import manifold3d
import numpy as np
from scipy.sparse.csgraph import connected_components
from scipy.sparse import coo_matrix
from scipy.spatial import cKDTree

from .discover import SourceMesh
from .repair import (EdgeCensus, Repair, RepairLimits, Surface, drop_collapsed, edge_census, repair_surface,
                     signed_volumes, unique_rows, unite)
from .report import PrimError
from .solid import NotAManifold, Solid, manifold_of, mesh_arrays

log = logging.getLogger(__name__)

WELD_TOLERANCE = 1e-6  # relative to the bounding-box diagonal


def triangulate(face_counts: np.ndarray, face_indices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Fan-triangulate polygons.

    Returns (triangles (t, 3) int64 point indices, corners (t, 3) int64 indices into face_indices,
    so face-varying attributes follow their corners).
    """
    counts = np.asarray(face_counts, dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    fans = np.maximum(counts - 2, 0)
    face_of_tri = np.repeat(np.arange(len(counts)), fans)
    k = np.arange(fans.sum()) - np.repeat(np.cumsum(fans) - fans, fans)  # fan index within its face
    first = starts[face_of_tri]
    corners = np.stack([first, first + k + 1, first + k + 2], axis=1)
    return face_indices[corners], corners


def _validate(mesh: SourceMesh, prim: str) -> None:
    n = len(mesh.points)
    if not np.isfinite(mesh.points).all():
        raise PrimError("non-finite-points", prim, f"{mesh.path} has NaN or infinite points")
    if mesh.face_counts.sum() != len(mesh.face_indices):
        raise PrimError("bad-topology", prim, f"{mesh.path}: faceVertexCounts sum to "
                        f"{mesh.face_counts.sum()} but there are {len(mesh.face_indices)} faceVertexIndices")
    if len(mesh.face_indices) and (mesh.face_indices.min() < 0 or mesh.face_indices.max() >= n):
        raise PrimError("bad-topology", prim, f"{mesh.path}: faceVertexIndices reference points outside "
                        f"0..{n - 1}")
    if (mesh.face_counts < 3).any():
        raise PrimError("bad-topology", prim, f"{mesh.path}: {(mesh.face_counts < 3).sum()} faces have fewer "
                        "than 3 vertices")


def _mesh_triangles(mesh: SourceMesh):
    triangles, corners = triangulate(mesh.face_counts, mesh.face_indices)
    if mesh.left_handed:  # clockwise faces: reverse so every triangle is counter-clockwise
        triangles, corners = triangles[:, ::-1], corners[:, ::-1]
    uvs = None if mesh.uvs is None else mesh.uvs[corners]
    normals = None if mesh.normals is None else mesh.normals[corners]
    return triangles, uvs, normals


def _subdivide(meshes: Sequence[SourceMesh], subdivision: str) -> tuple[list[SourceMesh], list[Repair]]:
    """Refine catmullClark meshes (unless `subdivision` is "cage"); say per mesh what was fractured."""
    done, notes = [], []
    for mesh in meshes:
        scheme = mesh.subdivision_scheme
        if scheme in ("none", "", "bilinear"):  # bilinear: the limit surface is the cage's own faces
            done.append(mesh)
            continue
        edges = np.sort(np.stack([mesh.face_indices, mesh.face_indices[_next_corner(mesh.face_counts)]], 1), 1)
        manifold = len(edges) == 0 or unique_rows(edges)[2].max() <= 2
        if subdivision == "refined" and scheme == "catmullClark" and manifold:
            refined = catmull_clark(mesh)
            done.append(refined)
            notes.append(Repair("subdivision-refined", 1, f"{mesh.path}: subdivisionScheme = catmullClark: "
                                f"fractured the surface refined by one Catmull-Clark level ({len(mesh.face_counts):,} "
                                f"-> {len(refined.face_counts):,} faces; creases, corners and authored normals are not "
                                "used); fragments are polygonal (subdivisionScheme = none)"))
            continue
        why = {"cage": "as usdfrac:subdivision = cage asks", "loop": "Loop refinement is not implemented"}.get(
            subdivision if subdivision == "cage" else scheme, "its edges are not manifold, so it cannot be refined")
        done.append(mesh)
        notes.append(Repair("subdivision-cage", 1, f"{mesh.path}: subdivisionScheme = {scheme}: the control cage is "
                            f"fractured ({why}); fragments are polygonal (subdivisionScheme = none)"))
    return done, notes


def _next_corner(face_counts: np.ndarray) -> np.ndarray:
    """(c,) index of the next corner of the same face, for every face corner."""
    starts = np.concatenate([[0], np.cumsum(face_counts)[:-1]])
    following = np.arange(int(face_counts.sum())) + 1
    following[starts + face_counts - 1] = starts
    return following


def catmull_clark(mesh: SourceMesh) -> SourceMesh:
    """One level of Catmull-Clark subdivision (DeRose et al. rules; boundaries as USD's default
    interpolateBoundary = edgeAndCorner: boundary edges are B-spline creases, corners stay).

    Every n-gon becomes n quads (corner, edge point, face point, edge point), keeping its winding;
    face-varying UVs are interpolated linearly; authored normals are dropped (they describe the cage)."""
    points, counts, corners = mesh.points, mesh.face_counts, mesh.face_indices
    n, f = len(points), len(counts)
    face = np.repeat(np.arange(f), counts)
    following = _next_corner(counts)
    previous = np.empty_like(following)
    previous[following] = np.arange(len(following))
    face_point = np.zeros((f, 3))
    np.add.at(face_point, face, points[corners])
    face_point /= counts[:, None]
    keys, edge, uses = unique_rows(np.sort(np.stack([corners, corners[following]], 1), 1))
    boundary = uses == 1
    e = len(keys)
    ends = points[keys]  # (e, 2, 3)
    around = np.zeros((e, 3))
    np.add.at(around, edge, face_point[face])
    edge_point = np.where(boundary[:, None], ends.mean(axis=1), (ends.sum(axis=1) + around) / (2 + uses[:, None]))
    # Interior vertex: (Q + 2R + (k - 3) S) / k, with Q the mean face point, R the mean edge midpoint.
    faces_at = np.bincount(corners, minlength=n).astype(np.float64)
    q = np.zeros((n, 3))
    np.add.at(q, corners, face_point[face])
    ends_flat = keys.T.ravel()
    k = np.bincount(ends_flat, minlength=n).astype(np.float64)
    r = np.zeros((n, 3))
    np.add.at(r, ends_flat, np.tile(ends.mean(axis=1), (2, 1)))
    on_boundary = np.bincount(keys[boundary].ravel(), minlength=n)
    vertex_point = points.copy()
    inner = (on_boundary == 0) & (k >= 3)
    vertex_point[inner] = ((q[inner] / faces_at[inner, None] + 2 * r[inner] / k[inner, None]
                            + (k[inner, None] - 3) * points[inner]) / k[inner, None])
    # Boundary vertex on a smooth boundary: 3/4 S + 1/8 of its two boundary neighbours.
    neighbours = np.zeros((n, 3))
    np.add.at(neighbours, keys[boundary, 0], points[keys[boundary, 1]])
    np.add.at(neighbours, keys[boundary, 1], points[keys[boundary, 0]])
    crease = (on_boundary == 2) & (faces_at > 1)
    vertex_point[crease] = 0.75 * points[crease] + neighbours[crease] / 8
    quads = np.stack([corners, n + edge, n + e + face, n + edge[previous]], axis=1)
    uvs = None
    if mesh.uvs is not None:
        face_uv = np.zeros((f, 2))
        np.add.at(face_uv, face, mesh.uvs)
        face_uv /= counts[:, None]
        uvs = np.stack([mesh.uvs, (mesh.uvs + mesh.uvs[following]) / 2, face_uv[face],
                        (mesh.uvs + mesh.uvs[previous]) / 2], axis=1).reshape(-1, 2)
    return replace(mesh, points=np.concatenate([vertex_point, edge_point, face_point]),
                   face_counts=np.full(len(corners), 4, dtype=np.int64), face_indices=quads.ravel(),
                   uvs=uvs, normals=None)


def weld(positions: np.ndarray, tolerance: float) -> tuple[np.ndarray, np.ndarray]:
    """Merge vertices closer than `tolerance`; returns (unique positions, old -> new index)."""
    pairs = cKDTree(positions, balanced_tree=False).query_pairs(tolerance, output_type="ndarray")  # faster build
    n = len(positions)
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    # Keep the lowest original index of each cluster as its representative, in original order.
    first = np.full(label.max() + 1, n)
    np.minimum.at(first, label, np.arange(n))
    order = np.argsort(first)
    new_index = np.empty_like(order)
    new_index[order] = np.arange(len(order))
    return positions[first[order]], new_index[label]


def extract_solid(meshes: Sequence[SourceMesh], *, prim: str, repair: bool = False) -> Solid:
    """Join the meshes of one tagged prim into one validated Solid, or raise PrimError.

    Strict and cage by default (no change to the authored faces); `extract` also says what it did."""
    return extract(meshes, prim=prim, repair=repair, subdivision="cage")[0]


def extract(meshes: Sequence[SourceMesh], *, prim: str, repair: bool = True, subdivision: str = "refined",
            limits: RepairLimits = RepairLimits()) -> tuple[Solid, list[Repair]]:
    """The meshes of one tagged prim as one closed, outward, manifold Solid, and what was done to
    them (repairs, subdivision) as Repair records.

    `subdivision` ("refined" or "cage", as usdfrac:subdivision) says what a catmullClark mesh
    becomes: its surface refined by one Catmull-Clark level, or its control cage as authored.

    With repair=False nothing is changed beyond welding coincident vertices (and dropping the faces
    that welding collapses): any other problem raises PrimError. With repair=True the problems that
    are safe to fix are fixed (see usdfrac.repair) and listed; the others raise PrimError."""
    for mesh in meshes:
        _validate(mesh, prim)
    meshes = _unite_shapes(meshes)
    meshes, notes = _subdivide(meshes, subdivision)
    parts = [_mesh_triangles(mesh) for mesh in meshes]
    offsets = np.cumsum([0] + [len(m.points) for m in meshes])
    positions = np.concatenate([m.points for m in meshes])
    triangles = np.concatenate([tris + offset for (tris, _, _), offset in zip(parts, offsets)])
    owner = np.concatenate([np.full(len(tris), i) for i, (tris, _, _) in enumerate(parts)])
    uvs = _join_corner_attribute([p[1] for p in parts], [len(p[0]) for p in parts], 2)
    normals = _join_corner_attribute([p[2] for p in parts], [len(p[0]) for p in parts], 3)
    names = ", ".join(m.path for m in meshes)
    if len(triangles) == 0:
        raise PrimError("empty-mesh", prim, f"its meshes ({names}) have no faces")
    extent = float(np.linalg.norm(positions.max(axis=0) - positions.min(axis=0)))
    if extent == 0:
        raise PrimError("zero-volume", prim, f"all points of {names} coincide")
    if not np.isfinite(extent):
        raise PrimError("non-finite-points", prim, f"{names} span more than the float range")
    positions, remap = weld(positions, WELD_TOLERANCE * extent)
    surface = Surface(positions, remap[triangles].astype(np.int64), owner.astype(np.int64), uvs, normals)
    surface, collapsed = drop_collapsed(surface)
    repairs = notes
    if collapsed:
        log.debug("%s: welding collapsed %d triangles", prim, collapsed)
        if repair:
            repairs.append(Repair("dropped-degenerate-faces", collapsed, f"dropped {collapsed} faces that "
                                  "collapsed to an edge or a point when coincident vertices were welded"))
    paths = [m.path for m in meshes]
    if repair:
        if len(surface.triangles) == 0:
            raise PrimError("zero-volume", prim, f"every face of {names} is degenerate")
        surface, more, census = repair_surface(surface, prim=prim, mesh_paths=paths, size=extent, limits=limits)
        repairs += more
    else:
        census = edge_census(surface.triangles)
    _check_edges(surface, census, paths, prim)
    used = np.zeros(len(surface.positions), dtype=bool)  # the vertices faces use, renumbered in order (no sort)
    used[surface.triangles.ravel()] = True
    triangles = (np.cumsum(used) - 1)[surface.triangles]
    solid = Solid(surface.positions[used], triangles.astype(np.int64), surface.uvs, surface.normals)
    _check_volume_and_overlaps(solid, census, prim, names)
    return solid, repairs


def _unite_shapes(meshes: Sequence[SourceMesh]) -> list[SourceMesh]:
    """The implicit solids among `meshes` as one, united exactly with manifold3d and named by the first, in its place.

    Physics scenes build bodies from overlapping shapes (NVIDIA Newton's ant: a sphere and four capsules whose ends
    meet at its centre); their tessellations then share faces exactly, which repair would report as 1,152 repeated
    faces and 96 non-manifold edges of geometry nobody authored."""
    shapes = [m for m in meshes if m.implicit]
    if len(shapes) < 2:
        return list(meshes)
    solids = [manifold_of(manifold3d.Mesh64(np.ascontiguousarray(m.points), np.ascontiguousarray(
        _mesh_triangles(m)[0].astype(np.uint64)))) for m in shapes]
    points, triangles = mesh_arrays(manifold3d.Manifold.batch_boolean(solids, manifold3d.OpType.Add))
    one = SourceMesh(shapes[0].path, points, np.full(len(triangles), 3, np.int64), triangles.ravel(), False, "none",
                     implicit=True)
    return [one if m is shapes[0] else m for m in meshes if not m.implicit or m is shapes[0]]


def _join_corner_attribute(values, sizes, width):
    """Concatenate per-mesh corner attributes; a mesh without them gets zeros."""
    if all(v is None for v in values):
        return None
    return np.concatenate([v if v is not None else np.zeros((n, 3, width)) for v, n in zip(values, sizes)])


def _check_edges(surface: Surface, census: EdgeCensus, mesh_paths: Sequence[str], prim: str) -> None:
    """Closed and manifold: every edge has exactly two faces, traversed in opposite directions."""
    edge_owner = np.repeat(surface.owner, 3)

    def where(mask_per_edge, what, code, hint):
        bad = np.flatnonzero(mask_per_edge)
        edge_rows = np.flatnonzero(mask_per_edge[census.inverse])
        culprits = sorted({mesh_paths[i] for i in edge_owner[edge_rows]})
        at = surface.positions[census.keys[bad[0]]].mean(axis=0)
        raise PrimError(code, prim, f"{len(bad)} {what} in {', '.join(culprits)} (first near "
                        f"({at[0]:.4g}, {at[1]:.4g}, {at[2]:.4g})); {hint}")

    if len(surface.triangles) == 0:
        raise PrimError("zero-volume", prim, f"every face of {', '.join(mesh_paths)} is degenerate")
    uses = census.uses
    if (uses == 1).any():
        holes = _count_loops(census.keys[uses == 1])
        where(uses == 1, f"open boundary edges ({holes} holes)", "open-boundary",
              "the mesh is not closed: close the holes in the DCC or tag a closed mesh")
    if (uses > 2).any():
        where(uses > 2, "non-manifold edges (shared by more than two faces)", "non-manifold-edge",
              "separate the touching shells or remove internal faces")
    if (census.forward != 1).any():
        where(census.forward != 1, "edges whose two faces have opposite winding", "inconsistent-winding",
              "some faces are flipped: unify the normals in the DCC")


def _count_loops(edges: np.ndarray) -> int:
    """Connected components of the boundary edges: about the number of holes."""
    nodes, flat = np.unique(edges, return_inverse=True)
    flat = flat.reshape(-1, 2)
    graph = coo_matrix((np.ones(len(flat)), (flat[:, 0], flat[:, 1])), shape=(len(nodes), len(nodes)))
    return connected_components(graph, directed=False)[0]


def _check_volume_and_overlaps(solid: Solid, census: EdgeCensus, prim: str, names: str) -> None:
    """`census`: the surface's, whose faces the solid keeps in order (only the vertices are renumbered)."""
    # Volumes about the mean point: far from the origin the plain divergence sum loses digits.
    count, label = census.shells  # shared with repair's count of shells after a union
    shells = signed_volumes(solid.positions, solid.triangles, label, count)
    volume = float(shells.sum())
    scale = solid.size ** 3
    if abs(volume) <= 1e-12 * scale:
        raise PrimError("zero-volume", prim, f"{names} enclose no volume (flat or degenerate surface)")
    if volume < 0:
        raise PrimError("inside-out", prim, f"{names} face inward (volume {volume:.4g}): check the "
                        "orientation attribute (rightHanded/leftHanded) or reverse the normals")
    try:
        solid.manifold  # built here once and kept for the site sampling and the booleans
    except NotAManifold as error:
        raise PrimError("not-manifold", prim, f"manifold3d rejects {names}: {error}") from None
    # Overlapping shells (kit-bashed props) are the common self-intersection: their exact union
    # (inward shells are hollows, subtracted) holds less than the sum of their volumes. A single
    # shell folding over itself is not checked.
    if count < 2:
        return
    united = unite(solid.positions, solid.triangles, label, np.sign(shells).astype(np.int64), prim=prim).volume()
    if abs(united - volume) > 1e-9 * max(volume, scale):
        raise PrimError("self-intersection", prim, f"{names} hold {count} closed shells that overlap (or are "
                        f"inside out): their union encloses {united:.4g}, their sum {volume:.4g}; union the "
                        "shells in the DCC")
