"""The Breaking Bad loader on a tiny folder with Breaking Bad's layout, made here by cutting a dumbbell."""
from __future__ import annotations

import manifold3d as m3d
import numpy as np
import trimesh

from usdfrac_training.breakingbad import fracture_folders, import_dataset, iter_objects
from usdfrac_training.dataset import iter_dataset
from usdfrac_training.evaluate import rebuild_fracture
from usdfrac_training.shapes import make_shape


def _write_fracture(folder, parts):
    folder.mkdir(parents=True)
    for i, part in enumerate(parts):
        mesh = part.to_mesh()
        trimesh.Trimesh(np.asarray(mesh.vert_properties)[:, :3], np.asarray(mesh.tri_verts)).export(
            folder / f"piece_{i}.obj")


def _cut(manifold, normal, offset):
    return list(manifold.split_by_plane(normal, offset))


def test_breaking_bad_folders_become_labelled_examples(tmp_path):
    shape = make_shape("dumbbell", 3)
    neck = float(shape.landmarks["neck"][0])
    solid = m3d.Manifold(m3d.Mesh(shape.solid.positions.astype(np.float32), shape.solid.triangles.astype(np.uint32)))
    obj = tmp_path / "bb" / "everyday" / "Dumbbell" / "obj0"
    _write_fracture(obj / "fractured_0", _cut(solid, (1.0, 0.0, 0.0), neck))
    left, right = _cut(solid, (1.0, 0.0, 0.0), neck - 0.25)
    _write_fracture(obj / "fractured_1", [right, *_cut(left, (0.0, 0.0, 1.0), 0.0)])
    _write_fracture(obj / "mode_0", _cut(solid, (1.0, 0.0, 0.0), neck + 0.2))
    assert [p.name for p in fracture_folders(obj)] == ["fractured_0", "fractured_1", "mode_0"]
    assert [(c, o) for c, o, _ in iter_objects(tmp_path / "bb")] == [("Dumbbell", "obj0")]

    out = tmp_path / "data"
    assert import_dataset(tmp_path / "bb", out, tessellations=2, cells=(40,)) == 2
    assert import_dataset(tmp_path / "bb", out, tessellations=2, cells=(40,)) == 0  # resumable
    examples = list(iter_dataset(out))
    assert len(examples) == 2 and examples[0].family == "Dumbbell"
    ex = examples[0]
    x = ex.cloud.centroid[:, 0]
    first = ex.labels.labels[ex.labels.fracture == 0][0]
    far = np.abs(x - neck) > 0.05
    assert len(np.unique(first[far & (x < neck)])) == 1 and len(np.unique(first[far & (x > neck)])) == 1
    assert first[far & (x < neck)][0] != first[far & (x > neck)][0]
    assert first.max() + 1 == 2 and set(ex.labels.fracture) <= {0, 1, 2}
    rebuilt = rebuild_fracture(ex)  # the example's Fracture is rebuilt from the object folder
    assert len(rebuilt.pieces) == len(ex.cloud.volume)
