"""Implicit solids (UsdGeom Cube, Sphere, Cylinder, Capsule, Cone), which physics scenes build bodies from: they are
tessellated, united exactly, fractured like meshes, and the fragments take their displayColor when no material is
bound. NVIDIA Newton's palletizer (crates of one Cube each, coloured by displayColor) is the real scene."""
import math
from pathlib import Path

import numpy as np
import pytest
from pxr import Gf, Usd, UsdGeom, UsdShade

import usdfrac
from usdfrac.discover import discover, source_meshes, tag_candidates
from usdfrac.extract import extract
from usdfrac.report import EXIT_OK

from usd_helpers import new_stage, tag_prim

# A tessellation's faces lie within 0.6 % of the radius inside the true surface at SHAPE_SEGMENTS = 48 (manifold3d's
# sphere: its face centres), so its volume falls short by less than three times that.
CURVED_SHORTFALL = 0.018


def shape_body(stage, path):
    """An Xform holding one of each shape, apart from each other, with axes, a scale and a rotation."""
    body = UsdGeom.Xform.Define(stage, path)
    cube = UsdGeom.Cube.Define(stage, f"{path}/Box")
    cube.CreateSizeAttr(2.0)
    cube.AddScaleOp().Set(Gf.Vec3f(0.5, 1.0, 0.25))  # 1 x 2 x 0.5
    sphere = UsdGeom.Sphere.Define(stage, f"{path}/Ball")
    sphere.CreateRadiusAttr(0.5)
    sphere.AddTranslateOp().Set(Gf.Vec3d(3, 0, 0))
    capsule = UsdGeom.Capsule.Define(stage, f"{path}/Pill")
    capsule.CreateRadiusAttr(0.25)
    capsule.CreateHeightAttr(1.0)
    capsule.CreateAxisAttr("X")
    capsule.AddTranslateOp().Set(Gf.Vec3d(0, 3, 0))
    cylinder = UsdGeom.Cylinder.Define(stage, f"{path}/Can")
    cylinder.CreateRadiusAttr(0.5)
    cylinder.CreateHeightAttr(1.0)
    cylinder.CreateAxisAttr("Y")
    cylinder.AddTranslateOp().Set(Gf.Vec3d(0, 0, 3))
    cylinder.AddRotateZOp().Set(90.0)  # its Y axis now along -X
    cone = UsdGeom.Cone.Define(stage, f"{path}/Cone")
    cone.CreateRadiusAttr(0.5)
    cone.CreateHeightAttr(1.5)
    cone.AddTranslateOp().Set(Gf.Vec3d(-3, 0, 0))
    return body


def test_each_shape_is_tessellated_to_its_own_volume_and_axis():
    stage = new_stage()
    body = shape_body(stage, "/World/Shapes")
    meshes = {Path(m.path).name: m for m in source_meshes(body.GetPrim(), time=Usd.TimeCode.Default())}
    assert set(meshes) == {"Box", "Ball", "Pill", "Can", "Cone"} and all(m.implicit for m in meshes.values())
    expected = {"Box": 1.0, "Ball": 4 / 3 * math.pi * 0.5 ** 3, "Pill": math.pi * 0.25 ** 2 * (1.0 + 4 / 3 * 0.25),
                "Can": math.pi * 0.5 ** 2 * 1.0, "Cone": math.pi * 0.5 ** 2 * 1.5 / 3}
    for name, mesh in meshes.items():
        solid, repairs = extract([mesh], prim="/World/Shapes")
        assert repairs == [], name
        assert expected[name] * (1 - CURVED_SHORTFALL) <= solid.volume <= expected[name] * (1 + 1e-9), name
    extent = {name: np.ptp(m.points, axis=0) for name, m in meshes.items()}
    np.testing.assert_allclose(extent["Box"], [1.0, 2.0, 0.5], atol=1e-9)
    assert np.argmax(extent["Pill"]) == 0 and extent["Pill"][0] == pytest.approx(1.5)  # axis X: 1 + two radii
    assert np.argmax(extent["Can"]) == 0 and extent["Can"][0] == pytest.approx(1.0)  # axis Y, turned onto X
    assert np.argmax(extent["Cone"]) == 2 and extent["Cone"][2] == pytest.approx(1.5)  # the default axis Z
    apex = meshes["Cone"].points[np.argmax(meshes["Cone"].points[:, 2])]
    np.testing.assert_allclose(apex, [-3, 0, 0.75], atol=1e-9)  # the apex at +height / 2


def test_overlapping_shapes_are_united_without_repairs():
    """Newton's ant torso: a sphere and four capsules whose ends meet at its centre. Their tessellations share
    faces exactly; united before repair, nothing is reported and one shell of the union's volume remains."""
    stage = new_stage()
    body = UsdGeom.Xform.Define(stage, "/World/Torso")
    UsdGeom.Sphere.Define(stage, "/World/Torso/Core").CreateRadiusAttr(0.25)
    for k in range(4):
        leg = UsdGeom.Capsule.Define(stage, f"/World/Torso/Leg{k}")
        leg.CreateAxisAttr("X")
        leg.CreateRadiusAttr(0.08)
        leg.CreateHeightAttr(0.4)
        leg.AddRotateZOp().Set(90.0 * k)
        leg.AddTranslateOp().Set(Gf.Vec3d(0.2, 0, 0))  # one end at the centre, in the leg's own frame
    meshes = source_meshes(body.GetPrim(), time=Usd.TimeCode.Default())
    solid, repairs = extract(meshes, prim="/World/Torso")
    assert repairs == []
    separate = sum(extract([m], prim="/World/Torso")[0].volume for m in meshes)
    core = 4 / 3 * math.pi * 0.25 ** 3
    assert core < solid.volume < separate


def test_a_body_of_shapes_fractures_and_its_fragments_take_its_display_color(tmp_path):
    stage = new_stage(tmp_path / "scene.usda")
    body = shape_body(stage, "/World/Shapes")
    for shape in body.GetPrim().GetChildren():
        UsdGeom.Gprim(shape).CreateDisplayColorAttr([(0.85, 0.35, 0.3)])
    tag_prim(body.GetPrim(), cellCount=24, groupCount=5, seeds=[0], clustering="impacts")
    stage.Save()
    report = usdfrac.process(tmp_path / "scene.usda", cache=False)
    assert report.exit_code == EXIT_OK and report.prims[0].status == "done", report.to_json()
    # Five apart shapes are five solids: no group spans two, and nothing was repaired.
    assert {i.code for i in report.all_issues} <= {"group-count"}
    output = Usd.Stage.Open(str(tmp_path / "scene.fractured.usda"))
    prim = output.GetPrimAtPath("/World/Shapes")
    prim.GetVariantSets().GetVariantSet("fracture").SetVariantSelection("seed_0")
    looks = "/World/Shapes/Fracture/Looks"
    colors = {name: UsdShade.Shader(output.GetPrimAtPath(f"{looks}/{name}/DefaultSurface")).GetInput(
        "diffuseColor").Get() for name in ("Exterior", "Interior")}
    assert colors["Exterior"] == pytest.approx(Gf.Vec3f(0.85, 0.35, 0.3))
    assert colors["Interior"] == pytest.approx(Gf.Vec3f(0.425, 0.175, 0.15))  # its darker tint
    for name in ("Box", "Ball", "Pill", "Can", "Cone"):  # the shapes give way to the fragments
        assert not output.GetPrimAtPath(f"/World/Shapes/{name}").IsActive()


def test_newtons_palletizer_crate_is_a_candidate_and_fractures():
    newton = pytest.importorskip("newton")
    scene = Path(newton.__file__).parent / "examples/assets/palletizer_scene.usda"
    candidates = {c["prim"]: c for c in tag_candidates(str(scene))}
    assert candidates["/pick_scene/PickBoxes/crate_0"] == {"prim": "/pick_scene/PickBoxes/crate_0", "meshes": 0,
                                                            "faces": 0, "shapes": 1}
    # Tagging the scene's root would fracture all of it: its 2 pallet Cubes (under a Scope) and the 7 boxes.
    assert candidates["/pick_scene"]["shapes"] == 9
    stage = Usd.Stage.Open(str(scene))
    tag_prim(stage.GetPrimAtPath("/pick_scene/PickBoxes/crate_0"), cellCount=12, groupCount=3)  # in memory only
    (crate,), issues = discover(stage)
    assert crate.display_color == pytest.approx((0.85, 0.35, 0.3)) and not crate.exterior_material
    solid, repairs = extract(crate.meshes, prim=crate.path)
    assert repairs == [] and solid.volume == pytest.approx(0.484 * 0.332 * 0.274)  # the Cube of size 2, scaled


def physics_crate(tmp_path, *, local_enabled=False, kilograms_per_unit=1.0, density=None):
    """A physics-ready crate as Newton's palletizer has them: an Xform rigid body of 12 (mass units), or of
    `density`, holding a collider Cube, in a stage of `kilograms_per_unit`."""
    from pxr import UsdPhysics

    stage = new_stage(tmp_path / "crate.usda")
    UsdPhysics.SetStageKilogramsPerUnit(stage, kilograms_per_unit)
    crate = UsdGeom.Xform.Define(stage, "/World/Crate").GetPrim()
    UsdPhysics.RigidBodyAPI.Apply(crate)
    if density is None:
        UsdPhysics.MassAPI.Apply(crate).CreateMassAttr(12.0)
    else:
        UsdPhysics.MassAPI.Apply(crate).CreateDensityAttr(density)
    if local_enabled:
        UsdPhysics.RigidBodyAPI(crate).CreateRigidBodyEnabledAttr(True)
    cube = UsdGeom.Cube.Define(stage, "/World/Crate/collision")
    cube.AddScaleOp().Set(Gf.Vec3f(0.242, 0.166, 0.137))
    UsdPhysics.CollisionAPI.Apply(cube.GetPrim())
    tag_prim(crate, cellCount=12, groupCount=3, seeds=[0], clustering="impacts")
    stage.Save()
    return tmp_path / "crate.usda"


def test_a_source_rigid_body_is_kept_still_in_the_seed_variants_and_its_mass_shared(tmp_path):
    from pxr import UsdPhysics

    report = usdfrac.process(physics_crate(tmp_path, kilograms_per_unit=0.5), cache=False)
    assert report.exit_code == EXIT_OK, report.to_json()
    (note,) = [i for i in report.all_issues if i.code == "source-rigid-body"]
    assert note.prim == "/World/Crate" and "physics:mass of 6 kg" in note.message  # 12 units of 0.5 kg
    assert report.prims[0].parameters["mass"] == 6.0
    stage = Usd.Stage.Open(str(tmp_path / "crate.fractured.usda"))
    crate = stage.GetPrimAtPath("/World/Crate")
    body = UsdPhysics.RigidBodyAPI(crate)
    assert body.GetRigidBodyEnabledAttr().Get() and not body.GetKinematicEnabledAttr().Get()  # intact: as authored
    crate.GetVariantSets().SetSelection("fracture", "seed_0")
    assert not body.GetRigidBodyEnabledAttr().Get() and body.GetKinematicEnabledAttr().Get()
    groups = [g for g in stage.GetPrimAtPath("/World/Crate/Fracture").GetChildren() if g.HasAPI(UsdPhysics.MassAPI)]
    assert len(groups) == 3
    assert sum(UsdPhysics.MassAPI(g).GetMassAttr().Get() for g in groups) == pytest.approx(12.0, rel=1e-5)
    # UsdPhysics' own parser (what Newton's importer reads): the fragments are bodies of their own.
    parsed = UsdPhysics.UsdPhysicsLoadStageFromPrimRange(stage, ["/World"])
    bodies = {str(path): desc for kind, (paths, descs) in parsed.items()
              if kind == UsdPhysics.ObjectType.RigidBody for path, desc in zip(paths, descs)}
    assert not bodies["/World/Crate"].rigidBodyEnabled and bodies["/World/Crate"].kinematicBody
    assert sum(path.startswith("/World/Crate/Fracture/Group_") for path in bodies) == 3


def test_a_source_rigid_body_enabled_on_the_prim_itself_is_reported_as_beyond_the_variants(tmp_path):
    report = usdfrac.process(physics_crate(tmp_path, local_enabled=True), cache=False)
    (note,) = [i for i in report.all_issues if i.code == "source-rigid-body"]
    assert "authors physics:rigidBodyEnabled itself, which the seed variants cannot override" in note.message


def physics_material(stage, path, density):
    from pxr import UsdPhysics

    material = UsdShade.Material.Define(stage, path)
    UsdPhysics.MaterialAPI.Apply(material.GetPrim()).CreateDensityAttr(density)
    return material


def bind_for_physics(prim, material):
    UsdShade.MaterialBindingAPI.Apply(prim).Bind(material, materialPurpose="physics")


def test_the_physics_material_bound_to_the_geometry_gives_the_fragments_density(tmp_path):
    """Newton's and Isaac's assets give a body's density through a PhysicsMaterialAPI material bound for physics
    (`material:binding:physics`) on its colliders, which UsdPhysics uses where the body has no physics:mass or
    physics:density: the fragments weighed usdfrac's 1,000 kg/m^3 instead (Newton's cube_cylinder: its plastic
    bottle of 1.2 kg became 1.5 kg, intact and fractured)."""
    from pxr import UsdPhysics

    stage = new_stage(tmp_path / "bottle.usda")
    UsdPhysics.SetStageKilogramsPerUnit(stage, 0.5)
    body = UsdGeom.Xform.Define(stage, "/World/Bottle").GetPrim()
    UsdPhysics.RigidBodyAPI.Apply(body)
    cube = UsdGeom.Cube.Define(stage, "/World/Bottle/Geom")
    UsdPhysics.CollisionAPI.Apply(cube.GetPrim())
    bind_for_physics(cube.GetPrim(), physics_material(stage, "/World/Looks/Plastic", 1600.0))  # 800 kg/m^3
    tag_prim(body, cellCount=8, groupCount=2, seeds=[0], clustering="impacts")
    stage.Save()
    report = usdfrac.process(tmp_path / "bottle.usda", cache=False)
    assert report.exit_code == EXIT_OK and report.prims[0].parameters["density"] == 800.0
    assert report.prims[0].parameters["mass"] is None
    fractured = Usd.Stage.Open(str(tmp_path / "bottle.fractured.usda"))
    bottle = fractured.GetPrimAtPath("/World/Bottle")
    assert UsdPhysics.MassAPI(bottle).GetMassAttr().Get() == pytest.approx(8 * 800.0 * 2, rel=1e-6)  # 2 units/kg
    bottle.GetVariantSets().SetSelection("fracture", "seed_0")
    groups = fractured.GetPrimAtPath("/World/Bottle/Fracture").GetChildren()
    masses = [UsdPhysics.MassAPI(g).GetMassAttr().Get() for g in groups if g.HasAPI(UsdPhysics.MassAPI)]
    assert len(masses) == 2 and sum(masses) == pytest.approx(8 * 1600.0, rel=1e-5)


def test_mixed_collider_densities_and_masses_give_the_fragments_their_sum(tmp_path):
    """Per collider as UsdPhysics ranks them: its own physics:mass, else its own physics:density, else the body's,
    else its physics material's. One density for all is the fragments' density; several give their total mass.
    Without any, the parameters are usdfrac's own."""
    from pxr import UsdPhysics

    stage = new_stage(tmp_path / "kit.usda")
    body = UsdGeom.Xform.Define(stage, "/World/Kit").GetPrim()
    wood = physics_material(stage, "/World/Looks/Wood", 500.0)
    parts = []
    for k in range(4):  # cubes of 2 units (8 units^3), apart
        cube = UsdGeom.Cube.Define(stage, f"/World/Kit/Part_{k}")
        cube.AddTranslateOp().Set(Gf.Vec3d(3.0 * k, 0, 0))
        bind_for_physics(cube.GetPrim(), wood)
        parts.append(cube.GetPrim())
    tag_prim(body, cellCount=8, groupCount=2, seeds=[0])

    def fragments():
        (prim,), _ = discover(stage)
        return prim.params.density, prim.params.mass

    assert fragments() == (500.0, None)  # one material for all
    UsdPhysics.MassAPI.Apply(parts[1]).CreateDensityAttr(2000.0)  # beats the material
    UsdPhysics.MassAPI.Apply(parts[2]).CreateMassAttr(3.0)  # beats any density
    assert fragments()[1] == pytest.approx(8 * (500 + 2000 + 500) + 3.0)
    UsdPhysics.MassAPI.Apply(body).CreateDensityAttr(100.0)  # the body's: beats the materials, not part 1's own
    assert fragments()[1] == pytest.approx(8 * (100 + 2000 + 100) + 3.0)
    UsdPhysics.MassAPI(body).CreateMassAttr(7.0)  # the body's mass beats everything
    assert fragments()[1] == 7.0
    body.GetAttribute("usdfrac:density").Set(900.0)  # usdfrac's own, authored: beats the source
    assert fragments() == (900.0, None)


def test_a_prim_sharing_anothers_payloads_reports_its_discovery_issues_once(tmp_path):
    """Newton's boxes_fourbar: four boxes of two sizes, each a rigid body. The copies share the payloads of the
    first of their size, and each reported its source-rigid-body warning twice (its own and the first's, rebased)."""
    from pxr import UsdPhysics

    stage = new_stage(tmp_path / "boxes.usda")
    for name in ("First", "Copy"):
        box = UsdGeom.Xform.Define(stage, f"/World/{name}").GetPrim()
        UsdPhysics.RigidBodyAPI.Apply(box)
        UsdGeom.Cube.Define(stage, f"/World/{name}/Geom")
        tag_prim(box, cellCount=6, groupCount=2, seeds=[0], clustering="impacts")
    stage.Save()
    report = usdfrac.process(tmp_path / "boxes.usda", cache=False)
    assert {r.prim: r.status for r in report.prims} == {"/World/Copy": "shared", "/World/First": "done"}
    for result in report.prims:
        assert [(i.code, i.prim) for i in result.issues] == [("source-rigid-body", result.prim)]


def test_a_processed_scene_processed_again_has_no_source_physics_of_usdfrac_s_own(tmp_path):
    """The intact variant's payload makes the tagged prim a rigid body with a mass: that is usdfrac's, not the
    source's, so fracturing the output again neither warns nor takes that mass."""
    stage = new_stage(tmp_path / "box.usda")
    box = UsdGeom.Xform.Define(stage, "/World/Box").GetPrim()
    UsdGeom.Cube.Define(stage, "/World/Box/Geom")
    tag_prim(box, cellCount=6, groupCount=2, seeds=[0], clustering="impacts")
    stage.Save()
    assert usdfrac.process(tmp_path / "box.usda", cache=False).exit_code == EXIT_OK
    again = usdfrac.process(tmp_path / "box.fractured.usda", output=tmp_path / "again.usda", cache=False)
    assert again.exit_code == EXIT_OK and again.all_issues == [], again.to_json()
    assert again.prims[0].parameters["mass"] is None


def test_a_source_rigid_body_that_joints_name_is_the_fragment_they_hold_in_the_seed_variants(tmp_path):
    """A robot's link (Newton's ant: joints name its legs): the joints lie outside the variant's reach, so the link
    stays the body and becomes the fragment at the joint's anchor; before, the seed variants kept it still and the
    joint held an empty, immovable body (Newton's importer refused the ant)."""
    from pxr import Sdf, UsdPhysics
    from usdfrac.author import held_group

    corner = Gf.Vec3f(0.2, 0.15, 0.12)  # inside the crate's box (0.242 x 0.166 x 0.137 half-extents)
    scene = hinged_crate(tmp_path, corner, density=500.0)
    report = usdfrac.process(scene, cache=False)
    assert report.exit_code == EXIT_OK, report.to_json()
    (note,) = [i for i in report.all_issues if i.code == "source-rigid-body"]
    assert "and 1 joint names it (/World/Hinge): in its seed variants it is the fragment where they hold it" \
        in note.message
    stage = Usd.Stage.Open(str(tmp_path / "crate.fractured.usda"))
    crate = stage.GetPrimAtPath("/World/Crate")
    crate.GetVariantSets().SetSelection("fracture", "seed_0")
    body = UsdPhysics.RigidBodyAPI(crate)
    assert body.GetRigidBodyEnabledAttr().Get() and not body.GetKinematicEnabledAttr().Get()
    payload = Sdf.Layer.FindOrOpen(str(next((tmp_path / "crate.fractured_payloads").glob("*.seed_0.usdc"))))
    held = f"/World/Crate/Fracture/Group_{held_group(payload, np.array(corner, dtype=float)):03d}"
    groups = [g for g in stage.GetPrimAtPath("/World/Crate/Fracture").GetChildren() if g.GetName().startswith("Group_")]
    assert len(groups) == 3
    held_prim = stage.GetPrimAtPath(held)
    assert not held_prim.HasAPI(UsdPhysics.RigidBodyAPI) and not held_prim.HasAPI(UsdPhysics.MassAPI)
    # the held group's hulls hold the corner: every face plane has it on its inner side
    hulls = [UsdGeom.Mesh(p) for p in Usd.PrimRange(held_prim) if p.IsA(UsdGeom.Mesh) and "Hull_" in p.GetName()]
    def inside(mesh):
        points = np.array(mesh.GetPointsAttr().Get(), dtype=float)
        corners = points[np.array(mesh.GetFaceVertexIndicesAttr().Get()).reshape(-1, 3)]
        normal = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
        return bool((np.einsum("ij,ij->i", normal, np.array(corner) - corners[:, 0]) <= 1e-9).all())
    assert any(inside(hull) for hull in hulls)
    mass = UsdPhysics.MassAPI(crate).GetMassAttr().Get()
    held_spec = payload.GetPrimAtPath(held.replace("/World/Crate", ""))
    assert mass == pytest.approx(held_spec.attributes["physics:mass"].default)
    others = [g for g in groups if g.GetPath() != held]
    assert all(g.HasAPI(UsdPhysics.RigidBodyAPI) for g in others)
    volume = 0.484 * 0.332 * 0.274
    assert mass + sum(UsdPhysics.MassAPI(g).GetMassAttr().Get() for g in others) == pytest.approx(500 * volume, rel=1e-5)
    named = [target for joint in stage.GetPrimAtPath("/World/Crate/Fracture/Bonds").GetChildren()
             for target in (*UsdPhysics.Joint(joint).GetBody0Rel().GetTargets(),
                            *UsdPhysics.Joint(joint).GetBody1Rel().GetTargets())]
    assert Sdf.Path(held) not in named and Sdf.Path("/World/Crate") in named
    # UsdPhysics' own parser: the crate is a body again, the held group none, the others bodies of their own;
    # the fragments do not collide with the post (whose collider overlaps the link where the hinge joins them).
    parsed = UsdPhysics.UsdPhysicsLoadStageFromPrimRange(stage, ["/World"])
    bodies = {str(path) for kind, (paths, _) in parsed.items() if kind == UsdPhysics.ObjectType.RigidBody
              for path in paths}
    assert "/World/Crate" in bodies and held not in bodies and {str(g.GetPath()) for g in others} <= bodies
    table = UsdPhysics.CollisionGroup.ComputeCollisionGroupTable(stage)
    assert not table.IsCollisionEnabled(Sdf.Path("/World/Crate/Fracture/LinkFragments"),
                                        Sdf.Path("/World/Crate/Fracture/JointNeighbours"))
    neighbours = UsdPhysics.CollisionGroup(stage.GetPrimAtPath("/World/Crate/Fracture/JointNeighbours"))
    assert neighbours.GetCollidersCollectionAPI().ComputeMembershipQuery().IsPathIncluded("/World/Post/Collider")
    crate.GetVariantSets().SetSelection("fracture", "intact")  # the intact variant is as before
    assert not stage.GetPrimAtPath("/World/Crate/Fracture/LinkFragments")


def test_a_jointed_source_rigid_body_with_its_own_mass_is_reported_as_beyond_the_variants(tmp_path):
    """A link that authors physics:mass on itself (URDF importers do) keeps it in the seed variants: said, with the
    way out."""
    report = usdfrac.process(hinged_crate(tmp_path, Gf.Vec3f(0, 0, 0)), cache=False)
    (note,) = [i for i in report.all_issues if i.code == "source-rigid-body"]
    assert "1 joint names it (/World/Hinge), and it authors physics:mass itself, which the seed variants cannot " \
        "override" in note.message


def test_a_held_link_processed_again_with_a_seed_variant_selected_counts_only_the_source_joints(tmp_path):
    """Its selected variant's bonds name the link too: they are usdfrac's own, not joints that hold it."""
    from pxr import Sdf

    scene = hinged_crate(tmp_path, Gf.Vec3f(0, 0, 0), density=500.0)
    assert usdfrac.process(scene, cache=False).exit_code == EXIT_OK
    selected = Sdf.Layer.CreateNew(str(tmp_path / "selected.usda"))
    selected.subLayerPaths.append("./crate.fractured.usda")
    Sdf.CreatePrimInLayer(selected, "/World/Crate").variantSelections["fracture"] = "seed_0"
    selected.Save()
    stage = Usd.Stage.Open(selected)
    assert any("/Fracture/Bonds/" in str(p.GetPath()) for p in stage.Traverse())  # bonds that name the link
    report = usdfrac.process(tmp_path / "selected.usda", output=tmp_path / "again.usda", cache=False)
    (note,) = [i for i in report.all_issues if i.code == "source-rigid-body"]
    assert "and 1 joint names it (/World/Hinge)" in note.message, note.message


def hinged_crate(tmp_path, anchor, **crate):
    """physics_crate on a revolute joint from a post, which holds it at `anchor` (in the crate's frame)."""
    from pxr import UsdPhysics

    scene = physics_crate(tmp_path, **crate)
    stage = Usd.Stage.Open(str(scene))
    post = UsdGeom.Xform.Define(stage, "/World/Post").GetPrim()
    UsdPhysics.RigidBodyAPI.Apply(post)
    UsdPhysics.CollisionAPI.Apply(UsdGeom.Cube.Define(stage, "/World/Post/Collider").GetPrim())
    hinge = UsdPhysics.RevoluteJoint.Define(stage, "/World/Hinge")
    hinge.CreateBody0Rel().SetTargets(["/World/Post"])
    hinge.CreateBody1Rel().SetTargets(["/World/Crate"])
    hinge.CreateLocalPos1Attr(anchor)
    stage.Save()
    return scene


def test_shapes_of_no_size_fail_their_prim_alone_naming_the_attribute(tmp_path):
    """A Sphere of radius 0, a Cube of size -1 and a Cylinder of NaN height stopped the whole run (manifold3d
    refuses such parameters with an exception): each tagged prim now fails with the attribute, the others go on."""
    stage = new_stage(tmp_path / "scene.usda")
    shapes = (("Zero", UsdGeom.Sphere, "radius", 0.0), ("Negative", UsdGeom.Cube, "size", -1.0),
              ("Nan", UsdGeom.Cylinder, "height", float("nan")))
    for name, define, attribute, value in shapes:
        prop = UsdGeom.Xform.Define(stage, f"/World/{name}").GetPrim()
        define.Define(stage, f"/World/{name}/Geom").GetPrim().GetAttribute(attribute).Set(value)
        tag_prim(prop, cellCount=6, groupCount=2, seeds=[0], clustering="impacts")
    UsdGeom.Capsule.Define(stage, "/World/Good/Geom")
    tag_prim(UsdGeom.Xform.Define(stage, "/World/Good").GetPrim(), cellCount=6, groupCount=2, seeds=[0],
             clustering="impacts")
    stage.Save()
    report = usdfrac.process(tmp_path / "scene.usda", cache=False)
    assert {r.prim: r.status for r in report.prims} == {"/World/Good": "done", "/World/Zero": "failed",
                                                        "/World/Negative": "failed", "/World/Nan": "failed"}
    messages = {i.prim: i.message for i in report.all_issues if i.code == "zero-volume"}
    assert messages["/World/Zero"].startswith("/World/Zero/Geom.radius = 0 encloses no volume")
    assert messages["/World/Negative"].startswith("/World/Negative/Geom.size = -1 encloses no volume")
    assert messages["/World/Nan"].startswith("/World/Nan/Geom.height = nan encloses no volume")
