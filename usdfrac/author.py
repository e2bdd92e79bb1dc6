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
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, UsdPhysics, UsdShade, Vt

if TYPE_CHECKING:  # type names only: importing usdfrac stays cheap
    from .collection import GeometryCollection, Hull, IntactBody, Joints, MassProperties
    from .discover import FractureParams, StageInfo
    from .fracture import Contacts, Fracture, Piece

VARIANT_SET = "fracture"
INTACT = "intact"
FRACTURE_PRIM = "Fracture"
# Materials inside each payload that fragments bind to. They are empty there (a payload cannot
# target prims outside itself); the output layer makes them reference the source's material and
# usdfrac:interiorMaterial, which it can see through its sublayer.
LOOKS, EXTERIOR, INTERIOR = "Looks", "Exterior", "Interior"


COLLISION, BONDS = "Collision", "Bonds"
# The intact payload's root: composed onto the tagged prim itself (in the intact variant only), it makes
# that prim the rigid body and adds its colliders under Fracture/Collision.
INTACT_ROOT = "Intact"


def variant_name(seed: int) -> str:
    return f"seed_{seed}"


def payload_file_name(prim_path: str, seed: int | None) -> str:
    """A file name from a prim path that cannot escape its folder: only [A-Za-z0-9_] from the path,
    plus a short hash of the path so /A_B and /A/B do not collide. `seed` None names the intact payload."""
    stem = re.sub(r"[^A-Za-z0-9_]+", "_", prim_path).strip("_")[:80] or "root"
    digest = hashlib.sha256(prim_path.encode()).hexdigest()[:8]
    return f"{stem}_{digest}.{INTACT if seed is None else variant_name(seed)}.usdc"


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
    dust: dict | None = None  # {"mergedGroups", "droppedBonds"}: recorded so a cached run reports them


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


def _new_payload_stage(path: Path, info: StageInfo, record: dict) -> Usd.Stage:
    stage = Usd.Stage.CreateInMemory(path.name)
    stage.GetRootLayer().customLayerData = {"usdfrac": record}
    UsdGeom.SetStageMetersPerUnit(stage, info.meters_per_unit)
    UsdGeom.SetStageUpAxis(stage, info.up_axis)
    UsdPhysics.SetStageKilogramsPerUnit(stage, info.kilograms_per_unit)
    return stage


def write_payload(collection: GeometryCollection, fracture: Fracture, path: Path, *, params: FractureParams,
                  info: StageInfo, payload: PayloadInfo) -> None:
    record = {"contentHash": payload.content_hash, "groups": len(collection.groups), "pieces": len(fracture.pieces)}
    if payload.dust is not None:
        record["dust"] = dict(payload.dust)
    stage = _new_payload_stage(path, info, record)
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
        _write_rigid_body(group_prim, group.mass)
        if group.mesh is not None:
            _write_mesh(stage, group_prim.GetPath().AppendChild("Fragment"), group.mesh, params, level=1,
                        materials=(exterior, interior))
        else:
            pieces_path = group_prim.GetPath().AppendChild("Pieces")
            UsdGeom.Scope.Define(stage, pieces_path)
            for i in group.pieces:
                _write_mesh(stage, pieces_path.AppendChild(f"Piece_{i:04d}"), fracture.pieces[i], params, level=2,
                            materials=(exterior, interior))
        _write_colliders(stage, group_prim.GetPath().AppendChild(COLLISION), group.colliders,
                         params.collision_approximation)
    _write_joints(stage, root.GetPath().AppendChild(BONDS), collection.joints, collection.group_bonds)
    atomic_export(stage.GetRootLayer(), path)


def write_intact_payload(body: IntactBody, path: Path, *, params: FractureParams, info: StageInfo,
                         content_hash: str, pieces: int) -> None:
    """The intact variant's physics: a root prim (composed onto the tagged prim) that is one rigid body with
    the whole solid's mass, and under Fracture/Collision a hull per fine piece (as the seed payloads have)."""
    stage = _new_payload_stage(path, info, {"contentHash": content_hash, "groups": 1, "pieces": pieces})
    root = UsdGeom.Xform.Define(stage, f"/{INTACT_ROOT}").GetPrim()
    stage.SetDefaultPrim(root)
    _write_rigid_body(root, body.mass)
    fracture_path = root.GetPath().AppendChild(FRACTURE_PRIM)
    _set(UsdGeom.Xform.Define(stage, fracture_path).GetPrim(), "usdfrac:level", Sdf.ValueTypeNames.Int, 0)
    _write_colliders(stage, fracture_path.AppendChild(COLLISION), body.colliders, params.collision_approximation)
    atomic_export(stage.GetRootLayer(), path)


def _write_rigid_body(prim: Usd.Prim, mass: MassProperties) -> None:
    UsdPhysics.RigidBodyAPI.Apply(prim)
    api = UsdPhysics.MassAPI.Apply(prim)
    api.CreateMassAttr(mass.mass)
    api.CreateCenterOfMassAttr(Gf.Vec3f(*mass.center_of_mass))
    api.CreateDiagonalInertiaAttr(Gf.Vec3f(*mass.diagonal_inertia))
    api.CreatePrincipalAxesAttr(Gf.Quatf(*mass.principal_axes))


def _write_colliders(stage: Usd.Stage, path: Sdf.Path, hulls: Sequence[Hull], approximation: str) -> None:
    """A compound collider: one guide-purpose convex Mesh per hull (so renderers skip them), each a collider
    of the nearest rigid-body ancestor."""
    UsdGeom.Scope.Define(stage, path)
    for k, hull in enumerate(hulls):
        mesh = UsdGeom.Mesh.Define(stage, path.AppendChild(f"Hull_{k:04d}"))
        points = hull.positions.astype(np.float32)
        mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(points))
        mesh.CreateExtentAttr(Vt.Vec3fArray.FromNumpy(np.stack([points.min(axis=0), points.max(axis=0)])))
        mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(hull.triangles), 3, dtype=np.int32)))
        mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(hull.triangles.astype(np.int32).ravel()))
        mesh.CreateOrientationAttr(UsdGeom.Tokens.rightHanded)
        mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
        mesh.CreatePurposeAttr(UsdGeom.Tokens.guide)
        prim = mesh.GetPrim()
        _set(prim, "usdfrac:piece", Sdf.ValueTypeNames.Int, hull.piece)
        UsdPhysics.CollisionAPI.Apply(prim)
        UsdPhysics.MeshCollisionAPI.Apply(prim).CreateApproximationAttr(approximation)


def _write_joints(stage: Usd.Stage, path: Sdf.Path, joints: Joints, group_bonds: Contacts) -> None:
    """One breakable fixed joint per bond, at the bond's centroid. The Group bodies have the identity
    transform relative to /Fracture, so the centroid is the joint frame's position in both bodies' frames.
    Bond graphs have cycles: the joints are loose (maximal-coordinate) constraints, never an articulation."""
    UsdGeom.Scope.Define(stage, path)
    fracture_path = path.GetParentPath()
    bonds = joints.bonds
    row = {tuple(pair): k for k, pair in enumerate(group_bonds.pairs.tolist())}
    for k, (a, b) in enumerate(bonds.pairs.tolist()):
        joint = UsdPhysics.FixedJoint.Define(stage, path.AppendChild(f"Bond_{k:03d}"))
        joint.CreateBody0Rel().SetTargets([fracture_path.AppendChild(group_name(a))])
        joint.CreateBody1Rel().SetTargets([fracture_path.AppendChild(group_name(b))])
        centroid = Gf.Vec3f(*bonds.centroid[k])
        joint.CreateLocalPos0Attr(centroid)
        joint.CreateLocalPos1Attr(centroid)
        joint.CreateLocalRot0Attr(Gf.Quatf(1, 0, 0, 0))
        joint.CreateLocalRot1Attr(Gf.Quatf(1, 0, 0, 0))
        joint.CreateBreakForceAttr(float(joints.break_force[k]))
        joint.CreateBreakTorqueAttr(float(joints.break_torque[k]))
        joint.CreateExcludeFromArticulationAttr(True)
        prim = joint.GetPrim()
        _set(prim, "usdfrac:area", Sdf.ValueTypeNames.Float, float(bonds.area[k]))
        _set(prim, "usdfrac:bond", Sdf.ValueTypeNames.Int, row[(a, b)])  # row in usdfrac:bonds:*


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
    payloads: Sequence[tuple[int, Path]]  # (seed, payload file)
    hidden: Sequence[str]  # source mesh paths hidden in the seed variants
    exterior_material: str | None  # the material bound to the source meshes
    interior_material: str | None
    intact: Path | None = None  # the intact payload (rigid body and colliders of the whole object)


PHYSICS_SCENE = "/PhysicsScene"
GRAVITY = 9.81  # m/s^2


def write_output_layer(input_layer: Sdf.Layer, output: Path, prims: Sequence[PrimOutput], *,
                       info: StageInfo, physics_scene: bool = False) -> None:
    """A layer that sublayers the input and adds the fracture variant set to each tagged prim.

    `physics_scene` adds /PhysicsScene with Earth gravity in stage units, for previews and tests; an asset
    normally leaves the scene (gravity, solver settings) to the level that loads it."""
    layer = Sdf.Layer.CreateAnonymous(output.name)
    layer.subLayerPaths.append(_relative(input_layer.realPath or input_layer.identifier, output.parent))
    if input_layer.defaultPrim:
        layer.defaultPrim = input_layer.defaultPrim
    layer.pseudoRoot.SetInfo("metersPerUnit", info.meters_per_unit)
    layer.pseudoRoot.SetInfo("upAxis", info.up_axis)
    layer.pseudoRoot.SetInfo("kilogramsPerUnit", info.kilograms_per_unit)
    if physics_scene:
        _write_physics_scene(layer, info)
    for item in sorted(prims, key=lambda p: p.prim):
        prim_path = Sdf.Path(item.prim)
        spec = Sdf.CreatePrimInLayer(layer, prim_path)
        spec.variantSetNameList.prependedItems.append(VARIANT_SET)
        spec.variantSelections[VARIANT_SET] = INTACT
        intact = Sdf.CreatePrimInLayer(layer, prim_path.AppendVariantSelection(VARIANT_SET, INTACT))
        if item.intact is not None:  # the tagged prim becomes a rigid body in this variant only
            intact.payloadList.prependedItems.append(Sdf.Payload(_relative(str(item.intact), output.parent)))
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


def _write_physics_scene(layer: Sdf.Layer, info: StageInfo) -> None:
    """/PhysicsScene: gravity 9.81 m/s^2 in stage units, pointing down the up axis (Sdf: this layer only)."""
    spec = Sdf.CreatePrimInLayer(layer, PHYSICS_SCENE)
    spec.specifier = Sdf.SpecifierDef
    spec.typeName = "PhysicsScene"
    down = Gf.Vec3f(0, 0, 0)
    down[{"X": 0, "Y": 1, "Z": 2}[info.up_axis]] = -1
    Sdf.AttributeSpec(spec, "physics:gravityDirection", Sdf.ValueTypeNames.Vector3f).default = down
    Sdf.AttributeSpec(spec, "physics:gravityMagnitude", Sdf.ValueTypeNames.Float).default = \
        GRAVITY / info.meters_per_unit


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
