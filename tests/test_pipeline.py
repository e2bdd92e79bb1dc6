"""End to end: usdfrac.process on real USD scenes, output layout, determinism, caching, bad input."""
import json

import pytest
from pxr import Sdf, Usd, UsdGeom, UsdPhysics, UsdValidation

import usdfrac
from usdfrac.report import EXIT_OK, EXIT_PRIM_FAILED

from usd_helpers import add_mesh, new_stage, tag_prim, teapot_scene


def build_props(tmp_path, *, cells=16, groups=3, seeds=(0, 1)):
    from build_samples import build_scene

    # `impacts`, not the default `physics`: these tests are about the pipeline, and the default's volume mesh would
    # cost them seconds per prop (tests/test_sim.py and tests/test_batch.py run the default)
    return build_scene(tmp_path / "props.usda", cell_count=cells, group_count=groups, seeds=seeds,
                       clustering="impacts")


def validation_messages(stage):
    context = UsdValidation.ValidationContext(UsdValidation.ValidationRegistry().GetOrLoadAllValidators())
    return {f"{e.GetName()}: {e.GetMessage()}" for e in context.Validate(stage)}


def folder_bytes(folder):
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def processed(tmp_path_factory):
    """The four sample props, fractured once for the tests that only read the result."""
    folder = tmp_path_factory.mktemp("props")
    scene = build_props(folder)
    report = usdfrac.process(scene, cache=False)  # other modules may have cached the same props this session
    return folder, scene, report


def test_samples_process_and_output_layout(processed):
    folder, scene, report = processed
    assert report.exit_code == EXIT_OK, report.to_json()
    output = folder / "props.fractured.usda"
    assert report.output == str(output) and output.exists()
    assert sorted(p.name for p in folder.iterdir()) == ["props.fractured.usda", "props.fractured_payloads",
                                                         "props.usda"]
    assert [r.status for r in report.prims] == ["done"] * 4
    for result in report.prims:
        assert result.pieces >= 16 and set(result.groups) == {"seed_0", "seed_1"}
        assert all(count >= 1 for count in result.groups.values())
    stage = Usd.Stage.Open(str(output))
    prim = stage.GetPrimAtPath("/World/Hourglass")
    variant_set = prim.GetVariantSets().GetVariantSet("fracture")
    assert variant_set.GetVariantNames() == ["intact", "seed_0", "seed_1"]
    assert variant_set.GetVariantSelection() == "intact"
    geom = UsdGeom.Imageable(stage.GetPrimAtPath("/World/Hourglass/Geom"))
    assert geom.ComputeVisibility() == UsdGeom.Tokens.inherited
    # intact: the prop itself is the rigid body; usdfrac adds only its colliders (under Fracture/Collision)
    assert prim.HasAPI(UsdPhysics.RigidBodyAPI) and prim.HasAPI(UsdPhysics.MassAPI)
    assert [c.GetName() for c in stage.GetPrimAtPath("/World/Hourglass/Fracture").GetChildren()] == ["Collision"]
    variant_set.SetVariantSelection("seed_0")
    assert not prim.HasAPI(UsdPhysics.RigidBodyAPI)  # the Group bodies are the bodies now
    assert not stage.GetPrimAtPath("/World/Hourglass/Geom").IsActive()  # not merely hidden: importers skip it
    root = stage.GetPrimAtPath("/World/Hourglass/Fracture")
    assert root.GetAttribute("usdfrac:level").Get() == 0 and root.GetAttribute("usdfrac:seed").Get() == 0
    groups = [c for c in root.GetChildren() if c.GetName().startswith("Group_")]
    assert len(groups) == report.prims[1].groups["seed_0"]
    for group in groups:
        assert group.HasAPI(UsdPhysics.RigidBodyAPI) and group.HasAPI(UsdPhysics.MassAPI)
        fragment = group.GetChild(f"Hourglass_{group.GetName()}")
        assert not fragment.HasAPI(UsdPhysics.CollisionAPI)  # the hulls under Collision are the collider
        hulls = group.GetChild("Collision").GetChildren()
        assert len(hulls) >= len(group.GetAttribute("usdfrac:pieces").Get())
        for hull in hulls:
            assert hull.HasAPI(UsdPhysics.CollisionAPI) and hull.HasAPI(UsdPhysics.MeshCollisionAPI)
            assert UsdPhysics.MeshCollisionAPI(hull).GetApproximationAttr().Get() == "convexHull"
            assert UsdGeom.Imageable(hull).GetPurposeAttr().Get() == UsdGeom.Tokens.guide
        assert UsdGeom.PrimvarsAPI(fragment).GetPrimvar("st").GetInterpolation() == "faceVarying"
    pairs = root.GetAttribute("usdfrac:bonds:pairs").Get()
    assert len(pairs) >= len(groups) - 1  # a connected object: groups are bonded into one tree at least


def test_output_is_validator_clean(processed):
    folder, scene, _ = processed
    before = validation_messages(Usd.Stage.Open(str(scene)))
    stage = Usd.Stage.Open(str(folder / "props.fractured.usda"))
    for name in ("Hourglass", "Table", "Mug", "Creature"):
        stage.GetPrimAtPath(f"/World/{name}").GetVariantSets().SetSelection("fracture", "seed_1")
    assert validation_messages(stage) - before == set()
    for name in ("Hourglass", "Table", "Mug", "Creature"):
        stage.GetPrimAtPath(f"/World/{name}").GetVariantSets().SetSelection("fracture", "intact")
    assert validation_messages(stage) - before == set()
    for kind in ("seed_0", "intact"):
        payload = next((folder / "props.fractured_payloads").glob(f"*.{kind}.usdc"))
        assert validation_messages(Usd.Stage.Open(str(payload))) == set()


def test_masses_follow_density_and_units(processed):
    """Samples are in centimetres: mass = volume (cm^3) * 1e-6 * 1000 kg/m^3 = volume / 1000 kg."""
    from build_samples import table

    folder, _, _ = processed
    stage = Usd.Stage.Open(str(folder / "props.fractured.usda"))
    stage.GetPrimAtPath("/World/Table").GetVariantSets().SetSelection("fracture", "seed_0")
    root = stage.GetPrimAtPath("/World/Table/Fracture")
    masses = [UsdPhysics.MassAPI(g).GetMassAttr().Get() for g in root.GetChildren() if g.HasAPI(UsdPhysics.MassAPI)]
    assert len(masses) >= 2
    assert sum(masses) == pytest.approx(table().volume() / 1000, rel=1e-5)


def test_rerun_is_byte_identical_cached_and_jobs_independent(tmp_path):
    scene = build_props(tmp_path, cells=12, groups=2, seeds=(3,))
    first = usdfrac.process(scene)
    snapshot = folder_bytes(tmp_path)
    second = usdfrac.process(scene)
    assert [r.status for r in second.prims] == ["cached"] * 4
    assert folder_bytes(tmp_path) == snapshot
    assert [r.cache for r in first.prims] == ["miss"] * 4 and [r.cache for r in second.prims] == ["hit"] * 4
    assert (second.to_json(timings=False).replace('"cached"', '"done"').replace('"hit"', '"miss"')
            == first.to_json(timings=False))
    forced = usdfrac.process(scene, force=True, jobs=2)
    assert [r.status for r in forced.prims] == ["done"] * 4
    assert folder_bytes(tmp_path) == snapshot
    layer = Sdf.Layer.FindOrOpen(str(tmp_path / "props.fractured.usda"))
    assert list(layer.GetPrimAtPath("/World/Mug").variantSets["fracture"].variants.keys()) == ["intact", "seed_3"]


def test_seed_override_and_dry_run(tmp_path):
    scene = build_props(tmp_path, cells=8, groups=2)
    report = usdfrac.process(scene, seeds=[5], dry_run=True)
    assert [r.status for r in report.prims] == ["planned"] * 4
    assert all(r.parameters["seeds"] == [5] for r in report.prims)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["props.usda"]


def test_open_mesh_among_good_ones(tmp_path, cube_arrays):
    """A clear message for the bad prim, the others processed, exit code 1, nothing half-written."""
    points, triangles = cube_arrays
    stage = new_stage(tmp_path / "scene.usda")
    for name, faces in (("Good", triangles), ("Open", triangles[:-2]), ("AlsoGood", triangles)):
        prop = UsdGeom.Xform.Define(stage, f"/World/{name}").GetPrim()
        tag_prim(prop, cellCount=6, groupCount=2)
        add_mesh(stage, f"/World/{name}/Geom", points, faces)
    stage.Save()
    report = usdfrac.process(tmp_path / "scene.usda")
    assert report.exit_code == EXIT_PRIM_FAILED
    status = {r.prim: r.status for r in report.prims}
    # AlsoGood is the same asset as Good: it shares Good's payloads (fractured once).
    assert status == {"/World/AlsoGood": "shared", "/World/Good": "done", "/World/Open": "failed"}
    (issue,) = report.all_issues
    assert (issue.code, issue.prim) == ("open-boundary", "/World/Open")
    assert "open boundary edges" in issue.message and "/World/Open/Geom" in issue.message
    files = [p.name for p in tmp_path.rglob("*")]
    assert not [name for name in files if ".tmp" in name]
    out = Usd.Stage.Open(str(tmp_path / "scene.fractured.usda"))
    assert out.GetPrimAtPath("/World/Good").GetVariantSets().HasVariantSet("fracture")
    assert not out.GetPrimAtPath("/World/Open").GetVariantSets().HasVariantSet("fracture")


def test_existing_variant_sets_are_kept_and_open_stage_accepted(tmp_path, cube_arrays):
    points, triangles = cube_arrays
    stage = new_stage(tmp_path / "scene.usda")
    prop = UsdGeom.Xform.Define(stage, "/World/Prop").GetPrim()
    tag_prim(prop, cellCount=6, groupCount=2)
    look = prop.GetVariantSets().AddVariantSet("look")
    look.AddVariant("red")
    look.SetVariantSelection("red")
    add_mesh(stage, "/World/Prop/Geom", points, triangles)
    stage.Save()
    report = usdfrac.process(stage, output=tmp_path / "out" / "result.usda")  # a stage a DCC holds open
    assert report.exit_code == EXIT_OK
    result = Usd.Stage.Open(str(tmp_path / "out" / "result.usda"))
    sets = result.GetPrimAtPath("/World/Prop").GetVariantSets()
    assert sets.GetNames() == ["fracture", "look"] or sorted(sets.GetNames()) == ["fracture", "look"]
    assert sets.GetVariantSelection("look") == "red"
    assert (tmp_path / "out" / "result_payloads").is_dir()


def test_teapot_fancy_processes_and_utah_fails_precisely(tmp_path):
    """The USD working group's Teapot: a payload, modelVariants, missing textures."""
    reports = {}
    for variant in ("Fancy", "Utah"):
        scene = teapot_scene(tmp_path, variant, cell_count=24, group_count=4)
        # Strict: the Utah teapot's holes are repaired by default (tests/test_repair.py).
        reports[variant] = usdfrac.process(scene, strict=variant == "Utah")
    fancy, utah = reports["Fancy"], reports["Utah"]
    assert fancy.exit_code == EXIT_OK and fancy.prims[0].status == "done", fancy.to_json()
    # The lid overlaps the body; the textures are missing from the asset; at 24 cells its walls are thinner than
    # half a sub-cube of the default's volume mesh, even of 2 x its 416 cells (a hollow vessel filling 5 % of its
    # box), so its seed comes from impacts (at the default 64 cells a 1,554-cell mesh keeps them).
    assert {i.code for i in fancy.all_issues} <= {"subdivision-refined", "unioned-shells", "missing-texture",
                                                  "volume-mesh"}
    assert utah.exit_code == EXIT_PRIM_FAILED
    (error,) = [i for i in utah.all_issues if i.severity == "error"]
    assert error.prim == "/Teapot" and error.code == "open-boundary"
    assert "holes" in error.message and "/Teapot/" in error.message
    report = json.loads(utah.to_json())
    assert report["exit_code"] == 1 and report["inputs"] and all(len(i["sha256"]) == 64 for i in report["inputs"])


@pytest.mark.slow  # ~25 s: the linear programs of a 1,554-cell volume mesh; CI runs it (-m slow)
def test_the_teapot_at_the_default_cells_keeps_its_walls_in_a_finer_volume_mesh(tmp_path):
    """At 64 cells the Fancy teapot's 1,000-cell volume mesh loses its handle, and the 1,500-cell one tried next
    keeps it: seed_0 is `volume-impacts`, with no volume-mesh warning."""
    report = usdfrac.process(teapot_scene(tmp_path, "Fancy", cell_count=64, group_count=4), cache=False)
    assert report.exit_code == EXIT_OK and report.prims[0].status == "done", report.to_json()
    assert "volume-mesh" not in {i.code for i in report.all_issues}


def test_group_count_shortfall_is_a_warning_with_the_counts(tmp_path, cube_arrays):
    """Groups of at least 30 % of the volume cannot number 4: done, with a group-count warning naming the prim and
    both counts, also when the result comes from the cache; the dust counts come back from the cache too."""
    points, triangles = cube_arrays
    stage = new_stage(tmp_path / "scene.usda")
    prop = UsdGeom.Xform.Define(stage, "/World/Cube").GetPrim()
    tag_prim(prop, cellCount=12, groupCount=4, clustering="kmeans", seeds=[0, 1])
    prop.CreateAttribute("usdfrac:minFragmentSize", Sdf.ValueTypeNames.Double).Set(0.3)
    add_mesh(stage, "/World/Cube/Geom", points, triangles)
    stage.Save()
    first = usdfrac.process(tmp_path / "scene.usda")
    (result,) = first.prims
    assert result.status == "done" and first.exit_code == EXIT_OK, first.to_json()
    (issue,) = [i for i in result.issues if i.code == "group-count"]
    assert issue.prim == "/World/Cube" and issue.severity == "warning"
    assert issue.message.startswith("asked for 4 groups, seed_0 has ")
    assert "seed_1 has " in issue.message and "minimum fragment size" in issue.message
    assert set(result.dust) == {"seed_0", "seed_1"} and all(d["mergedGroups"] >= 0 for d in result.dust.values())
    again = usdfrac.process(tmp_path / "scene.usda")
    assert again.prims[0].status == "cached"
    assert [(i.code, i.message) for i in again.prims[0].issues] == [(i.code, i.message) for i in result.issues]
    assert again.prims[0].dust == result.dust


def test_a_volume_mesh_that_loses_a_thin_part_is_a_warning_naming_the_seeds(tmp_path):
    """The default `physics` on a block with a fin thinner than half a sub-cube of its volume mesh: done, its even
    seeds from `impacts`, and a volume-mesh warning naming the prim and those seeds, also from the cache."""
    from manifold3d import Manifold

    from usd_helpers import manifold_arrays

    points, triangles = manifold_arrays(Manifold.cube([1, 1, 1]) + Manifold.cube([2, 1, 0.015]).translate([1, 0, 0.5]))
    stage = new_stage(tmp_path / "scene.usda")
    prop = UsdGeom.Xform.Define(stage, "/World/Finned").GetPrim()
    tag_prim(prop, cellCount=24, groupCount=2, seeds=[0, 1, 2])
    add_mesh(stage, "/World/Finned/Geom", points, triangles)
    stage.Save()
    first = usdfrac.process(tmp_path / "scene.usda")
    (result,) = first.prims
    assert result.status == "done" and first.exit_code == EXIT_OK and result.parameters["clustering"] == "physics"
    (issue,) = [i for i in result.issues if i.code == "volume-mesh"]
    assert issue.prim == "/World/Finned" and issue.severity == "warning"
    assert issue.message.startswith("seed_0, seed_2: its ") and "misses" in issue.message
    again = usdfrac.process(tmp_path / "scene.usda")
    assert again.prims[0].status == "cached" and issue in again.prims[0].issues
