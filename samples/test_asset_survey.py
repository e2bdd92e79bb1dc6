"""The test assets that ship in NVIDIA Newton's, NVIDIA Warp's and omniverse-asset-validator's packages, as a new user
would meet them: usdfrac must answer each one with an exit code and a message, never a traceback.

These are the packages' own regression inputs (negative scales, tet meshes, articulations, and the validator's
capability examples, several of which are deliberately malformed layers). For each file: `usdfrac inspect`, then,
where it lists prims that could be tagged (the deepest ones), `usdfrac tag -o --cells 16` and one cold
`usdfrac process`. The files are read where they are installed (what they reference resolves); everything written
goes under FOLDER. Prints one JSON line per file (exit codes, seconds, issues by code) and a summary; exits 1 when
any run hit an internal error (exit 3) or printed a traceback. Needs the `sim` and `dev` extras (the validator is a
dev dependency).

    python samples/test_asset_survey.py build/test-assets
"""
from __future__ import annotations

import argparse
import collections
import json
import shutil
import sys
from pathlib import Path

from scene_survey import usdfrac_cli

INTERNAL = 3


def test_assets() -> list[Path]:
    import newton
    import omni.capabilities
    import warp

    folders = [Path(newton.__file__).parent / "tests" / "assets", Path(warp.__file__).parent / "tests" / "assets",
               Path(omni.capabilities.__file__).parent / "resources" / "examples"]
    return sorted(p for folder in folders for p in folder.rglob("*") if p.suffix in (".usd", ".usda", ".usdc"))


def survey(source: Path, root: Path, folder: Path) -> dict:
    from usdfrac.discover import tag_candidates
    from usdfrac.report import InputError

    name = source.relative_to(root)
    work = folder / str(name.with_suffix("")).replace("/", "_")
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    scene = source  # in place, so that what it references resolves: every write goes to `work` (tag -o, process -o)
    entry = {"scene": str(name)}
    code, _, text = usdfrac_cli("inspect", scene, cache=work / "cache")
    entry["inspect"] = code
    crashed = [text] if "Traceback" in text else []
    try:
        paths = [c["prim"] for c in tag_candidates(str(scene)) if "problem" not in c]
    except InputError as error:  # what inspect said too: the layer does not open
        entry["refused"] = str(error).splitlines()[0][:200]
        paths = []
    paths = [p for p in paths if not any(q.startswith(p + "/") for q in paths)]
    entry["tagged"] = paths
    if paths:
        tagged = work / "tagged.usda"
        code, _, text = usdfrac_cli("tag", scene, *paths, "--cells", "16", "-o", tagged, cache=work / "cache")
        crashed += [text] if "Traceback" in text else []
        entry["tag"] = code
        if code == 0:
            code, seconds, text = usdfrac_cli("process", tagged, "-o", work / "out.usda", "--report",
                                              work / "report.json", cache=work / "cache")
            crashed += [text] if "Traceback" in text else []
            entry["process"], entry["seconds"] = code, round(seconds, 1)
            if (work / "report.json").exists():
                report = json.loads((work / "report.json").read_text())
                entry["issues"] = dict(collections.Counter(f"{i['severity']}:{i['code']}" for p in report["prims"]
                                                           for i in p["issues"]))
    entry["crashed"] = [t.strip().splitlines()[-1][:300] for t in crashed]
    return entry


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folder", type=Path)
    args = parser.parse_args()
    sources = test_assets()
    root = Path(*Path(sources[0]).parts[:next(i for i, p in enumerate(sources[0].parts) if p == "site-packages") + 1])
    summary = collections.Counter()
    bad = 0
    for source in sources:
        entry = survey(source, root, args.folder)
        print(json.dumps(entry), flush=True)
        codes = [entry.get(k) for k in ("inspect", "tag", "process") if k in entry]
        bad += INTERNAL in codes or bool(entry["crashed"])
        summary["fractured" if entry.get("process") == 0 else "refused" if "refused" in entry or
                any(c for c in codes) else "nothing to tag"] += 1
    print(json.dumps({"files": len(sources), **summary, "internal errors or tracebacks": bad}))
    sys.exit(1 if bad else 0)


if __name__ == "__main__":
    main()
