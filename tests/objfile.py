"""A minimal OBJ reader for the real test meshes: points and polygons as authored (no welding,
no triangulation), so extraction and repair see exactly what the file holds."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from usdfrac.discover import SourceMesh

DATA = Path(__file__).resolve().parent / "data" / "meshes"
SHARED = Path(__file__).resolve().parents[2] / "shared" / "assets" / "meshes"


def mesh_file(name: str) -> Path | None:
    """tests/data/meshes/NAME.obj, else ../shared/assets/meshes/NAME.obj, else None."""
    for folder in (DATA, SHARED):
        if (folder / f"{name}.obj").is_file():
            return folder / f"{name}.obj"
    return None


def read_obj(path: Path, *, mesh_path: str | None = None) -> SourceMesh:
    points, counts, indices = [], [], []
    for line in path.read_text(errors="replace").splitlines():
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "v":
            points.append([float(x) for x in parts[1:4]])
        elif parts[0] == "f":
            face = [int(corner.split("/")[0]) for corner in parts[1:]]
            indices += [i - 1 if i > 0 else len(points) + i for i in face]  # 1-based, or relative if < 0
            counts.append(len(face))
    name = mesh_path or "/Prop/" + path.stem.replace("-", "_")
    return SourceMesh(name, np.array(points, dtype=np.float64), np.array(counts, dtype=np.int64),
                      np.array(indices, dtype=np.int64), False, "none")
