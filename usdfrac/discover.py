"""Discover: a USD stage -> the prims tagged with UsdFracFractureAPI, their resolved parameters
and their source meshes as plain arrays in the tagged prim's local frame.

This and `author` are the only modules that import pxr. Everything is read from the composed
stage (references, payloads, variant selections, inherits all apply); inactive prims and
guide/proxy purposes are skipped.
"""
from __future__ import annotations

import functools
import json
import logging
import math
import os
import re
from contextlib import contextmanager
from dataclasses import dataclass, replace
from importlib import resources
from pathlib import Path
from typing import Callable

import manifold3d
import numpy as np
from pxr import Sdf, Usd, UsdGeom, UsdPhysics, UsdShade, UsdUtils

from . import files
from .report import ERROR, WARNING, InputError, Issue, PrimError
from .schema import ALLOWED_TOKENS, FALLBACKS, INTERIOR_MATERIAL_REL, SCHEMA_NAME, uses_model
from .solid import mesh_arrays

log = logging.getLogger(__name__)

MAX_CELLS = 4096  # above this the contact graph and authoring dominate and memory grows quickly
MAX_SEEDS = 64
MAX_SEED = 2**31 - 1  # seeds are stored as USD int (32-bit)
RENDERED_PURPOSES = (UsdGeom.Tokens.default_, UsdGeom.Tokens.render)
SOLID_SHAPES = (UsdGeom.Cube, UsdGeom.Sphere, UsdGeom.Cylinder, UsdGeom.Capsule, UsdGeom.Cone)
SHAPE_SEGMENTS = 48  # around a sphere, cylinder, capsule or cone: its faces within 0.6 % of the radius


@dataclass(frozen=True)
class FractureParams:
    cell_count: int
    group_count: int
    seeds: tuple[int, ...]
    clustering: str
    site_distribution: str
    density: float  # kg/m^3
    levels: int  # 1: fragments only, 2: fragments' fine pieces too
    collision_approximation: str
    interior_material: str | None  # prim path of the material bound to cut faces
    repair: str = "repair"  # "repair": fix what is safe and report it; "strict": any defect is an error
    subdivision: str = "refined"  # catmullClark meshes: "refined" one level, or the "cage" as authored
    strength: float = 1.0e6  # Pa: a bond breaks under strength x contact area
    min_fragment_size: float = 0.005  # fraction of the object's volume below which a group is merged
    mass: float | None = None  # kg the fragments add up to: the prim's own physics:mass, unless usdfrac:density is set

    def as_dict(self) -> dict:
        return {
            "cellCount": self.cell_count,
            "groupCount": self.group_count,
            "seeds": list(self.seeds),
            "clustering": self.clustering,
            "siteDistribution": self.site_distribution,
            "density": self.density,
            "levels": self.levels,
            "collisionApproximation": self.collision_approximation,
            "interiorMaterial": self.interior_material,
            "repair": self.repair,
            "subdivision": self.subdivision,
            "strength": self.strength,
            "minFragmentSize": self.min_fragment_size,
            "mass": self.mass,
        }


@dataclass(frozen=True)
class SourceMesh:
    """One Mesh prim under a tagged prim, in the tagged prim's local frame.

    points:       (n, 3) float64, transformed by the mesh's transform relative to the tagged prim
    face_counts:  (f,) int64 vertices per face
    face_indices: (c,) int64 point index per face corner
    left_handed:  the effective winding (authored orientation, flipped by a mirroring transform)
    uvs:          (c, 2) float64 per face corner (any interpolation expanded), or None
    normals:      (c, 3) float64 per face corner, in the tagged frame, or None
    implicit:     an implicit solid's tessellation (a Cube, Sphere, ...: `shape_manifold`), closed by construction
    """

    path: str
    points: np.ndarray
    face_counts: np.ndarray
    face_indices: np.ndarray
    left_handed: bool
    subdivision_scheme: str
    uvs: np.ndarray | None = None
    normals: np.ndarray | None = None
    implicit: bool = False


@dataclass(frozen=True)
class TaggedPrim:
    path: str
    params: FractureParams
    meshes: tuple[SourceMesh, ...]
    exterior_material: str | None = None  # the material bound to the source meshes, if one
    display_color: tuple[float, float, float] | None = None  # their primvars:displayColor (mean), if any
    rigid_body: bool = False  # the source applies PhysicsRigidBodyAPI to the prim itself
    held: HeldBody | None = None  # that body is a robot's link: source joints name it


@dataclass(frozen=True)
class StageInfo:
    meters_per_unit: float
    kilograms_per_unit: float
    up_axis: str


def _unrecognised(path: str) -> str | None:
    """Why USD took a file for no layer at all, when its first bytes say (a text layer must begin `#usda`)."""
    try:
        with open(path, "rb") as file:
            head = file.read(64)
    except OSError:
        return None
    if head.startswith((b"#usda", b"#sdf", b"PXR-USDC", b"PK")):
        return None
    if not head.strip():
        return "not a USD layer: it is empty"
    first = head.split(b"\n")[0].decode("utf-8", "replace").strip()
    return f"not a USD layer: it begins {first[:40]!r}, where a text layer begins '#usda 1.0'"


def open_stage(path: str) -> Usd.Stage:
    """Open a stage, turning USD's errors into an InputError that names the file. Layers that are not
    regular files (a FIFO, a device: USD would block or read forever) are refused before USD opens them.
    USD's warnings while opening are collected (not printed) and reported by `discover` on this stage."""
    files.check_regular_file(path)
    found: list[Issue] = []
    with usd_diagnostics(found):
        held = _regular_layers(str(path))  # opened once here; the stage reuses them while they are held
        try:
            stage = Usd.Stage.Open(str(path))
        except Exception as error:  # Tf.ErrorException carries USD's own message
            reasons = files.usd_reasons(error)
            if len(reasons) > 1:  # the last is USD's "Failed to open layer @...@", which this message says
                reasons = [r for r in reasons if not r.startswith("Failed to open layer")]
            why = _unrecognised(path) or "; ".join(reasons)
            raise InputError(f"cannot open {path}: {why}") from error
    del held
    if stage is None:
        raise InputError(f"cannot open {path}: not a USD layer")
    _OPENING_DIAGNOSTICS[stage.GetRootLayer().identifier] = found
    return stage


def _regular_layers(path: str) -> list[Sdf.Layer]:
    """Every layer reachable from `path` by sublayers, references, payloads and value clips, opened with
    Sdf after checking that each is a regular file; raises InputError naming the first that is not. Missing
    and corrupt layers are left for the stage to report."""
    opened, seen, todo = [], {path}, [path]
    while todo:
        try:
            layer = Sdf.Layer.FindOrOpen(todo.pop())
        except Exception:  # Tf errors from a corrupt layer: the stage reports them
            continue
        if layer is None:
            continue
        opened.append(layer)
        for asset in _dependencies(layer):
            resolved = Sdf.Layer.SplitIdentifier(layer.ComputeAbsolutePath(asset))[0]
            if resolved in seen or not os.path.exists(resolved):
                continue
            seen.add(resolved)
            files.check_regular_file(resolved, f"layer {asset} (used by {layer.identifier}):")
            todo.append(resolved)
    return opened


def _dependencies(layer: Sdf.Layer, *, clips: bool = True) -> list[str]:
    """The asset paths of the layers `layer` composes: sublayers, references, payloads, and value clips
    (found by visiting every spec: only where the stage has not opened them yet)."""
    assets = list(layer.GetCompositionAssetDependencies())
    if not clips:
        return assets

    if not _may_have_clips(layer):
        return assets

    def clip_assets(path):
        if not path.IsPrimPath() and not path.IsPrimVariantSelectionPath():
            return  # attributes cannot hold clips
        spec = layer.GetPrimAtPath(path)
        if spec and spec.HasInfo("clips"):
            for clip_set in dict(spec.GetInfo("clips")).values():
                for key in ("assetPaths", "manifestAssetPath"):
                    value = dict(clip_set).get(key)
                    values = value if isinstance(value, (list, tuple, Sdf.AssetPathArray)) else [value]
                    assets.extend(v.path for v in values if isinstance(v, Sdf.AssetPath) and v.path)

    layer.Traverse(Sdf.Path.absoluteRootPath, clip_assets)
    return assets


def _may_have_clips(layer: Sdf.Layer) -> bool:
    """False when a text layer's bytes never say "clips" (visiting every spec costs about 25 us a prim)."""
    try:
        with open(layer.realPath, "rb") as handle:
            return handle.read(5) != b"#usda" or b"clips" in handle.read()
    except (OSError, TypeError):
        return True


def layer_files(stage: Usd.Stage) -> list[str]:
    """The files of every layer the stage uses or asks for: root, sublayers, references, payloads, value
    clips, as absolute paths, including those that do not exist (yet): writing one would change the scene."""
    found = set()
    for layer in stage.GetUsedLayers():  # clip layers included, once the stage has opened them
        if layer.anonymous:
            continue
        if layer.realPath:
            found.add(layer.realPath)
        for asset in _dependencies(layer, clips=False):
            resolved = Sdf.Layer.SplitIdentifier(layer.ComputeAbsolutePath(asset))[0]
            if resolved and not Sdf.Layer.IsAnonymousLayerIdentifier(resolved):
                found.add(resolved)
    return sorted(found)


# What USD said while `open_stage` opened a stage, by root layer, until `discover` reports it.
_OPENING_DIAGNOSTICS: dict[str, list[Issue]] = {}


@contextmanager
def usd_diagnostics(issues: list[Issue]):
    """Collect USD's own diagnostics (Tf warnings and status messages) while the block runs, instead of USD printing
    them raw on stderr, and append each distinct one to `issues` as a warning `usd-warning` with the prim it is
    about; the message keeps the layer it names. Errors still raise (Tf.ErrorException) as before."""
    delegate = UsdUtils.CoalescingDiagnosticDelegate()
    try:
        yield
    finally:
        seen = {(issue.prim, issue.message) for issue in issues}
        for diagnostic in delegate.TakeUncoalescedDiagnostics():
            prim, message = _diagnostic_text(diagnostic.commentary)
            if (prim, message) not in seen:
                seen.add((prim, message))
                issues.append(Issue(WARNING, "usd-warning", prim, f"USD: {message}"))
        del delegate


_ADDRESS = re.compile(r"\s*(\(instantiating stage on stage @[^@]*@ <0x[0-9a-f]+>\)|<0x[0-9a-f]+>)")


def _diagnostic_text(commentary: str) -> tuple[str, str]:
    """(prim path or "", message) of a diagnostic; memory addresses dropped so reports stay byte-identical."""
    text = _ADDRESS.sub("", " ".join(str(commentary).split())).strip()
    match = re.match(r"In <(/[^>]*)>: (.*)", text)
    return (match.group(1), match.group(2)) if match else ("", text)


def stage_info(stage: Usd.Stage) -> StageInfo:
    from pxr import UsdPhysics

    return StageInfo(
        meters_per_unit=float(UsdGeom.GetStageMetersPerUnit(stage)),
        kilograms_per_unit=float(UsdPhysics.GetStageKilogramsPerUnit(stage)),
        up_axis=str(UsdGeom.GetStageUpAxis(stage)),
    )


def is_tagged(prim: Usd.Prim) -> bool:
    # Works whether or not the schema is registered: the applied list composes either way.
    return SCHEMA_NAME in prim.GetPrimTypeInfo().GetAppliedAPISchemas()


def find_tagged_prims(stage: Usd.Stage) -> tuple[list[Usd.Prim], list[Issue]]:
    """Tagged prims that can be fractured, and issues for those that cannot (with what to tag)."""
    prims, issues = [], []
    predicate = Usd.TraverseInstanceProxies(Usd.PrimDefaultPredicate)
    for prim in Usd.PrimRange.Stage(stage, predicate):
        if not is_tagged(prim):
            continue
        path = str(prim.GetPath())
        problem = untaggable(prim)
        if problem:
            issues.append(Issue(ERROR, problem[0], path, problem[1]))
        else:
            prims.append(prim)
    return prims, issues


def untaggable(prim: Usd.Prim) -> tuple[str, str] | None:
    """(issue code, message) when a tag on `prim` cannot be fractured, else None."""
    if prim.IsA(UsdGeom.Gprim):
        parent = prim.GetParent()
        if parent.IsPseudoRoot() or not parent.IsA(UsdGeom.Xformable):
            # Warp's nonuniform.usd: its only mesh sits under a typeless /root, so nothing in it can be tagged.
            under = "the stage's root" if parent.IsPseudoRoot() else \
                f"{parent.GetPath()}, a {parent.GetTypeName() or 'typeless prim'} that cannot be tagged either"
            return ("tagged-mesh", f"is a {prim.GetTypeName()} directly under {under}; put it under an Xform (or "
                    "make its parent one: def Xform rather than def) and tag that, so its fragments have a transform "
                    "to live under")
        return ("tagged-mesh", f"is a {prim.GetTypeName()}; tag its parent Xform ({parent.GetPath()}) "
                "or the model root instead, so all its meshes fracture as one solid")
    if prim.IsInstanceProxy():
        root = prim.GetParent()
        while root.IsInstanceProxy():
            root = root.GetParent()
        return ("tagged-instance-proxy", f"is inside the instance {root.GetPath()}, which cannot be edited "
                "per instance; tag the prim in the referenced asset itself, or set "
                f"instanceable = false on {root.GetPath()}")
    if prim.IsInstance():
        return ("tagged-instance", "is instanceable, so its meshes cannot be hidden per variant; set "
                "instanceable = false on it or tag the root prim inside the referenced asset")
    if not prim.IsA(UsdGeom.Xformable):
        if not prim.GetTypeName():
            return ("tagged-not-xformable", "is a typeless prim (def without a type); make it an Xform (def Xform) "
                    "or tag an Xformable prim (an Xform or a component model's root)")
        return ("tagged-not-xformable", f"is a {prim.GetTypeName()}; tag an Xformable prim (an Xform or a component "
                "model's root)")
    ancestor = prim.GetParent()
    while ancestor and not ancestor.IsPseudoRoot():
        if is_tagged(ancestor):
            return ("tagged-nested", f"is under the tagged prim {ancestor.GetPath()}, whose meshes already "
                    "include it; remove one of the two tags")
        ancestor = ancestor.GetParent()
    return None


def _value(prim: Usd.Prim, name: str):
    attr = prim.GetAttribute(name)
    if attr and attr.HasAuthoredValue():
        return attr.Get()
    return FALLBACKS[name]


@functools.lru_cache(maxsize=1)  # read once per process, not once per tagged prim
def neural_group_limit() -> int | None:
    """The most groups the shipped neural model handles (k_max in its card, read without importing torch);
    None when the card is unreadable (loading the model then stops the run with exit code 2)."""
    try:
        card = json.loads((resources.files("usdfrac") / "model" / "model.json").read_text())
        return int(card["config"]["k_max"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _kind(value) -> str:
    """What a value is, in words for a message: "string", "float", "bool", "float array"..."""
    names = {str: "string", float: "float", bool: "bool", int: "integer"}
    if type(value) in names:
        return names[type(value)]
    if value is None:
        return "empty value"
    name = type(value).__name__  # Vt.FloatArray, Gf.Vec3f...
    return re.sub(r"(?<=[a-z0-9])(?=[A-Z])", " ", name.replace("Array", " array")).lower().strip()


def read_params(prim: Usd.Prim, *, seeds: tuple[int, ...] | None = None) -> FractureParams:
    """Resolve the tag's parameters (fallbacks applied); all problems reported in one PrimError."""
    path = str(prim.GetPath())
    problems = []

    def attr_path(name: str) -> str:
        return f"{path}.{name}"

    def shown(value) -> str:
        text = repr(value)
        return text if len(text) <= 60 else text[:57] + "..."

    def integer(name: str, low: int, high: int) -> int:
        value = _value(prim, name)
        if isinstance(value, bool) or not isinstance(value, int):
            problems.append(f"{attr_path(name)} = {shown(value)} is a {_kind(value)}; it must be an integer "
                            f"in {low}..{high}")
            return low
        if not low <= value <= high:
            problems.append(f"{attr_path(name)} = {value!r} is outside {low}..{high}")
            return low
        return value

    def number(name: str, unit: str, valid: Callable[[float], bool], requirement: str) -> float:
        value = _value(prim, name)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            problems.append(f"{attr_path(name)} = {shown(value)} is a {_kind(value)}; it must be {requirement}{unit}")
            return float(FALLBACKS[name])
        value = float(value)
        if not (math.isfinite(value) and valid(value)):
            problems.append(f"{attr_path(name)} = {value} must be {requirement}{unit}")
        return value

    def token(name: str) -> str:
        value = _value(prim, name)
        if not isinstance(value, str):
            problems.append(f"{attr_path(name)} = {shown(value)} is a {_kind(value)}; it must be one of "
                            f"{', '.join(ALLOWED_TOKENS[name])}")
            return str(FALLBACKS[name])
        if value not in ALLOWED_TOKENS[name]:
            problems.append(f"{attr_path(name)} = {value!r} is not one of {', '.join(ALLOWED_TOKENS[name])}")
        return value

    def seed_list() -> tuple[int, ...]:
        value = _value(prim, "usdfrac:seeds")
        if value is None:
            return ()
        if isinstance(value, (str, bytes)) or not hasattr(value, "__len__"):
            problems.append(f"{attr_path('usdfrac:seeds')} = {shown(value)} is a {_kind(value)}; it must be an "
                            "array of integers (int[])")
            return (0,)
        wrong = [item for item in value if isinstance(item, bool) or not isinstance(item, int)]
        if wrong:
            problems.append(f"{attr_path('usdfrac:seeds')} = {shown(list(value))} holds {_kind(wrong[0])} values; "
                            "it must be an array of integers (int[])")
            return (0,)
        return tuple(value)

    reported = len(problems)
    cell_count = integer("usdfrac:cellCount", 1, MAX_CELLS)
    group_count = integer("usdfrac:groupCount", 1, MAX_CELLS)
    if len(problems) == reported and group_count > cell_count:  # both in range: else one message says it
        problems.append(f"{attr_path('usdfrac:groupCount')} = {group_count} is more than "
                        f"usdfrac:cellCount = {cell_count}")
    if seeds is None:
        seeds = seed_list()
    if not seeds:
        problems.append(f"{attr_path('usdfrac:seeds')} is empty; give at least one seed")
    elif len(set(seeds)) != len(seeds):
        problems.append(f"{attr_path('usdfrac:seeds')} = {list(seeds)} has duplicates")
    elif len(seeds) > MAX_SEEDS or min(seeds) < 0 or max(seeds) > MAX_SEED:
        problems.append(f"{attr_path('usdfrac:seeds')} needs 1..{MAX_SEEDS} seeds, each in 0..{MAX_SEED}")
    density = number("usdfrac:density", " (kg/m^3)", lambda v: v > 0, "a positive number")
    strength = number("usdfrac:strength", " (Pa)", lambda v: v > 0, "a positive number")
    min_fragment_size = number("usdfrac:minFragmentSize", "", lambda v: 0 <= v < 1,
                               "a fraction of the object's volume in 0..1")
    levels = integer("usdfrac:levels", 1, 2)
    clustering = token("usdfrac:clustering")
    limit = neural_group_limit() if uses_model(clustering) else None
    if limit is not None and group_count > limit:
        problems.append(f"{attr_path('usdfrac:groupCount')} = {group_count} is above the {limit} groups the "
                        "neural model handles; lower it or set usdfrac:clustering to kmeans or voronoi")
    site_distribution = token("usdfrac:siteDistribution")
    collision = token("usdfrac:collisionApproximation")
    repair = token("usdfrac:repair")
    subdivision = token("usdfrac:subdivision")
    interior_material = None
    rel = prim.GetRelationship(INTERIOR_MATERIAL_REL)
    targets = rel.GetForwardedTargets() if rel else []
    if targets:
        target = prim.GetStage().GetPrimAtPath(targets[0])
        if not target or not target.IsA(UsdShade.Material):
            problems.append(f"{path}.{INTERIOR_MATERIAL_REL} targets {targets[0]}, which is not a Material")
        else:
            interior_material = str(targets[0])
    if problems:
        raise PrimError("bad-parameter", path, "; ".join(problems))
    mass = None
    if not prim.GetAttribute("usdfrac:density").HasAuthoredValue():
        density, mass = _source_mass(prim, density)
    return FractureParams(cell_count, group_count, tuple(seeds), clustering, site_distribution,
                          density, levels, collision, interior_material, repair, subdivision,
                          strength, min_fragment_size, mass)


def _source_mass(prim: Usd.Prim, density: float) -> tuple[float, float | None]:
    """(density in kg/m^3, mass in kg or None) from the prim's own PhysicsMassAPI: a positive physics:mass is what
    the fragments must weigh together (UsdPhysics: mass wins over density), else a positive physics:density is
    theirs; else `density` (usdfrac's fallback) and None. Physics-ready assets carry these (Newton's crates)."""
    stage = prim.GetStage()
    kilograms, meters = UsdPhysics.GetStageKilogramsPerUnit(stage), UsdGeom.GetStageMetersPerUnit(stage)
    mass, source_density = _mass_api_value(prim, "physics:mass"), _mass_api_value(prim, "physics:density")
    if mass:
        return density, mass * kilograms
    if source_density:
        return source_density * kilograms / meters ** 3, None
    return density, None


def _collider_mass(prim: Usd.Prim, meshes: list[SourceMesh], params: FractureParams) -> FractureParams:
    """The fragments' density or total mass as UsdPhysics gives a body without physics:mass of its own: per piece of
    geometry, its own physics:mass (PhysicsMassAPI), else its volume times the first positive density of its own
    PhysicsMassAPI, the tagged prim's, or the PhysicsMaterialAPI bound to it for physics
    (`material:binding:physics`; Newton's and Isaac's assets carry these), else `params.density` (usdfrac's). One
    density for all of it is the fragments' density; else their mass is the sum (colliders that overlap count
    twice, as in UsdPhysics). `params` unchanged where the geometry names none."""
    stage = prim.GetStage()
    kilograms, meters = UsdPhysics.GetStageKilogramsPerUnit(stage), UsdGeom.GetStageMetersPerUnit(stage)
    body = _mass_api_value(prim, "physics:density")
    masses, densities = [], []
    for mesh in meshes:
        collider = stage.GetPrimAtPath(mesh.path)
        masses.append(_mass_api_value(collider, "physics:mass"))
        densities.append(_mass_api_value(collider, "physics:density") or body or _material_density(collider))
    if not any(masses) and not any(densities):
        return params
    densities = [density * kilograms / meters ** 3 if density else params.density for density in densities]
    if not any(masses) and len(set(densities)) == 1:
        return replace(params, density=densities[0])
    return replace(params, mass=sum(mass * kilograms if mass else _mesh_volume(mesh) * meters ** 3 * density
                                    for mesh, mass, density in zip(meshes, masses, densities)))


def _mass_api_value(prim: Usd.Prim, name: str) -> float | None:
    """The positive physics:mass or physics:density the source's PhysicsMassAPI gives the prim, or None."""
    return _positive(_source_value(prim.GetAttribute(name))) if source_applies(prim, "PhysicsMassAPI") else None


def _positive(value) -> float | None:
    return float(value) if value is not None and math.isfinite(value) and value > 0 else None


def _material_density(prim: Usd.Prim) -> float | None:
    """The positive physics:density of the PhysicsMaterialAPI material bound to the prim for physics, or None."""
    material, _ = UsdShade.MaterialBindingAPI(prim).ComputeBoundMaterial("physics")
    if not material or not material.GetPrim().HasAPI(UsdPhysics.MaterialAPI):
        return None
    return _positive(UsdPhysics.MaterialAPI(material.GetPrim()).GetDensityAttr().Get())


def _mesh_volume(mesh: SourceMesh) -> float:
    """The volume a mesh's faces enclose, in the tagged prim's units cubed."""
    from .extract import triangulate  # extract reads SourceMesh from here

    a, b, c = np.moveaxis(mesh.points[triangulate(mesh.face_counts, mesh.face_indices)[0]], 1, 0)
    return abs(float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum()) / 6)


def _ours(layer: Sdf.Layer) -> bool:
    """A layer usdfrac wrote (an output layer or a payload): a processed scene processed again is read without them."""
    return "usdfrac" in layer.customLayerData


def source_applies(prim: Usd.Prim, schema: str) -> bool:
    """Whether a layer of the source, not usdfrac's own (the intact variant's payload applies PhysicsRigidBodyAPI and
    PhysicsMassAPI), applies the API schema to the prim."""
    for spec in prim.GetPrimStack():
        listed = spec.GetInfo("apiSchemas")
        if not _ours(spec.layer) and schema in (*listed.explicitItems, *listed.prependedItems,
                                                 *listed.appendedItems, *listed.addedItems):
            return True
    return False


def _source_value(attribute: Usd.Attribute):
    """The strongest default value the source's layers (not usdfrac's own) give the attribute, or None."""
    for spec in attribute.GetPropertyStack(Usd.TimeCode.Default()) if attribute else []:
        if not _ours(spec.layer) and spec.default is not None:
            return spec.default
    return None


# Seconds per prim at 1,000 cells on one core for the clusterings that solve fracture-mode LPs on the piece graph
# (benchmarks/impacts.py: 20 modes for impacts, hybrid and physics, a prefix for modes), and the cell count above
# which a run says how long they will take. The LPs grow with about the square of the cell count; the volume
# mesh's (volume-impacts, physics) take 2-20 s whatever the cell count.
LP_SECONDS_AT_1000_CELLS = {"impacts": 45.0, "hybrid": 45.0, "physics": 45.0, "modes": 13.0}
SLOW_CELLS = 1024


def slow_clustering(params: FractureParams) -> str:
    """Why this prim's clustering will take minutes ("" when it will not)."""
    seconds = LP_SECONDS_AT_1000_CELLS.get(params.clustering)
    if seconds is None or params.cell_count <= SLOW_CELLS:
        return ""
    minutes = seconds * (params.cell_count / 1000) ** 2 / 60
    return (f"usdfrac:clustering = {params.clustering} solves fracture-mode linear programs on its "
            f"{params.cell_count} pieces: about {minutes:.0f} min on one core ({seconds:.0f} s at 1,000 cells, "
            "growing with the square of the cell count); usdfrac:clustering = neural groups them in about a second")


def source_meshes(prim: Usd.Prim, *, time: Usd.TimeCode) -> list[SourceMesh]:
    """All rendered meshes under `prim` (itself excluded), in `prim`'s local frame."""
    cache = UsdGeom.XformCache(time)
    meshes = []
    predicate = Usd.TraverseInstanceProxies(Usd.PrimDefaultPredicate)
    for child in Usd.PrimRange(prim, predicate):
        if not is_rendered_geometry(child, time):
            continue
        if child.IsA(UsdGeom.Mesh):
            meshes.append(_read_mesh(UsdGeom.Mesh(child), prim, cache, time))
        else:
            meshes.append(_read_shape(child, prim, cache, time))
    return meshes


def is_rendered_geometry(prim: Usd.Prim, time: Usd.TimeCode) -> bool:
    """A visible render or default purpose Mesh, or implicit solid (Cube, Sphere, Cylinder, Capsule, Cone: the
    crates and rocks of physics scenes)."""
    if not (prim.IsA(UsdGeom.Mesh) or any(prim.IsA(shape) for shape in SOLID_SHAPES)):
        return False
    imageable = UsdGeom.Imageable(prim)
    return imageable.ComputePurpose() in RENDERED_PURPOSES and \
        imageable.ComputeVisibility(time) != UsdGeom.Tokens.invisible


def _relative_matrix(prim: Usd.Prim, root: Usd.Prim, cache: UsdGeom.XformCache) -> np.ndarray:
    """(4, 4) prim's frame to root's; Gf matrices act on row vectors: p' = p @ M."""
    if prim == root:
        return np.eye(4)
    relative, _ = cache.ComputeRelativeTransform(prim, root)
    return np.array(relative, dtype=np.float64)


def _read_shape(prim: Usd.Prim, root: Usd.Prim, cache: UsdGeom.XformCache, time) -> SourceMesh:
    """An implicit solid tessellated as renderers draw it (SHAPE_SEGMENTS around), in root's frame. Its normals are
    left to the authoring, which shades it smooth across edges flatter than its crease angle."""
    points, triangles = mesh_arrays(shape_manifold(prim, time))
    matrix = _relative_matrix(prim, root, cache)
    linear = matrix[:3, :3]
    return SourceMesh(str(prim.GetPath()), points @ linear + matrix[3, :3], np.full(len(triangles), 3, np.int64),
                      triangles.ravel(), bool(np.linalg.det(linear) < 0), "none", implicit=True)


def shape_manifold(prim: Usd.Prim, time) -> manifold3d.Manifold:
    """The solid of an implicit shape prim (UsdGeom's Cube, Sphere, Cylinder, Capsule or Cone), about its origin;
    PrimError (zero-volume) naming the attribute where a size is not a positive number."""
    names = ("size",) if prim.IsA(UsdGeom.Cube) else ("radius",) if prim.IsA(UsdGeom.Sphere) else ("radius", "height")
    values = {name: float(prim.GetAttribute(name).Get(time)) for name in names}  # schema fallbacks apply
    wrong = [f"{prim.GetPath()}.{name} = {value:g}" for name, value in values.items()
             if not (math.isfinite(value) and value > 0)]
    if wrong:
        raise PrimError("zero-volume", str(prim.GetPath()), f"{', '.join(wrong)} encloses no volume; "
                        f"a {prim.GetTypeName()}'s {' and '.join(names)} must be positive")
    if prim.IsA(UsdGeom.Cube):
        return manifold3d.Manifold.cube([values["size"]] * 3, center=True)
    if prim.IsA(UsdGeom.Sphere):
        return manifold3d.Manifold.sphere(values["radius"], SHAPE_SEGMENTS)
    radius, height = values["radius"], values["height"]
    if prim.IsA(UsdGeom.Capsule):  # height is the cylinder's between the two hemispheres' centres
        ends = [manifold3d.Manifold.sphere(radius, SHAPE_SEGMENTS).translate([0, 0, z])
                for z in (-height / 2, height / 2)]
        along_z = manifold3d.Manifold.batch_hull(ends)
    else:  # Cylinder, or a Cone with its apex at +height / 2
        top = 0.0 if prim.IsA(UsdGeom.Cone) else radius
        along_z = manifold3d.Manifold.cylinder(height, radius, top, SHAPE_SEGMENTS, center=True)
    # A cyclic permutation of the axes (a rotation) turns the shape's Z axis into its authored axis.
    order = {"X": [2, 0, 1], "Y": [1, 2, 0], "Z": [0, 1, 2]}[str(prim.GetAttribute("axis").Get(time))]
    return along_z.transform(np.eye(4)[order][:3]) if order != [0, 1, 2] else along_z


def _read_mesh(mesh: UsdGeom.Mesh, root: Usd.Prim, cache: UsdGeom.XformCache, time) -> SourceMesh:
    path = str(mesh.GetPath())
    points = np.asarray(mesh.GetPointsAttr().Get(time) or [], dtype=np.float64).reshape(-1, 3)
    counts = np.asarray(mesh.GetFaceVertexCountsAttr().Get(time) or [], dtype=np.int64)
    indices = np.asarray(mesh.GetFaceVertexIndicesAttr().Get(time) or [], dtype=np.int64)
    matrix = _relative_matrix(mesh.GetPrim(), root, cache)
    linear = matrix[:3, :3]
    world_points = points @ linear + matrix[3, :3]
    mirrored = np.linalg.det(linear) < 0
    left_handed = (mesh.GetOrientationAttr().Get() == UsdGeom.Tokens.leftHanded) != mirrored
    uvs = _corner_primvar(mesh, "st", counts, indices, time, width=2)
    normals = _corner_primvar(mesh, "normals", counts, indices, time, width=3)
    if normals is None:
        normals = _corner_values(mesh.GetNormalsAttr().Get(time), mesh.GetNormalsInterpolation(),
                                 counts, indices, width=3)
    if normals is not None:
        # Normals transform by the inverse transpose; acting on rows that is inv(linear).T.
        normals = normals @ np.linalg.inv(linear).T if abs(np.linalg.det(linear)) > 0 else None
        if normals is not None:
            length = np.linalg.norm(normals, axis=1, keepdims=True)
            normals = np.divide(normals, length, out=np.zeros_like(normals), where=length > 0)
    return SourceMesh(path, world_points, counts, indices, bool(left_handed),
                      str(mesh.GetSubdivisionSchemeAttr().Get()), uvs, normals)


def _corner_primvar(mesh, name, counts, indices, time, *, width):
    primvar = UsdGeom.PrimvarsAPI(mesh.GetPrim()).GetPrimvar(name)
    if not primvar or not primvar.HasValue():
        return None
    return _corner_values(primvar.ComputeFlattened(time), primvar.GetInterpolation(), counts, indices,
                          width=width)


def _corner_values(values, interpolation, counts, indices, *, width):
    """Expand a primvar of any interpolation to one value per face corner, or None if unusable."""
    if values is None or len(values) == 0:
        return None
    values = np.asarray(values, dtype=np.float64).reshape(-1, width)
    if interpolation in (UsdGeom.Tokens.vertex, UsdGeom.Tokens.varying):
        if indices.size and indices.max() >= len(values):
            return None
        return values[indices]
    if interpolation == UsdGeom.Tokens.faceVarying:
        return values if len(values) == len(indices) else None
    if interpolation == UsdGeom.Tokens.uniform:
        return np.repeat(values, counts, axis=0) if len(values) == len(counts) else None
    if interpolation == UsdGeom.Tokens.constant:
        return np.repeat(values[:1], len(indices), axis=0)
    return None


def discover(stage: Usd.Stage, *, time: Usd.TimeCode | None = None,
             seeds: tuple[int, ...] | None = None) -> tuple[list[TaggedPrim], list[Issue]]:
    """Every fracturable tagged prim with parameters and meshes, plus the issues found on the way."""
    time = Usd.TimeCode.Default() if time is None else time
    said = _OPENING_DIAGNOSTICS.pop(stage.GetRootLayer().identifier, [])
    with usd_diagnostics(said):
        tagged, issues = _discover(stage, time, seeds)
    # USD warns about composition errors too: those are reported once, as composition issues.
    composed = {issue.message for issue in issues if issue.code in _LAYER_PROBLEMS.values() or
                issue.code == "composition-error"}
    return tagged, [issue for issue in said if issue.message.removeprefix("USD: ").rstrip(".") not in composed] + issues


def _discover(stage: Usd.Stage, time: Usd.TimeCode, seeds) -> tuple[list[TaggedPrim], list[Issue]]:
    prims, issues = find_tagged_prims(stage)
    composition = composition_issues(stage)
    issues = composition + issues
    tagged = []
    joints = None  # joint paths by the bodies they name, found once where a tagged prim is a rigid body
    for prim in prims:
        path = str(prim.GetPath())
        try:
            params = read_params(prim, seeds=seeds)
        except PrimError as error:
            issues.append(error.issue)
            continue
        slow = slow_clustering(params)
        if slow:
            issues.append(Issue(WARNING, "slow-clustering", path, slow))
        prim_time = _mesh_time(prim, time)
        if prim_time != time:
            issues.append(Issue(WARNING, "animated-points", path, "its mesh points are time-sampled with no default "
                                f"value: used time {prim_time.GetValue():g}, the first sample; pass --time to "
                                "choose another"))
        try:
            meshes = source_meshes(prim, time=prim_time)
        except PrimError as error:  # an implicit shape of no size: the tagged prim fails, naming it
            issues.append(Issue(ERROR, error.issue.code, path, error.issue.message))
            continue
        if not meshes:
            issues.append(Issue(ERROR, "no-meshes", path, "has no visible render or default purpose Mesh (or "
                                "Cube, Sphere, Cylinder, Capsule, Cone) under it; tag the prim that holds the "
                                "object's meshes"))
            continue
        if params.mass is None and not prim.GetAttribute("usdfrac:density").HasAuthoredValue():
            params = _collider_mass(prim, meshes, params)
        material, material_issue = _exterior_material(stage, meshes, path)
        if material_issue:
            issues.append(material_issue)
        if material:
            issues += _unreadable_material(material, path, composition)
        issues += missing_textures(stage, prim, meshes) + _uncarried_uv_sets(stage, path, meshes)
        rigid_body = source_applies(prim, "PhysicsRigidBodyAPI")
        holds = []
        if rigid_body:
            if joints is None:
                joints = _joints_by_body(stage)
            from .author import FRACTURE_PRIM

            own = prim.GetPath().AppendChild(FRACTURE_PRIM)  # a seed variant's own bonds, where one is selected
            holds = [hold for hold in joints.get(prim.GetPath(), []) if not Sdf.Path(hold.joint).HasPrefix(own)]
            issues.append(_source_rigid_body(stage, prim, params, [hold.joint for hold in holds]))
        tagged.append(TaggedPrim(path, params, tuple(meshes), material, _display_color(stage, meshes, prim_time),
                                 rigid_body, held_body(holds)))
    return tagged, issues


@dataclass(frozen=True)
class JointHold:
    """One side of a source joint: the joint names a body as body0 (side 0) or body1 and holds it at `anchor`
    (its localPos on that side, in the body's frame); `other` is the body on the other side ("" for the world)."""

    joint: str
    side: int
    anchor: tuple[float, float, float]
    other: str


@dataclass(frozen=True)
class HeldBody:
    """How source joints hold a tagged rigid body (a robot's link), for its seed variants (author._hold_by_joints).
    `anchor` (in the prim's frame) is the mean anchor of the joints that make it the child (body1: a link hangs
    from its parent joint), else of all of them; `neighbours` are the bodies those joints join it to."""

    anchor: tuple[float, float, float]
    neighbours: tuple[str, ...]


def _joints_by_body(stage: Usd.Stage) -> dict[Sdf.Path, list[JointHold]]:
    found: dict[Sdf.Path, list[JointHold]] = {}
    for prim in stage.Traverse():
        if prim.IsA(UsdPhysics.Joint):
            joint = UsdPhysics.Joint(prim)
            bodies = (joint.GetBody0Rel().GetTargets(), joint.GetBody1Rel().GetTargets())
            positions = (joint.GetLocalPos0Attr().Get(), joint.GetLocalPos1Attr().Get())
            for side in (0, 1):
                anchor = tuple(float(x) for x in (positions[side] or (0.0, 0.0, 0.0)))
                other = str(bodies[1 - side][0]) if bodies[1 - side] else ""
                for body in bodies[side]:
                    found.setdefault(body, []).append(JointHold(str(prim.GetPath()), side, anchor, other))
    return found


def held_body(holds: list[JointHold]) -> HeldBody | None:
    """How `holds` hold a body; None without joints."""
    if not holds:
        return None
    parents = [hold for hold in holds if hold.side == 1] or holds
    anchor = tuple(float(x) for x in np.mean([hold.anchor for hold in parents], axis=0))
    return HeldBody(anchor, tuple(sorted({hold.other for hold in holds if hold.other})))


def _source_rigid_body(stage: Usd.Stage, prim: Usd.Prim, params: FractureParams, joints: list[str]) -> Issue:
    """The warning for a tagged prim that is a rigid body in the source (physics-ready assets: Newton's crates, a
    robot's links)."""
    from .author import HELD_BODY_MASS, STILL_BODY

    path = str(prim.GetPath())
    more = f", and its fragments weigh its physics:mass of {params.mass:g} kg together" if params.mass else ""
    local = {layer.identifier for layer in stage.GetLayerStack()}
    # An opinion on the prim itself in the scene's own layers is stronger than any variant's (one inside a variant,
    # as a processed output's selected seed variant has, is not).
    overridden = HELD_BODY_MASS if joints else STILL_BODY
    stuck = [name for name in overridden
             if any(spec.layer.identifier in local and spec.path.GetPrimPath() == prim.GetPath()
                    and not spec.path.ContainsPrimVariantSelection()
                    for spec in prim.GetAttribute(name).GetPropertyStack(Usd.TimeCode.Default()))]
    if joints:  # a robot's link (Newton's ant): the fragment where the joints hold it becomes the link
        listed = joints[0] + (", …" if len(joints) > 1 else "")
        names = f"{len(joints)} {'joint names' if len(joints) == 1 else 'joints name'} it ({listed})"
        if stuck:
            return Issue(WARNING, "source-rigid-body", path, f"is a rigid body in the source (PhysicsRigidBodyAPI), "
                         f"{names}, and it authors {' and '.join(stuck)} itself, which the seed variants cannot "
                         "override: in them it is the fragment where its joints hold it, with the whole link's "
                         f"{' and '.join(stuck)}; author them in a weaker layer (a reference) or use "
                         f"physics:density{more}")
        return Issue(WARNING, "source-rigid-body", path, f"is a rigid body in the source (PhysicsRigidBodyAPI) and "
                     f"{names}: in its seed variants it is the fragment where they hold it, with that fragment's "
                     "mass, and the other fragments are bonded to it and do not collide with the bodies the joints "
                     f"join it to{more}")
    if stuck:
        return Issue(WARNING, "source-rigid-body", path, f"is a rigid body in the source (PhysicsRigidBodyAPI) and "
                     f"authors {' and '.join(stuck)} itself, which the seed variants cannot override: remove "
                     "PhysicsRigidBodyAPI from it (the intact variant makes it one), or engines simulate it beside "
                     f"its fragments{more}")
    settings = ", ".join(f"{name} = {str(value).lower()}" for name, value in STILL_BODY.items())
    return Issue(WARNING, "source-rigid-body", path, f"is a rigid body in the source (PhysicsRigidBodyAPI): its seed "
                 f"variants set {settings} on it so that only its fragments simulate{more}")


_LAYER_PROBLEMS = {"ErrorInvalidSublayerPath": "missing-sublayer", "ErrorInvalidAssetPath": "unreadable-layer"}


def composition_issues(stage: Usd.Stage) -> list[Issue]:
    """Layers that could not be loaded (missing or corrupt sublayers, references, payloads), as
    warnings on the prim that brought them in ("" for the stage's own sublayers): what they held is simply
    absent, and the prims that needed it say so."""
    issues = []
    for error in stage.GetCompositionErrors():
        site = str(error.rootSite.path) if getattr(error, "rootSite", None) else ""
        issues.append(Issue(WARNING, _LAYER_PROBLEMS.get(type(error).__name__, "composition-error"),
                            site if site.startswith("/") and site != "/" else "",
                            " ".join(str(error).split()).rstrip(".")))
    return issues


def _unreadable_material(material: str, prim: str, composition: list[Issue]) -> list[Issue]:
    """A warning on the tagged prim when its bound material, or what composes it, failed to load (e.g. a .mtlx
    reference, which pip's usd-core cannot read): the fragments' Exterior material still references it."""
    reasons = [issue.message for issue in composition if issue.prim and (
        issue.prim == material or material.startswith(issue.prim + "/") or issue.prim.startswith(material + "/"))]
    if not reasons:
        return []
    return [Issue(WARNING, "unreadable-material", prim, f"its bound material {material} cannot be read here "
                  f"({reasons[0]}); the fragments' Exterior material still references {material}, so it resolves "
                  "wherever that can be read")]


def missing_textures(stage: Usd.Stage, prim: Usd.Prim, meshes: list[SourceMesh]) -> list[Issue]:
    """Warnings for asset paths (textures, cards) on the tagged prim, its meshes and their bound
    materials that do not resolve: the fragments keep the references, which render as missing."""
    roots = [prim] + [m.GetPrim() for m in (UsdShade.MaterialBindingAPI(stage.GetPrimAtPath(mesh.path))
                                            .ComputeBoundMaterial()[0] for mesh in meshes) if m]
    found = {}
    for root in roots:
        for child in Usd.PrimRange(root, Usd.TraverseInstanceProxies(Usd.PrimDefaultPredicate)):
            for attribute in child.GetAttributes():
                if attribute.GetTypeName() != Sdf.ValueTypeNames.Asset:
                    continue
                value = attribute.Get()
                if value and value.path and not value.resolvedPath:
                    found[str(attribute.GetPath())] = value.path
    return [Issue(WARNING, "missing-texture", str(prim.GetPath()), f"{name} = @{asset}@ does not resolve; the "
                  "fragments keep the reference") for name, asset in sorted(found.items())]


def _uncarried_uv_sets(stage: Usd.Stage, prim: str, meshes: list[SourceMesh]) -> list[Issue]:
    """The fracture carries one UV set (primvars:st) onto the fragments: name the others."""
    names = sorted(f"{mesh.path}.{primvar.GetName()}" for mesh in meshes
                   for primvar in UsdGeom.PrimvarsAPI(stage.GetPrimAtPath(mesh.path)).GetPrimvars()
                   if primvar.GetTypeName().role == "TextureCoordinate" and primvar.GetPrimvarName() != "st")
    if not names:
        return []
    listed = ", ".join(names)
    more = f"1 more UV set ({listed}) is" if len(names) == 1 else f"{len(names)} more UV sets ({listed}) are"
    return [Issue(WARNING, "uv-sets-dropped", prim, f"only primvars:st is carried onto the fragments; {more} not")]


def _mesh_time(prim: Usd.Prim, time: Usd.TimeCode) -> Usd.TimeCode:
    """The time to read meshes at: `time`, unless it is the default time and some mesh's points are
    only time-sampled (no default value), then the first time sample."""
    if not time.IsDefault():
        return time
    firsts = []
    for child in Usd.PrimRange(prim, Usd.TraverseInstanceProxies(Usd.PrimDefaultPredicate)):
        if child.IsA(UsdGeom.Mesh):
            points = UsdGeom.Mesh(child).GetPointsAttr()
            if points.GetNumTimeSamples() and points.Get(Usd.TimeCode.Default()) is None:
                firsts.append(points.GetTimeSamples()[0])
    return Usd.TimeCode(min(firsts)) if firsts else time




def tag_candidates(scene: str | Usd.Stage) -> list[dict]:
    """Where a scene nobody tagged could be tagged: per visible rendered Mesh (with faces) or implicit solid, its
    outermost taggable ancestor of kind component, else its nearest taggable ancestor; with all the meshes, their
    faces and the shapes under it (what tagging it would fracture), in stage order. Geometry with no taggable
    ancestor comes last, each with the `problem` that keeps it from being tagged and what to change. `scene`: a
    path, or a stage already open."""
    stage = scene if isinstance(scene, Usd.Stage) else open_stage(scene)
    holders: list[str] = []
    geometry: list[tuple[str, int | None]] = []  # (path, faces; None for an implicit shape)
    blocked = []
    for prim in Usd.PrimRange(stage.GetPseudoRoot(), Usd.TraverseInstanceProxies(Usd.PrimDefaultPredicate)):
        if not is_rendered_geometry(prim, Usd.TimeCode.Default()):
            continue
        faces = len(UsdGeom.Mesh(prim).GetFaceVertexCountsAttr().Get() or []) if prim.IsA(UsdGeom.Mesh) else None
        if faces == 0:  # a placeholder (the asset validator's examples have them): nothing to fracture
            continue
        holder, ancestor = None, prim.GetParent()
        while not ancestor.IsPseudoRoot():
            if untaggable(ancestor) is None and (holder is None or Usd.ModelAPI(ancestor).GetKind() == "component"):
                holder = ancestor
            ancestor = ancestor.GetParent()
        if holder is None:
            blocked.append({"prim": str(prim.GetPath()), "problem": untaggable(prim)[1]})
            continue
        if str(holder.GetPath()) not in holders:
            holders.append(str(holder.GetPath()))
        geometry.append((str(prim.GetPath()), faces))
    found = []
    for holder in holders:  # a prim holding another's geometry too (Newton's /pick_scene) would fracture it all
        under = [faces for path, faces in geometry if path.startswith(holder + "/")]
        meshes = [faces for faces in under if faces is not None]
        found.append({"prim": holder, "meshes": len(meshes), "faces": sum(meshes), "shapes": len(under) - len(meshes)})
    return found + blocked


def inspect(scene: str) -> list[dict]:
    """Tagged prims with resolved parameters (or the problem) and existing fracture variants."""
    stage = open_stage(scene)
    prims, issues = find_tagged_prims(stage)
    entries = [{"prim": issue.prim, "problem": f"[{issue.code}] {issue.message}"} for issue in issues]
    for prim in prims:
        entry = {"prim": str(prim.GetPath())}
        try:
            entry["parameters"] = read_params(prim).as_dict()
        except PrimError as error:
            entry["problem"] = f"[{error.issue.code}] {error.issue.message}"
        variant_set = prim.GetVariantSets().GetVariantSet("fracture")
        if prim.GetVariantSets().HasVariantSet("fracture"):
            entry["variants"] = list(variant_set.GetVariantNames())
            entry["selection"] = variant_set.GetVariantSelection()
        entries.append(entry)
    return sorted(entries, key=lambda e: e["prim"])


def _display_color(stage: Usd.Stage, meshes: list[SourceMesh], time: Usd.TimeCode) -> tuple[float, ...] | None:
    """The mean of the source geometry's primvars:displayColor values, or None where none has one: the look of
    prims without a material (NVIDIA Newton's red crates), which the fragments' Exterior material then takes."""
    colors = []
    for mesh in meshes:
        primvar = UsdGeom.Gprim(stage.GetPrimAtPath(mesh.path)).GetDisplayColorPrimvar()
        values = primvar.ComputeFlattened(time) if primvar and primvar.HasValue() else None
        if values is not None and len(values):
            colors.append(np.asarray(values, dtype=np.float64).reshape(-1, 3).mean(axis=0))
    return tuple(float(c) for c in np.mean(colors, axis=0)) if colors else None


def _exterior_material(stage: Usd.Stage, meshes: list[SourceMesh], prim: str) -> tuple[str | None, Issue | None]:
    """The material the fragments' exterior faces get: the one bound to the source meshes.
    Per-face materials (GeomSubsets) are not carried through the fracture: warn and use the first."""
    found = []
    for mesh in meshes:
        mesh_prim = stage.GetPrimAtPath(mesh.path)
        material, _ = UsdShade.MaterialBindingAPI(mesh_prim).ComputeBoundMaterial()
        if material:
            found.append(str(material.GetPath()))
        subsets = UsdShade.MaterialBindingAPI(mesh_prim).GetMaterialBindSubsets()
        found += [str(m.GetPath()) for m in (UsdShade.MaterialBindingAPI(s.GetPrim()).ComputeBoundMaterial()[0]
                                            for s in subsets) if m]
    distinct = list(dict.fromkeys(found))
    if len(distinct) > 1:
        return distinct[0], Issue(WARNING, "several-materials", prim,
                                  f"its meshes use {len(distinct)} materials; fragments' exterior faces all get "
                                  f"{distinct[0]}")
    return (distinct[0] if distinct else None), None


@dataclass(frozen=True)
class OpenedScene:
    """A scene to fracture, and what its output can sublayer."""

    stage: Usd.Stage
    path: str | None  # the root layer's file; None when it is anonymous
    in_memory: bool  # anonymous or with unsaved edits: fractured as it is in memory
    files: tuple[str, ...]  # the other layers' files, sorted


def open_scene(scene) -> OpenedScene:
    """Open a path, or take an open stage. Unsaved edits outside the root layer (a sublayer, an
    anonymous layer, the session layer) could not be carried to the output: InputError saying so."""
    if not isinstance(scene, Usd.Stage) and not Path(scene).exists():
        raise InputError(f"{scene}: no such file")
    stage = scene if isinstance(scene, Usd.Stage) else open_stage(str(scene))
    root, session = stage.GetRootLayer(), stage.GetSessionLayer()
    if session and not session.empty:
        raise InputError("the stage's session layer holds edits, which the output cannot carry (it sublayers the "
                         "root layer): move them into the root layer, or clear the session layer")
    # USD makes an anonymous manifest for value clips that name none, and makes it again on every open.
    others = [layer for layer in stage.GetUsedLayers() if layer not in (root, session)
              and not (layer.anonymous and layer.identifier.endswith(":generated_manifest.usda"))]
    unsaved = sorted(layer.identifier for layer in others if layer.dirty or layer.anonymous)
    if unsaved:
        one = len(unsaved) == 1
        raise InputError(f"{', '.join(unsaved)} {'has' if one else 'have'} unsaved edits or no file on disk, so the "
                         f"output could not reproduce what was fractured: save {'it' if one else 'them'} first "
                         "(layer.Save())")
    files = sorted(layer.realPath for layer in others if layer.realPath and Path(layer.realPath).is_file())
    return OpenedScene(stage, None if root.anonymous else root.realPath, root.anonymous or root.dirty, tuple(files))
