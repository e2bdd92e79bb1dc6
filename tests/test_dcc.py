"""What DCCs see in the output: material subsets and real materials, normals, names, deactivated source
geometry, and `usdfrac select` view layers."""
import numpy as np
import pytest
from click.testing import CliRunner
from manifold3d import Manifold
from pxr import Sdf, Usd, UsdGeom, UsdShade, UsdUtils, Vt

import usdfrac
from usdfrac import author
from usdfrac.cli import main
from usdfrac.report import EXIT_OK, InputError
from usdfrac.variants import select_variant

from usd_helpers import add_mesh, manifold_arrays, material_scene, new_stage, tag_prim

PROPS = ("Hourglass", "Table", "Mug", "Creature")


def fragments(stage, prim_path):
    """(group prim, render mesh) of the selected variant: the default-purpose Mesh under each group."""
    root = stage.GetPrimAtPath(f"{prim_path}/Fracture")
    found = []
    for group in root.GetChildren():
        if group.GetName().startswith("Group_"):
            meshes = [p for p in Usd.PrimRange(group) if p.IsA(UsdGeom.Mesh)
                      and UsdGeom.Imageable(p).ComputePurpose() == UsdGeom.Tokens.default_]
            assert len(meshes) == 1, group.GetPath()
            found.append((group, UsdGeom.Mesh(meshes[0])))
    return found


def surface_inputs(material):
    shader = UsdShade.Material(material).ComputeSurfaceSource()[0]
    assert shader and shader.GetIdAttr().Get() == "UsdPreviewSurface", material.GetPath()
    return tuple(shader.GetInput("diffuseColor").Get()), shader.GetInput("roughness").Get(), shader


def corner_normals(mesh):
    primvar = UsdGeom.PrimvarsAPI(mesh).GetPrimvar("normals")
    assert primvar.GetInterpolation() == UsdGeom.Tokens.faceVarying and primvar.IsIndexed()
    return np.asarray(primvar.ComputeFlattened(), dtype=np.float64).reshape(-1, 3, 3)


def face_normals(mesh):
    """(t, 3) unit face normals from the float32 points, NaN for slivers whose normal they cannot tell."""
    points = np.asarray(mesh.GetPointsAttr().Get(), dtype=np.float64)
    corners = points[np.asarray(mesh.GetFaceVertexIndicesAttr().Get()).reshape(-1, 3)]
    normal = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    length = np.linalg.norm(normal, axis=1, keepdims=True)
    return np.where(length > 1e-4 * np.median(length), normal / length, np.nan)


@pytest.fixture(scope="module")
def processed(tmp_path_factory):
    from build_samples import build_scene

    folder = tmp_path_factory.mktemp("dcc")
    scene = build_scene(folder / "props.usda", cell_count=16, group_count=3, seeds=(0, 1), clustering="impacts")
    report = usdfrac.process(scene)
    assert report.exit_code == EXIT_OK, report.to_json()
    return folder, Usd.Stage.Open(str(folder / "props.fractured.usda"))


def test_fragments_have_two_bound_partition_subsets_and_real_materials(processed):
    _, stage = processed
    for prop in PROPS:
        stage.GetPrimAtPath(f"/World/{prop}").GetVariantSets().SetSelection("fracture", "seed_0")
        found = fragments(stage, f"/World/{prop}")
        assert found
        for group, mesh in found:
            assert mesh.GetPrim().GetName() == f"{prop}_{group.GetName()}"  # survives a DCC's flattening
            faces = len(mesh.GetFaceVertexCountsAttr().Get())
            subsets = UsdShade.MaterialBindingAPI(mesh).GetMaterialBindSubsets()
            assert [s.GetPrim().GetName() for s in subsets] == ["exterior", "interior"]
            assert UsdGeom.Subset.GetFamilyType(mesh, "materialBind") == UsdGeom.Tokens.partition
            exterior, interior = (np.asarray(s.GetIndicesAttr().Get()) for s in subsets)
            assert len(exterior) and len(interior)  # never an empty subset
            assert np.array_equal(np.sort(np.concatenate([exterior, interior])), np.arange(faces))
            looks = [UsdShade.MaterialBindingAPI(s.GetPrim()).ComputeBoundMaterial()[0].GetPrim() for s in subsets]
            assert [m.GetName() for m in looks] == ["Exterior", "Interior"]
            (outer, outer_rough, _), (cut, cut_rough, _) = (surface_inputs(m) for m in looks)
            assert sum(cut) < sum(outer) and cut_rough > outer_rough  # darker and rougher
            # Cut faces are flat (their normal is the face's); the seam between them and the outside is hard.
            normals, flat = corner_normals(mesh), face_normals(mesh)
            assert np.allclose(np.linalg.norm(normals, axis=2), 1, atol=1e-5)
            sound = interior[~np.isnan(flat[interior, 0])]
            assert len(sound) > 0.9 * len(interior)
            # within 0.5°: rounding the points to float32 turns a thin triangle's normal by up to 0.16° (manifold3d
            # 4.0's triangulation of the Creature's cuts); a smooth or wrong-plane normal is off by degrees
            assert (np.einsum("tcj,tj->tc", normals[sound], flat[sound]) > np.cos(np.radians(0.5))).all()
            assert not UsdGeom.Mesh(mesh).GetNormalsAttr().HasAuthoredValue()  # only primvars:normals
            assert UsdGeom.PrimvarsAPI(mesh).GetPrimvar("st").IsIndexed()
        stage.GetPrimAtPath(f"/World/{prop}").GetVariantSets().SetSelection("fracture", "intact")


def test_smooth_source_gets_smooth_exterior_and_hard_seams(processed):
    """The samples have no normals: the hourglass's revolved surface is shaded smooth (its facets meet
    at 11 degrees), its profile corners and the cuts stay hard."""
    _, stage = processed
    stage.GetPrimAtPath("/World/Hourglass").GetVariantSets().SetSelection("fracture", "seed_0")
    _, mesh = fragments(stage, "/World/Hourglass")[0]
    normals, flat = corner_normals(mesh), face_normals(mesh)
    interior = np.asarray(UsdShade.MaterialBindingAPI(mesh).GetMaterialBindSubsets()[1].GetIndicesAttr().Get())
    exterior = np.setdiff1d(np.flatnonzero(~np.isnan(flat[:, 0])), interior)
    smooth = np.linalg.norm(normals[exterior] - flat[exterior][:, None, :], axis=2).max(axis=1) > 1e-3
    assert smooth.mean() > 0.5
    indices = np.asarray(mesh.GetFaceVertexIndicesAttr().Get()).reshape(-1, 3)
    seam = np.intersect1d(indices[interior].ravel(), indices[exterior].ravel())
    assert len(seam)
    vertex = seam[0]
    around = [normals[f][list(indices[f]).index(vertex)] for f in np.flatnonzero((indices == vertex).any(axis=1))]
    assert np.ptp(np.array(around), axis=0).max() > 0.1  # two normals meet at a seam vertex: a hard edge
    stage.GetPrimAtPath("/World/Hourglass").GetVariantSets().SetSelection("fracture", "intact")


def test_authored_normals_are_carried_onto_exterior_faces(tmp_path):
    points, triangles = manifold_arrays(Manifold.sphere(1.0, 48))
    stage = new_stage(tmp_path / "ball.usda")
    tag_prim(UsdGeom.Xform.Define(stage, "/World/Ball").GetPrim(), cellCount=8, groupCount=2, seeds=[0])
    mesh = add_mesh(stage, "/World/Ball/Geom", points, triangles)
    radial = points / np.linalg.norm(points, axis=1, keepdims=True)
    mesh.CreateNormalsAttr(Vt.Vec3fArray.FromNumpy(radial.astype(np.float32)))
    mesh.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
    stage.Save()
    assert usdfrac.process(tmp_path / "ball.usda").exit_code == EXIT_OK
    out = Usd.Stage.Open(str(tmp_path / "ball.fractured.usda"))
    out.GetPrimAtPath("/World/Ball").GetVariantSets().SetSelection("fracture", "seed_0")
    for _, fragment in fragments(out, "/World/Ball"):
        normals = corner_normals(fragment)
        interior = np.asarray(UsdShade.MaterialBindingAPI(fragment).GetMaterialBindSubsets()[1].GetIndicesAttr().Get())
        exterior = np.setdiff1d(np.arange(len(normals)), interior)
        corners = np.asarray(fragment.GetPointsAttr().Get())[
            np.asarray(fragment.GetFaceVertexIndicesAttr().Get()).reshape(-1, 3)]
        expected = corners / np.linalg.norm(corners, axis=2, keepdims=True)
        assert np.abs(normals[exterior] - expected[exterior]).max() < 1e-3  # the source's, not recomputed


def test_one_kind_of_faces_binds_the_mesh_and_writes_no_subset(tmp_path, cube_arrays):
    """groupCount 1: the whole object is one fragment without cut faces; a mesh of only cut faces
    (a piece inside, at levels 2) likewise binds Interior on itself."""
    points, triangles = cube_arrays
    stage = new_stage(tmp_path / "crate.usda")
    tag_prim(UsdGeom.Xform.Define(stage, "/World/Crate").GetPrim(), cellCount=6, groupCount=1, seeds=[0])
    add_mesh(stage, "/World/Crate/Geom", points, triangles)
    stage.Save()
    assert usdfrac.process(tmp_path / "crate.usda").exit_code == EXIT_OK
    out = Usd.Stage.Open(str(tmp_path / "crate.fractured.usda"))
    out.GetPrimAtPath("/World/Crate").GetVariantSets().SetSelection("fracture", "seed_0")
    [(_, mesh)] = fragments(out, "/World/Crate")
    assert not UsdShade.MaterialBindingAPI(mesh).GetMaterialBindSubsets()
    assert UsdShade.MaterialBindingAPI(mesh).ComputeBoundMaterial()[0].GetPrim().GetName() == "Exterior"

    memory = Usd.Stage.CreateInMemory()
    materials = author._define_materials(memory, Sdf.Path("/Looks"))
    add_mesh(memory, "/Inside", points, triangles, uvs=False)
    inside = UsdGeom.Mesh(memory.GetPrimAtPath("/Inside"))
    author._bind_materials(inside, np.ones(len(triangles), dtype=bool), materials)
    assert not UsdShade.MaterialBindingAPI(inside).GetMaterialBindSubsets()
    assert UsdShade.MaterialBindingAPI(inside).ComputeBoundMaterial()[0].GetPrim().GetName() == "Interior"


def test_source_material_is_referenced_and_tints_the_interior(tmp_path):
    scene = material_scene(tmp_path)
    usdfrac.process(scene)
    out = Usd.Stage.Open(str(tmp_path / "props.fractured.usda"))
    for prop in ("Hourglass", "Table", "Mug"):
        out.GetPrimAtPath(f"/World/{prop}").GetVariantSets().SetSelection("fracture", "seed_0")
    looks = "/World/Hourglass/Fracture/Looks"
    color, roughness, shader = surface_inputs(out.GetPrimAtPath(f"{looks}/Exterior"))
    assert shader.GetPath() == Sdf.Path(f"{looks}/Exterior/Shader") and color == pytest.approx((0.8, 0.1, 0.1))
    assert not out.GetPrimAtPath(f"{looks}/Exterior/{author.SURFACE}").IsActive()  # the source's replaces ours
    color, roughness, _ = surface_inputs(out.GetPrimAtPath(f"{looks}/Interior"))
    assert color == pytest.approx((0.4, 0.05, 0.05)) and roughness == pytest.approx(0.6)
    # The MDL-only source cannot be read here: the payload's preview surface renders, the reference stays.
    table = out.GetPrimAtPath("/World/Table/Fracture/Looks/Exterior")
    color, _, shader = surface_inputs(table)
    assert shader.GetPrim().GetName() == author.SURFACE and color == pytest.approx(author.NEUTRAL_COLOR)
    assert UsdShade.Material(table).GetSurfaceOutput("mdl").GetConnectedSources()[0]  # kept for MDL renderers
    assert any(spec.path == Sdf.Path("/World/Looks/Stone") for spec in table.GetPrimStack())
    # usdfrac:interiorMaterial: the cut faces get that material.
    out.GetPrimAtPath("/World/Creature").GetVariantSets().SetSelection("fracture", "seed_0")
    color, _, shader = surface_inputs(out.GetPrimAtPath("/World/Creature/Fracture/Looks/Interior"))
    assert shader.GetPrim().GetName() == "Shader" and color == pytest.approx((0.8, 0.1, 0.1))
    # No source material: the neutral default and its tint.
    color, _, _ = surface_inputs(out.GetPrimAtPath("/World/Mug/Fracture/Looks/Interior"))
    assert color == pytest.approx(author.interior_look(author.NEUTRAL_COLOR, author.NEUTRAL_ROUGHNESS)[0])


def test_seed_variants_deactivate_all_source_geometry(tmp_path, cube_arrays):
    points, triangles = cube_arrays
    stage = new_stage(tmp_path / "crate.usda")
    tag_prim(UsdGeom.Xform.Define(stage, "/World/Crate").GetPrim(), cellCount=6, groupCount=2, seeds=[0])
    add_mesh(stage, "/World/Crate/Geom/Body", points, triangles)
    proxy = add_mesh(stage, "/World/Crate/Proxy", points, triangles)
    proxy.CreatePurposeAttr(UsdGeom.Tokens.proxy)
    collider = add_mesh(stage, "/World/Crate/Collider", points * 1.01, triangles)
    collider.CreatePurposeAttr(UsdGeom.Tokens.guide)
    UsdGeom.Xform.Define(stage, "/World/Crate/Socket")  # not geometry: stays
    stage.Save()
    assert usdfrac.process(tmp_path / "crate.usda").exit_code == EXIT_OK
    out = Usd.Stage.Open(str(tmp_path / "crate.fractured.usda"))
    sources = ["/World/Crate/Geom/Body", "/World/Crate/Proxy", "/World/Crate/Collider"]
    assert all(out.GetPrimAtPath(path).IsActive() for path in sources)
    out.GetPrimAtPath("/World/Crate").GetVariantSets().SetSelection("fracture", "seed_0")
    assert not any(out.GetPrimAtPath(path).IsActive() for path in sources)
    assert out.GetPrimAtPath("/World/Crate/Socket").IsActive()
    rendered = {p.GetName() for p in out.Traverse()  # what an importer walks at default purpose
                if p.IsA(UsdGeom.Mesh) and UsdGeom.Imageable(p).ComputePurpose() == UsdGeom.Tokens.default_}
    assert rendered and all(name.startswith("Crate_Group_") for name in rendered)
    colliders = [p for p in out.Traverse() if p.IsA(UsdGeom.Mesh) and p.GetName() not in rendered]
    assert colliders and all(p.GetName().startswith("Hull_") and p.GetParent().GetName() == "Collision"
                             and UsdGeom.Imageable(p).ComputePurpose() == UsdGeom.Tokens.guide for p in colliders)


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def test_select_writes_a_view_layer_and_a_flattened_file(processed, tmp_path):
    folder, _ = processed
    scene = folder / "props.fractured.usda"
    before = scene.read_bytes()
    result = run("select", scene, "--variant", "seed_1", "-o", tmp_path / "view.usda")
    assert result.exit_code == 0, result.output
    assert "selected seed_1 on 4 prim(s)" in result.output and scene.read_bytes() == before
    view = Usd.Stage.Open(str(tmp_path / "view.usda"))
    assert UsdGeom.GetStageUpAxis(view) == "Y" and UsdGeom.GetStageMetersPerUnit(view) == 0.01
    expected = {}
    for prop in PROPS:
        prim = view.GetPrimAtPath(f"/World/{prop}")
        assert prim.GetVariantSets().GetVariantSelection("fracture") == "seed_1"
        expected[prop] = sorted(m.GetPrim().GetName() for _, m in fragments(view, prim.GetPath()))
    mug = Sdf.Layer.FindOrOpen(str(tmp_path / "view.usda")).GetPrimAtPath("/World/Mug")
    assert sorted(mug.ListInfoKeys()) == ["specifier", "variantSelection"]  # a small layer: selections only

    result = run("select", scene, "--variant", "seed_1", "--flatten", "-o", tmp_path / "flat.usda")
    assert result.exit_code == 0, result.output
    layer = Sdf.Layer.FindOrOpen(str(tmp_path / "flat.usda"))
    assert not layer.subLayerPaths and not layer.externalReferences  # self-contained
    flat = Usd.Stage.Open(layer)
    for prop in PROPS:
        meshes = sorted(p.GetName() for p in Usd.PrimRange(flat.GetPrimAtPath(f"/World/{prop}"))
                        if p.IsA(UsdGeom.Mesh) and UsdGeom.Imageable(p).ComputePurpose() == "default")
        assert meshes == expected[prop]  # the fragments only: the intact mesh is gone
    layers, assets, unresolved = UsdUtils.ComputeAllDependencies(str(tmp_path / "flat.usda"))
    assert [Sdf.Layer.FindOrOpen(str(tmp_path / "flat.usda"))] == list(layers) and not unresolved


def test_select_refuses_unknown_variants_and_input_layers(processed):
    folder, _ = processed
    scene = folder / "props.fractured.usda"
    result = run("select", scene, "--variant", "seed_7")
    assert result.exit_code == 2 and "available: intact, seed_0, seed_1" in result.output
    result = run("select", scene, "--variant", "seed_0", "-o", folder / "props.usda")
    assert result.exit_code == 2 and "is a layer of" in result.output
    with pytest.raises(InputError, match="no prim with a 'fracture' variant set"):
        select_variant(folder / "props.usda", "seed_0", output=folder / "x.usda")


def test_an_in_memory_stage_gets_a_layer_to_sublayer(tmp_path, cube_arrays):
    """As in a Houdini Python LOP: the stage lives in memory; the written layer sublayers a snapshot of it
    (what was fractured), and sublayered into that stage it fractures the prop there."""
    points, triangles = cube_arrays
    stage = new_stage()
    tag_prim(UsdGeom.Xform.Define(stage, "/World/Crate").GetPrim(), cellCount=6, groupCount=2, seeds=[0])
    add_mesh(stage, "/World/Crate/Geom", points, triangles)
    report = usdfrac.process(stage, output=tmp_path / "crate.fracture.usda")
    assert report.exit_code == EXIT_OK
    layer = Sdf.Layer.FindOrOpen(str(tmp_path / "crate.fracture.usda"))
    assert list(layer.subLayerPaths) == ["./crate.fracture_source.usda"]  # never an anon: path nothing could open
    stage.GetRootLayer().subLayerPaths.append(layer.identifier)
    prim = stage.GetPrimAtPath("/World/Crate")
    prim.GetVariantSets().SetSelection("fracture", "seed_0")
    assert not stage.GetPrimAtPath("/World/Crate/Geom").IsActive()
    names = [mesh.GetPrim().GetName() for _, mesh in fragments(stage, "/World/Crate")]
    assert names == ["Crate_Group_000", "Crate_Group_001"]


def test_smooth_corner_normals_split_at_the_crease_angle():
    from usdfrac.fracture import Piece

    def piece(manifold):
        points, triangles = manifold_arrays(manifold)
        return Piece(points, triangles, np.zeros(len(triangles), dtype=bool), None, None, 0, 1.0, np.zeros(3))

    def flat(p):
        corners = p.positions[p.triangles]
        normal = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
        return normal / np.linalg.norm(normal, axis=1, keepdims=True)

    cube = piece(Manifold.cube([1, 2, 3]))
    assert np.allclose(author.smooth_corner_normals(cube), flat(cube)[:, None, :])  # 90 degrees: every edge sharp
    cylinder = piece(Manifold.cylinder(2, 1, 1, 32))
    normals, faces = author.smooth_corner_normals(cylinder), flat(cylinder)
    caps = np.abs(faces[:, 2]) > 0.99
    assert np.allclose(normals[caps], faces[caps][:, None, :])  # the caps stay flat up to the rim
    corners = cylinder.positions[cylinder.triangles][~caps]
    radial = corners * [1, 1, 0]
    assert np.allclose(normals[~caps], radial / np.linalg.norm(radial, axis=2, keepdims=True), atol=1e-9)


def test_select_names_prims_without_the_variant(tmp_path, cube_arrays):
    points, triangles = cube_arrays
    stage = new_stage(tmp_path / "crates.usda")
    for name, seeds in (("A", [0, 1]), ("B", [0])):
        tag_prim(UsdGeom.Xform.Define(stage, f"/World/{name}").GetPrim(), cellCount=6, groupCount=2, seeds=seeds)
        add_mesh(stage, f"/World/{name}/Geom", points, triangles)
    stage.Save()
    assert usdfrac.process(tmp_path / "crates.usda").exit_code == EXIT_OK
    result = CliRunner().invoke(main, ["select", str(tmp_path / "crates.fractured.usda"), "--variant", "seed_1"])
    assert result.exit_code == 0
    assert "warning: /World/B has no variant seed_1: left as it is" in result.stderr
    assert "selected seed_1 on 1 prim(s)" in result.stdout
    view = Usd.Stage.Open(str(tmp_path / "crates.fractured.seed_1.usda"))
    assert view.GetPrimAtPath("/World/B").GetVariantSets().GetVariantSelection("fracture") == "intact"
