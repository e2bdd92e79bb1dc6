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


def snapshot_text(layer: Sdf.Layer, folder: Path) -> str:
    """`layer` as it is in memory (unsaved edits included), as usda text to be saved in `folder`:
    relative asset paths (sublayers, references, textures) re-anchored so they still find their files."""
    from pxr import UsdUtils

    copy = Sdf.Layer.CreateAnonymous(".usda")
    copy.TransferContent(layer)
    if not layer.anonymous:
        source = Path(layer.realPath).parent

        def anchored(asset: str) -> str:
            if not asset or os.path.isabs(asset) or ":" in asset:  # absolute, or a URI/resolver path
                return asset
            return _relative(str(source / asset), folder)

        UsdUtils.ModifyAssetPaths(copy, anchored)
    return copy.ExportToString()


def write_snapshot(text: str, path: Path) -> Sdf.Layer:
    """Save a snapshot atomically and return it as a layer, freshly read from the file."""
    atomic_write_text(text, path)
    layer = Sdf.Layer.FindOrOpen(str(path))
    layer.Reload(force=True)  # a layer of that name loaded earlier in this process is replaced
    return layer


def atomic_write_text(text: str, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(f".{path.stem}.{os.getpid()}.tmp{path.suffix}")
    try:
        temporary.write_text(text)
        os.replace(temporary, path)
    finally:
        temporary.unlink(missing_ok=True)


@dataclass(frozen=True)
class PayloadInfo:
    """What a payload layer records about how it was made (read back for caching)."""

    content_hash: str  # hash of the inputs that determine this file
    seed: int
    clustering: str
    model_checksum: str  # "" unless clustering = neural


def read_payload_record(path: Path) -> dict:
    """What an existing payload layer records ({"contentHash", "pieces", "groups"}), or {} if it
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
                                         "pieces": len(fracture.pieces)}}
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


# keyword of tag() -> (schema attribute, value type, conversion); values are checked by discover.read_params
TAG_ATTRIBUTES = {
    "cell_count": ("usdfrac:cellCount", "Int", int),
    "group_count": ("usdfrac:groupCount", "Int", int),
    "seeds": ("usdfrac:seeds", "IntArray", lambda seeds: Vt.IntArray([int(seed) for seed in seeds])),
    "clustering": ("usdfrac:clustering", "Token", str),
    "site_distribution": ("usdfrac:siteDistribution", "Token", str),
    "density": ("usdfrac:density", "Float", float),
    "strength": ("usdfrac:strength", "Float", float),
    "min_fragment_size": ("usdfrac:minFragmentSize", "Double", float),
    "levels": ("usdfrac:levels", "Int", int),
    "collision_approximation": ("usdfrac:collisionApproximation", "Token", str),
    "repair": ("usdfrac:repair", "Token", str),
    "subdivision": ("usdfrac:subdivision", "Token", str),
}


def tag(scene: str, prim_paths: str | Sequence[str], *, output: str | None = None,
        interior_material: str | None = None, **values) -> str:
    """Apply UsdFracFractureAPI to every prim of `prim_paths` (paths, or globs such as
    "/World/Props/*" or "/World/**/Vase_?": `*` within one name, `**` across names) and author the
    given parameters (keywords of TAG_ATTRIBUTES, e.g. cell_count=128, and interior_material, a
    Material's path).

    Edits `scene`'s root layer in place (atomically), or with `output` a layer that sublayers it: a
    new one, or the existing `output`, whose earlier tags are kept. Values are checked before
    anything is written, as `process` would check them: InputError lists every problem. Returns
    the path written.
    """
    from .discover import open_stage
    from .report import InputError

    unknown = sorted(set(values) - set(TAG_ATTRIBUTES))
    if unknown:
        raise InputError(f"unknown tag parameters {unknown}; choose from {sorted(TAG_ATTRIBUTES)}")
    edits = {}
    for keyword, value in values.items():
        if value is not None:
            name, type_name, convert = TAG_ATTRIBUTES[keyword]
            try:
                edits[name] = (getattr(Sdf.ValueTypeNames, type_name), convert(value))
            except (TypeError, ValueError) as error:
                raise InputError(f"{keyword} = {value!r}: {error}") from None
    stage = open_stage(scene)
    root = stage.GetRootLayer()
    target = Path(output) if output else Path(root.realPath)
    if output and target.exists():
        layer, stage = _existing_tag_layer(target, root)
    elif output:
        layer = Sdf.Layer.CreateAnonymous(target.name)
        layer.subLayerPaths.append(_relative(root.realPath, target.parent))
        for key in ("defaultPrim", "metersPerUnit", "upAxis"):
            if root.pseudoRoot.HasInfo(key):
                layer.pseudoRoot.SetInfo(key, root.pseudoRoot.GetInfo(key))
    else:
        layer = root
    paths = _matching_prims(stage, [prim_paths] if isinstance(prim_paths, str) else list(prim_paths), scene)
    # Checked on the composed stage with the edits in its session layer, before the layer is touched.
    for path in paths:
        _author_tag(stage.GetSessionLayer(), path, edits, interior_material)
    problems = _tag_problems(stage, paths)
    stage.GetSessionLayer().Clear()
    if problems:
        raise InputError("; ".join(problems))
    for path in paths:
        _author_tag(layer, path, edits, interior_material)
    atomic_export(layer, target)
    return str(target)


def _existing_tag_layer(target: Path, root: Sdf.Layer) -> tuple[Sdf.Layer, Usd.Stage]:
    """An existing -o layer to add tags to: it must sublayer the scene."""
    from .discover import open_stage
    from .report import InputError

    stage = open_stage(str(target))
    layer = stage.GetRootLayer()
    sublayers = [Sdf.ComputeAssetPathRelativeToLayer(layer, path) for path in layer.subLayerPaths]
    if not any(os.path.realpath(path) == os.path.realpath(root.realPath) for path in sublayers):
        raise InputError(f"{target} exists and does not sublayer {root.realPath}: choose another -o, or tag "
                         f"{target} itself")
    return layer, stage


def _matching_prims(stage: Usd.Stage, patterns: list[str], scene: str) -> list[str]:
    """Prim paths for paths and globs; InputError for a path that is not there or a glob that matches none."""
    from .report import InputError

    all_paths = None
    found, missing = [], []
    for pattern in patterns:
        if any(char in pattern for char in "*?["):
            all_paths = all_paths or [str(prim.GetPath()) for prim in stage.Traverse()]
            expression = re.compile(_glob_regex(pattern))
            matched = [path for path in all_paths if expression.fullmatch(path)]
            found += matched
            missing += [] if matched else [pattern]
        elif Sdf.Path.IsValidPathString(pattern) and stage.GetPrimAtPath(pattern):
            found.append(str(Sdf.Path(pattern)))
        else:
            missing.append(pattern)
    if missing:
        raise InputError(f"{scene} has no prim at {', '.join(missing)}")
    return list(dict.fromkeys(found))


def _glob_regex(pattern: str) -> str:
    parts = re.split(r"(\*\*|\*|\?)", pattern)
    wildcards = {"**": ".*", "*": "[^/]*", "?": "[^/]"}
    return "".join(wildcards.get(part, re.escape(part)) for part in parts)


def _author_tag(layer: Sdf.Layer, prim_path: str, edits: dict, interior_material: str | None) -> None:
    """The tag as opinions in exactly this layer (Sdf rather than Usd: registered schema or not)."""
    from .schema import INTERIOR_MATERIAL_REL, SCHEMA_NAME

    spec = layer.GetPrimAtPath(prim_path) or Sdf.CreatePrimInLayer(layer, prim_path)
    schemas = spec.GetInfo("apiSchemas")
    if SCHEMA_NAME not in schemas.ApplyOperations([]):
        schemas.prependedItems = list(schemas.prependedItems) + [SCHEMA_NAME]
        spec.SetInfo("apiSchemas", schemas)
    for name, (type_name, value) in edits.items():
        attribute = spec.attributes.get(name) or Sdf.AttributeSpec(spec, name, type_name)
        attribute.default = value
    if interior_material:
        relationship = spec.relationships.get(INTERIOR_MATERIAL_REL) or Sdf.RelationshipSpec(
            spec, INTERIOR_MATERIAL_REL, custom=False)
        relationship.targetPathList.explicitItems = [Sdf.Path(interior_material)]


def _tag_problems(stage: Usd.Stage, paths: list[str]) -> list[str]:
    """What `process` would refuse about each tagged prim: where the tag sits, and its values."""
    from .discover import read_params, untaggable
    from .report import PrimError

    problems = []
    for path in paths:
        prim = stage.GetPrimAtPath(path)
        problem = untaggable(prim)
        if problem:
            problems.append(f"{path} {problem[1]}")
            continue
        try:
            read_params(prim)
        except PrimError as error:
            problems.append(error.issue.message)
    return problems
