"""Batch builds: the payload cache, libraries of files, shards, jobs from plain scripts, open stages, tag."""
import hashlib
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from pxr import Sdf, Usd, UsdGeom

import usdfrac
from usdfrac import cache, pipeline
from usdfrac.cli import main
from usdfrac.report import EXIT_INPUT_ERROR, EXIT_OK

from usd_helpers import ROOT, add_mesh, new_stage, tag_prim

from library import build_library  # samples/library.py


def folder_bytes(folder):
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(Path(folder).rglob("*")) if p.is_file()}


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


def cube_scene(path, cube_arrays, *, names=("A", "B"), cells=6, clustering="kmeans", save=True):
    points, triangles = cube_arrays
    stage = new_stage(path)
    for index, name in enumerate(names):
        prop = UsdGeom.Xform.Define(stage, f"/World/{name}").GetPrim()
        tag_prim(prop, cellCount=cells, groupCount=2, clustering=clustering)
        # Each prop its own solid (no two share payloads), so every prop is fractured.
        add_mesh(stage, f"/World/{name}/Geom", points * (1 + 0.1 * index), triangles)
    if save:
        stage.Save()
    return stage


def python_env():
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), str(ROOT / "tests"), str(ROOT / "samples"),
                                         env.get("PYTHONPATH", "")])
    return env


# ----------------------------------------------------------------------------------------------------- cache


def test_cache_key_changes_with_each_component(tmp_path, cube_arrays, monkeypatch):
    from usdfrac.discover import StageInfo, discover

    stage = cube_scene(tmp_path / "s.usda", cube_arrays, names=("A",), clustering="neural")
    (prim,), _ = discover(stage)
    info = StageInfo(1.0, 1.0, "Y")
    base, seeds = cache.prim_keys(prim, info)
    assert cache.prim_keys(prim, info) == (base, seeds)  # deterministic
    changed = {}
    moved = prim.meshes[0].__class__(**{**vars(prim.meshes[0]), "points": prim.meshes[0].points + 1e-6})
    changed["mesh"] = cache.prim_keys(prim.__class__(prim.path, prim.params, (moved,)), info)
    params = prim.params.__class__(**{**vars(prim.params), "cell_count": 7})
    changed["parameters"] = cache.prim_keys(prim.__class__(prim.path, params, prim.meshes), info)
    changed["units"] = cache.prim_keys(prim, StageInfo(0.01, 1.0, "Y"))
    monkeypatch.setattr(cache, "__version__", "9.9.9")
    changed["usdfrac version"] = cache.prim_keys(prim, info)
    monkeypatch.undo()
    installed = cache.dependency_versions()
    monkeypatch.setattr(cache, "dependency_versions", lambda: {**installed, "manifold3d": "0.0.1"})
    changed["dependency version"] = cache.prim_keys(prim, info)
    monkeypatch.undo()
    monkeypatch.setattr(cache, "_card_checksum", lambda: "0" * 64)
    changed["model checksum"] = cache.prim_keys(prim, info)
    monkeypatch.undo()
    for component, (whole, per_seed) in changed.items():
        assert whole != base and per_seed[0] != seeds[0], component
    # Another seed is another key; the interior material (bound outside the payload) is not in it.
    other = prim.params.__class__(**{**vars(prim.params), "seeds": (0, 1), "interior_material": "/Looks/Inside"})
    keys = cache.prim_keys(prim.__class__(prim.path, other, prim.meshes), info)[1]
    assert keys[0] == seeds[0] and keys[1] != seeds[0]


def test_fully_cached_run_does_no_work_and_no_torch(tmp_path, cube_arrays):
    """Neural clustering: the first run loads the model; the cached re-run (a fresh process) imports
    neither torch nor the extract/fracture stages, and writes the same bytes."""
    cube_scene(tmp_path / "scene.usda", cube_arrays, clustering="neural")
    first = usdfrac.process(tmp_path / "scene.usda")
    assert first.exit_code == EXIT_OK and [p.cache for p in first.prims] == ["miss", "miss"]
    before = folder_bytes(tmp_path)
    script = textwrap.dedent(f"""
        import json, sys
        import usdfrac
        report = usdfrac.process({str(tmp_path / 'scene.usda')!r})
        loaded = sorted(name for name in ("torch", "usdfrac.extract", "usdfrac.fracture", "usdfrac.cluster",
                                          "usdfrac.model") if name in sys.modules)
        print(json.dumps({{"loaded": loaded, "status": [(p.status, p.cache) for p in report.prims],
                           "exit": report.exit_code}}))
    """)
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=python_env(),
                          timeout=300)
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout.strip().splitlines()[-1])
    assert result == {"loaded": [], "status": [["cached", "hit"]] * 2, "exit": 0}
    assert folder_bytes(tmp_path) == before


def test_corrupt_entry_is_detected_and_rebuilt(tmp_path, cube_arrays):
    cube_scene(tmp_path / "scene.usda", cube_arrays)
    cache_dir = tmp_path / "cache"
    usdfrac.process(tmp_path / "scene.usda", cache_dir=cache_dir)
    outputs = folder_bytes(tmp_path / "scene.fractured_payloads")
    payloads = sorted(cache_dir.rglob("*.usdc"))
    records = sorted(cache_dir.rglob("*.json"))
    assert len(payloads) == len(records) == 4  # per prim: its seed payload and its intact payload
    by_prim = {}  # one damaged entry per prim: a flipped byte in A's payload, B's record truncated
    for record in records:
        by_prim.setdefault(json.loads(record.read_text())["prim"], record)
    (record_a, record_b), = [sorted(by_prim.values(), key=lambda r: json.loads(r.read_text())["prim"])]
    payload_a = record_a.with_suffix(".usdc")
    data = bytearray(payload_a.read_bytes())
    data[len(data) // 2] ^= 0xFF  # same size, other bytes: only the checksum can tell
    payload_a.write_bytes(bytes(data))
    record_b.write_text(record_b.read_text()[:20])  # a truncated record
    for path in (tmp_path / "scene.fractured_payloads").iterdir():
        path.write_bytes(b"garbage")  # the output's copies too: a hit must restore them
    report = usdfrac.process(tmp_path / "scene.usda", cache_dir=cache_dir)
    assert [p.cache for p in report.prims] == ["miss", "miss"] and [p.status for p in report.prims] == ["done"] * 2
    assert folder_bytes(tmp_path / "scene.fractured_payloads") == outputs
    for path in (tmp_path / "scene.fractured_payloads").iterdir():
        path.write_bytes(b"garbage")
    again = usdfrac.process(tmp_path / "scene.usda", cache_dir=cache_dir)
    assert [p.cache for p in again.prims] == ["hit", "hit"]
    assert folder_bytes(tmp_path / "scene.fractured_payloads") == outputs


def test_no_cache_and_force(tmp_path, cube_arrays):
    cube_scene(tmp_path / "scene.usda", cube_arrays, names=("A",))
    cache_dir = tmp_path / "cache"
    off = usdfrac.process(tmp_path / "scene.usda", cache=False, cache_dir=cache_dir)
    assert off.prims[0].cache == "off" and not cache_dir.exists()
    usdfrac.process(tmp_path / "scene.usda", cache_dir=cache_dir)
    forced = usdfrac.process(tmp_path / "scene.usda", cache_dir=cache_dir, force=True)
    assert (forced.prims[0].status, forced.prims[0].cache) == ("done", "miss")
    planned = usdfrac.process(tmp_path / "scene.usda", cache_dir=cache_dir, dry_run=True)
    assert (planned.prims[0].status, planned.prims[0].cache) == ("planned", "hit")


def test_fracture_modes_are_cached_for_other_parameters_of_the_same_pieces(tmp_path, cube_arrays, monkeypatch,
                                                                          caplog):
    """`impacts` solves the pieces' fracture modes (most of the default clustering's time): another groupCount or
    more seeds miss the payload cache but reuse the modes, and write the bytes of a run without any cache. A
    damaged modes file is computed again; --force computes them again too."""
    from usdfrac import modes

    scene = tmp_path / "scene.usda"
    stage = cube_scene(scene, cube_arrays, names=("A",), cells=24, clustering="impacts")
    cache_dir = tmp_path / "cache"
    assert usdfrac.process(scene, cache_dir=cache_dir).exit_code == EXIT_OK
    stored = sorted((cache_dir / "modes").rglob("*.npz"))
    assert len(stored) == 1
    prop = stage.GetPrimAtPath("/World/A")
    prop.GetAttribute("usdfrac:groupCount").Set(3)
    prop.GetAttribute("usdfrac:seeds").Set([0, 1, 2])
    stage.Save()
    solved = []
    real_guesses = modes.starting_guesses  # the first step of solving a graph's modes
    monkeypatch.setattr(modes, "starting_guesses", lambda *a, **k: solved.append(1) or real_guesses(*a, **k))

    def payloads(output):
        return folder_bytes(tmp_path / f"{output}_payloads")

    def processed(output, **options):
        solved.clear()
        report = usdfrac.process(scene, output=tmp_path / f"{output}.usda", **options)
        assert report.exit_code == EXIT_OK and [p.cache for p in report.prims] == ["miss" if options.get("cache", True)
                                                                                  else "off"]
        return payloads(output), len(solved)

    reference, solves = processed("fresh", cache=False)
    assert solves == 1
    assert processed("cached", cache_dir=cache_dir) == (reference, 0)  # the modes came from the cache
    data = bytearray(stored[0].read_bytes())
    data[len(data) // 2] ^= 0xFF
    stored[0].write_bytes(bytes(data))
    prop.GetAttribute("usdfrac:groupCount").Set(4)
    stage.Save()
    reference, _ = processed("fresh4", cache=False)
    assert processed("damaged", cache_dir=cache_dir) == (reference, 1)
    assert "cached fracture modes" in caplog.text
    prop.GetAttribute("usdfrac:groupCount").Set(5)
    stage.Save()
    reference, _ = processed("fresh5", cache=False)
    assert processed("again", cache_dir=cache_dir) == (reference, 0)  # the damaged file was replaced
    assert processed("forced", cache_dir=cache_dir, force=True) == (reference, 1)


def test_worker_processes_share_the_modes_cache(tmp_path, cube_arrays):
    cube_scene(tmp_path / "scene.usda", cube_arrays, cells=24, clustering="impacts")
    report = usdfrac.process(tmp_path / "scene.usda", cache_dir=tmp_path / "cache", jobs=2)
    assert report.exit_code == EXIT_OK
    assert len(list((tmp_path / "cache" / "modes").rglob("*.npz"))) == 2  # one per prop, from the workers


def test_only_a_whole_set_of_modes_is_cached_and_a_wrong_one_is_a_miss(tmp_path):
    from usdfrac.modes import PieceGraphModes

    rng = np.random.default_rng(0)
    n = 30
    pairs = np.array([[i, i + 1] for i in range(n - 1)] + [[i, i + 5] for i in range(n - 5)])
    graph = (rng.uniform(0.5, 1.5, n), pairs, rng.uniform(0.2, 1.0, len(pairs)), rng.standard_normal((n, 3)))
    with cache.modes_cache_in(tmp_path):
        PieceGraphModes(*graph, count=6).leading(3)  # a prefix (`modes`): a run going on from it could differ
        assert not list(tmp_path.rglob("*.npz"))
        whole = PieceGraphModes(*graph, count=6).leading(6)
        (stored,) = tmp_path.rglob("*.npz")
        np.testing.assert_array_equal(PieceGraphModes(*graph, count=6).leading(6), whole)
        assert cache.load_modes(stored, n + 1) is None  # another graph's size
        assert cache.load_modes(stored, n).shape == (6, n)
        outlived = PieceGraphModes(*graph, count=7)
        outlived.leading(2)
    assert cache.modes_file([graph[0]], {}) is None  # outside modes_cache_in: no cache
    outlived.leading(7)  # a graph that outlives the block stores in the folder it was opened in
    assert len(list(tmp_path.rglob("*.npz"))) == 2


def test_prune_removes_the_entries_used_longest_ago_and_a_hit_counts_as_use(tmp_path, cube_arrays):
    cache_dir = tmp_path / "cache"
    points, triangles = cube_arrays
    for scale, name in enumerate(("old", "hit", "new")):  # three solids: three sets of entries
        cube_scene(tmp_path / f"{name}.usda", (points * (1 + scale), triangles), names=("A",))
    day = 86400.0
    for age, name in ((30, "old"), (20, "hit"), (10, "new")):  # processed 30, 20 and 10 days ago
        before = set(cache_dir.rglob("*"))
        assert usdfrac.process(tmp_path / f"{name}.usda", cache_dir=cache_dir).exit_code == EXIT_OK
        for path in set(cache_dir.rglob("*")) - before:
            if path.is_file():
                os.utime(path, (path.stat().st_atime - age * day, path.stat().st_mtime - age * day))
    assert cache.usage(cache_dir).entries == 6  # per prim a seed payload and an intact one, each with its record
    again = usdfrac.process(tmp_path / "hit.usda", cache_dir=cache_dir)  # a hit today
    assert [p.cache for p in again.prims] == ["hit"]
    size = cache.usage(cache_dir).size
    planned = cache.prune(cache_dir, unused_for=15 * day, dry_run=True)
    assert planned.entries == 2 and cache.usage(cache_dir).size == size  # "old" only; a dry run removes nothing
    assert cache.prune(cache_dir, unused_for=15 * day) == planned
    left = cache.usage(cache_dir)
    assert left == cache.CacheUse(4, size - planned.size)
    # One byte under: one entry goes, one of "new"'s (written 10 days ago), not "hit"'s (hit today).
    assert cache.prune(cache_dir, max_size=left.size - 1).entries == 1
    assert [p.cache for p in usdfrac.process(tmp_path / "hit.usda", cache_dir=cache_dir).prims] == ["hit"]
    assert [p.cache for p in usdfrac.process(tmp_path / "new.usda", cache_dir=cache_dir).prims] == ["miss"]
    for record in cache_dir.rglob("*.json"):  # no record outlives its payload
        assert record.with_suffix(".usdc").is_file()


def test_an_entry_pruned_while_a_build_restores_it_is_fractured_afresh(tmp_path, cube_arrays, monkeypatch):
    """`usdfrac cache` beside a build: the entry found at lookup is gone when it is copied. That prim failed
    (write-failed, exit 1); it is now a miss, fractured again, with the bytes of a build without a cache."""
    cache_dir = tmp_path / "cache"
    scene = cube_scene(tmp_path / "scene.usda", cube_arrays, names=("A",))
    assert usdfrac.process(scene.GetRootLayer().realPath, cache_dir=cache_dir).exit_code == EXIT_OK
    fresh = folder_bytes(tmp_path / "scene.fractured_payloads")
    for path in (tmp_path / "scene.fractured_payloads").iterdir():
        path.unlink()  # so that restoring must copy
    restore = cache.restore

    def pruned_meanwhile(entry, target):
        cache.prune(cache_dir, max_size=0)
        restore(entry, target)

    monkeypatch.setattr(cache, "restore", pruned_meanwhile)
    report = usdfrac.process(scene.GetRootLayer().realPath, cache_dir=cache_dir)
    assert report.exit_code == EXIT_OK and [(p.status, p.cache) for p in report.prims] == [("done", "miss")], \
        report.to_json()
    assert folder_bytes(tmp_path / "scene.fractured_payloads") == fresh


def test_cli_cache_says_what_it_holds_and_prunes(tmp_path, cube_arrays):
    cache_dir = tmp_path / "cache"
    assert "no cache yet" in run("cache", "--cache-dir", cache_dir).output
    cube_scene(tmp_path / "scene.usda", cube_arrays, names=("A",))
    usdfrac.process(tmp_path / "scene.usda", cache_dir=cache_dir)
    held = run("cache", "--cache-dir", cache_dir)
    assert held.exit_code == 0 and "2 entries" in held.output
    dry = run("cache", "--cache-dir", cache_dir, "--max-size", "0", "--dry-run")
    assert "would remove 2 entries" in dry.output and cache.usage(cache_dir).entries == 2
    pruned = run("cache", "--cache-dir", cache_dir, "--unused-for", "0s")
    assert "removed 2 entries" in pruned.output and cache.usage(cache_dir).entries == 0
    for option, value in (("--max-size", "5 apples"), ("--unused-for", "30")):
        bad = run("cache", "--cache-dir", cache_dir, option, value)
        assert bad.exit_code == 2 and "give" in bad.output


# ----------------------------------------------------------------------------------------------------- libraries


def test_expand_inputs_globs_and_own_outputs(tmp_path):
    for name in ("a/one.usda", "a/deep/two.usdc", "b/three.usd", "b/notes.txt", "x.fractured.usda",
                 "x.fractured_payloads/p.usdc", "x.fractured_source.usda"):
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text("")
    relative = [str(r) for _, r in pipeline.expand_inputs([tmp_path])]
    assert relative == ["a/deep/two.usdc", "a/one.usda", "b/three.usd"]
    assert [str(r) for _, r in pipeline.expand_inputs([tmp_path], include=["a/*"], exclude=["*.usdc"])] == \
        ["a/one.usda"]
    scenes = pipeline.expand_inputs([tmp_path])
    shards = [pipeline.select_shard(scenes, (i, 2)) for i in (1, 2)]
    assert sorted(shards[0] + shards[1]) == scenes and not set(shards[0]) & set(shards[1])
    with pytest.raises(usdfrac.InputError):
        pipeline.expand_inputs([tmp_path], include=["*.nothing"])


@pytest.fixture(scope="module")
def library(tmp_path_factory):
    folder = tmp_path_factory.mktemp("library")
    build_library(folder / "assets", files=4, props=2, cells=5, groups=2)
    return folder


@pytest.fixture(scope="module")
def serial_bytes(library):
    """The library fractured serially (the reference for every other way of running it)."""
    serial = pipeline.process_many([library / "assets"], output=library / "serial", jobs=1, cache=False)
    assert serial.exit_code == EXIT_OK and len(serial.reports) == 4 and len(serial.prims) == 8
    return folder_bytes(library / "serial")


def test_library_bytes_identical_for_jobs_and_shards(library, serial_bytes):
    """-o mirrors the input tree; the bytes do not depend on the job count or on sharding."""
    assets = library / "assets"
    written = serial_bytes
    assert "set_1/props_01.fractured.usda" in written and "props_00.fractured.usda" in written
    parallel = pipeline.process_many([assets], output=library / "parallel", jobs=2, cache=False)
    assert [p.status for p in parallel.prims] == ["done"] * 8
    assert folder_bytes(library / "parallel") == written
    for index in (1, 2):
        shard = pipeline.process_many([assets], output=library / "sharded", shard=(index, 2), cache=False)
        assert len(shard.reports) == 2
    assert folder_bytes(library / "sharded") == written
    stage = Usd.Stage.Open(str(library / "serial" / "set_1" / "props_01.fractured.usda"))
    prop = stage.GetPrimAtPath("/World/Prop_00")
    prop.GetVariantSets().SetSelection("fracture", "seed_0")
    assert stage.GetPrimAtPath("/World/Prop_00/Fracture/Group_000")


def test_touching_one_file_recomputes_only_its_prims(library, tmp_path):
    import shutil

    assets = tmp_path / "assets"
    shutil.copytree(library / "assets", assets)
    cold = pipeline.process_many([assets], output=tmp_path / "out")
    assert {p.cache for p in cold.prims} == {"miss"}
    touched = assets / "set_2" / "props_02.usdc"
    layer = Sdf.Layer.FindOrOpen(str(touched))
    layer.GetAttributeAtPath("/World/Prop_01.usdfrac:cellCount").default = 6
    layer.Save()
    again = pipeline.process_many([assets], output=tmp_path / "out")
    misses = {(Path(r.inputs[0]["path"]).name, p.prim) for r in again.reports for p in r.prims if p.cache == "miss"}
    assert misses == {("props_02.usdc", "/World/Prop_01")}
    assert sum(p.cache == "hit" for p in again.prims) == 7


def test_cli_library_run(library, tmp_path):
    result = CliRunner().invoke(main, ["process", str(library / "assets"), "-o", str(tmp_path / "out"), "-j", "1",
                                       "--include", "set_1/*", "--report", str(tmp_path / "new" / "r.json")])
    assert result.exit_code == 0, result.output
    lines = [line for line in result.stdout.splitlines() if line.startswith(("done", "cached"))]
    assert len(lines) == 2 and all("props_01.usdc" in line for line in lines)  # one line per prim
    report = json.loads((tmp_path / "new" / "r.json").read_text())
    assert report["exit_code"] == 0 and len(report["scenes"]) == 1


# ----------------------------------------------------------------------------------------------------- jobs


@pytest.mark.parametrize("how", ["script", "module", "embedded"])
def test_jobs_2_never_reruns_the_callers_module(tmp_path, cube_arrays, how):
    """A script without a main guard, run as a file, as a module (-m) and as if embedded in a DCC
    (sys.executable is the host application, which must never be started)."""
    cube_scene(tmp_path / "scene.usda", cube_arrays)
    host = tmp_path / "dcc-host"
    host.write_text(f"#!/bin/sh\necho started >> {tmp_path / 'host-started'}\nexit 1\n")
    host.chmod(0o755)
    (tmp_path / "caller.py").write_text(textwrap.dedent(f"""
        import sys
        with open({str(tmp_path / 'runs')!r}, "a") as handle:
            handle.write("ran\\n")  # once per execution of this module
        if {how == 'embedded'}:
            sys.executable = {str(host)!r}
        import usdfrac
        report = usdfrac.process({str(tmp_path / 'scene.usda')!r}, jobs=2, cache=False)
        print("RESULT", report.exit_code, [p.status for p in report.prims])
    """))
    command = [sys.executable, "-m", "caller"] if how == "module" else [sys.executable, "caller.py"]
    done = subprocess.run(command, cwd=tmp_path, capture_output=True, text=True, env=python_env(), timeout=300)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip().splitlines()[-1] == "RESULT 0 ['done', 'done']"
    assert (tmp_path / "runs").read_text() == "ran\n"
    assert not (tmp_path / "host-started").exists()


EMBEDDING_HOST = r"""
#include <Python.h>
#include <stdio.h>
/* A minimal DCC: Python embedded in another program, so sys.executable is this program. */
int main(int argc, char **argv) {
    FILE *log = fopen(getenv("HOST_LOG"), "a");
    fprintf(log, "started with %d arguments\n", argc);
    fclose(log);
    if (argc != 2) return 4;  /* started as a worker: never */
    PyConfig config;
    PyConfig_InitPythonConfig(&config);
    PyConfig_SetBytesString(&config, &config.program_name, argv[0]);
    PyStatus status = Py_InitializeFromConfig(&config);
    PyConfig_Clear(&config);
    if (PyStatus_Exception(status)) return 2;
    FILE *script = fopen(argv[1], "r");
    int failed = PyRun_SimpleFile(script, argv[1]);
    fclose(script);
    return Py_FinalizeEx() < 0 ? 3 : failed;
}
"""


def test_jobs_2_from_a_real_embedded_interpreter(tmp_path, cube_arrays):
    """Python embedded in a compiled host program (as in Maya or Houdini): the workers run a real Python."""
    import shutil
    import sysconfig

    compiler = shutil.which("cc") or shutil.which("gcc")
    include, libdir = sysconfig.get_config_var("INCLUDEPY"), sysconfig.get_config_var("LIBDIR")
    if not (compiler and sysconfig.get_config_var("Py_ENABLE_SHARED") and include and
            (Path(include) / "Python.h").exists()):
        pytest.skip("needs a C compiler and a shared libpython with its headers")
    (tmp_path / "host.c").write_text(EMBEDDING_HOST)
    host = tmp_path / "dcc"
    subprocess.run([compiler, str(tmp_path / "host.c"), f"-I{include}", f"-L{libdir}",
                    f"-lpython{sysconfig.get_config_var('VERSION')}", f"-Wl,-rpath,{libdir}", "-o", str(host)],
                   check=True, timeout=120)
    cube_scene(tmp_path / "scene.usda", cube_arrays)
    (tmp_path / "tool.py").write_text(textwrap.dedent(f"""
        import sys
        assert sys.executable == {str(host)!r}, sys.executable
        import usdfrac
        report = usdfrac.process({str(tmp_path / 'scene.usda')!r}, jobs=2, cache=False)
        print("RESULT", report.exit_code, [p.status for p in report.prims])
    """))
    env = python_env()
    site = [path for path in sys.path if path.endswith("site-packages")]
    env["PYTHONPATH"] = os.pathsep.join([env["PYTHONPATH"], *site])
    env["HOST_LOG"] = str(tmp_path / "host.log")
    done = subprocess.run([str(host), str(tmp_path / "tool.py")], capture_output=True, text=True, env=env,
                          timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr
    assert done.stdout.strip().splitlines()[-1] == "RESULT 0 ['done', 'done']"
    assert (tmp_path / "host.log").read_text() == "started with 2 arguments\n"  # only by us, never as a worker


def test_worker_python_is_a_python(monkeypatch, tmp_path):
    assert Path(pipeline.worker_python()).name.startswith("python")
    monkeypatch.setattr(sys, "executable", str(tmp_path / "maya"))
    assert Path(pipeline.worker_python()).name.startswith("python")
    monkeypatch.setenv("USDFRAC_PYTHON", "/opt/dcc/bin/mayapy")
    assert pipeline.worker_python() == "/opt/dcc/bin/mayapy"


# ----------------------------------------------------------------------------------------------------- open stages


def test_anonymous_stage_is_exported_as_fractured(tmp_path, cube_arrays):
    stage = cube_scene(None, cube_arrays, names=("A",), save=False)
    with pytest.raises(usdfrac.InputError, match="anonymous"):
        usdfrac.process(stage)
    report = usdfrac.process(stage, output=tmp_path / "out.usda")
    assert report.exit_code == EXIT_OK, report.to_json()
    snapshot = tmp_path / "out_source.usda"
    assert report.inputs[0]["path"] == str(snapshot)
    assert report.inputs[0]["sha256"] == hashlib.sha256(snapshot.read_bytes()).hexdigest()
    result = Usd.Stage.Open(str(tmp_path / "out.usda"))
    prop = result.GetPrimAtPath("/World/A")
    assert prop and prop.GetVariantSets().GetVariantSet("fracture").GetVariantNames() == ["intact", "seed_0"]
    prop.GetVariantSets().SetSelection("fracture", "seed_0")
    assert result.GetPrimAtPath("/World/A/Fracture/Group_000")


def test_dirty_stage_fractures_its_unsaved_state(tmp_path, cube_arrays):
    (tmp_path / "assets").mkdir()
    stage = cube_scene(tmp_path / "assets" / "scene.usda", cube_arrays, names=("A",))
    on_disk = (tmp_path / "assets" / "scene.usda").read_bytes()
    stage.GetPrimAtPath("/World/A").GetAttribute("usdfrac:cellCount").Set(9)  # unsaved
    report = usdfrac.process(stage, output=tmp_path / "out" / "scene.fractured.usda")
    assert report.exit_code == EXIT_OK
    assert (tmp_path / "assets" / "scene.usda").read_bytes() == on_disk
    snapshot = tmp_path / "out" / "scene.fractured_source.usda"
    assert report.inputs[0] == {"path": str(snapshot), "sha256": hashlib.sha256(snapshot.read_bytes()).hexdigest(),
                                "inMemory": str(tmp_path / "assets" / "scene.usda")}
    assert report.prims[0].parameters["cellCount"] == 9
    result = Usd.Stage.Open(str(tmp_path / "out" / "scene.fractured.usda"))
    assert result.GetPrimAtPath("/World/A").GetAttribute("usdfrac:cellCount").Get() == 9


def test_unsaved_sublayer_is_refused(tmp_path, cube_arrays):
    cube_scene(tmp_path / "base.usda", cube_arrays, names=("A",))
    top = Sdf.Layer.CreateNew(str(tmp_path / "top.usda"))
    top.subLayerPaths.append("./base.usda")
    top.Save()
    stage = Usd.Stage.Open(str(tmp_path / "top.usda"))
    Sdf.Layer.FindOrOpen(str(tmp_path / "base.usda")).GetPrimAtPath("/World/A").SetInfo("documentation", "edit")
    with pytest.raises(usdfrac.InputError, match="base.usda has unsaved edits"):
        usdfrac.process(stage)
    Sdf.Layer.FindOrOpen(str(tmp_path / "base.usda")).Reload(force=True)


# ----------------------------------------------------------------------------------------------------- tag & CLI


def untagged(tmp_path, cube_arrays, names=("Crate_1", "Crate_2", "Barrel")):
    points, triangles = cube_arrays
    stage = new_stage(tmp_path / "scene.usda")
    for name in names:
        UsdGeom.Xform.Define(stage, f"/World/{name}")
        add_mesh(stage, f"/World/{name}/Geom", points, triangles)
    stage.Save()
    return tmp_path / "scene.usda"


def test_tag_several_prims_globs_and_output_keeps_earlier_tags(tmp_path, cube_arrays):
    scene = untagged(tmp_path, cube_arrays)
    out = tmp_path / "tags.usda"
    result = run("tag", scene, "/World/Crate_*", "--cells", 6, "--groups", 2, "--clustering", "kmeans", "-o", out)
    assert result.exit_code == 0, result.output
    result = run("tag", scene, "/World/Barrel", "--cells", 7, "--groups", 3, "--strength", 5e5, "--min-fragment-size", 0.01,
                 "--levels", 2, "--collision", "convexDecomposition", "--repair", "strict", "--subdivision", "cage",
                 "--density", 700, "--seeds", "1,2", "-o", out)
    assert result.exit_code == 0, result.output
    entries = {e["prim"]: e["parameters"] for e in json.loads(run("inspect", out, "--json").output)}
    assert sorted(entries) == ["/World/Barrel", "/World/Crate_1", "/World/Crate_2"]  # -o kept the first call's
    assert entries["/World/Crate_2"]["cellCount"] == 6 and entries["/World/Crate_2"]["clustering"] == "kmeans"
    barrel = entries["/World/Barrel"]
    assert (barrel["cellCount"], barrel["strength"], barrel["minFragmentSize"], barrel["levels"],
            barrel["collisionApproximation"], barrel["repair"], barrel["subdivision"], barrel["density"],
            barrel["seeds"]) == (7, 5e5, 0.01, 2, "convexDecomposition", "strict", "cage", 700, [1, 2])


def test_tag_checks_values_before_writing(tmp_path, cube_arrays):
    scene = untagged(tmp_path, cube_arrays)
    before = scene.read_bytes()
    for args, message in (((scene, "/World/Barrel", "--cells", 0), "is outside 1..4096"),
                          ((scene, "/World/Barrel/Geom"), "is a Mesh"),
                          ((scene, "/World/Barrel", "--groups", 9, "--cells", 4), "is more than"),
                          ((scene, "/World/Barrel", "--interior-material", "/World/Crate_1"), "not a Material"),
                          ((scene, "/World/Nothing*"), "has no prim at /World/Nothing*")):
        result = run("tag", *args)
        assert result.exit_code == EXIT_INPUT_ERROR and message in result.output, (args, result.output)
    assert scene.read_bytes() == before
    other = tmp_path / "other.usda"
    Sdf.Layer.CreateNew(str(other)).Save()
    result = run("tag", scene, "/World/Barrel", "-o", other)
    assert result.exit_code == EXIT_INPUT_ERROR and "does not sublayer" in result.output


def test_cli_usage_errors_exit_2_before_any_work(tmp_path, cube_arrays):
    cube_scene(tmp_path / "scene.usda", cube_arrays, names=("A",))
    (tmp_path / "file").write_text("")
    for args in (("--seeds", "1,1"), ("--seeds", "-3"), ("--report", tmp_path / "file" / "r.json"),
                 ("--shard", "3/2")):
        result = run("process", tmp_path / "scene.usda", *args)
        assert result.exit_code == EXIT_INPUT_ERROR, (args, result.output)
    assert not (tmp_path / "scene.fractured.usda").exists()
    result = run("process", tmp_path / "scene.usda", "--report", tmp_path / "a" / "b" / "r.json")
    assert result.exit_code == 0 and (tmp_path / "a" / "b" / "r.json").is_file()
    assert result.stdout.startswith("done    /World/A")  # printed as the prim finished, no terminal needed


# ----------------------------------------------------------------------------------------------------- Dask


@pytest.mark.slow  # ~35 s, most of it two worker processes starting and importing usdfrac; CI runs it (-m slow)
def test_dask_cluster_writes_the_same_bytes(library, serial_bytes):
    """A local Dask cluster (two worker processes) started here, behind the same scheduler."""
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        with pipeline.dask_executor(cluster.scheduler_address) as executor:
            report = pipeline.process_many([library / "assets"], output=library / "dask", cache=False,
                                           executor=executor)
        workers = set(cluster.scheduler_info["workers"])
    assert report.exit_code == EXIT_OK and [p.status for p in report.prims] == ["done"] * 8 and len(workers) == 2
    assert folder_bytes(library / "dask") == serial_bytes  # a sibling of serial/: the same relative paths
    with pytest.raises(usdfrac.InputError, match="cannot reach the Dask scheduler"):
        with pipeline.dask_executor("tcp://127.0.0.1:9"):
            pass


def test_outputs_mirror_the_input_tree(tmp_path):
    for name in ("lib/set_1/a.usda", "lib/set_1/deep/b.usda", "other/c.usda"):
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text("#usda 1.0\n")
    one = pipeline.expand_inputs([tmp_path / "lib"])
    assert [p.relative_to(tmp_path / "out").as_posix() for p in pipeline.mirrored_outputs(one, tmp_path / "out")] \
        == ["set_1/a.fractured.usda", "set_1/deep/b.fractured.usda"]  # relative to the folder given
    both = pipeline.expand_inputs([tmp_path / "lib", tmp_path / "other" / "c.usda"])
    assert [p.relative_to(tmp_path / "out").as_posix() for p in pipeline.mirrored_outputs(both, tmp_path / "out")] \
        == ["lib/set_1/a.fractured.usda", "lib/set_1/deep/b.fractured.usda", "other/c.fractured.usda"]
    assert pipeline.mirrored_outputs(one, None)[0] == (tmp_path / "lib/set_1/a.fractured.usda").resolve()


def test_cli_cache_options(tmp_path, cube_arrays):
    cube_scene(tmp_path / "scene.usda", cube_arrays, names=("A",))
    result = run("process", tmp_path / "scene.usda", "--cache-dir", tmp_path / "c", "--report", tmp_path / "1.json")
    assert result.exit_code == 0 and len(list((tmp_path / "c" / "payloads").rglob("*.usdc"))) == 2  # seed, intact
    result = run("process", tmp_path / "scene.usda", "--cache-dir", tmp_path / "c", "--report", tmp_path / "2.json")
    assert result.stdout.startswith("cached  /World/A")
    run("process", tmp_path / "scene.usda", "--no-cache", "--report", tmp_path / "3.json")
    caches = [json.loads((tmp_path / f"{n}.json").read_text())["prims"][0]["cache"] for n in (1, 2, 3)]
    assert caches == ["miss", "hit", "off"]
