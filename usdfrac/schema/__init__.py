"""The UsdFracFractureAPI schema: registration and the fallbacks mirrored in Python.

The schema is codeless (plugInfo.json + generatedSchema.usda, generated from schemas/schema.usda).
USD builds its schema registry once, when the first stage is opened, so `register()` runs at
`import usdfrac`. DCCs build the registry before user code runs: there, set PXR_PLUGINPATH_NAME to
`plugin_path()` (what `usdfrac plugin-path` prints) before the application starts.

When the schema is not registered the tag still composes and authored values read fine; only the
fallbacks are missing, so they are mirrored here (a test checks the two agree).
"""
from __future__ import annotations

import logging
from importlib import resources
from pathlib import Path

log = logging.getLogger(__name__)

SCHEMA_NAME = "UsdFracFractureAPI"

# attribute name -> fallback value, as in schema.usda
FALLBACKS: dict[str, object] = {
    "usdfrac:cellCount": 64,
    "usdfrac:groupCount": 8,
    "usdfrac:seeds": [0],
    "usdfrac:clustering": "physics",
    "usdfrac:siteDistribution": "uniform",
    "usdfrac:density": 1000.0,
    "usdfrac:strength": 1.0e6,
    "usdfrac:minFragmentSize": 0.005,
    "usdfrac:levels": 1,
    "usdfrac:collisionApproximation": "convexHull",
    "usdfrac:repair": "repair",
    "usdfrac:subdivision": "refined",
}


def uses_model(clustering: str) -> bool:
    """Whether a usdfrac:clustering method runs the neural network (needs torch and the shipped weights)."""
    return clustering in ("neural", "hybrid")


ALLOWED_TOKENS: dict[str, tuple[str, ...]] = {
    "usdfrac:clustering": ("physics", "impacts", "volume-impacts", "neural", "hybrid", "modes", "kmeans", "voronoi"),
    "usdfrac:siteDistribution": ("uniform",),
    "usdfrac:collisionApproximation": (
        "convexHull",
        "convexDecomposition",
        "boundingCube",
        "boundingSphere",
        "meshSimplification",
        "none",
    ),
    "usdfrac:repair": ("repair", "strict"),
    "usdfrac:subdivision": ("refined", "cage"),
}
INTERIOR_MATERIAL_REL = "usdfrac:interiorMaterial"


def plugin_path() -> Path:
    """Folder holding the schema's plugInfo.json (the value for PXR_PLUGINPATH_NAME)."""
    return Path(str(resources.files(__name__)))


def register() -> bool:
    """Register the schema plugin; True if the schema is usable for ApplyAPI afterwards."""
    from pxr import Plug, Usd

    Plug.Registry().RegisterPlugins(str(plugin_path()))
    registered = Usd.SchemaRegistry().FindAppliedAPIPrimDefinition(SCHEMA_NAME) is not None
    if not registered:
        log.warning(
            "%s could not be registered (a stage was opened before usdfrac was imported?); "
            "tags are still read with Python fallbacks. Set PXR_PLUGINPATH_NAME=%s to register it.",
            SCHEMA_NAME,
            plugin_path(),
        )
    return registered
