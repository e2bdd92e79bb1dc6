"""Examples from real Breaking Bad data, for users who have it (it is not downloadable here).

Breaking Bad's layout is `<root>/<subset>/<Category>/<object_id>/{fractured_<k>,mode_<k>}/piece_<i>.obj`, every
piece in place in the object normalised to the unit cube. An object's solid is the union of the pieces of its first
fracture; it is Voronoi-fractured with usdfrac exactly like a procedural shape, and each Voronoi piece takes the
fragment (piece_<i>.obj) that contains its center of mass (the nearest fragment when none does). The examples
written are those of `usdfrac_training.dataset` (same arrays and meta; family = category, split by the object's
position in its category, `source` = the object folder), so training and evaluation read both alike.
"""
from __future__ import annotations

import json
import logging
import re
from pathlib import Path
from typing import Iterator

import manifold3d as m3d
import numpy as np
from scipy.spatial import cKDTree

from usdfrac.solid import Solid

from . import GENERATOR_VERSION
from .dataset import DatasetError, save_example, split_of
from .labelling import PieceCloud, distinct_labellings, tessellate
from .shapes import load_mesh, normalise, solid_from_manifold
from usdfrac.voxels import inside

log = logging.getLogger(__name__)

_FRACTURE = re.compile(r"^(fractured|mode)_(\d+)$")


def iter_objects(root: str | Path) -> Iterator[tuple[str, str, Path]]:
    """(category, object_id, folder) of every object under `root`, sorted."""
    for folder in sorted(Path(root).glob("*/*/*")):
        if folder.is_dir() and any(_FRACTURE.match(p.name) for p in folder.iterdir()):
            yield folder.parent.name, folder.name, folder


def fracture_folders(folder: Path) -> list[Path]:
    """The object's fracture folders: fractured_<k> by k, then mode_<k> by k."""
    found = [p for p in folder.iterdir() if p.is_dir() and _FRACTURE.match(p.name)]
    return sorted(found, key=lambda p: (_FRACTURE.match(p.name)[1] != "fractured", int(_FRACTURE.match(p.name)[2])))


def _pieces(fracture: Path) -> list[Solid]:
    paths = sorted(fracture.glob("piece_*.obj"), key=lambda p: int(p.stem.split("_")[1]))
    return [load_mesh(p, normalised=False).solid for p in paths]


def object_solid(folder: str | Path) -> tuple[Solid, np.ndarray, float]:
    """The object (the union of its first fracture's pieces) in the unit-cube frame, with the (offset, scale)
    that maps the pieces' frame onto it."""
    pieces = _pieces(fracture_folders(Path(folder))[0])
    manifolds = [m3d.Manifold(m3d.Mesh(p.positions.astype(np.float32), p.triangles.astype(np.uint32)))
                 for p in pieces]
    return normalise(solid_from_manifold(m3d.Manifold.batch_boolean(manifolds, m3d.OpType.Add)))


def fragment_rows(folder: Path, centroid: np.ndarray, offset: np.ndarray, scale: float) -> np.ndarray:
    """(f, n) fragment of each of n piece centroids (unit-cube frame), one row per fracture folder."""
    rows = []
    for fracture in fracture_folders(folder):
        pieces = [Solid((p.positions - offset) * scale, p.triangles) for p in _pieces(fracture)]
        found = np.full(len(centroid), -1)
        for i, piece in enumerate(pieces):
            found[(found < 0) & inside(centroid, piece)] = i
        if (found < 0).any():  # outside every fragment (a non-convex piece): the nearest fragment's surface
            owner = np.concatenate([np.full(len(p.positions), i) for i, p in enumerate(pieces)])
            near = cKDTree(np.concatenate([p.positions for p in pieces])).query(centroid[found < 0])[1]
            found[found < 0] = owner[near]
        rows.append(found)
    return np.array(rows)


def import_dataset(root: str | Path, out: str | Path, *, tessellations: int = 8,
                   cells: tuple[int, ...] = (64, 96, 128, 192, 256), seed: int = 0, min_groups: int = 2,
                   max_groups: int = 20) -> int:
    """Write examples for every Breaking Bad object under `root` into `out` (resumable: existing examples are
    kept); returns the number of examples written."""
    out = Path(out)
    (out / "examples").mkdir(parents=True, exist_ok=True)
    manifest = out / "manifest.json"
    wanted = dict(generator_version=GENERATOR_VERSION, breakingbad=dict(root=str(Path(root).resolve()),
                  tessellations=tessellations, cells=list(cells), seed=seed, min_groups=min_groups,
                  max_groups=max_groups))
    if manifest.exists() and json.loads(manifest.read_text()) != wanted:
        raise DatasetError(f"{out} was imported with other options; use a new folder")
    manifest.write_text(json.dumps(wanted, indent=2, sort_keys=True) + "\n")
    written = 0
    member: dict[str, int] = {}
    for category, object_id, folder in iter_objects(root):
        j = member[category] = member.get(category, -1) + 1
        shape_id = f"{category}_{object_id}"
        paths = [out / "examples" / f"{shape_id}_t{t:02d}.npz" for t in range(tessellations)]
        if all(p.exists() for p in paths):
            continue
        solid, offset, scale = object_solid(folder)
        shape_seed = int(np.random.SeedSequence([seed, j, *map(ord, shape_id)]).generate_state(1)[0])
        rng = np.random.default_rng(np.random.SeedSequence([shape_seed, 1]))
        drawn = rng.choice(np.asarray(cells), size=tessellations)
        site_seeds = rng.integers(0, 2**31 - 1, size=tessellations)
        for t, path in enumerate(paths):
            if path.exists():
                continue
            cloud: PieceCloud = tessellate(solid, int(drawn[t]), seed=int(site_seeds[t]))
            rows = fragment_rows(folder, cloud.centroid, offset, scale)
            labels = distinct_labellings(rows, cloud.pairs, min_groups=min_groups, max_groups=max_groups)
            meta = dict(shape_id=shape_id, family=category, split=split_of(j), shape_index=written,
                        shape_member=j, shape_seed=shape_seed, shape_params={}, landmarks={}, source=str(folder),
                        tessellation=t, cells=int(drawn[t]), site_seed=int(site_seeds[t]), pieces=len(cloud.volume),
                        labellings=len(labels.labels), physical_fractures=len(rows),
                        generator_version=GENERATOR_VERSION, breakingbad_subset=folder.parent.parent.name)
            save_example(path, cloud, labels, meta)
            written += 1
        log.info("imported %s (%d fractures)", shape_id, len(fracture_folders(folder)))
    return written
