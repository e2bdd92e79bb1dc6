"""Author: geometry collections -> USD, written atomically.

Per tagged prim and seed, one binary payload layer holds the geometry collection; a new output
layer sublayers the input and adds a `fracture` variant set on the tagged prim: `intact` (the
source meshes as authored) and `seed_<n>` (a `Fracture` child with the payload, the source geometry
deactivated, so importers without variant support do not show it). Inputs are never modified; every
file goes to a temporary name and is renamed into place. Authoring order is fixed, so the same
collections give byte-identical files.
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
    from .collection import GeometryCollection, Hull, IntactBody, Joints, MassProperties
    from .discover import FractureParams, HeldBody, StageInfo
    from .fracture import Contacts, Fracture, Piece

# What a seed variant sets on a tagged prim that the source makes a rigid body, so that only its fragments simulate:
# disabled is UsdPhysics' own word for it (NVIDIA Newton 1.9 skips the body), and where an engine loads disabled
# bodies anyway (Newton 1.8 did), kinematic keeps the empty body still instead of falling forever.
STILL_BODY = {"physics:rigidBodyEnabled": False, "physics:kinematicEnabled": True}
# A source body that joints name (a robot's link) stays the body in a seed variant: the fragment where the joints
# hold it gives it these, in place of the whole link's, and joins it (see _hold_by_joints).
HELD_BODY_MASS = ("physics:mass", "physics:centerOfMass", "physics:diagonalInertia", "physics:principalAxes")
LINK_FRAGMENTS, JOINT_NEIGHBOURS = "LinkFragments", "JointNeighbours"  # that link's collision groups, filtered

# MuJoCo's own USD schema (mjcPhysics), which NVIDIA Newton's importer reads for its SolverMuJoCo: MuJoCo's welds and
# contacts are soft, mass-normalised springs (solref: time constant, damping ratio; 0.02 s by default), so a bond
# holding a heavy group on a light one sags by about the load's acceleration on the light one times the time
# constant squared (the sample table's top on a leg cut in two: 0.3 m, and it flies apart). The shortest time
# constant asks for the stiffest the solver's step allows (MuJoCo raises it to two steps). MjcEqualityWeldAPI also
# makes Newton import each bond as a loop joint with its weld, where it refuses the bodies of bare fixed joints.
MJC_WELD_API = "MjcEqualityWeldAPI"
MJC_COLLISION_API = "MjcCollisionAPI"
MJC_SOLREF = (0.001, 1.0)
# A weld's impedance (solimp: dmin, dmax, width, midpoint, power; MuJoCo's default 0.9, 0.95): nearer 1 it gives less
# under load (the sample props' worst rest 0.87 -> 0.20 mm at 1,200 Hz, 24 -> 1.4 mm at 240 Hz; Newton's cartpole
# rail, 8 m held at its middle, 372 -> 6.5 mm).
MJC_WELD_SOLIMP = (0.99, 0.999, 0.001, 0.5, 2.0)
# A contact takes the solref (and friction) of its geom of higher priority, and mixes them where the priorities are
# equal: a fragment's contacts with the rest of the scene keep its own, as stiff as its bonds (a light foot carrying
# the body through a bond sank into the default contact). MuJoCo 4.1 dropped per-geom solmix, which did this before.
MJC_PRIORITY = 1
VARIANT_SET = "fracture"
INTACT = "intact"
FRACTURE_PRIM = "Fracture"
# Materials inside each payload that fragments bind to (a payload cannot target prims outside
# itself). Each is a real UsdPreviewSurface, so fragments render in any DCC on their own; the output
# layer, which sees the source scene through its sublayer, references the source's material and
# usdfrac:interiorMaterial onto them (stronger opinions) and tints Interior from the exterior colour.
LOOKS, EXTERIOR, INTERIOR = "Looks", "Exterior", "Interior"
SURFACE = "DefaultSurface"  # the payload's shader in each material: a name source materials rarely use
NEUTRAL_COLOR = (0.5, 0.5, 0.5)  # exterior diffuse colour when the source's cannot be read
NEUTRAL_ROUGHNESS = 0.5
CREASE_ANGLE = 45.0  # degrees: a source without normals is shaded smooth across flatter edges than this


COLLISION, BONDS = "Collision", "Bonds"
# The intact payload's root: composed onto the tagged prim itself (in the intact variant only), it makes
# that prim the rigid body and adds its colliders under Fracture/Collision.
INTACT_ROOT = "Intact"


def variant_name(seed: int) -> str:
    return f"seed_{seed}"


PAYLOAD_HASH_CHARS = 32  # 128 bits of the prim path's sha256: no two prims of any scene share a payload name
# Our payload names (payload_file_name; an `intact` payload has the same form): the only files in a payload
# folder a run ever removes.
PAYLOAD_NAME = re.compile(r"^[A-Za-z0-9_]+_[0-9a-f]{8,32}\.[A-Za-z0-9_]+\.usdc$")


def payload_file_name(prim_path: str, seed: int | None) -> str:
    """A file name from a prim path that cannot escape its folder: up to 64 of [A-Za-z0-9_] from the path
    (for people), plus 128 bits of the path's hash (for uniqueness: /A_B and /A/B, or two long paths that
    agree in their first 64 characters, never share a name). `seed` None names the intact payload."""
    stem = re.sub(r"[^A-Za-z0-9_]+", "_", prim_path).strip("_")[:64] or "root"
    digest = hashlib.sha256(prim_path.encode()).hexdigest()[:PAYLOAD_HASH_CHARS]
    return f"{stem}_{digest}.{INTACT if seed is None else variant_name(seed)}.usdc"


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
    path.parent.mkdir(parents=True, exist_ok=True)
    files.write_atomically(path, text.encode())
    layer = Sdf.Layer.FindOrOpen(str(path))
    layer.Reload(force=True)  # a layer of that name loaded earlier in this process is replaced
    return layer


@dataclass(frozen=True)
class PayloadInfo:
    """What a payload layer records about how it was made (read back for caching)."""

    content_hash: str  # hash of the inputs that determine this file
    seed: int
    clustering: str
    model_checksum: str  # "" unless clustering = neural
    dust: dict | None = None  # {"mergedGroups", "droppedBonds", "foldedBonds"}: so a cached run reports them
    prop: str = "Prop"  # the tagged prim's name: fragment meshes are named after it (see fragment_name)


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
    materials = _define_materials(stage, root.GetPath().AppendChild(LOOKS))
    _write_bonds(root, "usdfrac:bonds", collection.group_bonds)
    _write_bonds(root, "usdfrac:pieceBonds", fracture.contacts)
    for g, group in enumerate(collection.groups):
        group_prim = UsdGeom.Xform.Define(stage, root.GetPath().AppendChild(group_name(g))).GetPrim()
        _set(group_prim, "usdfrac:level", Sdf.ValueTypeNames.Int, 1)
        _set(group_prim, "usdfrac:pieces", Sdf.ValueTypeNames.IntArray, Vt.IntArray(group.pieces.tolist()))
        _write_rigid_body(group_prim, group.mass)
        if group.mesh is not None:
            _write_mesh(stage, group_prim.GetPath().AppendChild(fragment_name(payload.prop, g)), group.mesh,
                        level=1, materials=materials)
        else:
            pieces_path = group_prim.GetPath().AppendChild("Pieces")
            UsdGeom.Scope.Define(stage, pieces_path)
            for i in group.pieces:
                _write_mesh(stage, pieces_path.AppendChild(piece_name(payload.prop, i)), fracture.pieces[i],
                            level=2, materials=materials)
        _write_colliders(stage, group_prim.GetPath().AppendChild(COLLISION), group.colliders,
                         params.collision_approximation)
    _write_joints(stage, root.GetPath().AppendChild(BONDS), collection.joints)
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


def _triangle_mesh(stage: Usd.Stage, path: Sdf.Path, positions: np.ndarray, triangles: np.ndarray) -> UsdGeom.Mesh:
    """A polygonal (subdivisionScheme none), right-handed triangle Mesh with its extent."""
    mesh = UsdGeom.Mesh.Define(stage, path)
    points = positions.astype(np.float32)
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(points))
    mesh.CreateExtentAttr(Vt.Vec3fArray.FromNumpy(np.stack([points.min(axis=0), points.max(axis=0)])))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(triangles), 3, dtype=np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(triangles.astype(np.int32).ravel()))
    mesh.CreateOrientationAttr(UsdGeom.Tokens.rightHanded)
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)  # fragments and hulls are polygonal
    return mesh


def _write_colliders(stage: Usd.Stage, path: Sdf.Path, hulls: Sequence[Hull], approximation: str) -> None:
    """A compound collider: one guide-purpose convex Mesh per hull (so renderers skip them), each a collider
    of the nearest rigid-body ancestor."""
    UsdGeom.Scope.Define(stage, path)
    for k, hull in enumerate(hulls):
        mesh = _triangle_mesh(stage, path.AppendChild(f"Hull_{k:04d}"), hull.positions, hull.triangles)
        mesh.CreatePurposeAttr(UsdGeom.Tokens.guide)
        corners = hull.positions[hull.triangles]  # flat normals: validators ask every polygonal mesh for them
        face = _unit(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]))
        _indexed_primvar(mesh, UsdGeom.Tokens.normals, Sdf.ValueTypeNames.Normal3fArray, np.repeat(face, 3, axis=0))
        prim = mesh.GetPrim()
        _set(prim, "usdfrac:piece", Sdf.ValueTypeNames.Int, hull.piece)
        UsdPhysics.CollisionAPI.Apply(prim)
        UsdPhysics.MeshCollisionAPI.Apply(prim).CreateApproximationAttr(approximation)
        _mujoco_softness(prim, MJC_COLLISION_API)
        _set_uniform(prim, "mjc:priority", Sdf.ValueTypeNames.Int, MJC_PRIORITY)


def _write_joints(stage: Usd.Stage, path: Sdf.Path, joints: Joints) -> None:
    """One breakable fixed joint per bond of the joint tree (collection.joint_tree), at that bond's centroid, with
    the area and limits of the whole cut it holds. The Group bodies have the identity transform relative to
    /Fracture, so the centroid is the joint frame's position in both bodies' frames. The joints are loose
    (maximal-coordinate) constraints, not an articulation: the bond arrays beside them keep the whole contact
    graph, cycles and all, for engines with bonds of their own."""
    UsdGeom.Scope.Define(stage, path)
    fracture_path = path.GetParentPath()
    bonds = joints.bonds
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
        _mujoco_softness(prim, MJC_WELD_API)
        _set_uniform(prim, "mjc:solimp", Sdf.ValueTypeNames.DoubleArray, Vt.DoubleArray(MJC_WELD_SOLIMP))
        _set(prim, "usdfrac:area", Sdf.ValueTypeNames.Float, float(bonds.area[k]))
        _set(prim, "usdfrac:bond", Sdf.ValueTypeNames.Int, int(joints.rows[k]))  # row in usdfrac:bonds:*
        _set(prim, "usdfrac:cutBonds", Sdf.ValueTypeNames.IntArray, Vt.IntArray(joints.cuts[k].tolist()))


def group_name(index: int) -> str:
    return f"Group_{index:03d}"


def fragment_name(prop: str, group: int) -> str:
    """The render mesh of a group, named so that it stays recognisable once a DCC flattens the
    hierarchy into objects: `Vase_Group_003`."""
    return f"{prop}_{group_name(group)}"


def piece_name(prop: str, piece: int) -> str:
    """A fine piece's mesh at usdfrac:levels = 2: `Vase_Piece_0012` (piece indices are per prim)."""
    return f"{prop}_Piece_{piece:04d}"


def _mujoco_softness(prim: Usd.Prim, api: str) -> None:
    """Apply mjcPhysics' `api` (not registered with usd-core: listed by name, as MuJoCo's own exporter writes it)
    with the stiff MJC_SOLREF."""
    prim.AddAppliedSchema(api)
    _set_uniform(prim, "mjc:solref", Sdf.ValueTypeNames.DoubleArray, Vt.DoubleArray(MJC_SOLREF))


def _set_uniform(prim: Usd.Prim, name: str, type_name, value) -> None:
    """A schema's own (not custom) uniform attribute, as its schema declares it."""
    prim.CreateAttribute(name, type_name, False, Sdf.VariabilityUniform).Set(value)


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


def _write_mesh(stage: Usd.Stage, path: Sdf.Path, piece: Piece, *, level: int,
                materials: tuple[UsdShade.Material, UsdShade.Material]) -> None:
    mesh = _triangle_mesh(stage, path, piece.positions, piece.triangles)
    if piece.corner_uvs is not None:
        _indexed_primvar(mesh, "st", Sdf.ValueTypeNames.TexCoord2fArray, piece.corner_uvs.reshape(-1, 2))
    _write_normals(mesh, piece)
    prim = mesh.GetPrim()
    _set(prim, "usdfrac:level", Sdf.ValueTypeNames.Int, level)
    _bind_materials(mesh, piece.interior, materials)


def _indexed_primvar(mesh: UsdGeom.Mesh, name: str, type_name, corner_values: np.ndarray) -> None:
    """A faceVarying primvar from (corners, k) values, stored once each plus indices (validators
    flag repeated values, and the seam corners of a fragment repeat most of them)."""
    values, indices = np.unique(corner_values.astype(np.float32), axis=0, return_inverse=True)
    primvar = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar(name, type_name, UsdGeom.Tokens.faceVarying)
    array = Vt.Vec2fArray if values.shape[1] == 2 else Vt.Vec3fArray
    primvar.Set(array.FromNumpy(np.ascontiguousarray(values)))
    primvar.SetIndices(Vt.IntArray.FromNumpy(indices.astype(np.int32).ravel()))


def _write_normals(mesh: UsdGeom.Mesh, piece: Piece) -> None:
    """faceVarying primvars:normals (not the `normals` attribute: validators refuse both at once):
    the source's on exterior faces and the flat cut-plane normal on cut faces, so the seam between
    them is a hard edge. A source without normals gets smooth exterior normals (split at
    CREASE_ANGLE), as a DCC would shade it."""
    normals = piece.corner_normals if piece.corner_normals is not None else smooth_corner_normals(piece)
    _indexed_primvar(mesh, UsdGeom.Tokens.normals, Sdf.ValueTypeNames.Normal3fArray, normals.reshape(-1, 3))


def smooth_corner_normals(piece: Piece, *, crease_angle: float = CREASE_ANGLE) -> np.ndarray:
    """(t, 3, 3) unit corner normals: on cut faces their flat normal; on exterior faces the
    angle-weighted mean of the exterior faces around the corner's vertex whose normals lie within
    `crease_angle` degrees of this face's, so sharp edges of the source stay sharp."""
    corners = piece.positions[piece.triangles]  # (t, 3, 3)
    face = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    face = _unit(face)
    normals = np.repeat(face[:, None, :], 3, axis=1)
    exterior = np.flatnonzero(~piece.interior)
    if len(exterior) == 0:
        return normals
    # Corner angles: the weight that makes the mean independent of how the cut split the source triangles.
    edges_out = _unit(np.roll(corners, -1, axis=1) - corners)
    edges_in = _unit(np.roll(corners, 1, axis=1) - corners)
    angle = np.arccos(np.clip(np.einsum("tki,tki->tk", edges_out, edges_in), -1.0, 1.0))
    vertex = piece.triangles[exterior].ravel()  # (c,) exterior corners, face-major
    corner_face = np.repeat(exterior, 3)
    weight = angle[exterior].ravel()
    # Every pair of exterior corners around the same vertex (sum of degree^2 pairs: small on a surface),
    # a few hundred thousand pairs at a time so that large fragments stay within tens of MiB.
    order = np.argsort(vertex, kind="stable")
    starts = np.flatnonzero(np.r_[True, vertex[order][1:] != vertex[order][:-1]])
    sizes = np.diff(np.r_[starts, len(order)])
    degree = np.repeat(sizes, sizes)  # per sorted corner: the corner count of its vertex
    block = np.repeat(starts, sizes)  # per sorted corner: where its vertex's corners start
    pairs = np.cumsum(degree)
    smooth = np.zeros((len(vertex), 3))
    threshold = np.cos(np.radians(crease_angle))
    bounds = np.unique(np.r_[0, np.searchsorted(pairs, np.arange(1, pairs[-1] // 2**18 + 1) * 2**18), len(order)])
    for lo, hi in zip(bounds[:-1], bounds[1:]):
        count = degree[lo:hi]
        mine = np.repeat(np.arange(lo, hi), count)
        partner = np.repeat(block[lo:hi], count) + np.arange(len(mine)) - np.repeat(np.cumsum(count) - count, count)
        a, b = order[mine], order[partner]
        n_b = face[corner_face[b]]
        keep = np.einsum("ij,ij->i", face[corner_face[a]], n_b) >= threshold
        for k in range(3):
            smooth[:, k] += np.bincount(a[keep], weights=weight[b[keep]] * n_b[keep, k], minlength=len(vertex))
    smooth = _unit(smooth)
    flat = np.linalg.norm(smooth, axis=1) == 0  # degenerate corners keep the face normal
    smooth[flat] = face[corner_face[flat]]
    normals[exterior] = smooth.reshape(-1, 3, 3)
    return normals


def _unit(vectors: np.ndarray) -> np.ndarray:
    length = np.linalg.norm(vectors, axis=-1, keepdims=True)
    return np.divide(vectors, length, out=np.zeros_like(vectors), where=length > 0)


def _bind_materials(mesh: UsdGeom.Mesh, interior: np.ndarray,
                    materials: tuple[UsdShade.Material, UsdShade.Material]) -> None:
    """Exterior and interior faces as two GeomSubsets (materialBind, partition) each bound to its
    material; never an empty subset: a mesh with faces of one kind binds that material on itself.
    The mesh binds Exterior as well, for importers that ignore subsets (Blender uses a mesh's own
    binding only where no subset binds one, so the two subsets decide every face there)."""
    binding = UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim())
    if interior.all() or not interior.any():
        binding.Bind(materials[1] if interior.all() else materials[0])
        return
    binding.Bind(materials[0])
    for name, faces, material in (("exterior", ~interior, materials[0]), ("interior", interior, materials[1])):
        subset = UsdGeom.Subset.Define(mesh.GetPrim().GetStage(), mesh.GetPath().AppendChild(name))
        subset.CreateElementTypeAttr(UsdGeom.Tokens.face)
        subset.CreateIndicesAttr(Vt.IntArray.FromNumpy(np.flatnonzero(faces).astype(np.int32)))
        subset.CreateFamilyNameAttr(UsdShade.Tokens.materialBind)
        UsdShade.MaterialBindingAPI.Apply(subset.GetPrim()).Bind(material)
    UsdGeom.Subset.SetFamilyType(mesh, UsdShade.Tokens.materialBind, UsdGeom.Tokens.partition)


def interior_look(color: Sequence[float], roughness: float) -> tuple[tuple[float, float, float], float]:
    """The default cut-face look from an exterior one: half as bright, halfway to fully rough
    (fresh fractures are duller than finished surfaces). From the neutral exterior: 0.25 grey, 0.75."""
    return tuple(0.5 * float(c) for c in color), 1.0 - 0.5 * (1.0 - float(roughness))


def _define_materials(stage: Usd.Stage, looks: Sdf.Path) -> tuple[UsdShade.Material, UsdShade.Material]:
    """The payload's Exterior (neutral) and Interior (its darker, rougher tint) materials."""
    UsdGeom.Scope.Define(stage, looks)
    interior_color, interior_roughness = interior_look(NEUTRAL_COLOR, NEUTRAL_ROUGHNESS)
    return (_preview_material(stage, looks.AppendChild(EXTERIOR), NEUTRAL_COLOR, NEUTRAL_ROUGHNESS),
            _preview_material(stage, looks.AppendChild(INTERIOR), interior_color, interior_roughness))


def _preview_material(stage: Usd.Stage, path: Sdf.Path, color, roughness: float) -> UsdShade.Material:
    material = UsdShade.Material.Define(stage, path)
    shader = UsdShade.Shader.Define(stage, path.AppendChild(SURFACE))
    shader.CreateIdAttr("UsdPreviewSurface")
    shader.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(*color))
    shader.CreateInput("roughness", Sdf.ValueTypeNames.Float).Set(float(roughness))
    shader.CreateInput("metallic", Sdf.ValueTypeNames.Float).Set(0.0)
    material.CreateSurfaceOutput().ConnectToSource(shader.ConnectableAPI(), "surface")
    return material


@dataclass(frozen=True)
class PrimOutput:
    """What the output layer says about one tagged prim."""

    prim: str
    payloads: Sequence[tuple[int, Path]]  # (seed, payload file)
    hidden: Sequence[str]  # the fractured source meshes: deactivated in the seed variants
    exterior_material: str | None  # the material bound to the source meshes
    interior_material: str | None
    intact: Path | None = None  # the intact payload (rigid body and colliders of the whole object)
    display_color: tuple[float, float, float] | None = None  # the source's displayColor, for want of a material
    rigid_body: bool = False  # the source makes the prim a rigid body: the seed variants keep it still, unless held
    held: HeldBody | None = None  # that body is a robot's link: how source joints hold it


PHYSICS_SCENE = "/PhysicsScene"
GRAVITY = 9.81  # m/s^2


def write_output_layer(input_layer: Sdf.Layer, output: Path, prims: Sequence[PrimOutput], *,
                       info: StageInfo, stage: Usd.Stage, physics_scene: bool = False) -> None:
    """A layer that sublayers the input and adds the fracture variant set to each tagged prim.

    `stage` is the composed input: it says what other geometry a seed variant deactivates and what
    the source materials look like. An in-memory input (a DCC's session, a Houdini LOP) cannot be
    sublayered from a file: the layer then holds only its own opinions, for the caller to sublayer
    into that stage. `physics_scene` adds /PhysicsScene with Earth gravity in stage units, for previews
    and tests; an asset normally leaves the scene (gravity, solver settings) to the level that loads it."""
    layer = Sdf.Layer.CreateAnonymous(output.name)
    if not input_layer.anonymous:
        layer.subLayerPaths.append(_relative(input_layer.realPath, output.parent))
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
        source_geometry = geometry_to_deactivate(stage, item.prim, item.hidden)
        for seed, payload_path in item.payloads:
            variant = prim_path.AppendVariantSelection(VARIANT_SET, variant_name(seed))
            fracture_spec = Sdf.CreatePrimInLayer(layer, variant.AppendChild(FRACTURE_PRIM))
            fracture_spec.specifier = Sdf.SpecifierDef
            fracture_spec.typeName = "Xform"
            fracture_spec.payloadList.prependedItems.append(Sdf.Payload(_relative(str(payload_path), output.parent)))
            _deactivate(layer, variant, prim_path, source_geometry)
            if item.rigid_body and item.held is not None:
                _hold_by_joints(layer, variant, payload_path, item.held)
            elif item.rigid_body:
                body = Sdf.CreatePrimInLayer(layer, variant)
                for name, value in STILL_BODY.items():
                    Sdf.AttributeSpec(body, name, Sdf.ValueTypeNames.Bool).default = value
            _material_opinions(layer, stage, variant.AppendChild(FRACTURE_PRIM).AppendChild(LOOKS), item)
    # The sha256 of every payload as written: the cache reuses a payload only if its bytes still match.
    hashes = {asset: sha256_file(output.parent / asset) for asset in sorted(layer.GetCompositionAssetDependencies())
              if asset and asset not in layer.subLayerPaths}  # "" is an internal reference (a material)
    layer.customLayerData = {**layer.customLayerData, "usdfrac": {"payloadSha256": hashes}}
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


def geometry_to_deactivate(stage: Usd.Stage, prim_path: str, fractured: Sequence[str]) -> list[str]:
    """What a seed variant deactivates under the tagged prim: the fractured meshes and any other
    geometry (proxy and guide meshes, an artist's collider, point instancers), outermost prims only.
    Deactivated, not made invisible: importers that bring in hidden prims (Blender can) would show
    the intact object on top of its fragments. A mesh inside an instance is reached through its
    instance, since an instance proxy cannot be edited."""
    found = []
    root = stage.GetPrimAtPath(prim_path)
    walk = iter(Usd.PrimRange(root))
    next(walk)  # the tagged prim itself stays
    for prim in walk:
        if prim.GetParent() == root and prim.GetName() == FRACTURE_PRIM:
            walk.PruneChildren()  # a seed variant selected on the stage being processed
        elif prim.IsInstance() or prim.IsA(UsdGeom.Gprim) or prim.IsA(UsdGeom.PointInstancer):
            found.append(prim.GetPath())
            walk.PruneChildren()
    for path in map(Sdf.Path, fractured):
        prim = stage.GetPrimAtPath(path)
        while prim and prim.IsInstanceProxy():
            prim = prim.GetParent()
        if prim and not any(prim.GetPath().HasPrefix(outer) for outer in found):
            found.append(prim.GetPath())
    return sorted(str(path) for path in found)


def _hold_by_joints(layer: Sdf.Layer, variant: Sdf.Path, payload: Path, held: HeldBody) -> None:
    """A seed variant of a body that source joints name (a robot's link), whose joints lie outside the variant's
    reach: the tagged prim stays that body, and the fragment (group) at the joints' anchor becomes it. The group's
    mass goes onto the prim, the group is no body of its own (its colliders and mesh then move with the prim, their
    nearest rigid-body ancestor), and its bonds name the prim; the group frames are the prim's, so the bonds' frames
    hold. The other fragments hang on the bonds and break away as any, and do not collide with the bodies the
    joints join the link to: those overlap the link where they join it (engines filter a joint's own two bodies)."""
    source = Sdf.Layer.OpenAsAnonymous(str(payload))  # not FindOrOpen: a registry copy may predate the file
    fracture = source.GetPrimAtPath(f"/{FRACTURE_PRIM}")
    held_name = group_name(held_group(source, np.asarray(held.anchor, dtype=float)))
    body = Sdf.CreatePrimInLayer(layer, variant)
    body.SetInfo("apiSchemas", Sdf.TokenListOp.Create(prependedItems=["PhysicsMassAPI"]))
    for name in HELD_BODY_MASS:
        value = fracture.nameChildren[held_name].attributes[name]
        Sdf.AttributeSpec(body, name, value.typeName).default = value.default
    over = Sdf.CreatePrimInLayer(layer, variant.AppendChild(FRACTURE_PRIM).AppendChild(held_name))
    over.SetInfo("apiSchemas", Sdf.TokenListOp.Create(deletedItems=["PhysicsRigidBodyAPI", "PhysicsMassAPI"]))
    prim_path = variant.StripAllVariantSelections()
    if held.neighbours:  # whole subtrees: a neighbour's fragments too, in whichever variant it shows
        filtered = variant.AppendChild(FRACTURE_PRIM).AppendChild(JOINT_NEIGHBOURS)
        _collision_group(layer, variant.AppendChild(FRACTURE_PRIM).AppendChild(LINK_FRAGMENTS),
                         [prim_path.AppendChild(FRACTURE_PRIM)], filtered=filtered.StripAllVariantSelections())
        _collision_group(layer, filtered, [Sdf.Path(path) for path in held.neighbours])
    bonds = fracture.nameChildren.get(BONDS)
    held_path = fracture.path.AppendChild(held_name)
    for bond in (bonds.nameChildren if bonds else []):
        for name in ("physics:body0", "physics:body1"):
            if list(bond.relationships[name].targetPathList.explicitItems) == [held_path]:
                path = variant.AppendChild(FRACTURE_PRIM).AppendChild(BONDS).AppendChild(bond.name)
                relationship = Sdf.RelationshipSpec(Sdf.CreatePrimInLayer(layer, path), name, custom=False)
                relationship.targetPathList.explicitItems = [prim_path]


def _collision_group(layer: Sdf.Layer, path: Sdf.Path, colliders: list[Sdf.Path], *,
                     filtered: Sdf.Path | None = None) -> None:
    """A PhysicsCollisionGroup of the colliders under `colliders` that collides with nothing in group `filtered`."""
    spec = Sdf.CreatePrimInLayer(layer, path)
    spec.specifier = Sdf.SpecifierDef
    spec.typeName = "PhysicsCollisionGroup"
    spec.SetInfo("apiSchemas", Sdf.TokenListOp.Create(prependedItems=["CollectionAPI:colliders"]))
    Sdf.RelationshipSpec(spec, "collection:colliders:includes", custom=False).targetPathList.explicitItems = colliders
    if filtered is not None:
        Sdf.RelationshipSpec(spec, "physics:filteredGroups", custom=False).targetPathList.explicitItems = [filtered]


def held_group(payload: Sdf.Layer, anchor: np.ndarray) -> int:
    """The group of a seed payload whose colliders hold `anchor` (a point in the tagged prim's frame), or else come
    nearest to it: by the largest signed distance to a hull's face planes (exact inside a hull, a lower bound
    outside), the lowest index on ties."""
    fracture = payload.GetPrimAtPath(f"/{FRACTURE_PRIM}")
    best, best_distance = 0, np.inf
    for g in range(sum(child.name.startswith("Group_") for child in fracture.nameChildren)):
        collision = fracture.nameChildren[group_name(g)].nameChildren.get(COLLISION)
        for hull in (collision.nameChildren if collision else []):
            points = np.asarray(hull.attributes["points"].default, dtype=float)
            corners = points[np.asarray(hull.attributes["faceVertexIndices"].default).reshape(-1, 3)]
            normal = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
            normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-30)
            distance = float(np.max(np.einsum("ij,ij->i", normal, anchor - corners[:, 0])))
            if distance < best_distance:
                best, best_distance = g, distance
    return best


def _deactivate(layer: Sdf.Layer, variant: Sdf.Path, prim_path: Sdf.Path, paths: Sequence[str]) -> None:
    for path in paths:
        over = Sdf.CreatePrimInLayer(layer, variant.AppendPath(Sdf.Path(path).MakeRelativePath(prim_path)))
        over.active = False


def _material_opinions(layer: Sdf.Layer, stage: Usd.Stage, looks: Sdf.Path, item: PrimOutput) -> None:
    """Make the payload's materials the prim's own: each references its source material (the
    exterior's bound material, usdfrac:interiorMaterial) so that DCCs that can read it use it. A
    source whose surface cannot be read (missing, MDL or MaterialX only) keeps the payload's
    UsdPreviewSurface connected; one that can be read replaces it. Without an exterior material, Exterior takes
    the source's displayColor, if it has one. Without an interior material, Interior becomes a darker, rougher
    tint of the exterior's UsdPreviewSurface colour."""
    exterior_look = None
    for name, source in ((EXTERIOR, item.exterior_material), (INTERIOR, item.interior_material)):
        if not source:
            continue
        material_path = looks.AppendChild(name)
        spec = Sdf.CreatePrimInLayer(layer, material_path)
        spec.referenceList.prependedItems.append(Sdf.Reference(primPath=source))
        surface = _source_surface(stage, source)
        if surface is None:
            output = Sdf.AttributeSpec(spec, "outputs:surface", Sdf.ValueTypeNames.Token)
            target = material_path.StripAllVariantSelections().AppendChild(SURFACE)
            output.connectionPathList.explicitItems = [target.AppendProperty("outputs:surface")]
        elif not stage.GetPrimAtPath(source).GetChild(SURFACE):
            Sdf.CreatePrimInLayer(layer, material_path.AppendChild(SURFACE)).active = False
        if name == EXTERIOR and surface is not None:
            exterior_look = _preview_look(surface)
    if not item.exterior_material and item.display_color:  # no material: the fragments look as the source shows
        exterior_look = item.display_color, NEUTRAL_ROUGHNESS
        shader = Sdf.CreatePrimInLayer(layer, looks.AppendChild(EXTERIOR).AppendChild(SURFACE))
        Sdf.AttributeSpec(shader, "inputs:diffuseColor", Sdf.ValueTypeNames.Color3f).default = \
            Gf.Vec3f(*item.display_color)
    if exterior_look and not item.interior_material:
        shader = Sdf.CreatePrimInLayer(layer, looks.AppendChild(INTERIOR).AppendChild(SURFACE))
        color, roughness = interior_look(*exterior_look)
        Sdf.AttributeSpec(shader, "inputs:diffuseColor", Sdf.ValueTypeNames.Color3f).default = Gf.Vec3f(*color)
        Sdf.AttributeSpec(shader, "inputs:roughness", Sdf.ValueTypeNames.Float).default = roughness


def _source_surface(stage: Usd.Stage, material_path: str) -> UsdShade.Shader | None:
    """The shader behind a material's universal surface output, or None when there is none to read."""
    material = UsdShade.Material(stage.GetPrimAtPath(material_path))
    if not material:
        return None
    shader = material.ComputeSurfaceSource()[0]
    return shader if shader and shader.GetPrim().IsDefined() else None


def _preview_look(shader: UsdShade.Shader) -> tuple[tuple[float, ...], float] | None:
    """(diffuse colour, roughness) of a UsdPreviewSurface with a constant colour; None for other
    shaders or a textured colour (the interior then keeps the neutral tint)."""
    if shader.GetIdAttr().Get() != "UsdPreviewSurface":
        return None
    values = []
    for name, fallback in (("diffuseColor", (0.18, 0.18, 0.18)), ("roughness", 0.5)):  # the spec's defaults
        shader_input = shader.GetInput(name)
        if shader_input and shader_input.HasConnectedSource():
            if name == "diffuseColor":
                return None
            values.append(fallback)
        else:
            value = shader_input.Get() if shader_input else None
            values.append(fallback if value is None else value)
    return tuple(values[0]), float(values[1])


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
        interior_material: str | None = None, lock_timeout: float = files.LOCK_TIMEOUT, **values) -> str:
    """Apply UsdFracFractureAPI to every prim of `prim_paths` (paths, or globs such as
    "/World/Props/*" or "/World/**/Vase_?": `*` within one name, `**` across names) and author the
    given parameters (keywords of TAG_ATTRIBUTES, e.g. cell_count=128, and interior_material, a
    Material's path).

    Edits `scene`'s root layer in place (atomically), or with `output` a layer that sublayers it: a
    new one, or the existing `output`, whose earlier tags are kept. Values are checked before
    anything is written, as `process` would check them: InputError lists every problem. Returns
    the path written; OSError when the file cannot be written.

    In place, the file stays what it was: a symlink's target is written (the link stays), its mode bits,
    hardlinks and text or binary format are kept (see files.replace_keeping_file), and an advisory lock
    serialises concurrent edits (of the scene, or of an existing `output`), so none is lost. USD does not
    keep `#` comments when it rewrites a layer: `output` leaves the scene's bytes alone.
    """
    from .report import InputError

    unknown = sorted(set(values) - set(TAG_ATTRIBUTES))
    if unknown:
        raise InputError(f"unknown tag parameters {unknown}; choose from {sorted(TAG_ATTRIBUTES)}")
    _check_storable(cell_count=values.get("cell_count"), group_count=values.get("group_count"),
                    seeds=values.get("seeds"), density=values.get("density"))
    edits = {}
    for keyword, value in values.items():
        if value is not None:
            name, type_name, convert = TAG_ATTRIBUTES[keyword]
            try:
                edits[name] = (getattr(Sdf.ValueTypeNames, type_name), convert(value))
            except (TypeError, ValueError) as error:
                raise InputError(f"{keyword} = {value!r}: {error}") from None
    patterns = [prim_paths] if isinstance(prim_paths, str) else list(prim_paths)
    if output:
        target = Path(output)
        files.check_writable_format(target, "output")
        stage = _open_for_tag(scene)
        files.check_writes({"output": target}, _stage_layer_files(stage))
        root = stage.GetRootLayer()
        if not target.exists():  # a new layer, made from nothing it reads: no lock needed
            layer = Sdf.Layer.CreateAnonymous(target.name)
            layer.subLayerPaths.append(_relative(root.realPath, target.parent))
            for key in ("defaultPrim", "metersPerUnit", "upAxis"):
                if root.pseudoRoot.HasInfo(key):
                    layer.pseudoRoot.SetInfo(key, root.pseudoRoot.GetInfo(key))
            _tag_prims(stage, layer, patterns, edits, interior_material, scene)
            atomic_export(layer, target)
            return str(target)
        with files.locked(target, timeout=lock_timeout, what="layer"):
            layer, stage = _existing_tag_layer(target, root)
            _tag_prims(stage, layer, patterns, edits, interior_material, scene)
            atomic_export(layer, target)
        return str(target)
    target = files.real(scene)  # a symlink: edit the file it points to and keep the link
    if target.suffix.lower() not in files.WRITABLE_FORMATS:
        raise InputError(f"{scene}: USD cannot rewrite a {target.suffix} file in place; use -o to write the tag "
                         "to a new layer that sublayers it")
    files.check_regular_file(target)
    with files.locked(target, timeout=lock_timeout, what="scene"):
        files.sweep_temporaries(target.parent, targets=[target], locked=True)
        stage = _open_for_tag(scene)  # read under the lock: a concurrent tag's edit is kept
        layer = stage.GetRootLayer()
        _tag_prims(stage, layer, patterns, edits, interior_material, scene)
        temporary = files.temporary_path(target)
        try:
            _export(layer, temporary, target, text=is_text_layer(target))
            files.replace_keeping_file(target, temporary)
        finally:
            temporary.unlink(missing_ok=True)
    return str(target)


def _tag_prims(stage: Usd.Stage, layer: Sdf.Layer, patterns: list[str], edits: dict, interior_material: str | None,
               scene: str) -> None:
    """Author the tag on every prim the patterns match, in `layer`, after checking it on the composed stage
    (with the edits in its session layer) as `process` would: InputError lists every problem."""
    from .report import InputError

    paths = _matching_prims(stage, patterns, scene)
    for path in paths:
        _author_tag(stage.GetSessionLayer(), path, edits, interior_material)
    problems = _tag_problems(stage, paths)
    stage.GetSessionLayer().Clear()
    if problems:
        raise InputError("; ".join(problems))
    for path in paths:
        _author_tag(layer, path, edits, interior_material)


INT32 = (-2**31, 2**31 - 1)


def _check_storable(*, cell_count, group_count, seeds, density) -> None:
    from .report import InputError

    for name, value in (("--cells", cell_count), ("--groups", group_count), *(("--seeds", s) for s in seeds or ())):
        if value is not None and not INT32[0] <= value <= INT32[1]:
            raise InputError(f"{name} {value} does not fit a 32-bit integer, which USD stores")
    if density is not None and not (np.isfinite(density) and abs(density) < float(np.finfo(np.float32).max)):
        raise InputError(f"--density {density} does not fit a 32-bit float, which USD stores")


def _open_for_tag(scene: str) -> Usd.Stage:
    from .discover import open_stage

    cached = Sdf.Layer.Find(str(scene))
    if cached:  # opened before in this process: read what is on disk now
        cached.Reload()
    return open_stage(scene)


def _stage_layer_files(stage: Usd.Stage) -> list[str]:
    from .discover import layer_files

    return layer_files(stage)


def _existing_tag_layer(target: Path, root: Sdf.Layer) -> tuple[Sdf.Layer, Usd.Stage]:
    """An existing -o layer to add tags to: it must sublayer the scene."""
    from .discover import open_stage
    from .report import InputError

    cached = Sdf.Layer.Find(str(target))
    if cached:  # read what is on disk now, under the lock
        cached.Reload()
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
