"""Preview: headless PNG renders of fractured prims, for artists and CI (no display, no GPU).

Per tagged prim: the intact solid; per seed variant an exploded view of the fragments as authored,
coloured by group with the cut faces darker; and a contact sheet that clusters the same fine pieces
with every clustering method for the prim's seeds, side by side.

The renderer is a small z-buffered triangle rasteriser in numpy (flat Lambert shading, an
orthographic camera, dark outlines where groups meet), with Pillow for PNG files and labels (the
`preview` extra). It was chosen over matplotlib's Poly3DCollection, which sorts whole polygons
(painter's algorithm) so that interlocking fragments draw through each other, and over OpenGL
(pyrender + OSMesa), which needs system libraries a CI image may lack; `benchmarks/preview.py`
measures it against matplotlib. Shading is banded so that cut faces can be told from exterior
faces in any image: exterior faces are lit in [EXTERIOR_SHADE, 1] of their group's colour, cut
faces in [CUT_SHADE * EXTERIOR_SHADE, CUT_SHADE].
"""
from __future__ import annotations

import colorsys
import importlib.util
import io
import logging
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
from pxr import Usd, UsdGeom, UsdShade

from . import discover
from .author import FRACTURE_PRIM, INTACT, INTERIOR, VARIANT_SET
from .extract import extract, triangulate
from .fracture import fracture, sample_sites
from .pipeline import SITE_SEED
from .report import InputError

log = logging.getLogger(__name__)

EXTERIOR_SHADE = 0.5  # ambient share of the light: exterior faces never get darker than this
CUT_SHADE = 0.42  # cut faces: this fraction of the exterior shading (bands do not overlap: 0.42 < 0.5)
BACKGROUND = (1.0, 1.0, 1.0)
OUTLINE = (0.12, 0.12, 0.12)
INTACT_COLOR = (0.55, 0.66, 0.82)
EXPLODE = 0.6  # exploded views move each group out by this fraction of its centroid's offset
VIEW_SIZE = (512, 384)
CELL_SIZE = (256, 192)
LABEL_HEIGHT = 18


@dataclass(frozen=True)
class Shape:
    """Triangles to render, in the tagged prim's frame.

    corners:  (t, 3, 3) float64 triangle corners, counter-clockwise seen from outside
    group:    (t,) int64 colour index per triangle (-1: INTACT_COLOR)
    interior: (t,) bool, True for cut faces (drawn darker)
    """

    corners: np.ndarray
    group: np.ndarray
    interior: np.ndarray


def group_colors(count: int) -> np.ndarray:
    """(count, 3) distinct saturated colours, evenly spaced in hue (so tests can count groups by hue);
    past 24 groups hues repeat at a lower saturation."""
    hues = (np.arange(count) % 24) / min(max(count, 1), 24)
    saturation = np.where(np.arange(count) < 24, 0.75, 0.45)
    return np.array([colorsys.hsv_to_rgb(h, s, 0.95) for h, s in zip(hues, saturation)]).reshape(-1, 3)


def camera_basis(up_axis: str) -> np.ndarray:
    """(3, 3) rows: right, up, forward (into the screen), for a view from the front, right and above."""
    up = np.array([0.0, 0.0, 1.0]) if up_axis.upper() == "Z" else np.array([0.0, 1.0, 0.0])
    front = np.array([0.0, -1.0, 0.0]) if up_axis.upper() == "Z" else np.array([0.0, 0.0, 1.0])
    side = np.cross(up, front)  # right-handed: the viewer's right when looking at the front
    eye = front * 1.0 + side * 0.7 + up * 0.6  # from the object towards the camera
    forward = -eye / np.linalg.norm(eye)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    return np.stack([right, np.cross(right, forward), forward])  # right x forward: up on the screen


def render(shape: Shape, *, up_axis: str = "Y", size: tuple[int, int] = VIEW_SIZE) -> np.ndarray:
    """(h, w, 3) uint8 image of `shape` (group g in group_colors(groups)[g]), fitted to the frame."""
    width, height = size
    basis = camera_basis(up_axis)
    view = shape.corners @ basis.T  # (t, 3, 3): x right, y up, z depth
    normal = np.cross(shape.corners[:, 1] - shape.corners[:, 0], shape.corners[:, 2] - shape.corners[:, 0])
    length = np.linalg.norm(normal, axis=1)
    front = (normal @ basis[2] < 0) & (length > 0)  # outward normals facing the camera
    image = np.empty((height, width, 3))
    image[:] = BACKGROUND
    if not front.any():
        return (image * 255).round().astype(np.uint8)
    low, high = view[..., :2].reshape(-1, 2).min(axis=0), view[..., :2].reshape(-1, 2).max(axis=0)
    scale = 0.9 * min(width / max(high[0] - low[0], 1e-12), height / max(high[1] - low[1], 1e-12))
    center = (low + high) / 2
    screen = np.empty_like(view)
    screen[..., 0] = (view[..., 0] - center[0]) * scale + width / 2
    screen[..., 1] = height / 2 - (view[..., 1] - center[1]) * scale  # rows grow downwards
    screen[..., 2] = view[..., 2]
    triangle = rasterize(screen[front], width, height)
    to_light = -0.4 * basis[0] + 0.6 * basis[1] - 0.7 * basis[2]  # from the upper left, behind the camera
    unit = normal[front] / length[front, None]
    shade = EXTERIOR_SHADE + (1 - EXTERIOR_SHADE) * np.clip(unit @ (to_light / np.linalg.norm(to_light)), 0, 1)
    shade = np.where(shape.interior[front], CUT_SHADE * shade, shade)
    groups = shape.group[front]
    palette = group_colors(max(int(shape.group.max()) + 1, 1))
    base = np.where(groups[:, None] < 0, np.array(INTACT_COLOR), palette[np.maximum(groups, 0)])
    covered = triangle >= 0
    image[covered] = (base * shade[:, None])[triangle[covered]]
    # Outlines where the silhouette or the group changes, one pixel wide.
    key = np.where(covered, np.where(groups >= 0, groups, 0)[np.maximum(triangle, 0)], -1)
    edge = np.zeros_like(covered)
    edge[:, 1:] |= key[:, 1:] != key[:, :-1]
    edge[1:, :] |= key[1:, :] != key[:-1, :]
    image[edge] = OUTLINE
    return (image * 255).round().astype(np.uint8)


def rasterize(screen: np.ndarray, width: int, height: int, *, chunk: int = 1 << 21) -> np.ndarray:
    """(height, width) int64 index of the nearest triangle at each pixel centre, -1 where none.

    screen: (t, 3, 3) corners in pixels (x right, y down) and depth (smaller is nearer). All
    triangles' candidate pixels (their bounding boxes) are tested at once, in chunks of about
    `chunk` pixels; a z-buffer keeps the nearest."""
    depth_buffer = np.full(width * height, np.inf)
    index_buffer = np.full(width * height, -1, dtype=np.int64)
    x, y, z = screen[..., 0], screen[..., 1], screen[..., 2]
    x0 = np.clip(np.ceil(x.min(axis=1) - 0.5), 0, width).astype(np.int64)
    x1 = np.clip(np.floor(x.max(axis=1) - 0.5), -1, width - 1).astype(np.int64)
    y0 = np.clip(np.ceil(y.min(axis=1) - 0.5), 0, height).astype(np.int64)
    y1 = np.clip(np.floor(y.max(axis=1) - 0.5), -1, height - 1).astype(np.int64)
    columns = np.maximum(x1 - x0 + 1, 0)
    count = columns * np.maximum(y1 - y0 + 1, 0)
    area = (x[:, 1] - x[:, 0]) * (y[:, 2] - y[:, 0]) - (x[:, 2] - x[:, 0]) * (y[:, 1] - y[:, 0])
    todo = np.flatnonzero((count > 0) & (area != 0))
    bounds = np.searchsorted(np.cumsum(count[todo]), np.arange(chunk, count[todo].sum() + chunk, chunk))
    start = 0
    for stop in np.unique(np.append(bounds + 1, len(todo))):
        batch = todo[start:stop]
        start = stop
        if len(batch) == 0:
            continue
        n = count[batch]
        tri = np.repeat(batch, n)
        local = np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)
        px = x0[tri] + local % columns[tri] + 0.5
        py = y0[tri] + local // columns[tri] + 0.5
        # Barycentric weights from edge functions, normalised by the signed area (either winding).
        w0 = ((x[tri, 1] - px) * (y[tri, 2] - py) - (x[tri, 2] - px) * (y[tri, 1] - py)) / area[tri]
        w1 = ((x[tri, 2] - px) * (y[tri, 0] - py) - (x[tri, 0] - px) * (y[tri, 2] - py)) / area[tri]
        w2 = 1 - w0 - w1
        inside = (w0 >= -1e-9) & (w1 >= -1e-9) & (w2 >= -1e-9)
        depth = (w0 * z[tri, 0] + w1 * z[tri, 1] + w2 * z[tri, 2])[inside]
        pixel = (py[inside].astype(np.int64)) * width + px[inside].astype(np.int64)
        tri = tri[inside]
        order = np.lexsort((tri, depth, pixel))  # nearest first; ties to the lower triangle index
        pixel, depth, tri = pixel[order], depth[order], tri[order]
        first = np.r_[True, pixel[1:] != pixel[:-1]]
        pixel, depth, tri = pixel[first], depth[first], tri[first]
        nearer = depth < depth_buffer[pixel]
        depth_buffer[pixel[nearer]] = depth[nearer]
        index_buffer[pixel[nearer]] = tri[nearer]
    return index_buffer.reshape(height, width)


def exploded(parts: Sequence[tuple[np.ndarray, np.ndarray, int]], *, factor: float = EXPLODE) -> Shape:
    """One Shape from parts (corners (t, 3, 3), interior (t,), group), each group moved away from
    the object's centre by `factor` times its centroid's offset (area-weighted surface centroids)."""
    groups = sorted({group for _, _, group in parts})
    weights, centroids = {}, {}
    for corners, _, group in parts:
        area = np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)
        weights[group] = weights.get(group, 0.0) + area.sum()
        centroids[group] = centroids.get(group, 0.0) + (area[:, None] * corners.mean(axis=1)).sum(axis=0)
    center = {g: centroids[g] / max(weights[g], 1e-300) for g in groups}
    middle = sum(center[g] * weights[g] for g in groups) / max(sum(weights.values()), 1e-300)
    moved = [corners + factor * (center[group] - middle) for corners, _, group in parts]
    return Shape(corners=np.concatenate(moved),
                 group=np.concatenate([np.full(len(c), g, dtype=np.int64) for c, _, g in parts]),
                 interior=np.concatenate([np.asarray(i, dtype=bool) for _, i, _ in parts]))


def pieces_shape(fracture, labels: np.ndarray) -> Shape:
    """The fine pieces of a Fracture, grouped by `labels` (n,) and exploded by group."""
    return exploded([(p.positions[p.triangles], p.interior, int(label))
                     for p, label in zip(fracture.pieces, labels)])


def solid_shape(solid) -> Shape:
    return Shape(corners=solid.positions[solid.triangles], group=np.full(len(solid.triangles), -1),
                 interior=np.zeros(len(solid.triangles), dtype=bool))


# USD side: what the fractured scene holds


def variant_shapes(stage, prim_path: str) -> dict[str, Shape]:
    """Per seed variant of a fractured prim, its fragments as authored (the default-purpose meshes
    under each group; cut faces from the `interior` subset), exploded by group."""
    prim = stage.GetPrimAtPath(prim_path)
    variant_set = prim.GetVariantSets().GetVariantSet(VARIANT_SET)
    if not prim.GetVariantSets().HasVariantSet(VARIANT_SET):
        return {}
    shapes = {}
    cache = UsdGeom.XformCache()
    with Usd.EditContext(stage, stage.GetSessionLayer()):
        selected = variant_set.GetVariantSelection()
        try:
            for name in variant_set.GetVariantNames():
                if name == INTACT:
                    continue
                variant_set.SetVariantSelection(name)
                cache.Clear()
                root = stage.GetPrimAtPath(f"{prim_path}/{FRACTURE_PRIM}")
                parts = []
                for group, group_prim in enumerate(c for c in root.GetChildren() if c.IsA(UsdGeom.Xformable)
                                                   and c.GetName().startswith("Group_")):
                    for mesh_prim in Usd.PrimRange(group_prim):
                        if not mesh_prim.IsA(UsdGeom.Mesh) or UsdGeom.Imageable(mesh_prim).ComputePurpose() \
                                != UsdGeom.Tokens.default_:
                            continue
                        corners, interior = _mesh_corners(mesh_prim, prim, cache, INTERIOR)
                        parts.append((corners, interior, group))
                if parts:
                    shapes[name] = exploded(parts)
        finally:
            variant_set.SetVariantSelection(selected)
    return shapes


def _mesh_corners(mesh_prim, root, cache, interior_material: str) -> tuple[np.ndarray, np.ndarray]:
    """(t, 3, 3) triangle corners in `root`'s frame and (t,) cut-face flags of a fragment mesh."""
    mesh = UsdGeom.Mesh(mesh_prim)
    points = np.asarray(mesh.GetPointsAttr().Get(), dtype=np.float64).reshape(-1, 3)
    counts = np.asarray(mesh.GetFaceVertexCountsAttr().Get(), dtype=np.int64)
    indices = np.asarray(mesh.GetFaceVertexIndicesAttr().Get(), dtype=np.int64)
    triangles, _ = triangulate(counts, indices)
    face = np.repeat(np.arange(len(counts)), np.maximum(counts - 2, 0))  # the polygon of each triangle
    matrix = np.array(cache.ComputeRelativeTransform(mesh_prim, root)[0])
    points = points @ matrix[:3, :3] + matrix[3, :3]
    if mesh.GetOrientationAttr().Get() == UsdGeom.Tokens.leftHanded:
        triangles = triangles[:, ::-1]
    cut = np.zeros(len(counts), dtype=bool)
    binding = UsdShade.MaterialBindingAPI(mesh_prim)
    for subset in binding.GetMaterialBindSubsets():
        material = UsdShade.MaterialBindingAPI(subset.GetPrim()).ComputeBoundMaterial()[0]
        if subset.GetPrim().GetName() == "interior" or (material and material.GetPrim().GetName() == interior_material):
            cut[np.asarray(subset.GetIndicesAttr().Get(), dtype=np.int64)] = True
    if not binding.GetMaterialBindSubsets():
        material = binding.ComputeBoundMaterial()[0]
        cut[:] = bool(material) and material.GetPrim().GetName() == interior_material
    return points[triangles], cut[face]


@dataclass(frozen=True)
class PrimPreview:
    prim: str
    files: dict[str, Path]  # "intact", "seed_<n>", "sheet" -> PNG file
    groups: dict[str, int]  # "seed_<n>" -> group count in that view
    problem: str = ""  # why this prim has no preview (its files are then empty)


def file_stem(prim_path: str) -> str:
    return re.sub(r"[^A-Za-z0-9_]+", "_", prim_path).strip("_") or "root"


def default_folder(scene: Path) -> Path:
    """props.fractured.usda -> props.fractured_previews/ beside it."""
    return scene.with_name(f"{scene.stem}_previews")


def preview(scene, *, prim: str | None = None, out: str | Path | None = None,
            methods: Sequence[str] | None = None) -> list[PrimPreview]:
    """Render every tagged prim of `scene` (a path; or only `prim`) into PNGs under `out`.

    A prim that cannot be rendered gets a PrimPreview with its `problem` and no files. Raises
    InputError when the scene cannot be opened, `prim` is not a tagged prim, or Pillow is missing
    (install the `preview` extra)."""
    if importlib.util.find_spec("PIL") is None:  # the user's to fix, not each prim's problem
        raise InputError("previews need Pillow: pip install 'usdfrac[preview]'")

    scene = Path(scene)
    stage = discover.open_stage(str(scene))
    folder = Path(out) if out else default_folder(scene)
    info = discover.stage_info(stage)
    # Read the source meshes as authored, whatever variant the scene selects.
    with Usd.EditContext(stage, stage.GetSessionLayer()):
        for fractured in stage.Traverse():
            if fractured.GetVariantSets().HasVariantSet(VARIANT_SET):
                fractured.GetVariantSets().SetSelection(VARIANT_SET, INTACT)
    tagged, issues = discover.discover(stage)
    if prim is not None:
        tagged = [t for t in tagged if t.path == prim]
        if not tagged:
            problem = next((i.message for i in issues if i.prim == prim), "is not a tagged prim")
            raise InputError(f"{scene}: {prim} {problem}")
    previews = []
    for item in tagged:
        try:
            previews.append(preview_prim(stage, item, folder, up_axis=info.up_axis, methods=methods))
        except Exception as error:  # one prim's bad mesh must not stop the others' previews
            log.debug("no preview of %s", item.path, exc_info=True)
            previews.append(PrimPreview(item.path, {}, {}, problem=f"{type(error).__name__}: {error}"))
    return previews


def preview_prim(stage, item, folder: Path, *, up_axis: str, methods: Sequence[str] | None = None) -> PrimPreview:
    """The intact view, one exploded view per seed variant and the contact sheet of one tagged prim."""
    from .cluster import METHODS, cluster_seeds  # torch: only when a sheet is drawn

    params = item.params
    solid, _ = extract(item.meshes, prim=item.path, repair=params.repair == "repair", subdivision=params.subdivision)
    stem = file_stem(item.path)
    files, groups = {}, {}
    files["intact"] = _save(render(solid_shape(solid), up_axis=up_axis), folder / f"{stem}.intact.png")
    authored = variant_shapes(stage, item.path)
    for name, shape in authored.items():
        files[name] = _save(render(shape, up_axis=up_axis), folder / f"{stem}.{name}.png")
        groups[name] = len(np.unique(shape.group))
    pieces = fracture(solid, sample_sites(solid, params.cell_count, seed=SITE_SEED))
    # The first row is what was authored, by the prim's own method (the default `physics` included); the others
    # are computed here. `physics` and `volume-impacts` are left out of those: their volume mesh costs 2-20 s per
    # prim, more than the rest together.
    rows = []
    if all(f"seed_{seed}" in authored for seed in params.seeds):
        rows.append((f"{params.clustering} (authored)", [(seed, authored[f"seed_{seed}"]) for seed in params.seeds]))
    default = [m for m in ("neural", *METHODS) if m not in ("physics", "volume-impacts", params.clustering)]
    for method in methods or default:
        try:
            labels = cluster_seeds(pieces, params.group_count, method=method, seeds=params.seeds)
        except (InputError, ValueError) as error:  # e.g. unusable model weights: the other rows still show
            log.warning("%s: no %s row in the contact sheet (%s)", item.path, method, error)
            continue
        rows.append((method, [(seed, pieces_shape(pieces, labels[seed])) for seed in params.seeds]))
    files["sheet"] = _save(contact_sheet(item.path, rows, up_axis=up_axis), folder / f"{stem}.sheet.png")
    return PrimPreview(item.path, files, groups)


def contact_sheet(title: str, rows: Sequence[tuple[str, Sequence[tuple[int, Shape]]]], *, up_axis: str,
                  cell: tuple[int, int] = CELL_SIZE) -> np.ndarray:
    """A grid of exploded views: one row per clustering method, one column per seed, labelled."""
    from PIL import Image, ImageDraw

    width, height = cell
    columns = max((len(cells) for _, cells in rows), default=1)
    sheet = Image.new("RGB", (columns * width, LABEL_HEIGHT + len(rows) * (height + LABEL_HEIGHT)), "white")
    draw = ImageDraw.Draw(sheet)
    draw.text((4, 3), f"{title}: the same pieces, by clustering method (rows) and seed (columns)", fill="black")
    for r, (method, cells) in enumerate(rows):
        top = LABEL_HEIGHT + r * (height + LABEL_HEIGHT)
        for c, (seed, shape) in enumerate(cells):
            groups = len(np.unique(shape.group))
            draw.text((c * width + 4, top + 3), f"{method}, seed {seed}: {groups} groups", fill="black")
            sheet.paste(Image.fromarray(render(shape, up_axis=up_axis, size=cell)), (c * width, top + LABEL_HEIGHT))
    return np.asarray(sheet)


def _save(image: np.ndarray, path: Path) -> Path:
    """Write a PNG atomically (temporary name, then rename), as every usdfrac output."""
    from PIL import Image

    from .files import write_atomically

    png = io.BytesIO()
    Image.fromarray(image).save(png, format="PNG", optimize=False)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomically(path, png.getvalue())
    return path
