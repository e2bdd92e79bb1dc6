"""usdfrac: prefracture tagged USD prims into physics-aware geometry collections.

Importing usdfrac registers the UsdFracFractureAPI schema, so import it before opening any stage.

    import usdfrac
    report = usdfrac.process("scene.usda", seeds=[0, 1])   # or an open Usd.Stage
    print(report.exit_code, report.to_json())
    batch = usdfrac.process_many(["assets/"], output="build/fractured", jobs=4)   # a library of files
"""
__version__ = "0.8.2"

from .schema import register as _register_schema

SCHEMA_REGISTERED = _register_schema()

from .author import tag  # noqa: E402  (after registration, on purpose)
from .discover import inspect  # noqa: E402
from .pipeline import process, process_many  # noqa: E402
from .report import BatchReport, InputError, Issue, PrimResult, Report  # noqa: E402

__all__ = ["process", "process_many", "tag", "inspect", "Report", "BatchReport", "PrimResult", "Issue", "InputError",
           "SCHEMA_REGISTERED"]
