"""The usdfrac command, driven in-process with click's CliRunner."""
import json

import pytest
from click.testing import CliRunner
from pxr import Usd, UsdGeom

from usdfrac.cli import main

from usd_helpers import add_mesh, new_stage


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


@pytest.mark.parametrize("command", sorted(main.commands))
def test_every_command_has_help(command):
    result = run(command, "--help")
    assert result.exit_code == 0 and "Usage:" in result.output
    assert main.commands[command].help


def untagged_scene(tmp_path, cube_arrays):
    points, triangles = cube_arrays
    stage = new_stage(tmp_path / "scene.usda")
    UsdGeom.Xform.Define(stage, "/World/Crate")
    add_mesh(stage, "/World/Crate/Geom", points, triangles)
    stage.Save()
    return tmp_path / "scene.usda"


def test_inspect_says_what_to_change_where_nothing_can_be_tagged(tmp_path, cube_arrays):
    """Warp's nonuniform.usd and Newton's unisex_shirt.usd: their only mesh sits under a typeless /root."""
    stage = Usd.Stage.CreateNew(str(tmp_path / "scene.usda"))
    stage.DefinePrim("/root")
    add_mesh(stage, "/root/shirt", *cube_arrays)
    stage.Save()
    output = run("inspect", tmp_path / "scene.usda").output
    assert output.splitlines()[0] == "no tagged prims"
    assert "/root/shirt cannot be tagged: it is a Mesh directly under /root, a typeless prim" in output


def test_inspect_lists_no_holder_of_placeholder_meshes_only(tmp_path, cube_arrays):
    """The asset validator's examples: Mesh prims with no faces (placeholders) under /Chair/Legs. Listed, tagging
    them failed with empty-mesh; the chair's seat, a real mesh, is listed alone."""
    stage = Usd.Stage.CreateNew(str(tmp_path / "scene.usda"))
    UsdGeom.Xform.Define(stage, "/Chair")
    UsdGeom.Xform.Define(stage, "/Chair/Legs")
    UsdGeom.Mesh.Define(stage, "/Chair/Legs/FrontLeftLeg")
    UsdGeom.Xform.Define(stage, "/Chair/Seat")
    add_mesh(stage, "/Chair/Seat/Cushion", *cube_arrays)
    stage.Save()
    output = run("inspect", tmp_path / "scene.usda").output
    assert "  /Chair/Seat  (1 mesh, 12 faces)" in output.splitlines() and "/Chair/Legs" not in output


def test_inspect_says_which_layers_did_not_load(tmp_path):
    """Newton's ant_multi copied without the ant.usda its 64 robots reference: inspect listed nothing, silently."""
    stage = Usd.Stage.CreateNew(str(tmp_path / "scene.usda"))
    for k in range(3):
        stage.DefinePrim(f"/World/env_{k}/Robot").GetReferences().AddReference("./ant.usda")
    stage.Save()
    output = run("inspect", tmp_path / "scene.usda").output
    (line,) = [line for line in output.splitlines() if "not loaded" in line]
    assert "ant.usda@ for reference" in line and "(and 2 more prims)" in line


def test_tag_inspect_process_report(tmp_path, cube_arrays):
    scene = untagged_scene(tmp_path, cube_arrays)
    output = run("inspect", scene).output
    # A scene nobody tagged: where to tag it
    assert "no tagged prims; these prims hold visible geometry" in output
    assert "/World/Crate  (1 mesh, 12 faces)" in output
    before = scene.read_bytes()
    result = run("tag", scene, "/World/Crate", "--cells", 6, "--groups", 2, "--seeds", "4,5",
                 "-o", tmp_path / "tagged.usda")
    assert result.exit_code == 0, result.output
    assert scene.read_bytes() == before  # -o leaves the scene alone
    entries = json.loads(run("inspect", tmp_path / "tagged.usda", "--json").output)
    assert entries[0]["prim"] == "/World/Crate"
    assert entries[0]["parameters"]["seeds"] == [4, 5] and entries[0]["parameters"]["cellCount"] == 6
    result = CliRunner().invoke(main, ["process", str(tmp_path / "tagged.usda"), "--report", "-"])
    assert result.exit_code == 0, result.stderr
    report = json.loads(result.stdout)
    assert report["prims"][0]["groups"].keys() == {"seed_4", "seed_5"}
    assert report["tool"]["usdfrac"] and report["exit_code"] == 0
    text = run("inspect", tmp_path / "tagged.fractured.usda").output
    assert "fracture variants: intact, seed_4, seed_5" in text


def test_tag_in_place_and_bad_prim(tmp_path, cube_arrays):
    scene = untagged_scene(tmp_path, cube_arrays)
    assert run("tag", scene, "/World/Crate", "--groups", 3).exit_code == 0
    assert "UsdFracFractureAPI" in Usd.Stage.Open(str(scene)).GetPrimAtPath("/World/Crate").GetAppliedSchemas()
    result = run("tag", scene, "/World/Nothing")
    assert result.exit_code == 2 and "has no prim at /World/Nothing" in result.output


def test_input_errors_exit_2(tmp_path):
    assert run("process", tmp_path / "missing.usda").exit_code == 2
    broken = tmp_path / "broken.usda"
    broken.write_text("#usda 1.0\ndef Xform \"A\" {\n")
    result = run("process", broken)
    assert result.exit_code == 2 and "cannot open" in result.output
    assert run("process", broken, "--seeds", "a,b").exit_code == 2


def test_plugin_path_points_at_plug_info():
    from pathlib import Path

    result = run("plugin-path")
    assert (Path(result.output.strip()) / "plugInfo.json").is_file()
