"""Blender round trip (`make test-dcc`): a seed variant of the samples, selected with `usdfrac select`, imported
with Blender's own USD importer (bpy 5, in its own Python 3.13 venv) and rendered with Cycles.

Skipped unless USDFRAC_BLENDER_PYTHON (default: .venv-dcc/bin/python, made by `make .venv-dcc/.installed`)
is a Python that imports bpy."""
import json
import os
import re
import subprocess
from pathlib import Path

import numpy as np
import pytest
from pxr import Usd, UsdGeom, UsdShade

import usdfrac
from usdfrac.report import EXIT_OK
from usdfrac.variants import select_variant

from usd_helpers import ROOT

BLENDER_PYTHON = Path(os.environ.get("USDFRAC_BLENDER_PYTHON", ROOT / ".venv-dcc" / "bin" / "python"))
SCRIPT = Path(__file__).with_name("dcc") / "blender_roundtrip.py"

pytestmark = pytest.mark.skipif(not BLENDER_PYTHON.exists(),
                                reason=f"no Blender Python at {BLENDER_PYTHON} (make test-dcc installs bpy)")


def expected_fragments(view):
    """Per fragment mesh of the selected variant: its name and which faces are cut faces."""
    stage = Usd.Stage.Open(str(view))
    fragments = {}
    for prim in stage.Traverse():
        if prim.IsA(UsdGeom.Mesh) and UsdGeom.Imageable(prim).ComputePurpose() == UsdGeom.Tokens.default_:
            faces = len(UsdGeom.Mesh(prim).GetFaceVertexCountsAttr().Get())
            interior = np.zeros(faces, dtype=bool)
            for subset in UsdShade.MaterialBindingAPI(prim).GetMaterialBindSubsets():
                if subset.GetPrim().GetName() == "interior":
                    interior[np.asarray(subset.GetIndicesAttr().Get())] = True
            fragments[prim.GetName()] = interior
    return fragments


def test_blender_imports_a_seed_variant_and_renders_it(tmp_path):
    from build_samples import build_scene

    Image = pytest.importorskip("PIL.Image")
    scene = build_scene(tmp_path / "props.usda", cell_count=16, group_count=3, seeds=(0,))
    assert usdfrac.process(scene).exit_code == EXIT_OK
    view = select_variant(tmp_path / "props.fractured.usda", "seed_0").output
    expected = expected_fragments(view)
    run = subprocess.run([str(BLENDER_PYTHON), str(SCRIPT), str(view), str(tmp_path / "blender")],
                         capture_output=True, text=True, timeout=900)
    assert run.returncode == 0, run.stdout + run.stderr
    # Blender prints importer problems as "Warning: ..." / "WARNING ..." lines (bad faces, missing files).
    problems = [line for line in (run.stdout + run.stderr).splitlines() if re.search(r"warning|error", line, re.I)]
    assert problems == []
    result = json.loads((tmp_path / "blender" / "blender.json").read_text())
    meshes = {name: entry for name, entry in result["objects"].items() if entry["type"] == "MESH"}
    assert set(meshes) == set(expected)  # one object per fragment, named by prop and group; no intact mesh
    assert all(re.fullmatch(r"(Hourglass|Table|Mug|Creature)_Group_\d{3}", name) for name in meshes)
    for name, entry in meshes.items():
        slots = [re.sub(r"\.\d+$", "", slot) for slot in entry["slots"]]
        assert slots == ["Exterior", "Interior"], name
        got = np.array([re.sub(r"\.\d+$", "", slot) == "Interior" for slot in entry["face_material"]])
        assert np.array_equal(got, expected[name]), name  # each face in its slot
        assert "st" in entry["uv_layers"] and entry["custom_normals"], name
    for name, material in result["materials"].items():
        assert material is not None, name  # UsdPreviewSurface became a Principled BSDF
    exterior, interior = result["materials"]["Exterior"], result["materials"]["Interior"]
    assert sum(interior["base_color"]) < sum(exterior["base_color"]) and interior["roughness"] > exterior["roughness"]
    render = np.asarray(Image.open(tmp_path / "blender" / "render.png").convert("RGB"), dtype=np.float64) / 255
    lit = render.max(axis=2) > 0.2
    assert lit.mean() > 0.01, "the Cycles render is black"
