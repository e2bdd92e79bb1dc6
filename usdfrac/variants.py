"""Variant selection layers: a fractured scene seen with one variant chosen, for importers that
cannot pick a variant themselves (Blender's USD importer has no variant option).

`select_variant` writes a small layer that sublayers the scene and selects the variant on every
prim with a `fracture` variant set; `flatten=True` writes the composed result as one
self-contained layer instead (payloads, references and sublayers baked in).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from pxr import Sdf, Usd, UsdGeom

from .author import VARIANT_SET, _relative, atomic_export
from .report import InputError

LAYER_METADATA = ("defaultPrim", "metersPerUnit", "upAxis", "kilogramsPerUnit")


@dataclass
class Selection:
    output: Path
    selected: list[str] = field(default_factory=list)  # prims whose variant was set
    missing: list[str] = field(default_factory=list)  # fractured prims without that variant (left as they are)


def default_view_path(scene: Path, variant: str) -> Path:
    """props.fractured.usda + seed_0 -> props.fractured.seed_0.usda beside it."""
    return scene.with_name(f"{scene.stem}.{variant}.usda")


def fractured_prims(stage: Usd.Stage) -> list[Usd.Prim]:
    """Prims that carry the `fracture` variant set (instance proxies cannot take a selection)."""
    return [prim for prim in stage.Traverse() if prim.GetVariantSets().HasVariantSet(VARIANT_SET)]


def select_variant(scene: str | Path, variant: str, *, output: str | Path | None = None,
                   flatten: bool = False) -> Selection:
    """Write a layer that selects `variant` of the `fracture` variant set on every prim that has it.

    Raises InputError when the scene cannot be opened, no prim has that variant, or `output` is
    one of the scene's own layers (inputs are never overwritten)."""
    from .discover import open_stage

    scene = Path(scene)
    stage = open_stage(str(scene))
    target = Path(output) if output else default_view_path(scene, variant)
    inputs = {Path(layer.realPath).resolve() for layer in stage.GetUsedLayers() if layer.realPath}
    if target.resolve() in inputs:
        raise InputError(f"{target} is a layer of {scene}; choose another output path")
    prims = fractured_prims(stage)
    if not prims:
        raise InputError(f"{scene} has no prim with a '{VARIANT_SET}' variant set (run `usdfrac process` first)")
    selection = Selection(target)
    for prim in prims:
        names = prim.GetVariantSets().GetVariantSet(VARIANT_SET).GetVariantNames()
        (selection.selected if variant in names else selection.missing).append(str(prim.GetPath()))
    if not selection.selected:
        available = sorted({name for prim in prims
                            for name in prim.GetVariantSets().GetVariantSet(VARIANT_SET).GetVariantNames()})
        raise InputError(f"no fractured prim of {scene} has the variant {variant!r}; "
                         f"available: {', '.join(available)}")

    root = stage.GetRootLayer()
    if flatten:
        session = stage.GetSessionLayer()
        with Usd.EditContext(stage, session):
            for path in selection.selected:
                stage.GetPrimAtPath(path).GetVariantSets().SetSelection(VARIANT_SET, variant)
        layer = stage.Flatten()
    else:
        layer = Sdf.Layer.CreateAnonymous(target.name)
        layer.subLayerPaths.append(_relative(root.realPath, target.parent))
        for path in selection.selected:
            Sdf.CreatePrimInLayer(layer, path).variantSelections[VARIANT_SET] = variant
    for key in LAYER_METADATA:
        if root.pseudoRoot.HasInfo(key) and not layer.pseudoRoot.HasInfo(key):
            layer.pseudoRoot.SetInfo(key, root.pseudoRoot.GetInfo(key))
    if not layer.pseudoRoot.HasInfo("upAxis"):  # a stage's fallback, made explicit for importers
        layer.pseudoRoot.SetInfo("upAxis", UsdGeom.GetStageUpAxis(stage))
    atomic_export(layer, target)
    return selection
