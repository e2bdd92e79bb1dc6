"""Helpers for the tests: small real USD scenes built on the fly with manifold3d solids.

A module of its own (not conftest) so that test files can import it by a unique name."""
from __future__ import annotations

import shutil
import sys
from pathlib import Path

import numpy as np

import usdfrac  # noqa: F401  (registers the schema before any stage is opened)
from pxr import Gf, Sdf, Usd, UsdGeom, UsdShade, Vt

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(__file__).resolve().parent / "data"
sys.path.insert(0, str(ROOT / "samples"))


def manifold_arrays(manifold):
    mesh = manifold.to_mesh64()
    return np.asarray(mesh.vert_properties)[:, :3].copy(), np.asarray(mesh.tri_verts, dtype=np.int64).copy()


def add_mesh(stage, path, points, triangles, *, left_handed=False, translate=None, uvs=True):
    """Define a triangle Mesh prim; leftHanded meshes get their winding reversed so the solid is the same."""
    mesh = UsdGeom.Mesh.Define(stage, path)
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    faces = triangles[:, ::-1] if left_handed else triangles
    if left_handed:
        mesh.CreateOrientationAttr(UsdGeom.Tokens.leftHanded)
    if translate is not None:
        mesh.AddTranslateOp().Set(Gf.Vec3d(*translate))
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(np.asarray(points, dtype=np.float32)))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray([3] * len(faces)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(np.asarray(faces, dtype=np.int32).ravel()))
    if uvs:
        st = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray,
                                                     UsdGeom.Tokens.faceVarying)
        corner = np.asarray(points)[faces][:, :, :2]
        st.Set(Vt.Vec2fArray.FromNumpy(corner.reshape(-1, 2).astype(np.float32)))
    return mesh


def tag_prim(prim, **values):
    prim.ApplyAPI("UsdFracFractureAPI")
    types = {"cellCount": Sdf.ValueTypeNames.Int, "groupCount": Sdf.ValueTypeNames.Int,
             "seeds": Sdf.ValueTypeNames.IntArray, "clustering": Sdf.ValueTypeNames.Token,
             "density": Sdf.ValueTypeNames.Float, "levels": Sdf.ValueTypeNames.Int}
    for name, value in values.items():
        prim.CreateAttribute(f"usdfrac:{name}", types[name]).Set(value)


def new_stage(path: Path | None = None):
    stage = Usd.Stage.CreateNew(str(path)) if path else Usd.Stage.CreateInMemory()
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    world = UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(world.GetPrim())
    return stage


def teapot_scene(tmp_path, variant, *, cell_count=12, group_count=3):
    """The USD working group's Teapot (copied into tmp_path) under `variant` of its modelVariant, tagged with one
    seed: a layer that sublayers it, its path returned."""
    if not (tmp_path / "Teapot").exists():
        shutil.copytree(DATA / "Teapot", tmp_path / "Teapot")
    layer = Sdf.Layer.CreateNew(str(tmp_path / f"{variant}.usda"))
    layer.subLayerPaths.append("./Teapot/Teapot.usd")
    layer.defaultPrim = "Teapot"
    Sdf.CreatePrimInLayer(layer, "/Teapot").variantSelections["modelVariant"] = variant
    layer.Save()
    usdfrac.tag(str(tmp_path / f"{variant}.usda"), "/Teapot", cell_count=cell_count, group_count=group_count,
                seeds=[0])
    return tmp_path / f"{variant}.usda"


def material_scene(tmp_path):
    """The samples with a red UsdPreviewSurface on the hourglass and an MDL-only material on the table; the
    creature's cut faces get the red one (usdfrac:interiorMaterial)."""
    from build_samples import build_scene

    scene = build_scene(tmp_path / "props.usda", cell_count=8, group_count=2, seeds=(0,), clustering="impacts")
    stage = Usd.Stage.Open(str(scene))
    UsdGeom.Scope.Define(stage, "/World/Looks")
    red = UsdShade.Material.Define(stage, "/World/Looks/Red")
    shader = UsdShade.Shader.Define(stage, "/World/Looks/Red/Shader")
    shader.CreateIdAttr("UsdPreviewSurface")
    shader.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(0.8, 0.1, 0.1))
    shader.CreateInput("roughness", Sdf.ValueTypeNames.Float).Set(0.2)
    red.CreateSurfaceOutput().ConnectToSource(shader.ConnectableAPI(), "surface")
    mdl = UsdShade.Material.Define(stage, "/World/Looks/Stone")
    mdl_shader = UsdShade.Shader.Define(stage, "/World/Looks/Stone/Shader")
    mdl_shader.SetSourceAsset(Sdf.AssetPath("./Stone.mdl"), "mdl")
    mdl.CreateSurfaceOutput("mdl").ConnectToSource(mdl_shader.ConnectableAPI(), "out")
    for prop, material in (("Hourglass", red), ("Table", mdl)):
        UsdShade.MaterialBindingAPI.Apply(stage.GetPrimAtPath(f"/World/{prop}/Geom")).Bind(material)
    stage.GetPrimAtPath("/World/Creature").CreateRelationship("usdfrac:interiorMaterial").SetTargets([red.GetPath()])
    stage.Save()
    return scene
