"""Discover (composition, purposes, parameters) and extract (triangulation, orientation, welding,
precise errors for meshes that are not solids)."""
import numpy as np
import pytest
from manifold3d import Manifold
from pxr import Usd, UsdGeom

from usdfrac.discover import SourceMesh, discover, find_tagged_prims, untaggable
from usdfrac.extract import extract_solid, triangulate
from usdfrac.report import PrimError

from usd_helpers import add_mesh, manifold_arrays, new_stage, tag_prim


def asset_file(tmp_path, name="asset.usda"):
    """A component asset with one cube mesh, tagged at its root."""
    stage = new_stage(tmp_path / name)
    points, triangles = manifold_arrays(Manifold.cube([2, 1, 1], center=True))
    add_mesh(stage, "/World/Geom", points, triangles)
    tag_prim(stage.GetPrimAtPath("/World"), cellCount=8, groupCount=2)
    stage.Save()
    return tmp_path / name


@pytest.mark.parametrize("arc", ["reference", "payload"])
def test_tag_found_through_reference_and_payload(tmp_path, arc):
    asset = asset_file(tmp_path)
    stage = new_stage()
    prop = stage.DefinePrim("/World/Prop", "Xform")
    if arc == "reference":
        prop.GetReferences().AddReference(str(asset))
    else:
        prop.GetPayloads().AddPayload(str(asset))
    tagged, issues = discover(stage)
    assert [t.path for t in tagged] == ["/World/Prop"] and not issues
    assert tagged[0].params.cell_count == 8
    assert tagged[0].meshes[0].path == "/World/Prop/Geom"


def test_tag_found_in_selected_variant_and_through_inherits():
    stage = new_stage()
    prop = UsdGeom.Xform.Define(stage, "/World/Prop").GetPrim()
    variants = prop.GetVariantSets().AddVariantSet("look")
    variants.AddVariant("plain")
    variants.AddVariant("breakable")
    variants.SetVariantSelection("breakable")
    points, triangles = manifold_arrays(Manifold.cube([1, 1, 1]))
    with variants.GetVariantEditContext():
        tag_prim(prop, cellCount=5, groupCount=2)
        add_mesh(stage, "/World/Prop/Geom", points, triangles)
    klass = stage.CreateClassPrim("/_class_Crate")
    tag_prim(klass, groupCount=3)
    crate = UsdGeom.Xform.Define(stage, "/World/Crate").GetPrim()
    crate.GetInherits().AddInherit("/_class_Crate")
    add_mesh(stage, "/World/Crate/Geom", points, triangles)
    tagged, _ = discover(stage)
    assert {t.path: t.params.cell_count for t in tagged} == {"/World/Prop": 5, "/World/Crate": 64}
    variants.SetVariantSelection("plain")
    assert [t.path for t in discover(stage)[0]] == ["/World/Crate"]


def test_skips_inactive_guides_and_proxies(cube_arrays):
    stage = new_stage()
    points, triangles = cube_arrays
    prop = UsdGeom.Xform.Define(stage, "/World/Prop").GetPrim()
    tag_prim(prop)
    add_mesh(stage, "/World/Prop/Render", points, triangles)
    for purpose in ("guide", "proxy"):
        UsdGeom.Imageable(add_mesh(stage, f"/World/Prop/{purpose}", points, triangles)).CreatePurposeAttr(purpose)
    inactive = UsdGeom.Xform.Define(stage, "/World/Off").GetPrim()
    tag_prim(inactive)
    add_mesh(stage, "/World/Off/Geom", points, triangles)
    inactive.SetActive(False)
    tagged, issues = discover(stage)
    assert [t.path for t in tagged] == ["/World/Prop"] and not issues
    assert [m.path for m in tagged[0].meshes] == ["/World/Prop/Render"]


def test_transforms_are_composed_into_the_tagged_frame(cube_arrays):
    stage = new_stage()
    points, triangles = cube_arrays
    prop = UsdGeom.Xform.Define(stage, "/World/Prop")
    prop.AddTranslateOp().Set((100, 0, 0))  # the tagged prim's own transform is not applied
    tag_prim(prop.GetPrim())
    group = UsdGeom.Xform.Define(stage, "/World/Prop/Group")
    group.AddScaleOp().Set((2, 2, 2))
    add_mesh(stage, "/World/Prop/Group/Geom", points, triangles, translate=(1, 0, 0))
    mesh = discover(stage)[0][0].meshes[0]
    np.testing.assert_allclose(mesh.points, (points + [1, 0, 0]) * 2, atol=1e-6)


def test_left_handed_and_mirrored_meshes_give_the_same_solid(cube_arrays):
    points, triangles = cube_arrays
    stage = new_stage()
    for name, left in (("Right", False), ("Left", True)):
        prop = UsdGeom.Xform.Define(stage, f"/World/{name}").GetPrim()
        tag_prim(prop)
        add_mesh(stage, f"/World/{name}/Geom", points, triangles, left_handed=left)
    mirrored = UsdGeom.Xform.Define(stage, "/World/Mirror")
    tag_prim(mirrored.GetPrim())
    inner = UsdGeom.Xform.Define(stage, "/World/Mirror/Flip")
    inner.AddScaleOp().Set((-1, 1, 1))
    add_mesh(stage, "/World/Mirror/Flip/Geom", points, triangles)
    tagged = {t.path: t for t in discover(stage)[0]}
    volumes = {path: extract_solid(t.meshes, prim=path).volume for path, t in tagged.items()}
    assert volumes == pytest.approx({"/World/Right": 2.0, "/World/Left": 2.0, "/World/Mirror": 2.0})


def test_tagged_mesh_and_instance_proxy_get_instructions(tmp_path, cube_arrays):
    stage = new_stage()
    points, triangles = cube_arrays
    tag_prim(add_mesh(stage, "/World/Lone", points, triangles).GetPrim())
    asset = asset_file(tmp_path)
    holder = UsdGeom.Xform.Define(stage, "/World/Holder").GetPrim()
    holder.GetReferences().AddReference(str(asset.parent / "wrap.usda"))
    wrap = new_stage(asset.parent / "wrap.usda")
    inner = wrap.DefinePrim("/World/Inner", "Xform")
    inner.GetReferences().AddReference(str(asset))
    wrap.Save()
    holder.SetInstanceable(True)
    _, issues = find_tagged_prims(stage)
    codes = {issue.prim: issue.code for issue in issues}
    assert codes == {"/World/Lone": "tagged-mesh", "/World/Holder/Inner": "tagged-instance-proxy"}
    message = next(i.message for i in issues if i.code == "tagged-instance-proxy")
    assert "/World/Holder" in message and "instanceable = false" in message
    assert "tag its parent Xform (/World)" in next(i.message for i in issues if i.code == "tagged-mesh")


def test_a_mesh_under_a_typeless_prim_is_told_how_to_make_it_taggable(cube_arrays):
    """Warp's nonuniform.usd holds its only mesh under a typeless /root: neither can be tagged, and the messages say
    what to change instead of pointing from one to the other."""
    stage = Usd.Stage.CreateInMemory()
    stage.DefinePrim("/root")
    mesh = add_mesh(stage, "/root/nonuniform", *cube_arrays).GetPrim()
    assert untaggable(stage.GetPrimAtPath("/root")) == (
        "tagged-not-xformable", "is a typeless prim (def without a type); make it an Xform (def Xform) or tag an "
        "Xformable prim (an Xform or a component model's root)")
    code, message = untaggable(mesh)
    assert code == "tagged-mesh" and "under /root, a typeless prim that cannot be tagged either" in message
    assert "def Xform rather than def" in message


def test_bad_parameters_name_the_attribute_and_range(cube_arrays):
    stage = new_stage()
    points, triangles = cube_arrays
    prop = UsdGeom.Xform.Define(stage, "/World/Prop").GetPrim()
    tag_prim(prop, cellCount=0, groupCount=9, seeds=[1, 1], clustering="magic", density=-1.0)
    add_mesh(stage, "/World/Prop/Geom", points, triangles)
    tagged, issues = discover(stage)
    assert not tagged and [i.code for i in issues] == ["bad-parameter"]
    message = issues[0].message
    for expected in ("/World/Prop.usdfrac:cellCount = 0 is outside 1..4096", "has duplicates",
                     "'magic' is not one of physics, impacts, volume-impacts, neural, hybrid, modes, kmeans, voronoi",
                     "usdfrac:density"):
        assert expected in message
    assert "is more than" not in message  # the out-of-range cellCount gets one message, not a second one


def source(points, faces, path="/P/Geom", counts=None):
    faces = np.asarray(faces)
    counts = np.full(len(faces), faces.shape[1]) if counts is None else counts
    return SourceMesh(path, np.asarray(points, float), np.asarray(counts), faces.ravel(), False, "none")


def test_quads_are_triangulated_with_their_corners():
    triangles, corners = triangulate(np.array([4, 3]), np.array([0, 1, 2, 3, 4, 5, 6]))
    assert triangles.tolist() == [[0, 1, 2], [0, 2, 3], [4, 5, 6]]
    assert corners.tolist() == [[0, 1, 2], [0, 2, 3], [4, 5, 6]]
    cube = [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]]
    quads = [[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7]]
    assert extract_solid([source(cube, quads)], prim="/P").volume == pytest.approx(1.0)


def test_duplicate_vertices_are_welded(cube_arrays):
    points, triangles = cube_arrays
    soup = points[triangles].reshape(-1, 3) + np.random.default_rng(0).normal(0, 1e-9, (len(triangles) * 3, 3))
    solid = extract_solid([source(soup, np.arange(len(soup)).reshape(-1, 3))], prim="/P")
    assert len(solid.positions) == len(points)
    assert solid.volume == pytest.approx(2.0)


def expect_error(meshes, code, *words):
    with pytest.raises(PrimError) as raised:
        extract_solid(meshes, prim="/P")
    issue = raised.value.issue
    assert issue.code == code and issue.prim == "/P", issue
    for word in words:
        assert word in issue.message, issue.message


def test_precise_errors_for_meshes_that_are_not_solids(cube_arrays):
    points, triangles = cube_arrays
    expect_error([source(points, triangles[:-1])], "open-boundary", "3 open boundary edges (1 holes)", "/P/Geom")
    fin = np.vstack([points, [[0, 3, 0]]])
    extra = np.vstack([triangles, [[0, 1, len(points)]]])
    edge = triangles[0, :2]
    extra[-1] = [edge[0], edge[1], len(points)]
    extra = np.vstack([extra, [[edge[1], edge[0], len(points)]]])
    expect_error([source(fin, extra)], "non-manifold-edge", "non-manifold edges")
    expect_error([source(points, triangles[:, ::-1])], "inside-out", "face inward")
    sheet = [[0, 0, 0], [1, 0, 0], [0, 1, 0]]  # a double-sided triangle: closed but no inside
    expect_error([source(sheet, [[0, 1, 2], [0, 2, 1]])], "zero-volume")
    nan = points.copy()
    nan[0, 0] = np.nan
    expect_error([source(nan, triangles)], "non-finite-points", "/P/Geom")
    shifted = points + [0.5, 0, 0]
    expect_error([source(points, triangles, "/P/A"), source(shifted, triangles, "/P/B")], "self-intersection",
                 "/P/A, /P/B")
    flipped = triangles.copy()
    flipped[0] = flipped[0, ::-1]
    expect_error([source(points, flipped)], "inconsistent-winding")


def test_disjoint_shells_and_hollow_solids_are_accepted(cube_arrays):
    points, triangles = cube_arrays
    far = points + [10, 0, 0]
    solid = extract_solid([source(points, triangles, "/P/A"), source(far, triangles, "/P/B")], prim="/P")
    assert solid.volume == pytest.approx(4.0)
    cavity = points * 0.5
    hollow = extract_solid([source(points, triangles, "/P/A"), source(cavity, triangles[:, ::-1], "/P/C")],
                           prim="/P")
    assert hollow.volume == pytest.approx(2.0 - 0.25)


def test_more_groups_than_the_neural_model_handles_is_a_parameter_error(cube_arrays):
    from usdfrac.discover import neural_group_limit

    limit = neural_group_limit()
    assert limit == 32  # the shipped card's k_max
    stage = new_stage()
    points, triangles = cube_arrays
    for name, clustering in (("Neural", "neural"), ("Kmeans", "kmeans")):
        prop = UsdGeom.Xform.Define(stage, f"/World/{name}").GetPrim()
        tag_prim(prop, cellCount=200, groupCount=limit + 1, clustering=clustering)
        add_mesh(stage, f"/World/{name}/Geom", points, triangles)
    tagged, issues = discover(stage)
    assert [t.path for t in tagged] == ["/World/Kmeans"]  # only neural has a group limit
    assert [i.code for i in issues] == ["bad-parameter"]
    assert "/World/Neural.usdfrac:groupCount = 33 is above the 32 groups the neural model handles" in issues[0].message


MTLX = """<?xml version="1.0"?>
<materialx version="1.38">
  <standard_surface name="SR_wood" type="surfaceshader"/>
  <surfacematerial name="Wood" type="material">
    <input name="surfaceshader" type="surfaceshader" nodename="SR_wood"/>
  </surfacematerial>
</materialx>
"""


def test_usd_diagnostics_are_reported_once_with_their_prim_and_an_unreadable_material_is_named(tmp_path, capfd):
    """A look referenced from a .mtlx file, which pip's usd-core cannot read (like the chess set's): USD's warning
    is collected instead of printed, reported once on the material's prim, and the tagged prim that binds it is
    warned; its fragments' Exterior material still references the source material."""
    import usdfrac
    from pxr import Sdf, UsdShade

    (tmp_path / "wood.mtlx").write_text(MTLX)
    stage = new_stage(tmp_path / "scene.usda")
    material = UsdShade.Material.Define(stage, "/World/Looks/Wood")
    material.GetPrim().GetReferences().AddReference("./wood.mtlx", "/MaterialX/Materials/Wood")
    points, triangles = manifold_arrays(Manifold.cube([2, 1, 1], center=True))
    UsdGeom.Xform.Define(stage, "/World/Prop")
    mesh = add_mesh(stage, "/World/Prop/Geom", points, triangles)
    UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim()).Bind(material)
    tag_prim(stage.GetPrimAtPath("/World/Prop"), cellCount=4, groupCount=2, clustering="kmeans", seeds=[0])
    stage.Save()
    capfd.readouterr()
    report = usdfrac.process(tmp_path / "scene.usda")
    assert capfd.readouterr().err == ""  # nothing raw on stderr
    assert report.exit_code == 0, report.to_json()
    (layer,) = [i for i in report.all_issues if i.code == "unreadable-layer"]
    assert layer.prim == "/World/Looks/Wood" and "wood.mtlx" in layer.message
    (warning,) = [i for i in report.all_issues if i.code == "unreadable-material"]
    assert warning.prim == "/World/Prop" and "/World/Looks/Wood cannot be read here" in warning.message
    assert "wood.mtlx" in warning.message and "still references /World/Looks/Wood" in warning.message
    assert not [i for i in report.all_issues if i.code == "usd-warning"]  # the same warning is not repeated
    output = Sdf.Layer.FindOrOpen(report.output)
    references = [spec.referenceList.prependedItems[0].primPath for spec in _all_specs(output)
                  if spec.name == "Exterior"]
    assert references and all(str(path) == "/World/Looks/Wood" for path in references)


def _all_specs(layer):
    found = []
    layer.Traverse(layer.pseudoRoot.path, lambda path: found.append(layer.GetPrimAtPath(path))
                   if path.IsPrimPath() or path.IsPrimVariantSelectionPath() else None)
    return [spec for spec in found if spec is not None]


def test_diagnostic_text_names_the_prim_and_drops_addresses():
    from usdfrac.discover import _diagnostic_text

    prim, message = _diagnostic_text("In </World/A>: Could not open asset @a.mtlx@ (instantiating stage on stage "
                                     "@/x/scene.usda@ <0x55d1e049d090>)")
    assert (prim, message) == ("/World/A", "Could not open asset @a.mtlx@")
    assert _diagnostic_text("plain <0xdeadbeef> text") == ("", "plain text")
