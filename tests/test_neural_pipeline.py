"""clustering = neural through the whole pipeline: shipped weights, checksum in the payload, and
corrupt weights giving a clear error and exit code 2 (never a silent fallback)."""
import json
import shutil
from importlib import resources

from click.testing import CliRunner
from pxr import Usd, UsdGeom

import usdfrac
from usdfrac import model as M
from usdfrac.cli import main
from usdfrac.report import EXIT_INPUT_ERROR, EXIT_OK

from build_samples import hourglass
from usd_helpers import add_mesh, manifold_arrays, new_stage, tag_prim


def neural_scene(tmp_path):
    stage = new_stage(tmp_path / "scene.usda")
    points, triangles = manifold_arrays(hourglass())
    prop = UsdGeom.Xform.Define(stage, "/World/Hourglass").GetPrim()
    tag_prim(prop, cellCount=40, groupCount=3, seeds=[0, 1], clustering="neural")
    add_mesh(stage, "/World/Hourglass/Geom", points, triangles)
    stage.Save()
    return tmp_path / "scene.usda"


def test_neural_clustering_end_to_end(tmp_path):
    report = usdfrac.process(neural_scene(tmp_path))
    assert report.exit_code == EXIT_OK, report.to_json()
    (result,) = report.prims
    assert result.status == "done" and all(count >= 1 for count in result.groups.values())
    card = json.loads((resources.files("usdfrac") / "model" / "model.json").read_text())
    stage = Usd.Stage.Open(str(tmp_path / "scene.fractured.usda"))
    stage.GetPrimAtPath("/World/Hourglass").GetVariantSets().SetSelection("fracture", "seed_1")
    root = stage.GetPrimAtPath("/World/Hourglass/Fracture")
    assert root.GetAttribute("usdfrac:modelChecksum").Get() == card["sha256"]
    assert root.GetAttribute("usdfrac:clustering").Get() == "neural"


def test_corrupt_weights_exit_2_with_a_clear_message(tmp_path, monkeypatch):
    folder = tmp_path / "model"
    shutil.copytree(resources.files("usdfrac") / "model", folder)
    weights = folder / "model.pt"
    data = bytearray(weights.read_bytes())
    data[len(data) // 2] ^= 0xFF
    weights.write_bytes(bytes(data))
    monkeypatch.setattr(M, "shipped_model", lambda: M.load_model(weights))
    scene = neural_scene(tmp_path)
    result = CliRunner().invoke(main, ["process", str(scene)])
    assert result.exit_code == EXIT_INPUT_ERROR, result.output
    assert "checksum mismatch" in result.stderr
    assert not (tmp_path / "scene.fractured.usda").exists()
