"""Bad input and hostile conditions: runs killed at random points, paths from prim names, unreadable
layers and missing textures, units and frames, animated points, parameters and memory limits,
PointInstancer prototypes."""
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from click.testing import CliRunner
from manifold3d import Manifold
from pxr import Sdf, Usd, UsdGeom, UsdPhysics, Vt

import usdfrac
from usdfrac.author import payload_file_name
from usdfrac.cli import main
from usdfrac.discover import SourceMesh
from usdfrac.extract import extract
from usdfrac.report import EXIT_OK, EXIT_PRIM_FAILED

from usd_helpers import ROOT, add_mesh, manifold_arrays, new_stage, tag_prim


def folder_bytes(folder):
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def build_props(folder, cells):
    from build_samples import build_scene

    folder.mkdir(parents=True, exist_ok=True)
    return build_scene(folder / "props.usda", cell_count=cells, group_count=3, seeds=(0, 1), clustering="impacts")


def run_cli(scene, *, kill_after=None, sig=signal.SIGTERM):
    """Run `usdfrac process` in a child process, optionally sending `sig` after `kill_after` s."""
    child = subprocess.Popen([sys.executable, "-m", "usdfrac.cli", "process", str(scene)], cwd=ROOT,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    if kill_after is not None:
        try:
            child.wait(timeout=kill_after)
        except subprocess.TimeoutExpired:
            child.send_signal(sig)
    out, err = child.communicate(timeout=120)
    return child.returncode, err.decode()


def assert_nothing_half_written(folder, *, temporaries_allowed=False):
    for path in sorted(folder.rglob("*")):
        if ".tmp" in path.name:
            assert temporaries_allowed and path.name.startswith("."), path
            continue
        if path.suffix in (".usda", ".usdc"):
            layer = Sdf.Layer.OpenAsAnonymous(str(path))  # a truncated crate file does not open
            assert layer is not None, path
            if path.suffix == ".usdc":
                assert layer.customLayerData["usdfrac"]["contentHash"], path


def test_killed_runs_leave_no_partial_file_and_a_rerun_finishes_the_job(tmp_path):
    reference = build_props(tmp_path / "reference", cells=16)
    started = time.perf_counter()
    code, err = run_cli(reference)
    full = time.perf_counter() - started
    assert code == EXIT_OK, err
    expected = folder_bytes(reference.parent)
    rng = np.random.default_rng(7)
    for trial, sig in enumerate([signal.SIGTERM, signal.SIGINT, signal.SIGKILL]):
        scene = build_props(tmp_path / f"trial{trial}", cells=16)
        source = scene.read_bytes()
        code, err = run_cli(scene, kill_after=rng.uniform(0.5, 0.95) * full, sig=sig)
        # Finished before the signal, stopped by it (128 + n), or killed while still importing (-n).
        assert code in (EXIT_OK, 128 + sig, -sig), err
        if code == 128 + sig:
            assert "interrupted" in err, err
        assert scene.read_bytes() == source
        assert_nothing_half_written(scene.parent, temporaries_allowed=sig == signal.SIGKILL)
        code, err = run_cli(scene)
        assert code == EXIT_OK, err
        assert folder_bytes(scene.parent) == expected, f"trial {trial} ({sig.name})"


@pytest.mark.parametrize("prim_path", ["/World/Ünïcødé_Prop", "/World/" + "Long" * 60, "/World/A_B", "/World/A/B"])
def test_payload_names_stay_inside_their_folder(tmp_path, prim_path):
    folder = tmp_path / "payloads"
    path = (folder / payload_file_name(prim_path, 3)).resolve()
    assert path.parent == folder.resolve() and len(path.name) < 120
    assert path.name.isascii() and path.name.endswith(".seed_3.usdc")
    assert payload_file_name("/World/A_B", 0) != payload_file_name("/World/A/B", 0)


def test_unreadable_layers_and_missing_textures_do_not_stop_other_prims(tmp_path, cube_arrays):
    points, triangles = cube_arrays
    (tmp_path / "broken.usda").write_text('#usda 1.0\ndef Xform "X" { this is not usd }\n')
    stage = new_stage(tmp_path / "scene.usda")
    stage.GetRootLayer().subLayerPaths.append("./missing.usda")
    prop = UsdGeom.Xform.Define(stage, "/World/Good").GetPrim()
    tag_prim(prop, cellCount=6, groupCount=2)
    prop.CreateAttribute("model:cardTextureXPos", Sdf.ValueTypeNames.Asset).Set(Sdf.AssetPath("./cards/x.png"))
    add_mesh(stage, "/World/Good/Geom", points, triangles)
    stage.DefinePrim("/World/Broken", "Xform").GetReferences().AddReference("./broken.usda")
    stage.DefinePrim("/World/Gone", "Xform").GetReferences().AddReference("./nowhere.usda")
    stage.Save()
    report = usdfrac.process(tmp_path / "scene.usda")
    assert report.exit_code == EXIT_OK and [(r.prim, r.status) for r in report.prims] == [("/World/Good", "done")]
    stage_issues = {(i.code, i.severity) for i in report.issues}
    assert stage_issues == {("missing-sublayer", "warning"), ("unreadable-layer", "warning")}
    messages = " ".join(i.message for i in report.issues)
    assert "missing.usda" in messages and "broken.usda" in messages and "Expected }" in messages
    assert "nowhere.usda" in messages
    (texture,) = report.prims[0].issues
    assert texture.code == "missing-texture" and "model:cardTextureXPos = @./cards/x.png@" in texture.message


def test_corrupt_root_layer_is_an_input_error(tmp_path):
    (tmp_path / "scene.usda").write_text("#usda 1.0\ndef Xform \"X\" { nope }\n")
    result = CliRunner().invoke(main, ["process", str(tmp_path / "scene.usda")])
    assert result.exit_code == 2 and "cannot open" in result.output


@pytest.mark.parametrize("text, said", [
    # The asset validator's examples: an elided array, and a comment above the header.
    ('#usda 1.0\ndef Mesh "Cube" {\n    int[] faceVertexIndices = [0, 1, 2, 3, ...]\n}\n',
     "line 3, column 45: parse error at '..]' in </Cube.faceVertexIndices>"),
    ('# Invalid: a cube\n#usda 1.0\ndef Mesh "Cube" {\n}\n',
     "not a USD layer: it begins '# Invalid: a cube', where a text layer begins '#usda 1.0'"),
])
def test_an_unreadable_layer_is_named_with_where_and_why_not_usds_internals(tmp_path, text, said):
    (tmp_path / "scene.usda").write_text(text)
    result = CliRunner().invoke(main, ["inspect", str(tmp_path / "scene.usda")])
    assert result.exit_code == 2 and f"scene.usda: {said}" in result.output, result.output
    assert "pxrInternal" not in result.output and "Error in" not in result.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scene.usda"]


def test_units_and_up_axis_are_honoured(tmp_path, cube_arrays):
    """Centimetres, Z up: a 2 x 1 x 1 cm box of density 1000 kg/m^3 weighs 2 g."""
    points, triangles = cube_arrays
    stage = Usd.Stage.CreateNew(str(tmp_path / "scene.usda"))
    UsdGeom.SetStageMetersPerUnit(stage, UsdGeom.LinearUnits.centimeters)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    prop = UsdGeom.Xform.Define(stage, "/Prop").GetPrim()
    stage.SetDefaultPrim(prop)
    tag_prim(prop, cellCount=6, groupCount=2, density=1000.0)
    add_mesh(stage, "/Prop/Geom", points, triangles)
    stage.Save()
    report = usdfrac.process(tmp_path / "scene.usda")
    assert report.exit_code == EXIT_OK, report.to_json()
    out = Usd.Stage.Open(str(tmp_path / "scene.fractured.usda"))
    assert UsdGeom.GetStageUpAxis(out) == "Z" and UsdGeom.GetStageMetersPerUnit(out) == pytest.approx(0.01)
    out.GetPrimAtPath("/Prop").GetVariantSets().SetSelection("fracture", "seed_0")
    groups = [g for g in out.GetPrimAtPath("/Prop/Fracture").GetChildren() if g.GetName().startswith("Group_")]
    assert sum(UsdPhysics.MassAPI(g).GetMassAttr().Get() for g in groups) == pytest.approx(2e-3, rel=1e-5)
    payload = Usd.Stage.Open(report.prims[0].outputs[0])
    assert UsdGeom.GetStageUpAxis(payload) == "Z" and UsdGeom.GetStageMetersPerUnit(payload) == pytest.approx(0.01)


@pytest.mark.parametrize("scale", [1e-4, 1.0, 1e5])
def test_tolerances_scale_with_the_object(scale, cube_arrays):
    """The same cracked, flipped box repairs the same way in any unit."""
    points, triangles = cube_arrays
    soup = points[triangles].reshape(-1, 3)
    soup[0] += 2e-5  # a crack of 1e-5 of the size
    faces = np.arange(len(soup)).reshape(-1, 3)
    faces[1] = faces[1, ::-1]
    mesh = SourceMesh("/P/Geom", soup * scale, np.full(len(faces), 3), faces.ravel(), False, "none")
    solid, repairs = extract([mesh], prim="/P")
    assert {r.code: r.count for r in repairs} == {"welded-vertices": 1, "reoriented-faces": 1}
    assert solid.volume == pytest.approx(2.0 * scale ** 3, rel=1e-4)


def animated_scene(tmp_path, *, default=False):
    points, triangles = manifold_arrays(Manifold.cube([1, 1, 1]))
    stage = new_stage(tmp_path / "scene.usda")
    prop = UsdGeom.Xform.Define(stage, "/World/Prop").GetPrim()
    tag_prim(prop, cellCount=4, groupCount=2)
    mesh = add_mesh(stage, "/World/Prop/Geom", points, triangles, uvs=False)
    attribute = mesh.GetPointsAttr()
    attribute.Clear()
    for frame, size in ((1, 1.0), (2, 2.0)):
        attribute.Set(Vt.Vec3fArray.FromNumpy((points * size).astype(np.float32)), frame)
    if default:
        attribute.Set(Vt.Vec3fArray.FromNumpy((points * 3).astype(np.float32)))
    stage.Save()
    return tmp_path / "scene.usda"


def test_animated_points_use_the_first_sample_or_the_given_time(tmp_path):
    from usdfrac.discover import discover

    scene = animated_scene(tmp_path)
    tagged, issues = discover(Usd.Stage.Open(str(scene)))
    assert np.ptp(tagged[0].meshes[0].points, axis=0) == pytest.approx([1, 1, 1])
    (issue,) = issues
    assert issue.code == "animated-points" and "used time 1" in issue.message and "--time" in issue.message
    tagged, issues = discover(Usd.Stage.Open(str(scene)), time=Usd.TimeCode(2))
    assert np.ptp(tagged[0].meshes[0].points, axis=0) == pytest.approx([2, 2, 2]) and not issues
    report = usdfrac.process(scene, time=2.0, dry_run=True)
    assert report.exit_code == EXIT_OK and not report.all_issues
    tagged, issues = discover(Usd.Stage.Open(str(animated_scene(tmp_path / "d", default=True))))
    assert np.ptp(tagged[0].meshes[0].points, axis=0) == pytest.approx([3, 3, 3]) and not issues


@pytest.fixture
def two_props(tmp_path, cube_arrays):
    points, triangles = cube_arrays
    stage = new_stage(tmp_path / "scene.usda")
    for name, cells in (("Small", 6), ("Huge", 4096)):
        prop = UsdGeom.Xform.Define(stage, f"/World/{name}").GetPrim()
        tag_prim(prop, cellCount=cells, groupCount=2)
        add_mesh(stage, f"/World/{name}/Geom", points, triangles)
    stage.Save()
    return tmp_path / "scene.usda"


def test_large_requests_are_refused_before_any_work(two_props):
    report = usdfrac.process(two_props, memory_limit=300 * 2**20)
    assert report.exit_code == EXIT_PRIM_FAILED
    results = {r.prim: r for r in report.prims}
    assert results["/World/Small"].status == "done"
    huge = results["/World/Huge"]
    assert huge.status == "failed" and huge.timings == {}  # refused before extraction
    slow, issue = sorted(huge.issues, key=lambda i: i.code)
    # the default clustering's LPs would take minutes on 4,096 pieces: said up front, with the fast way out
    assert slow.code == "slow-clustering" and "about 13 min" in slow.message and "neural" in slow.message
    assert issue.code == "too-large" and "GiB" in issue.message and "usdfrac:cellCount = 4096" in issue.message
    assert "more than the memory limit (0.3 GiB)" in issue.message
    result = CliRunner().invoke(main, ["process", str(two_props), "--dry-run", "--max-memory", "0.3"])
    assert result.exit_code == EXIT_PRIM_FAILED and "[too-large]" in result.output
    assert usdfrac.process(two_props, dry_run=True).exit_code == EXIT_OK  # 3/4 of this machine's memory


def test_out_of_range_parameters_name_the_attribute_and_the_range(tmp_path, cube_arrays):
    points, triangles = cube_arrays
    stage = new_stage(tmp_path / "scene.usda")
    prop = UsdGeom.Xform.Define(stage, "/World/Prop").GetPrim()
    tag_prim(prop, cellCount=5000, groupCount=2, seeds=[], levels=3)
    add_mesh(stage, "/World/Prop/Geom", points, triangles)
    stage.Save()
    (issue,) = usdfrac.process(tmp_path / "scene.usda", dry_run=True).all_issues
    assert issue.code == "bad-parameter"
    for words in ("/World/Prop.usdfrac:cellCount = 5000 is outside 1..4096", "usdfrac:seeds is empty",
                  "/World/Prop.usdfrac:levels = 3 is outside 1..2"):
        assert words in issue.message, issue.message


def test_point_instancer_prototype_is_fractured_once(tmp_path, cube_arrays):
    """Tagging the prototype fractures it once; every instance shows the selected variant."""
    points, triangles = cube_arrays
    stage = new_stage(tmp_path / "scene.usda")
    instancer = UsdGeom.PointInstancer.Define(stage, "/World/Crates")
    prototype = UsdGeom.Xform.Define(stage, "/World/Crates/Prototypes/Crate").GetPrim()
    tag_prim(prototype, cellCount=6, groupCount=2)
    add_mesh(stage, "/World/Crates/Prototypes/Crate/Geom", points, triangles)
    instancer.CreatePrototypesRel().SetTargets([prototype.GetPath()])
    instancer.CreateProtoIndicesAttr([0, 0, 0])
    instancer.CreatePositionsAttr([(0, 0, 0), (3, 0, 0), (6, 0, 0)])
    stage.Save()
    report = usdfrac.process(tmp_path / "scene.usda")
    assert report.exit_code == EXIT_OK
    assert [(r.prim, r.status) for r in report.prims] == [("/World/Crates/Prototypes/Crate", "done")]


def test_one_asset_referenced_many_times_is_fractured_once(tmp_path, cube_arrays):
    """Pawns: one tagged asset referenced three times (one of them moved) and a different prop."""
    points, triangles = cube_arrays
    asset = new_stage(tmp_path / "pawn.usda")
    pawn = UsdGeom.Xform.Define(asset, "/World").GetPrim()
    tag_prim(pawn, cellCount=6, groupCount=2, seeds=[0, 1])
    add_mesh(asset, "/World/Geom", points, triangles)
    asset.Save()
    stage = new_stage(tmp_path / "board.usda")
    for i in range(3):
        prim = UsdGeom.Xform.Define(stage, f"/World/Pawn_{i}")
        prim.GetPrim().GetReferences().AddReference("./pawn.usda")
        prim.AddTranslateOp().Set((3.0 * i, 0, 0))  # its own transform: the asset is the same
    other = UsdGeom.Xform.Define(stage, "/World/Crate").GetPrim()
    tag_prim(other, cellCount=6, groupCount=2, seeds=[0, 1])
    add_mesh(stage, "/World/Crate/Geom", points * 2, triangles)
    stage.Save()
    report = usdfrac.process(tmp_path / "board.usda")
    assert report.exit_code == EXIT_OK
    status = {r.prim: r.status for r in report.prims}
    assert status == {"/World/Crate": "done", "/World/Pawn_0": "done", "/World/Pawn_1": "shared",
                      "/World/Pawn_2": "shared"}
    outputs = {r.prim: r.outputs for r in report.prims}
    assert outputs["/World/Pawn_1"] == outputs["/World/Pawn_0"] != outputs["/World/Crate"]
    assert len(list((tmp_path / "board.fractured_payloads").iterdir())) == 6  # 2 assets x (2 seeds + intact)
    out = Usd.Stage.Open(str(tmp_path / "board.fractured.usda"))
    for i in range(3):
        prim = out.GetPrimAtPath(f"/World/Pawn_{i}")
        prim.GetVariantSets().SetSelection("fracture", "seed_1")
        assert not out.GetPrimAtPath(f"/World/Pawn_{i}/Geom").IsActive()
        # One payload for all three: the fragments carry the name of the prim that was fractured.
        assert out.GetPrimAtPath(f"/World/Pawn_{i}/Fracture/Group_000/Pawn_0_Group_000").IsA(UsdGeom.Mesh)
    again = usdfrac.process(tmp_path / "board.usda")
    assert {r.prim: r.status for r in again.prims}["/World/Pawn_2"] == "shared"
    assert {r.prim: r.status for r in again.prims}["/World/Pawn_0"] == "cached"


def test_catmull_clark_refines_and_cage_is_an_option(tmp_path):
    from usdfrac.extract import catmull_clark

    cube = [[-1, -1, -1], [1, -1, -1], [1, 1, -1], [-1, 1, -1], [-1, -1, 1], [1, -1, 1], [1, 1, 1], [-1, 1, 1]]
    quads = [[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7]]
    uvs = np.array(cube, float)[np.ravel(quads)][:, :2]
    mesh = SourceMesh("/P/Geom", np.array(cube, float), np.full(6, 4), np.ravel(quads), False, "catmullClark", uvs)
    refined = catmull_clark(mesh)
    assert len(refined.face_counts) == 24 and set(refined.face_counts) == {4}
    np.testing.assert_allclose(refined.points[6], [5 / 9] * 3)  # the textbook corner after one step
    assert refined.uvs.shape == (96, 2) and refined.normals is None
    solid, notes = extract([mesh], prim="/P")
    assert [n.code for n in notes] == ["subdivision-refined"] and "6 -> 24 faces" in notes[0].message
    assert 0 < solid.volume < 8.0  # winding kept, shrunk towards the limit surface
    cage, notes = extract([mesh], prim="/P", subdivision="cage")
    assert [n.code for n in notes] == ["subdivision-cage"] and cage.volume == pytest.approx(8.0)


@pytest.mark.parametrize("choice, code", [(None, "subdivision-refined"), ("cage", "subdivision-cage")])
def test_subdivision_choice_is_read_from_the_tag(tmp_path, cube_arrays, choice, code):
    points, triangles = cube_arrays
    stage = new_stage(tmp_path / "scene.usda")
    prop = UsdGeom.Xform.Define(stage, "/World/Prop").GetPrim()
    tag_prim(prop, cellCount=4, groupCount=2)
    if choice:
        prop.CreateAttribute("usdfrac:subdivision", Sdf.ValueTypeNames.Token).Set(choice)
    add_mesh(stage, "/World/Prop/Geom", points, triangles).CreateSubdivisionSchemeAttr("catmullClark")
    stage.Save()
    report = usdfrac.process(tmp_path / "scene.usda", dry_run=True)
    assert [(i.code, i.prim) for i in report.all_issues] == [(code, "/World/Prop")]
    assert report.prims[0].parameters["subdivision"] == (choice or "refined")


def test_a_full_disk_fails_cleanly_and_a_rerun_finishes(tmp_path, cube_arrays, monkeypatch):
    import errno

    from usdfrac import author

    points, triangles = cube_arrays
    stage = new_stage(tmp_path / "scene.usda")
    prop = UsdGeom.Xform.Define(stage, "/World/Prop").GetPrim()
    tag_prim(prop, cellCount=6, groupCount=2, seeds=[0, 1])
    add_mesh(stage, "/World/Prop/Geom", points, triangles)
    stage.Save()
    real_replace = os.replace
    written = []

    def disk_full_after_one_file(source, target):
        if written:
            raise OSError(errno.ENOSPC, "No space left on device", str(target))
        written.append(target)
        real_replace(source, target)

    monkeypatch.setattr(author.os, "replace", disk_full_after_one_file)
    report = usdfrac.process(tmp_path / "scene.usda")
    monkeypatch.undo()
    assert report.exit_code == EXIT_PRIM_FAILED
    (issue,) = report.all_issues
    assert issue.code == "write-failed" and "No space left on device" in issue.message
    assert_nothing_half_written(tmp_path)
    assert not (tmp_path / "scene.fractured.usda").exists()  # no output layer pointing at missing payloads
    again = usdfrac.process(tmp_path / "scene.usda")
    assert again.exit_code == EXIT_OK and (tmp_path / "scene.fractured.usda").exists()


def test_extra_uv_sets_are_named_as_not_carried(tmp_path, cube_arrays):
    points, triangles = cube_arrays
    stage = new_stage(tmp_path / "scene.usda")
    prop = UsdGeom.Xform.Define(stage, "/World/Prop").GetPrim()
    tag_prim(prop, cellCount=4, groupCount=2)
    mesh = add_mesh(stage, "/World/Prop/Geom", points, triangles)
    UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("st1", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.vertex).Set(
        Vt.Vec2fArray.FromNumpy(points[:, :2].astype(np.float32)))
    stage.Save()
    (issue,) = usdfrac.process(tmp_path / "scene.usda", dry_run=True).all_issues
    assert issue.code == "uv-sets-dropped" and "/World/Prop/Geom.primvars:st1" in issue.message
