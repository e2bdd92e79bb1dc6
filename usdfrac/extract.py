"""Extract: the source meshes of one tagged prim -> one closed, outward, manifold `Solid`.

Plain arrays in, plain arrays out (no pxr): triangulate n-gons, honour leftHanded winding, weld
duplicate vertices with a tolerance relative to the object's size, repair what is safe to repair
(`usdfrac.repair`, unless strict), then require a closed manifold solid. Each problem raises a
PrimError naming the mesh and the numbers, so an artist knows what to fix.
"""
from __future__ import annotations

import logging
from typing import Sequence

import manifold3d
import numpy as np
from scipy.sparse.csgraph import connected_components
from scipy.sparse import coo_matrix
from scipy.spatial import cKDTree

from .discover import SourceMesh
from .repair import (Repair, RepairLimits, Surface, drop_collapsed, edge_census, probes_inside, repair_surface,
                     winding_numbers)
from .report import PrimError
from .solid import Solid

log = logging.getLogger(__name__)

WELD_TOLERANCE = 1e-6  # relative to the bounding-box diagonal
WINDING_SAMPLES = 64  # surface points probed for overlapping shells / self-intersection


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


def _mesh_triangles(mesh: SourceMesh, prim: str):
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
    triangles, corners = triangulate(mesh.face_counts, mesh.face_indices)
    if mesh.left_handed:  # clockwise faces: reverse so every triangle is counter-clockwise
        triangles, corners = triangles[:, ::-1], corners[:, ::-1]
    uvs = None if mesh.uvs is None else mesh.uvs[corners]
    normals = None if mesh.normals is None else mesh.normals[corners]
    return triangles, uvs, normals


def weld(positions: np.ndarray, tolerance: float) -> tuple[np.ndarray, np.ndarray]:
    """Merge vertices closer than `tolerance`; returns (unique positions, old -> new index)."""
    pairs = cKDTree(positions).query_pairs(tolerance, output_type="ndarray")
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

    Strict by default (as `usdfrac:repair = "strict"`); `extract` also says what was repaired."""
    return extract(meshes, prim=prim, repair=repair)[0]


def extract(meshes: Sequence[SourceMesh], *, prim: str, repair: bool = True,
            limits: RepairLimits = RepairLimits()) -> tuple[Solid, list[Repair]]:
    """The meshes of one tagged prim as one closed, outward, manifold Solid, and the repairs made.

    With repair=False nothing is changed beyond welding coincident vertices (and dropping the faces
    that welding collapses): any other problem raises PrimError. With repair=True the problems that
    are safe to fix are fixed (see usdfrac.repair) and listed; the others raise PrimError."""
    parts = [_mesh_triangles(mesh, prim) for mesh in meshes]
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
    repairs = []
    if collapsed:
        log.debug("%s: welding collapsed %d triangles", prim, collapsed)
        if repair:
            repairs.append(Repair("dropped-degenerate-faces", collapsed, f"dropped {collapsed} faces that "
                                  "collapsed to an edge or a point when coincident vertices were welded"))
    paths = [m.path for m in meshes]
    if repair:
        if len(surface.triangles) == 0:
            raise PrimError("zero-volume", prim, f"every face of {names} is degenerate")
        surface, more = repair_surface(surface, prim=prim, mesh_paths=paths, size=extent, limits=limits)
        repairs += more
    _check_edges(surface, paths, prim)
    used, triangles = np.unique(surface.triangles, return_inverse=True)
    solid = Solid(surface.positions[used], triangles.reshape(-1, 3).astype(np.int64), surface.uvs, surface.normals)
    _check_volume_and_overlaps(solid, prim, names)
    return solid, repairs


def _join_corner_attribute(values, sizes, width):
    """Concatenate per-mesh corner attributes; a mesh without them gets zeros."""
    if all(v is None for v in values):
        return None
    return np.concatenate([v if v is not None else np.zeros((n, 3, width)) for v, n in zip(values, sizes)])


def _check_edges(surface: Surface, mesh_paths: Sequence[str], prim: str) -> None:
    """Closed and manifold: every edge has exactly two faces, traversed in opposite directions."""
    census = edge_census(surface.triangles)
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


def _check_volume_and_overlaps(solid: Solid, prim: str, names: str) -> None:
    volume = solid.volume
    scale = solid.size ** 3
    if abs(volume) <= 1e-12 * scale:
        raise PrimError("zero-volume", prim, f"{names} enclose no volume (flat or degenerate surface)")
    if volume < 0:
        raise PrimError("inside-out", prim, f"{names} face inward (volume {volume:.4g}): check the "
                        "orientation attribute (rightHanded/leftHanded) or reverse the normals")
    status = to_manifold(solid).status()
    if status != manifold3d.Error.NoError:
        raise PrimError("not-manifold", prim, f"manifold3d rejects {names}: {status.name}")
    # Overlapping shells (kit-bashed props) are the common self-intersection; a single shell is
    # not probed, because the probe costs (probes x triangles) and one shell rarely folds over.
    if _shell_count(solid.triangles, len(solid.positions)) < 2:
        return
    probes = probes_inside(solid.positions, solid.triangles, WINDING_SAMPLES, 1e-5 * solid.size)
    winding = winding_numbers(probes, solid.positions, solid.triangles)
    if (np.abs(winding - 1) > 0.5).any():
        raise PrimError("self-intersection", prim, f"{names} intersect themselves or hold overlapping "
                        f"shells (winding number {winding.max():.0f} found inside); union the shells "
                        "in the DCC")


def _shell_count(triangles: np.ndarray, vertex_count: int) -> int:
    """Shells through shared vertices; vertices no face uses are not shells."""
    rows = np.repeat(triangles[:, 0], 2)
    cols = triangles[:, 1:].ravel()
    graph = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(vertex_count, vertex_count))
    unused = vertex_count - len(np.unique(triangles))
    return connected_components(graph, directed=False)[0] - unused


def to_manifold(solid: Solid) -> manifold3d.Manifold:
    mesh = manifold3d.Mesh64(np.ascontiguousarray(solid.positions, dtype=np.float64),
                             np.ascontiguousarray(solid.triangles, dtype=np.uint64))
    return manifold3d.Manifold(mesh)
