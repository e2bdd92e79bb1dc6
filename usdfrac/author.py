"""Author: geometry collections -> USD, written atomically.

Per tagged prim and seed, one binary payload layer holds the geometry collection; a new output
layer sublayers the input and adds a `fracture` variant set on the tagged prim: `intact` (the
source meshes as authored) and `seed_<n>` (a `Fracture` child with the payload, the source meshes
hidden). Inputs are never modified; every file goes to a temporary name and is renamed into place.
Authoring order is fixed, so the same collections give byte-identical files.
"""
from __future__ import annotations

import hashlib
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, UsdPhysics, UsdShade, Vt

if TYPE_CHECKING:  # type names only: importing usdfrac stays cheap
    from .collection import GeometryCollection
    from .discover import FractureParams, StageInfo
    from .fracture import Contacts, Fracture, Piece

VARIANT_SET = "fracture"
INTACT = "intact"
FRACTURE_PRIM = "Fracture"
# Materials inside each payload that fragments bind to. They are empty there (a payload cannot
# target prims outside itself); the output layer makes them reference the source's material and
# usdfrac:interiorMaterial, which it can see through its sublayer.
LOOKS, EXTERIOR, INTERIOR = "Looks", "Exterior", "Interior"


def variant_name(seed: int) -> str:
    return f"seed_{seed}"


def payload_file_name(prim_path: str, seed: int) -> str:
    """A file name from a prim path that cannot escape its folder: only [A-Za-z0-9_] from the path,
    plus a short hash of the path so /A_B and /A/B do not collide."""
    stem = re.sub(r"[^A-Za-z0-9_]+", "_", prim_path).strip("_")[:80] or "root"
    digest = hashlib.sha256(prim_path.encode()).hexdigest()[:8]
    return f"{stem}_{digest}.{variant_name(seed)}.usdc"


def atomic_export(layer: Sdf.Layer, path: Path) -> None:
    """Export to a temporary file in the same folder, then rename: readers never see half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(f".{path.stem}.{os.getpid()}.tmp{path.suffix}")
    try:
        if not layer.Export(str(temporary)):
            raise OSError(f"USD could not write {temporary}")
        os.replace(temporary, path)
    finally:
        if temporary.exists():
            temporary.unlink()


@dataclass(frozen=True)
class PayloadInfo:
    """What a payload layer records about how it was made (read back for caching)."""

    content_hash: str  # hash of the inputs that determine this file
    seed: int
    clustering: str
    model_checksum: str  # "" unless clustering = neural
    dust: dict = field(default_factory=dict)  # PrimResult.dust of this variant, reported again from the cache


def read_payload_record(path: Path) -> dict:
    """What an existing payload layer records ({"contentHash", "pieces", "groups", "dust"}), or {} if it
    is absent, unreadable or not ours: such a file is simply rebuilt."""
    if not path.exists():
        return {}
    try:
        layer = Sdf.Layer.OpenAsAnonymous(str(path))
    except Exception:  # Tf errors from a corrupt file
        return {}
    return dict((layer.customLayerData or {}).get("usdfrac", {})) if layer else {}


def write_payload(collection: GeometryCollection, fracture: Fracture, path: Path, *, params: FractureParams,
                  info: StageInfo, payload: PayloadInfo) -> None:
    stage = Usd.Stage.CreateInMemory(path.name)
    layer = stage.GetRootLayer()
    layer.customLayerData = {"usdfrac": {"contentHash": payload.content_hash, "groups": len(collection.groups),
                                         "pieces": len(fracture.pieces), "dust": dict(payload.dust)}}
    UsdGeom.SetStageMetersPerUnit(stage, info.meters_per_unit)
    UsdGeom.SetStageUpAxis(stage, info.up_axis)
    UsdPhysics.SetStageKilogramsPerUnit(stage, info.kilograms_per_unit)
    root = UsdGeom.Xform.Define(stage, f"/{FRACTURE_PRIM}").GetPrim()
    stage.SetDefaultPrim(root)
    _set(root, "usdfrac:level", Sdf.ValueTypeNames.Int, 0)
    _set(root, "usdfrac:levels", Sdf.ValueTypeNames.Int, collection.levels)
    _set(root, "usdfrac:seed", Sdf.ValueTypeNames.Int, payload.seed)
    _set(root, "usdfrac:clustering", Sdf.ValueTypeNames.Token, payload.clustering)
    _set(root, "usdfrac:modelChecksum", Sdf.ValueTypeNames.String, payload.model_checksum)
    _set(root, "usdfrac:pieceGroup", Sdf.ValueTypeNames.IntArray, Vt.IntArray(collection.piece_group.tolist()))
    looks = UsdGeom.Scope.Define(stage, root.GetPath().AppendChild(LOOKS)).GetPath()
    exterior = UsdShade.Material.Define(stage, looks.AppendChild(EXTERIOR))
    interior = UsdShade.Material.Define(stage, looks.AppendChild(INTERIOR))
    _write_bonds(root, "usdfrac:bonds", collection.group_bonds)
    _write_bonds(root, "usdfrac:pieceBonds", fracture.contacts)
    for g, group in enumerate(collection.groups):
        group_prim = UsdGeom.Xform.Define(stage, root.GetPath().AppendChild(group_name(g))).GetPrim()
        _set(group_prim, "usdfrac:level", Sdf.ValueTypeNames.Int, 1)
        _set(group_prim, "usdfrac:pieces", Sdf.ValueTypeNames.IntArray, Vt.IntArray(group.pieces.tolist()))
        UsdPhysics.RigidBodyAPI.Apply(group_prim)
        mass = UsdPhysics.MassAPI.Apply(group_prim)
        mass.CreateMassAttr(group.mass.mass)
        mass.CreateCenterOfMassAttr(Gf.Vec3f(*group.mass.center_of_mass))
        mass.CreateDiagonalInertiaAttr(Gf.Vec3f(*group.mass.diagonal_inertia))
        mass.CreatePrincipalAxesAttr(Gf.Quatf(*group.mass.principal_axes))
        if group.mesh is not None:
            _write_mesh(stage, group_prim.GetPath().AppendChild("Fragment"), group.mesh, params, level=1,
                        materials=(exterior, interior))
        else:
            pieces_path = group_prim.GetPath().AppendChild("Pieces")
            UsdGeom.Scope.Define(stage, pieces_path)
            for i in group.pieces:
                _write_mesh(stage, pieces_path.AppendChild(f"Piece_{i:04d}"), fracture.pieces[i], params, level=2,
                            materials=(exterior, interior))
    atomic_export(layer, path)


def group_name(index: int) -> str:
    return f"Group_{index:03d}"


def _set(prim: Usd.Prim, name: str, type_name, value) -> None:
    prim.CreateAttribute(name, type_name, custom=True).Set(value)


def _write_bonds(prim: Usd.Prim, namespace: str, bonds: Contacts) -> None:
    T = Sdf.ValueTypeNames
    _set(prim, f"{namespace}:pairs", T.Int2Array, Vt.Vec2iArray.FromNumpy(bonds.pairs.astype(np.int32).reshape(-1, 2)))
    _set(prim, f"{namespace}:area", T.FloatArray, Vt.FloatArray.FromNumpy(bonds.area.astype(np.float32)))
    _set(prim, f"{namespace}:centroid", T.Point3fArray,
         Vt.Vec3fArray.FromNumpy(bonds.centroid.astype(np.float32).reshape(-1, 3)))
    _set(prim, f"{namespace}:normal", T.Normal3fArray,
         Vt.Vec3fArray.FromNumpy(bonds.normal.astype(np.float32).reshape(-1, 3)))


def _write_mesh(stage: Usd.Stage, path: Sdf.Path, piece: Piece, params: FractureParams, *, level: int,
                materials: tuple[UsdShade.Material, UsdShade.Material]) -> None:
    mesh = UsdGeom.Mesh.Define(stage, path)
    points = piece.positions.astype(np.float32)
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(points))
    mesh.CreateExtentAttr(Vt.Vec3fArray.FromNumpy(np.stack([points.min(axis=0), points.max(axis=0)])))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(piece.triangles), 3, dtype=np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(piece.triangles.astype(np.int32).ravel()))
    mesh.CreateOrientationAttr(UsdGeom.Tokens.rightHanded)
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)  # fragments are polygonal
    if piece.corner_uvs is not None:
        st = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray,
                                                     UsdGeom.Tokens.faceVarying)
        st.Set(Vt.Vec2fArray.FromNumpy(piece.corner_uvs.astype(np.float32).reshape(-1, 2)))
    if piece.corner_normals is not None:
        mesh.CreateNormalsAttr(Vt.Vec3fArray.FromNumpy(piece.corner_normals.astype(np.float32).reshape(-1, 3)))
        mesh.SetNormalsInterpolation(UsdGeom.Tokens.faceVarying)
    prim = mesh.GetPrim()
    _set(prim, "usdfrac:level", Sdf.ValueTypeNames.Int, level)
    UsdPhysics.CollisionAPI.Apply(prim)
    UsdPhysics.MeshCollisionAPI.Apply(prim).CreateApproximationAttr(params.collision_approximation)
    interior = np.flatnonzero(piece.interior).astype(np.int32)
    subset = UsdGeom.Subset.Define(stage, path.AppendChild("interior"))
    subset.CreateElementTypeAttr(UsdGeom.Tokens.face)
    subset.CreateIndicesAttr(Vt.IntArray.FromNumpy(interior))
    subset.CreateFamilyNameAttr(UsdShade.Tokens.materialBind)
    UsdGeom.Subset.SetFamilyType(mesh, UsdShade.Tokens.materialBind, UsdGeom.Tokens.nonOverlapping)
    UsdShade.MaterialBindingAPI.Apply(prim).Bind(materials[0])
    UsdShade.MaterialBindingAPI.Apply(subset.GetPrim()).Bind(materials[1])


@dataclass(frozen=True)
class PrimOutput:
    """What the output layer says about one tagged prim."""

    prim: str
    payloads: Sequence[tuple[int, Path, int]]  # (seed, payload file, group count)
    hidden: Sequence[str]  # source mesh paths hidden in the seed variants
    exterior_material: str | None  # the material bound to the source meshes
    interior_material: str | None


def write_output_layer(input_layer: Sdf.Layer, output: Path, prims: Sequence[PrimOutput], *,
                       info: StageInfo) -> None:
    """A layer that sublayers the input and adds the fracture variant set to each tagged prim."""
    layer = Sdf.Layer.CreateAnonymous(output.name)
    layer.subLayerPaths.append(_relative(input_layer.realPath or input_layer.identifier, output.parent))
    if input_layer.defaultPrim:
        layer.defaultPrim = input_layer.defaultPrim
    layer.pseudoRoot.SetInfo("metersPerUnit", info.meters_per_unit)
    layer.pseudoRoot.SetInfo("upAxis", info.up_axis)
    for item in sorted(prims, key=lambda p: p.prim):
        prim_path = Sdf.Path(item.prim)
        spec = Sdf.CreatePrimInLayer(layer, prim_path)
        spec.variantSetNameList.prependedItems.append(VARIANT_SET)
        spec.variantSelections[VARIANT_SET] = INTACT
        Sdf.CreatePrimInLayer(layer, prim_path.AppendVariantSelection(VARIANT_SET, INTACT))
        for seed, payload_path in item.payloads:
            variant = prim_path.AppendVariantSelection(VARIANT_SET, variant_name(seed))
            fracture_spec = Sdf.CreatePrimInLayer(layer, variant.AppendChild(FRACTURE_PRIM))
            fracture_spec.specifier = Sdf.SpecifierDef
            fracture_spec.typeName = "Xform"
            fracture_spec.payloadList.prependedItems.append(Sdf.Payload(_relative(str(payload_path), output.parent)))
            for mesh_path in item.hidden:
                relative = Sdf.Path(mesh_path).MakeRelativePath(prim_path)
                over = Sdf.CreatePrimInLayer(layer, variant.AppendPath(relative))
                visibility = Sdf.AttributeSpec(over, "visibility", Sdf.ValueTypeNames.Token)
                visibility.default = UsdGeom.Tokens.invisible
            looks = variant.AppendChild(FRACTURE_PRIM).AppendChild(LOOKS)
            for name, material in ((EXTERIOR, item.exterior_material), (INTERIOR, item.interior_material)):
                if material:
                    look = Sdf.CreatePrimInLayer(layer, looks.AppendChild(name))
                    look.referenceList.prependedItems.append(Sdf.Reference(primPath=material))
    atomic_export(layer, output)


def _relative(target: str, folder: Path) -> str:
    """An asset path relative to `folder`, './'-prefixed (USD resolves it against the layer)."""
    relative = os.path.relpath(os.path.abspath(target), os.path.abspath(folder))
    return relative if relative.startswith("..") else f"./{relative}"


def tag(scene: str, prim_path: str, *, cell_count: int | None = None, group_count: int | None = None,
        seeds: Sequence[int] | None = None, clustering: str | None = None, density: float | None = None,
        output: str | None = None) -> str:
    """Apply UsdFracFractureAPI to `prim_path` and author the given parameters.

    Edits `scene`'s root layer in place (atomically), or with `output` writes a new layer that
    sublayers it. Returns the path written. Values are checked when the scene is processed.
    """
    from .discover import open_stage
    from .report import InputError
    from .schema import SCHEMA_NAME

    stage = open_stage(scene)
    if not Sdf.Path.IsValidPathString(prim_path) or not stage.GetPrimAtPath(prim_path):
        raise InputError(f"{scene} has no prim at {prim_path}")
    root = stage.GetRootLayer()
    if output:
        target = Path(output)
        layer = Sdf.Layer.CreateAnonymous(target.name)
        layer.subLayerPaths.append(_relative(root.realPath, target.parent))
        for key in ("defaultPrim", "metersPerUnit", "upAxis"):
            if root.pseudoRoot.HasInfo(key):
                layer.pseudoRoot.SetInfo(key, root.pseudoRoot.GetInfo(key))
    else:
        target, layer = Path(root.realPath), root
    # Sdf rather than Usd: the tag is an opinion in exactly this layer, registered schema or not.
    spec = layer.GetPrimAtPath(prim_path) or Sdf.CreatePrimInLayer(layer, prim_path)
    schemas = spec.GetInfo("apiSchemas")
    if SCHEMA_NAME not in schemas.ApplyOperations([]):
        schemas.prependedItems = list(schemas.prependedItems) + [SCHEMA_NAME]
        spec.SetInfo("apiSchemas", schemas)
    T = Sdf.ValueTypeNames
    values = {"usdfrac:cellCount": (T.Int, cell_count), "usdfrac:groupCount": (T.Int, group_count),
              "usdfrac:seeds": (T.IntArray, None if seeds is None else Vt.IntArray(list(seeds))),
              "usdfrac:clustering": (T.Token, clustering), "usdfrac:density": (T.Float, density)}
    for name, (type_name, value) in values.items():
        if value is not None:
            attribute = spec.attributes.get(name) or Sdf.AttributeSpec(spec, name, type_name)
            attribute.default = value
    atomic_export(layer, target)
    return str(target)
