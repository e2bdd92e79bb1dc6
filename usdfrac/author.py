"""Author: geometry collections -> USD, written atomically.

Per tagged prim and seed, one binary payload layer holds the geometry collection; a new output
layer sublayers the input and adds a `fracture` variant set on the tagged prim: `intact` (the
source meshes as authored) and `seed_<n>` (a `Fracture` child with the payload, the source meshes
hidden). Inputs are never modified; every file goes to a temporary name and is renamed into place.
Authoring order is fixed, so the same collections give byte-identical files.
"""
from __future__ import annotations

import errno
import hashlib
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, UsdPhysics, UsdShade, Vt

from . import files
from .report import sha256_file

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


PAYLOAD_HASH_CHARS = 32  # 128 bits of the prim path's sha256: no two prims of any scene share a payload name
# Our payload names (payload_file_name; an `intact` payload has the same form): the only files in a payload
# folder a run ever removes.
PAYLOAD_NAME = re.compile(r"^[A-Za-z0-9_]+_[0-9a-f]{8,32}\.[A-Za-z0-9_]+\.usdc$")


def payload_file_name(prim_path: str, seed: int) -> str:
    """A file name from a prim path that cannot escape its folder: up to 64 of [A-Za-z0-9_] from the path
    (for people), plus 128 bits of the path's hash (for uniqueness: /A_B and /A/B, or two long paths that
    agree in their first 64 characters, never share a name)."""
    stem = re.sub(r"[^A-Za-z0-9_]+", "_", prim_path).strip("_")[:64] or "root"
    digest = hashlib.sha256(prim_path.encode()).hexdigest()[:PAYLOAD_HASH_CHARS]
    return f"{stem}_{digest}.{variant_name(seed)}.usdc"


def atomic_export(layer: Sdf.Layer, path: Path) -> None:
    """Export to a temporary file in the same folder, then rename: readers never see half a file.
    Any failure to write (USD's Tf.ErrorException for a full disk included) is raised as an OSError."""
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = files.temporary_path(path)
    try:
        _export(layer, temporary, path)
        os.replace(temporary, path)
    finally:
        temporary.unlink(missing_ok=True)


def _export(layer: Sdf.Layer, temporary: Path, path: Path, *, text: bool | None = None) -> None:
    """layer.Export to `temporary` (which stands for `path`), failures raised as OSError naming `path`.
    `text` picks usda or usdc for a .usd file (USD writes .usd as binary unless told)."""
    args = {"format": "usda" if text else "usdc"} if text is not None and path.suffix == ".usd" else {}
    try:
        written = layer.Export(str(temporary), args=args)
    except Exception as error:  # Tf.ErrorException: USD's own error type for failed writes
        raise files.write_error(path, error) from error
    if not written:
        raise OSError(errno.EIO, "USD could not write it", str(path))


def is_text_layer(path: Path) -> bool:
    """Whether a layer file is text (usda): its first bytes are the `#usda` header."""
    with open(path, "rb") as handle:
        return handle.read(5) == b"#usda"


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
    if not path.is_file():
        return {}
    try:
        layer = Sdf.Layer.OpenAsAnonymous(str(path))
        record = (layer.customLayerData or {}).get("usdfrac", {}) if layer else {}
    except Exception:  # Tf errors from a corrupt file
        return {}
    return dict(record) if isinstance(record, dict) else {}


def verified_record(path: Path, sha256: str | None) -> dict | None:
    """The cache record of an existing payload when the file can be trusted: its bytes have the `sha256`
    that the output layer recorded when it last referenced it, and its record is ours and well formed
    ({"contentHash": str, "pieces": int >= 1, "groups": int >= 1}). None otherwise, never an exception:
    a damaged, replaced or unknown payload is a cache miss and is rebuilt."""
    if not sha256:
        return None
    try:
        if sha256_file(path) != sha256:
            return None
    except OSError:
        return None
    record = read_payload_record(path)
    ok = (isinstance(record.get("contentHash"), str)
          and all(type(record.get(key)) is int and record[key] >= 1 for key in ("pieces", "groups")))
    return record if ok else None


def recorded_payloads(output: Path) -> dict[str, str]:
    """{real path of a payload: sha256} as the output layer at `output` recorded them when it was written;
    {} if it is absent, unreadable or records none."""
    if not output.is_file():
        return {}
    try:
        layer = Sdf.Layer.OpenAsAnonymous(str(output))
        recorded = ((layer.customLayerData or {}).get("usdfrac") or {}).get("payloadSha256") or {}
    except Exception:  # Tf errors, or a customLayerData that is not ours
        return {}
    if not isinstance(recorded, dict):
        return {}
    return {str(files.real(output.parent / asset)): digest for asset, digest in recorded.items()
            if isinstance(asset, str) and isinstance(digest, str)}


def referenced_files(output: Path) -> set[Path]:
    """Real paths of the files the layer at `output` references or payloads (its sublayers excluded);
    empty if it is absent or unreadable."""
    if not output.is_file():
        return set()
    try:
        layer = Sdf.Layer.OpenAsAnonymous(str(output))
        return _referenced(layer, output.parent)
    except Exception:  # Tf errors from a corrupt file
        return set()


def _referenced(layer: Sdf.Layer, folder: Path) -> set[Path]:
    sublayers = set(layer.subLayerPaths)
    return {files.real(folder / asset) for asset in layer.GetCompositionAssetDependencies()
            if asset and asset not in sublayers}  # "" is an internal reference (a material)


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
    # The sha256 of every payload as written: the cache reuses a payload only if its bytes still match.
    hashes = {asset: sha256_file(output.parent / asset) for asset in sorted(layer.GetCompositionAssetDependencies())
              if asset and asset not in layer.subLayerPaths}  # "" is an internal reference (a material)
    layer.customLayerData = {**layer.customLayerData, "usdfrac": {"payloadSha256": hashes}}
    atomic_export(layer, output)


def _relative(target: str, folder: Path) -> str:
    """An asset path relative to `folder`, './'-prefixed (USD resolves it against the layer)."""
    relative = os.path.relpath(os.path.abspath(target), os.path.abspath(folder))
    return relative if relative.startswith("..") else f"./{relative}"


def tag(scene: str, prim_path: str, *, cell_count: int | None = None, group_count: int | None = None,
        seeds: Sequence[int] | None = None, clustering: str | None = None, density: float | None = None,
        output: str | None = None, lock_timeout: float = files.LOCK_TIMEOUT) -> str:
    """Apply UsdFracFractureAPI to `prim_path` and author the given parameters.

    Edits `scene`'s root layer in place, or with `output` writes a new layer that sublayers it. Returns the
    path written. In place, the file stays what it was: a symlink's target is written (the link stays), its
    mode bits, hardlinks and text or binary format are kept (see files.replace_keeping_file), and an advisory
    lock serialises concurrent edits, so none is lost. USD does not keep `#` comments when it rewrites a
    layer: `-o` leaves the scene's bytes alone. Values are range-checked here only as far as USD can store
    them; the rest is checked when the scene is processed. Raises InputError for a usage error and OSError
    when the file cannot be written.
    """
    from .report import InputError

    _check_storable(cell_count=cell_count, group_count=group_count, seeds=seeds, density=density)
    if output:
        target = Path(output)
        files.check_writable_format(target, "output")
        stage = _open_for_tag(scene, prim_path)
        files.check_writes({"output": target}, _stage_layer_files(stage))
        root = stage.GetRootLayer()
        layer = Sdf.Layer.CreateAnonymous(target.name)
        layer.subLayerPaths.append(_relative(root.realPath, target.parent))
        for key in ("defaultPrim", "metersPerUnit", "upAxis"):
            if root.pseudoRoot.HasInfo(key):
                layer.pseudoRoot.SetInfo(key, root.pseudoRoot.GetInfo(key))
        _author_tag(layer, prim_path, cell_count, group_count, seeds, clustering, density)
        atomic_export(layer, target)  # a new layer, made from nothing it reads: no lock needed
        return str(target)
    target = files.real(scene)  # a symlink: edit the file it points to and keep the link
    if target.suffix.lower() not in files.WRITABLE_FORMATS:
        raise InputError(f"{scene}: USD cannot rewrite a {target.suffix} file in place; use -o to write the tag "
                         "to a new layer that sublayers it")
    files.check_regular_file(target)
    with files.locked(target, timeout=lock_timeout, what="scene"):
        files.sweep_temporaries(target.parent, targets=[target], locked=True)
        stage = _open_for_tag(scene, prim_path)  # read under the lock: a concurrent tag's edit is kept
        layer = stage.GetRootLayer()
        _author_tag(layer, prim_path, cell_count, group_count, seeds, clustering, density)
        temporary = files.temporary_path(target)
        try:
            _export(layer, temporary, target, text=is_text_layer(target))
            files.replace_keeping_file(target, temporary)
        finally:
            temporary.unlink(missing_ok=True)
    return str(target)


INT32 = (-2**31, 2**31 - 1)


def _check_storable(*, cell_count, group_count, seeds, density) -> None:
    from .report import InputError

    for name, value in (("--cells", cell_count), ("--groups", group_count), *(("--seeds", s) for s in seeds or ())):
        if value is not None and not INT32[0] <= value <= INT32[1]:
            raise InputError(f"{name} {value} does not fit a 32-bit integer, which USD stores")
    if density is not None and not (np.isfinite(density) and abs(density) < float(np.finfo(np.float32).max)):
        raise InputError(f"--density {density} does not fit a 32-bit float, which USD stores")


def _open_for_tag(scene: str, prim_path: str) -> Usd.Stage:
    from .discover import open_stage
    from .report import InputError

    cached = Sdf.Layer.Find(str(scene))
    if cached:  # opened before in this process: read what is on disk now
        cached.Reload()
    stage = open_stage(scene)
    if not Sdf.Path.IsValidPathString(prim_path) or not stage.GetPrimAtPath(prim_path):
        raise InputError(f"{scene} has no prim at {prim_path}")
    return stage


def _stage_layer_files(stage: Usd.Stage) -> list[str]:
    from .discover import layer_files

    return layer_files(stage)


def _author_tag(layer: Sdf.Layer, prim_path: str, cell_count, group_count, seeds, clustering, density) -> None:
    from .schema import SCHEMA_NAME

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
