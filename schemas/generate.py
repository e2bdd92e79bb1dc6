"""Generate plugInfo.json and generatedSchema.usda from schemas/schema.usda.

Runs OpenUSD's own usdGenSchema (in the usd-core wheel from 25.5, needs jinja2), fills in the
@PLUG_INFO_*@ placeholders it leaves for a build system (left in, registration "succeeds" but every
attribute is silently missing), and copies the result into the package (usdfrac/schema/) so the
installed plugin ships it. Like usdGenSchema, unchanged files are not rewritten, and `--check`
fails when a generated file is stale, so CI catches a schema.usda edited without regenerating.

    python schemas/generate.py          # regenerate (writes only what changed)
    python schemas/generate.py --check  # exit 1 if anything is stale
"""
from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
PACKAGE_SCHEMA = HERE.parent / "usdfrac" / "schema"
GENERATED = ("plugInfo.json", "generatedSchema.usda")
PLACEHOLDERS = {
    "@PLUG_INFO_LIBRARY_PATH@": "",  # codeless: no shared library
    "@PLUG_INFO_RESOURCE_PATH@": ".",
    "@PLUG_INFO_ROOT@": ".",
}


def generate() -> dict[str, str]:
    """Run usdGenSchema in a scratch folder; return {file name: final text}."""
    with tempfile.TemporaryDirectory() as scratch:
        # It warns about C++ build files a codeless schema does not have: keep stderr for failures.
        run = subprocess.run(
            [sys.executable, "-m", "pxr.Usd.usdGenSchema", "-q", str(HERE / "schema.usda"), scratch],
            capture_output=True,
            text=True,
        )
        if run.returncode != 0:
            raise RuntimeError(f"usdGenSchema failed:\n{run.stderr}")
        texts = {name: (Path(scratch) / name).read_text() for name in GENERATED}
    plug_info = texts["plugInfo.json"]
    for placeholder, value in PLACEHOLDERS.items():
        plug_info = plug_info.replace(placeholder, value)
    if "@PLUG_INFO" in plug_info:
        raise RuntimeError("usdGenSchema left an unknown placeholder in plugInfo.json")
    # Plug accepts '#' comments, json does not: check it parses once they are stripped.
    json.loads(re.sub(r"^#.*$", "", plug_info, flags=re.M))
    texts["plugInfo.json"] = plug_info
    texts["schema.usda"] = (HERE / "schema.usda").read_text()
    return texts


def targets(texts: dict[str, str]) -> list[tuple[Path, str]]:
    """Every file that must hold the generated text: schemas/ and the package copy."""
    out = [(HERE / name, texts[name]) for name in GENERATED]
    out += [(PACKAGE_SCHEMA / name, text) for name, text in texts.items()]
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="fail if a generated file is stale")
    args = parser.parse_args(argv)
    stale = []
    for path, text in targets(generate()):
        if path.exists() and path.read_text() == text:
            continue
        stale.append(path)
        if not args.check:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(text)
            print(f"wrote {path.relative_to(HERE.parent)}")
    if args.check and stale:
        for path in stale:
            print(f"stale: {path.relative_to(HERE.parent)} (run: python schemas/generate.py)")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
