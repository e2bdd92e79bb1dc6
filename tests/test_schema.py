"""The UsdFracFractureAPI schema: generated files current, shipped copy equal, registration, fallbacks."""
import subprocess
import sys

from pxr import Usd

import usdfrac
from usdfrac import schema

from usd_helpers import ROOT


def test_generated_files_are_current():
    run = subprocess.run([sys.executable, str(ROOT / "schemas" / "generate.py"), "--check"],
                         capture_output=True, text=True)
    assert run.returncode == 0, run.stdout + run.stderr


def test_shipped_copy_equals_schemas_folder():
    for name in ("plugInfo.json", "generatedSchema.usda", "schema.usda"):
        shipped = (schema.plugin_path() / name).read_text()
        assert shipped == (ROOT / "schemas" / name).read_text(), name
    assert "@PLUG_INFO" not in (schema.plugin_path() / "plugInfo.json").read_text()


def test_registered_at_import_and_apply_works():
    assert usdfrac.SCHEMA_REGISTERED
    stage = Usd.Stage.CreateInMemory()
    prim = stage.DefinePrim("/Prop", "Xform")
    assert prim.ApplyAPI(schema.SCHEMA_NAME)
    assert prim.HasAPI(schema.SCHEMA_NAME)
    assert prim.GetAttribute("usdfrac:cellCount").Get() == 64


def test_python_fallbacks_mirror_the_registered_schema():
    definition = Usd.SchemaRegistry().FindAppliedAPIPrimDefinition(schema.SCHEMA_NAME)
    names = set(definition.GetPropertyNames())
    assert set(schema.FALLBACKS) | {schema.INTERIOR_MATERIAL_REL} == names
    for name, fallback in schema.FALLBACKS.items():
        value = definition.GetAttributeFallbackValue(name)
        value = list(value) if name == "usdfrac:seeds" else value
        assert value == fallback, name
    for name, tokens in schema.ALLOWED_TOKENS.items():
        allowed = definition.GetPropertyDefinition(name).GetMetadata("allowedTokens")
        assert tuple(allowed) == tokens, name


UNREGISTERED = """
from pxr import Sdf, Usd
layer = Sdf.Layer.CreateAnonymous(".usda")
layer.ImportFromString('#usda 1.0\\ndef Xform "Prop" (prepend apiSchemas = ["UsdFracFractureAPI"])\\n'
                       '{\\n    int usdfrac:cellCount = 12\\n}\\n')
stage = Usd.Stage.Open(layer)  # the registry is built now, before usdfrac is imported
import usdfrac
from usdfrac.discover import read_params
params = read_params(stage.GetPrimAtPath("/Prop"))
print(usdfrac.SCHEMA_REGISTERED, params.cell_count, params.group_count, list(params.seeds), params.clustering)
"""


def test_tag_reads_without_registration():
    """As in a DCC that opened a stage first: the tag composes, authored values read, and the
    fallbacks come from Python."""
    run = subprocess.run([sys.executable, "-c", UNREGISTERED], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    assert run.stdout.split() == ["False", "12", "8", "[0]", "physics"]
