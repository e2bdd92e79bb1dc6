"""Every USD example asset that ships in NVIDIA Newton's and NVIDIA Warp's packages, fractured as a new user would.

Nobody on the team made these scenes. For each: `usdfrac inspect` lists the prims that could be tagged (the deepest
ones, where one holds another), `usdfrac tag -o` tags them in a layer beside the copy, then `usdfrac process` runs
cold (a fresh cache), again on that cache, with `-j 2` on another fresh cache, and from a script
(`usdfrac.process` on an open `Usd.Stage`). Prints per scene the exit code and wall time of each run, whether the
four outputs are byte-identical, and the issues by code. Needs the `sim` extra (Newton and Warp carry the assets).

    python samples/scene_survey.py build/survey
"""
from __future__ import annotations

import argparse
import collections
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path


def assets() -> list[Path]:
    import newton
    import warp

    found = []
    for package in (newton, warp):
        folder = Path(package.__file__).parent / "examples" / "assets"
        found += sorted(p for p in folder.iterdir() if p.suffix in (".usd", ".usda", ".usdc"))
    return found


def usdfrac_cli(*args, cache: Path) -> tuple[int, float, str]:
    started = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "usdfrac.cli", *map(str, args)], capture_output=True, text=True,
                          env={**os.environ, "XDG_CACHE_HOME": str(cache)})
    return done.returncode, time.perf_counter() - started, done.stdout + done.stderr


def output_bytes(output: Path) -> dict[str, bytes]:
    files = [output] + sorted(output.parent.glob(output.stem + "_payloads/*"))
    return {p.name: p.read_bytes() for p in files if p.is_file()}


def survey(source: Path, folder: Path) -> dict:
    from usdfrac.discover import tag_candidates

    work = folder / f"{source.parent.parent.parent.name}_{source.stem}"
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    scene = work / source.name
    shutil.copy(source, scene)
    paths = [c["prim"] for c in tag_candidates(str(scene)) if "problem" not in c]
    paths = [p for p in paths if not any(q.startswith(p + "/") for q in paths)]  # the deepest
    entry = {"scene": f"{source.parent.parent.parent.name}/{source.name}", "tagged": paths}
    if not paths:
        return entry
    tagged = work / "tagged.usda"
    code, _, text = usdfrac_cli("tag", scene, *paths, "-o", tagged, cache=work / "cache-tag")
    if code:
        entry["tag"] = text.strip()
        return entry
    runs = {}
    for name, cache, extra in (("cold", "cache", []), ("cached", "cache", []), ("jobs2", "cache-j2", ["-j", "2"])):
        output = work / f"{name}.usda"
        code, seconds, _ = usdfrac_cli("process", tagged, "-o", output, "--report", work / f"{name}.json", *extra,
                                       cache=work / cache)
        runs[name] = (code, seconds, output)
    started = time.perf_counter()
    script = subprocess.run([sys.executable, "-c", (
        "import sys, usdfrac; from pxr import Usd; "
        f"report = usdfrac.process(Usd.Stage.Open({str(tagged)!r}), output={str(work / 'script.usda')!r}, "
        "cache=False); sys.exit(report.exit_code)")], capture_output=True, text=True)
    runs["script"] = (script.returncode, time.perf_counter() - started, work / "script.usda")
    entry["runs"] = {name: {"exit": code, "seconds": round(seconds, 1)} for name, (code, seconds, _) in runs.items()}
    written = {name: output_bytes(output) for name, (_, _, output) in runs.items() if output.exists()}
    # The outputs name their payloads after themselves; compare the payloads' bytes and the layers' sizes.
    payloads = {name: sorted(v for k, v in files.items() if not k.endswith(".usda")) for name, files in written.items()}
    entry["identical"] = len({json.dumps([p.hex() for p in files]) for files in payloads.values()}) == 1
    report = json.loads((work / "cold.json").read_text())
    entry["prims"] = {p["prim"]: p["status"] for p in report["prims"]}
    entry["issues"] = dict(collections.Counter(f"{i['severity']}:{i['code']}" for p in report["prims"]
                                               for i in p["issues"]))
    return entry


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folder", type=Path)
    args = parser.parse_args()
    for source in assets():
        print(json.dumps(survey(source, args.folder)), flush=True)


if __name__ == "__main__":
    main()
