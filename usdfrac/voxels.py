"""Adaptive voxel cells of a Solid: the volume mesh the runtime's `volume-impacts` clustering simulates on.

A coarse grid of cubes, each kept whole where it lies wholly inside the solid, and split `refine`^3 ways where the
surface crosses it, its inside sub-cubes kept one by one. Insideness is tested at every sub-cube's centre, so a part
survives down to about half a sub-cube: a bottle's neck, a table's legs or a mug's handle, which a uniform grid of
the same cell count loses (1,000 of the ground truth's tets, usdfrac_training.tetmesh, drop 15 % of the sample
table: its legs). The impact simulation (usdfrac.modes.CellImpacts) only needs the dual graph, so the coarse and
fine cells need not conform: two cells touch with the area of the sub-cube faces between them, or of one face where
their sub-cubes meet only at an edge or a corner (a thin sloped wall's staircase). Its surface is the cells' outer
sub-cube faces.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import manifold3d as m3d
import numpy as np
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from usdfrac.solid import Solid

log = logging.getLogger(__name__)

# The square face of a sub-cube normal to each axis at its lower side, as 4 corners (offsets in sub-cubes).
_FACE = {0: np.array([[0, 0, 0], [0, 1, 0], [0, 1, 1], [0, 0, 1]]),
         1: np.array([[0, 0, 0], [0, 0, 1], [1, 0, 1], [1, 0, 0]]),
         2: np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]])}


def inside(points: np.ndarray, solid: Solid) -> np.ndarray:
    """(p,) bool: which (p, 3) points lie inside the closed `solid`.

    Points are grouped by height; each height's manifold3d cross-section is tested with the 2D winding number
    (angles summed over its polygon edges), which is robust for points on the axis of a revolved profile where
    ray parity is not. Grid points take one height per layer, so this stays cheap; points go through in chunks of
    about WINDING_CHUNK (point, edge) pairs, so memory stays bounded on a detailed mesh's cross-sections.
    """
    manifold = m3d.Manifold(m3d.Mesh(solid.positions.astype(np.float32), solid.triangles.astype(np.uint32)))
    heights, group = np.unique(np.round(points[:, 2], 12), return_inverse=True)
    order = np.argsort(group.ravel(), kind="stable")
    starts = np.searchsorted(group.ravel()[order], np.arange(len(heights) + 1))
    out = np.zeros(len(points), bool)
    for g, z in enumerate(heights):
        polygons = manifold.slice(float(z)).to_polygons()
        if not polygons:
            continue
        a = np.concatenate(polygons)
        b = np.concatenate([np.roll(p, -1, axis=0) for p in polygons])
        at_height = order[starts[g]:starts[g + 1]]
        step = max(1, WINDING_CHUNK // len(a))
        for first in range(0, len(at_height), step):
            sel = at_height[first:first + step]
            da = a[None] - points[sel, None, :2]  # (p, e, 2)
            db = b[None] - points[sel, None, :2]
            cross = da[..., 0] * db[..., 1] - da[..., 1] * db[..., 0]
            dot = (da * db).sum(-1)
            out[sel] = np.abs(np.arctan2(cross, dot).sum(1)) > np.pi  # winding number 1 <=> angle sum 2 pi
    return out


WINDING_CHUNK = 1 << 21


@dataclass(frozen=True)
class VoxelMesh:
    """Cells of a solid and their dual graph.

    volume:        (n,) float64
    centroid:      (n, 3) float64
    pairs:         (m, 2) int64, cells sharing sub-cube faces, pairs[:, 0] < pairs[:, 1]
    face_area:     (m,) float64, the area they share
    surface:       (b, 3, 3) float64 triangles of the cells' outer faces
    surface_cell:  (b,) int64, the cell owning each
    origin, step:  the sub-cube grid: sub-cube (i, j, k) spans origin + [i, i + 1] * step, ...
    cell_of:       (grid) int64, the cell of each sub-cube, -1 outside
    voxel:         the coarse cube's side (refine * step)
    """

    volume: np.ndarray
    centroid: np.ndarray
    pairs: np.ndarray
    face_area: np.ndarray
    surface: np.ndarray
    surface_cell: np.ndarray
    origin: np.ndarray
    step: float
    cell_of: np.ndarray
    voxel: float

    def locate(self, points: np.ndarray) -> np.ndarray:
        """(p,) int64: the cell holding each (p, 3) point, or the one with the nearest centroid for a point in no
        cell."""
        points = np.asarray(points, float)
        index = np.floor((points - self.origin) / self.step).astype(np.int64)
        on_grid = ((index >= 0) & (index < np.array(self.cell_of.shape))).all(1)
        cells = np.full(len(points), -1, np.int64)
        cells[on_grid] = self.cell_of[tuple(index[on_grid].T)]
        lost = cells < 0
        if lost.any():
            cells[lost] = cKDTree(self.centroid).query(points[lost])[1]
        return cells


def _sub_cubes_inside(solid: Solid, origin: np.ndarray, size: float, dims: np.ndarray, refine: int) -> np.ndarray:
    """(dims * refine) bool: which sub-cube centres lie inside `solid`. Only the sub-cubes of the coarse cubes a
    surface triangle's bounding box touches are tested one by one: every other cube lies wholly on one side, as
    does each face-connected region of them, so one centre per region is tested. On sparse shapes (a wire frame
    fills a thousandth of its box) that is a few percent of the sub-cubes."""
    triangles = solid.positions[solid.triangles]
    low = np.clip(np.floor((triangles.min(1) - origin) / size).astype(np.int64), 0, dims - 1)
    high = np.clip(np.floor((triangles.max(1) - origin) / size).astype(np.int64), 0, dims - 1)
    crossed = np.zeros(tuple(dims), bool)
    small = ((high - low) <= 1).all(1)  # most triangles of a fine mesh: at most 2 x 2 x 2 cubes
    for offset in _block(2):
        cube = np.minimum(low[small] + offset, high[small])
        crossed[tuple(cube.T)] = True
    for a, b in zip(low[~small], high[~small]):
        crossed[a[0]:b[0] + 1, a[1]:b[1] + 1, a[2]:b[2] + 1] = True
    regions, count = ndimage.label(~crossed)  # 6-connected, numbered from 1; the crossed cubes are 0
    label, first = np.unique(regions.ravel(), return_index=True)
    first = first[label > 0]
    region_inside = np.zeros(count + 1, bool)
    region_inside[label[label > 0]] = inside(origin + (np.stack(np.unravel_index(first, tuple(dims)), 1) + 0.5)
                                             * size, solid)
    sub_inside = _spread(region_inside[regions], refine)
    step = size / refine
    sub = (np.argwhere(crossed)[:, None, :] * refine + _block(refine)[None]).reshape(-1, 3)
    sub_inside[tuple(sub.T)] = inside(origin + (sub + 0.5) * step, solid)
    return sub_inside


def _spread(coarse: np.ndarray, refine: int) -> np.ndarray:
    """A per-cube array repeated onto the cube's `refine`^3 sub-cubes."""
    return coarse.repeat(refine, 0).repeat(refine, 1).repeat(refine, 2)


def _block(refine: int) -> np.ndarray:
    """(refine^3, 3) the offsets of the sub-cubes of one cube."""
    return np.stack(np.meshgrid(*[np.arange(refine)] * 3, indexing="ij"), -1).reshape(-1, 3)


def _cells(sub_inside: np.ndarray, refine: int) -> tuple[np.ndarray, int]:
    """The cell of each sub-cube (-1 outside) and the cell count: a coarse cube wholly inside is one cell, each
    inside sub-cube of the others one cell."""
    dims = np.array(sub_inside.shape) // refine
    whole = sub_inside.reshape(dims[0], refine, dims[1], refine, dims[2], refine).all(axis=(1, 3, 5))
    coarse_id = np.full(whole.shape, -1, np.int64)
    coarse_id[whole] = np.arange(int(whole.sum()))
    cell_of = _spread(coarse_id, refine)
    alone = sub_inside & (cell_of < 0)
    cell_of[alone] = int(whole.sum()) + np.arange(int(alone.sum()))
    return cell_of, int(whole.sum() + alone.sum())


def voxelise(solid: Solid, *, target_cells: int = 1000, refine: int = 2, passes: int = 6,
             keep_share: float = 0.05) -> VoxelMesh:
    """Adaptive voxel cells of `solid`, about `target_cells` of them (within 15 % when `passes` refinements of the
    cube size reach it, else the nearest tried), and of its face-connected components those holding at least
    `keep_share` of the volume (a prop's parts, not crumbs). ValueError when no sub-cube centre lies inside."""
    lo, hi = solid.bounds
    size = (abs(solid.volume) / target_cells) ** (1 / 3)
    best = None
    for _ in range(passes):
        dims = np.ceil((hi - lo) / size).astype(int) + 2  # a cube of margin all round
        origin = (lo + hi) / 2 - dims * size / 2
        step = size / refine
        sub_inside = _sub_cubes_inside(solid, origin, size, dims, refine)
        cell_of, count = _cells(sub_inside, refine)
        if best is None or abs(count - target_cells) < abs(best[3] - target_cells):
            best = (origin, step, cell_of, count)
        if abs(count - target_cells) <= 0.15 * target_cells or count == 0:
            break
        size *= (count / target_cells) ** (1 / 2)  # the count grows between size^-2 (surface) and size^-3 (bulk)
    origin, step, cell_of, count = best
    if count == 0:
        raise ValueError("the solid is thinner than the voxel grid everywhere: no cell kept")
    pairs, face_area, surface, surface_cell = _faces(cell_of, origin, step)
    occupied = np.argwhere(cell_of >= 0)
    cell = cell_of[tuple(occupied.T)]
    volume = np.bincount(cell, minlength=count) * step ** 3
    centroid = np.stack([np.bincount(cell, origin[a] + (occupied[:, a] + 0.5) * step, count) for a in range(3)], 1)
    centroid /= np.bincount(cell, minlength=count)[:, None]
    parts, part = connected_components(coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])),
                                                  shape=(count, count)), directed=False)
    if parts > 1:
        share = np.bincount(part, volume) / volume.sum()
        kept_parts = share >= min(keep_share, share.max())
        keep = kept_parts[part]
        log.info("voxel cells: kept %d of %d components (%.1f%% of the volume)", kept_parts.sum(), parts,
                 100 * volume[keep].sum() / volume.sum())
        renumber = np.where(keep, np.cumsum(keep) - 1, -1)
        joint = keep[pairs[:, 0]] & keep[pairs[:, 1]]
        pairs, face_area = renumber[pairs[joint]], face_area[joint]
        outer = keep[surface_cell]
        surface, surface_cell = surface[outer], renumber[surface_cell[outer]]
        volume, centroid = volume[keep], centroid[keep]
        cell_of = np.where(cell_of >= 0, renumber[np.maximum(cell_of, 0)], -1)
    return VoxelMesh(volume, centroid, pairs, face_area, surface, surface_cell, origin, step, cell_of,
                     step * refine)


def _faces(cell_of: np.ndarray, origin: np.ndarray, step: float):
    """The dual graph (pairs, shared area) and outer faces (triangles, owning cell) of the sub-cube grid."""
    padded = np.pad(cell_of, 1, constant_values=-1)
    pairs, surface, surface_cell = [], [], []
    for axis in range(3):
        moved = np.moveaxis(padded, axis, 0)
        low, high = moved[:-1], moved[1:]  # the sub-cubes either side of each face normal to `axis`
        between = (low >= 0) & (high >= 0) & (low != high)
        pairs.append(np.stack([low[between], high[between]], 1))
        for own, other in ((low, high), (high, low)):
            outer = (own >= 0) & (other < 0)
            index = np.argwhere(outer)  # moved (padded) coordinates: `axis` first
            corner = np.empty_like(index)
            corner[:, [axis] + [a for a in range(3) if a != axis]] = index
            corner -= 1  # unpadded sub-cube coordinates, but along `axis` the face between padded i, i + 1 is at i
            corner[:, axis] += 1
            quad = origin + (corner[:, None, :] + _FACE[axis][None]) * step  # (q, 4, 3)
            surface += [quad[:, [0, 1, 2]], quad[:, [0, 2, 3]]]
            surface_cell += [own[outer], own[outer]]
    pairs.append(_diagonal_pairs(cell_of))
    pairs, shared = np.unique(np.sort(np.concatenate(pairs), axis=1), axis=0, return_counts=True)
    return pairs.reshape(-1, 2), shared * step ** 2, np.concatenate(surface), np.concatenate(surface_cell)


# Sub-cube offsets to the neighbours across an edge or a corner, one of each opposite two.
_DIAGONALS = np.array([d for d in _block(3).reshape(-1, 3) - 1
                       if (d != 0).sum() >= 2 and d[np.flatnonzero(d)[0]] > 0])


def _diagonal_pairs(cell_of: np.ndarray) -> np.ndarray:
    """Cells whose sub-cubes touch only at an edge or a corner, every sub-cube between them (of their 2 x 2 or
    2 x 2 x 2 block) outside: a wall thinner than a sub-cube, sloped to the grid, voxelises as a staircase of such
    steps, and without them falls apart into face-connected strips (the USD Teapot's body into 227). Each step
    shares one sub-cube face's area, as the strips' faces do: the wall is no weaker at its steps. Inside a thicker
    part some sub-cube between always lies inside, so it gets none."""
    padded = np.pad(cell_of, 1, constant_values=-1)

    def at(offset) -> np.ndarray:  # the cell of the sub-cube at `offset` from each sub-cube
        return padded[tuple(slice(1 + o, n - 1 + o) for o, n in zip(offset, padded.shape))]

    pairs = []
    for d in _DIAGONALS:
        # the sub-cubes between: every offset taking some of d's nonzero steps, not none or all
        between = {tuple(d * corner) for corner in _block(2)} - {(0, 0, 0), tuple(d)}
        there = at(d)
        step = (cell_of >= 0) & (there >= 0) & (cell_of != there)
        for offset in sorted(between):
            step &= at(offset) < 0
        pairs.append(np.stack([cell_of[step], there[step]], 1))
    return np.concatenate(pairs)
