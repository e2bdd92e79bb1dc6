"""Data safety (issue 14): usdfrac never loses or corrupts the user's data. One test per promise, named after
it (README, "Data safety"). Signals, orphans and concurrent writers use real subprocesses with bounded waits;
a full disk is a real EFBIG from RLIMIT_FSIZE."""
import hashlib
import json
import math
import os
import re
import resource
import shutil
import signal
import stat
import subprocess
import sys
import threading
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from manifold3d import Manifold
from pxr import Sdf, Usd, UsdGeom, Vt

import usdfrac
from usdfrac import author, files, pipeline, workers
from usdfrac.cli import main
from usdfrac.report import EXIT_INPUT_ERROR, EXIT_INTERNAL_ERROR, EXIT_OK, EXIT_PRIM_FAILED, InputError

from usd_helpers import ROOT, add_mesh, manifold_arrays, new_stage, tag_prim

CLI = [sys.executable, "-m", "usdfrac.cli"]


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


def props_scene(path: Path, names=("A", "B"), *, cells=6, seeds=(0,), shape=None, clustering="kmeans"):
    """A scene of small tagged props (kmeans: no torch), saved at `path`."""
    points, triangles = manifold_arrays(shape or Manifold.cube([2, 1, 1], center=True))
    path.parent.mkdir(parents=True, exist_ok=True)
    stage = new_stage(path)
    for i, name in enumerate(names):
        prop = UsdGeom.Xform.Define(stage, f"/World/{name}").GetPrim()
        tag_prim(prop, cellCount=cells, groupCount=2, seeds=list(seeds), clustering=clustering)
        add_mesh(stage, f"/World/{name}/Geom", points * (1 + 0.1 * i), triangles)
    stage.Save()
    return path


def folder_state(folder: Path) -> dict:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


# --------------------------------------------------------------------------------------------------------------------
# 1. Every path that will be written is checked against every layer the stage uses, before any work


@pytest.fixture
def layered_scene(tmp_path, cube_arrays):
    """A scene with a sublayer, a reference, a payload and a value clip, each its own file."""
    points, triangles = cube_arrays
    for name in ("sub", "ref", "pay", "clip"):
        layer = new_stage(tmp_path / "layers" / f"{name}.usda")
        if name != "sub":
            add_mesh(layer, "/World/Geom", points, triangles)
        layer.Save()
    stage = new_stage(tmp_path / "scene.usda")
    stage.GetRootLayer().subLayerPaths.append("./layers/sub.usda")
    prop = UsdGeom.Xform.Define(stage, "/World/Prop").GetPrim()
    tag_prim(prop, cellCount=4, groupCount=2, clustering="kmeans")
    prop.GetReferences().AddReference("./layers/ref.usda", "/World")
    stage.DefinePrim("/World/Payloaded", "Xform").GetPayloads().AddPayload("./layers/pay.usda", "/World")
    clipped = Usd.ClipsAPI(stage.DefinePrim("/World/Clipped", "Xform"))
    clipped.SetClipAssetPaths([Sdf.AssetPath("./layers/clip.usda")])
    clipped.SetClipPrimPath("/World")
    clipped.SetClipActive([(0, 0)])
    clipped.SetClipTimes([(0, 0)])
    stage.Save()
    return tmp_path / "scene.usda"


@pytest.mark.parametrize("layer", ["scene.usda", "layers/sub.usda", "layers/ref.usda", "layers/pay.usda",
                                   "layers/clip.usda", "layers/missing_sublayer.usda"])
def test_outputs_never_overwrite_a_layer_the_scene_uses(layered_scene, layer):
    """-o, --report, the payload folder (through a symlink too) and tag -o, aimed at the root, a sublayer, a
    reference, a payload, a clip, or a sublayer the scene asks for that does not exist yet: exit 2 naming both
    paths, before any work, and every file as it was."""
    folder = layered_scene.parent
    if layer == "layers/missing_sublayer.usda":
        stage = Usd.Stage.Open(str(layered_scene))
        stage.GetRootLayer().subLayerPaths.append("./layers/missing_sublayer.usda")
        stage.Save()
    before = folder_state(folder)
    target = folder / layer
    (folder / "link.usda").symlink_to(target)
    for args in (["process", layered_scene, "-o", target], ["process", layered_scene, "--report", target],
                 ["process", layered_scene, "-o", folder / "link.usda"],
                 ["tag", layered_scene, "/World/Prop", "-o", target]):
        result = run(*args)
        assert result.exit_code == EXIT_INPUT_ERROR, (args, result.output)
        assert "a layer the scene uses" in result.output and Path(layer).name in result.output, result.output
    (folder / "link.usda").unlink()
    assert folder_state(folder) == before


def test_the_payload_folder_may_not_hold_a_layer_the_scene_uses(layered_scene):
    folder = layered_scene.parent
    before = folder_state(folder)
    (folder / "out_payloads").symlink_to(folder / "layers")  # out.usda's payloads would land among the layers
    result = run("process", layered_scene, "-o", folder / "out.usda")
    assert result.exit_code == EXIT_INPUT_ERROR and "the payload folder" in result.output
    assert "holds" in result.output and "layers/" in result.output, result.output
    (folder / "out_payloads").unlink()
    assert folder_state(folder) == before


def test_unsupported_output_formats_are_refused_up_front(tmp_path):
    scene = props_scene(tmp_path / "scene.usda", names=("A",))
    for args in (["process", scene, "-o", tmp_path / "x.usdz"], ["tag", scene, "/World/A", "-o", tmp_path / "x.usdz"],
                 ["process", scene, "-o", tmp_path / "x.abc"]):
        result = run(*args)
        assert result.exit_code == EXIT_INPUT_ERROR and "usdfrac writes .usda, .usdc, .usd layers" in result.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scene.usda"]


def test_report_into_a_missing_folder_is_created_up_front(tmp_path):
    scene = props_scene(tmp_path / "scene.usda", names=("A",))
    result = run("process", scene, "--dry-run", "--report", tmp_path / "new" / "deeper" / "report.json")
    assert result.exit_code == EXIT_OK, result.output
    assert json.loads((tmp_path / "new" / "deeper" / "report.json").read_text())["exit_code"] == 0
    (tmp_path / "file").write_text("not a folder")
    result = run("process", scene, "--report", tmp_path / "file" / "report.json")
    assert result.exit_code == EXIT_INPUT_ERROR and "cannot create its folder" in result.output
    assert not (tmp_path / "scene.fractured.usda").exists()  # refused before the work


def test_seeds_beyond_int32_are_refused_up_front(tmp_path):
    scene = props_scene(tmp_path / "scene.usda", names=("A",))
    result = run("process", scene, "--seeds", f"0,{2**31}")
    assert result.exit_code == EXIT_INPUT_ERROR and "outside 0..2147483647" in result.output
    with pytest.raises(InputError, match="seeds must be integers in 0..2147483647"):
        usdfrac.process(scene, seeds=[2**40])
    result = run("tag", scene, "/World/A", "--cells", 2**31)
    assert result.exit_code == EXIT_INPUT_ERROR and "2147483648" in result.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scene.usda"]


# --------------------------------------------------------------------------------------------------------------------
# 2. Process lifetime: signals, orphans, dead workers


def _children(pid: int) -> list[int]:
    found = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            found += [int(c) for c in (task / "children").read_text().split()]
        except OSError:
            pass
    return found


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def _workers_of(pid: int) -> list[int]:
    return [c for c in _children(pid) if "spawn_main" in _cmdline(c)]


def _working(pids) -> bool:
    """Every worker has loaded manifold3d: past its start-up, into the fracture."""
    def loaded(pid):
        try:
            return "manifold3d" in Path(f"/proc/{pid}/maps").read_text()
        except OSError:
            return False
    return all(loaded(pid) for pid in pids)


def _gone(pid: int) -> bool:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return True
    return fields[0] in ("Z", "X")


def _wait_for(condition, timeout: float, step: float = 0.05):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(step)
    return condition()


def _start(scene: Path, *args) -> subprocess.Popen:
    # SIGINT at its default, as in a terminal: a test run started in the background (`make test &`) ignores it, the
    # child would inherit that, and usdfrac keeps a SIGINT its launcher ignores ignored (as a shell's `&` asks)
    return subprocess.Popen(CLI + ["process", str(scene), "-j", "2", *map(str, args)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))


@pytest.fixture(scope="module")
def slow_scene(tmp_path_factory):
    """Four props that take a while each: a run is still working when the tests signal it."""
    return props_scene(tmp_path_factory.mktemp("slow") / "scene.usda", names=("A", "B", "C", "D"), cells=300,
                       shape=Manifold.sphere(1.0, 64))


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
@pytest.mark.parametrize("moment", ["start-up", "work"])
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_ctrl_c_and_sigterm_with_jobs_end_the_run_within_seconds(tmp_path, slow_scene, sig, moment):
    """Signalled while the workers start (where a concurrent.futures pool used to hang) or while they work."""
    scene = tmp_path / "scene.usda"
    shutil.copy(slow_scene, scene)
    child = _start(scene)
    try:
        found = _wait_for(lambda: _workers_of(child.pid), 60, step=0.005)
        assert found, "the workers did not start"
        if moment == "work":
            found = _wait_for(lambda: len(_workers_of(child.pid)) == 2 and _workers_of(child.pid), 60)
            assert _wait_for(lambda: _working(found), 60), "the workers did not get to work"
            time.sleep(0.5)
        os.killpg(child.pid, sig)  # as a terminal's Ctrl-C or a CI runner's SIGTERM: the whole group
        started = time.monotonic()
        _, err = child.communicate(timeout=30)
        elapsed = time.monotonic() - started
    finally:
        if child.poll() is None:
            os.killpg(child.pid, signal.SIGKILL)
    assert child.returncode == 128 + sig, err.decode()
    assert "interrupted" in err.decode() and "Traceback" not in err.decode(), err.decode()
    assert elapsed < 15, elapsed
    assert all(_wait_for(lambda: _gone(pid), 5) for pid in found + _workers_of(child.pid))
    assert not [p for p in tmp_path.rglob("*") if ".tmp" in p.name]
    assert not (tmp_path / "scene.fractured.usda").exists()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_workers_die_with_their_parent(tmp_path, slow_scene):
    """SIGKILL of the main process with -j 2: the workers are gone within seconds, the caller's pipes close,
    and no payload is written after the kill."""
    scene = tmp_path / "scene.usda"
    shutil.copy(slow_scene, scene)
    child = _start(scene)
    try:
        found = _wait_for(lambda: len(_workers_of(child.pid)) == 2 and _workers_of(child.pid), 60)
        assert found, "the workers did not start"
        assert _wait_for(lambda: _working(found), 60), "the workers did not get to work"
        time.sleep(0.5)
        os.kill(child.pid, signal.SIGKILL)
        killed = time.time()
        child.communicate(timeout=15)  # returns only when no process holds the pipes: tracker and workers gone
        assert all(_wait_for(lambda: _gone(pid), 10) for pid in found)
    finally:
        if child.poll() is None:
            os.killpg(child.pid, signal.SIGKILL)
    payloads = tmp_path / "scene.fractured_payloads"
    written = {p: p.stat().st_mtime for p in payloads.iterdir()} if payloads.exists() else {}
    assert all(mtime <= killed + 0.5 for mtime in written.values()), written
    time.sleep(1.0)
    assert ({p: p.stat().st_mtime for p in payloads.iterdir()} if payloads.exists() else {}) == written


@pytest.mark.skipif(not hasattr(signal, "pthread_sigmask"), reason="POSIX signal masks")
def test_the_first_worker_starts_with_ctrl_c_blocked():
    """Python's resource tracker, started with the first spawned child, unblocks SIGINT and SIGTERM when it is up:
    the first worker used to start with them unblocked, so a Ctrl-C while it imported killed it. In a fresh
    process (no tracker yet) every worker must be exec'd with both blocked."""
    probe = textwrap.dedent("""
        import math, signal
        from multiprocessing import util
        from usdfrac import workers
        masks, spawn = [], util.spawnv_passfds
        def recording(path, args, passfds):
            masks.append(signal.pthread_sigmask(signal.SIG_BLOCK, []))
            return spawn(path, args, passfds)
        util.spawnv_passfds = recording
        pool = workers.WorkerPool(math.factorial, jobs=2, on_death=lambda task, how: how)
        try:
            assert [pool.submit(n) for n in (3, 4)] and pool.next_done().result() in (6, 24)
        finally:
            pool.shutdown()
        print(all({signal.SIGINT, signal.SIGTERM} <= set(m) for m in masks[-2:]), len(masks))  # the two workers
    """)
    run = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert run.returncode == 0, run.stderr
    blocked, spawned = run.stdout.split()
    assert blocked == "True" and int(spawned) >= 3  # the tracker and two workers


def _interrupt_swallowed(*args, **kwargs):
    """What numpy's structured comparison did to a Ctrl-C in CI: the Interrupted raised in its code came out as a
    TypeError."""
    try:
        workers.raise_interrupted(signal.SIGINT, None)
    except workers.Interrupted:
        raise TypeError("Cannot compare structured arrays unless they have a common dtype") from None


def test_an_interrupt_a_library_turned_into_another_error_is_still_an_interrupt(tmp_path, monkeypatch):
    scene = props_scene(tmp_path / "scene.usda", names=("A", "B"))
    monkeypatch.setattr(pipeline, "process", _interrupt_swallowed)
    result = run("process", scene)
    assert result.exit_code == 128 + signal.SIGINT and "interrupted" in result.output, result.output
    assert "internal error" not in result.output
    monkeypatch.setattr(pipeline, "process", lambda *a, **k: 1 / 0)  # the record is per run: a bug is a bug
    result = CliRunner().invoke(main, ["process", str(scene)])
    assert result.exit_code == EXIT_INTERNAL_ERROR and "internal error" in result.output
    workers.STOPS_RECEIVED.clear()


def test_a_prim_does_not_turn_an_interrupt_into_its_own_internal_error(tmp_path, monkeypatch):
    """The per-prim `except Exception` keeps one prim's bug from stopping the others; an interrupt that a library
    disguised must still stop the run."""
    from usdfrac import discover, extract

    scene = props_scene(tmp_path / "scene.usda", names=("A",))
    (prim,) = discover.discover(Usd.Stage.Open(str(scene)))[0]
    monkeypatch.setattr(extract, "extract", _interrupt_swallowed)
    try:
        with pytest.raises(workers.Interrupted):
            pipeline.compute_prim(prim, {}, False)
    finally:
        workers.STOPS_RECEIVED.clear()


def test_an_idle_worker_that_died_does_not_fail_the_next_task():
    """A worker killed between tasks costs nothing: the next task goes to a new worker, and each finished task
    is handed out once."""
    pool = workers.WorkerPool(math.factorial, jobs=1, on_death=lambda task, how: ("died", how))
    try:
        first = pool.submit(3)
        assert pool.next_done() is first and first.result() == 6
        (idle,) = pool.idle
        idle.process.kill()
        idle.process.join(5)
        second = pool.submit(4)
        assert pool.next_done() is second and second.result() == 24
        assert not pool.done and not pool.busy
    finally:
        pool.shutdown()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_a_dead_worker_is_a_prim_error_in_a_written_report(tmp_path):
    scene = props_scene(tmp_path / "scene.usda", names=("A", "B"))
    child = _start(scene, "--report", tmp_path / "report.json")
    try:
        victim = _wait_for(lambda: _workers_of(child.pid), 60, step=0.005)
        assert victim, "no worker started"
        os.kill(victim[0], signal.SIGKILL)  # it is busy with its first prim (still importing, even)
        _, err = child.communicate(timeout=120)
    finally:
        if child.poll() is None:
            os.killpg(child.pid, signal.SIGKILL)
    assert child.returncode == EXIT_PRIM_FAILED, err.decode()
    report = json.loads((tmp_path / "report.json").read_text())
    status = sorted(prim["status"] for prim in report["prims"])
    assert status == ["done", "failed"], report
    (failed,) = [prim for prim in report["prims"] if prim["status"] == "failed"]
    (issue,) = failed["issues"]
    assert issue["code"] == "worker-died" and "SIGKILL" in issue["message"], issue
    assert report["exit_code"] == EXIT_PRIM_FAILED


def _pool_results(tasks):
    """Each task's result through a WorkerPool, in task order; an exception a task raised is raised here."""
    pool = workers.WorkerPool(math.factorial, jobs=2, on_death=None)
    try:
        futures = [pool.submit(*task) for task in tasks]
        for _ in futures:
            pool.next_done()
        return [future.result() for future in futures]
    finally:
        pool.shutdown()


def test_workers_give_results_in_task_order_and_stop_on_an_exception():
    results = _pool_results([(n,) for n in range(5)])
    assert results == [math.factorial(n) for n in range(5)]
    with pytest.raises(ValueError):
        _pool_results([(3,), (-1,)])


# --------------------------------------------------------------------------------------------------------------------
# 3. Collision-free, verified payloads


def test_payload_names_carry_128_bits_of_the_prim_paths_hash():
    """Two long prim paths that agree in all the characters a name keeps still get different names."""
    prefix = "/World/" + "Environment_Props_Destructible_" * 3
    first, second = prefix + "Crate_01", prefix + "Crate_02"
    a, b = author.payload_file_name(first, 0), author.payload_file_name(second, 0)
    assert a[:64] == b[:64] and a != b  # the readable part agrees; the hash tells them apart
    assert hashlib.sha256(first.encode()).hexdigest()[:32] in a and author.PAYLOAD_NAME.match(a)


def _cache_entries(cache_dir: Path) -> dict[str, list[tuple[Path, Path]]]:
    """(payload, record) of every cache entry, by the prim that made it."""
    entries: dict[str, list] = {}
    for record in sorted(cache_dir.rglob("*.json")):
        entries.setdefault(json.loads(record.read_text())["prim"], []).append((record.with_suffix(".usdc"), record))
    return entries


@pytest.mark.parametrize("damage", ["flipped", "zeroed", "other-prims-payload", "truncated"])
def test_a_damaged_cached_payload_is_rebuilt(tmp_path, damage):
    """Damaged bytes in the cache are a miss that rebuilds; damaged bytes in the output folder are replaced by
    the verified cache entry's. Either way the output ends with the right bytes."""
    scene = props_scene(tmp_path / "scene.usda", names=("A", "B"))
    cache_dir = tmp_path / "cache"
    first = usdfrac.process(scene, cache_dir=cache_dir)
    assert first.exit_code == EXIT_OK
    payload_a, payload_b = (Path(r.outputs[0]) for r in first.prims)
    good, other = payload_a.read_bytes(), payload_b.read_bytes()
    data = bytearray(good)
    if damage == "flipped":
        data[len(data) // 2] ^= 0xFF
    elif damage == "zeroed":
        data[100:400] = bytes(300)
    elif damage == "truncated":
        data = data[: len(data) // 2]
    else:  # another prim's payload in its place
        data = bytearray(other)
    payload_a.write_bytes(bytes(data))  # the output's copy: a hit restores it
    again = usdfrac.process(scene, cache_dir=cache_dir)
    assert {r.prim: r.status for r in again.prims} == {"/World/A": "cached", "/World/B": "cached"}
    assert payload_a.read_bytes() == good
    for cached, _ in _cache_entries(cache_dir)["/World/A"]:
        if cached.read_bytes() == good:
            cached.write_bytes(bytes(data))  # the cache's own copy: a miss that rebuilds
    payload_a.write_bytes(bytes(data))
    third = usdfrac.process(scene, cache_dir=cache_dir)
    assert third.exit_code == EXIT_OK
    assert {r.prim: r.status for r in third.prims} == {"/World/A": "done", "/World/B": "cached"}
    assert payload_a.read_bytes() == good


def test_a_bad_cache_record_is_a_miss_not_a_crash(tmp_path):
    """A cache record with nonsense values is a miss that rebuilds, never a crash."""
    scene = props_scene(tmp_path / "scene.usda", names=("A",))
    cache_dir = tmp_path / "cache"
    assert usdfrac.process(scene, cache_dir=cache_dir).exit_code == EXIT_OK
    (payload,) = [p for p in (tmp_path / "scene.fractured_payloads").iterdir() if ".seed_" in p.name]
    good = payload.read_bytes()
    for bogus in ({"groups": "lots"}, {"pieces": None}, {"issues": "none"}, "not a dict", [1, 2]):
        for _, record_path in _cache_entries(cache_dir)["/World/A"]:
            record = json.loads(record_path.read_text())
            record_path.write_text(json.dumps({**record, **bogus} if isinstance(bogus, dict) else bogus))
        report = usdfrac.process(scene, cache_dir=cache_dir)
        assert report.exit_code == EXIT_OK and report.prims[0].status == "done", bogus
        assert payload.read_bytes() == good


# --------------------------------------------------------------------------------------------------------------------
# 4. Per-prim parameter errors for every type problem


BAD_TYPES = [
    ("usdfrac:density", Sdf.ValueTypeNames.String, "heavy", "is a string; it must be a positive number"),
    ("usdfrac:seeds", Sdf.ValueTypeNames.String, "0,1", "is a string; it must be an array of integers"),
    ("usdfrac:seeds", Sdf.ValueTypeNames.FloatArray, [0.5, 1.0], "holds float values"),
    ("usdfrac:seeds", Sdf.ValueTypeNames.Int64Array, [0, 2**40], "each in 0..2147483647"),
    ("usdfrac:cellCount", Sdf.ValueTypeNames.Float, 6.0, "is a float; it must be an integer in 1..4096"),
    ("usdfrac:cellCount", Sdf.ValueTypeNames.Bool, True, "is a bool; it must be an integer"),
    ("usdfrac:groupCount", Sdf.ValueTypeNames.Int64, 2**40, "is outside 1..4096"),
    ("usdfrac:strength", Sdf.ValueTypeNames.Double, float("nan"), "= nan must be a positive number (Pa)"),
    ("usdfrac:minFragmentSize", Sdf.ValueTypeNames.Float, float("inf"), "must be a fraction"),
    ("usdfrac:clustering", Sdf.ValueTypeNames.Int, 3, "is a integer; it must be one of"),
]


@pytest.mark.parametrize("name, type_name, value, words", BAD_TYPES, ids=[f"{b[0]}-{b[1]}" for b in BAD_TYPES])
def test_badly_typed_parameters_are_errors_on_that_prim_only(tmp_path, name, type_name, value, words):
    scene = props_scene(tmp_path / "scene.usda", names=("Bad", "Good"))
    layer = Sdf.Layer.FindOrOpen(str(scene))
    spec = layer.GetPrimAtPath("/World/Bad")
    if name in spec.attributes:
        spec.RemoveProperty(spec.attributes[name])
    Sdf.AttributeSpec(spec, name, type_name).default = value  # Sdf: Usd refuses a type the schema does not say
    layer.Save()
    report = usdfrac.process(scene)
    assert report.exit_code == EXIT_PRIM_FAILED, report.to_json()
    status = {r.prim: r.status for r in report.prims}
    assert status == {"/World/Bad": "failed", "/World/Good": "done"}
    (issue,) = [i for i in report.all_issues if i.prim == "/World/Bad"]
    assert issue.code == "bad-parameter" and f"/World/Bad.{name}" in issue.message and words in issue.message, \
        issue.message
    entries = {e["prim"]: e for e in json.loads(run("inspect", scene, "--json").output)}
    assert words in entries["/World/Bad"]["problem"] and entries["/World/Good"]["parameters"]


# --------------------------------------------------------------------------------------------------------------------
# 5. Write errors are write errors


def _file_size_limit(limit: int):
    return lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))


def test_a_real_full_disk_is_write_failed(tmp_path):
    """RLIMIT_FSIZE makes the kernel refuse writes past 60 kB with EFBIG, as a full disk refuses them: USD's
    own error becomes write-failed (exit 1), no temporary is left, and a rerun finishes."""
    scene = props_scene(tmp_path / "scene.usda", names=("A",), cells=8, shape=Manifold.sphere(1.0, 48))
    result = subprocess.run(CLI + ["process", str(scene), "--report", str(tmp_path / "report.json")], cwd=ROOT,
                            capture_output=True, text=True, timeout=300, preexec_fn=_file_size_limit(60_000))
    assert result.returncode == EXIT_PRIM_FAILED, result.stderr
    (issue,) = json.loads((tmp_path / "report.json").read_text())["prims"][0]["issues"]
    assert issue["code"] == "write-failed" and "File too large" in issue["message"], issue
    assert not [p for p in tmp_path.rglob("*") if ".tmp" in p.name]
    assert not (tmp_path / "scene.fractured.usda").exists()
    assert usdfrac.process(scene).exit_code == EXIT_OK


def test_tag_write_errors_are_clean(tmp_path):
    scene = props_scene(tmp_path / "scene.usda", names=("A",), shape=Manifold.sphere(1.0, 48))
    before = scene.read_bytes()
    result = subprocess.run(CLI + ["tag", str(scene), "/World/A", "--cells", "9"], cwd=ROOT, capture_output=True,
                            text=True, timeout=120, preexec_fn=_file_size_limit(len(before) // 2))
    assert result.returncode == EXIT_PRIM_FAILED, result.stderr
    assert "[write-failed]" in result.stderr and "File too large" in result.stderr and "Traceback" not in result.stderr
    assert scene.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["scene.usda"]
    result = run("tag", scene, "/World/A", "--density", "1e300")
    assert result.exit_code == EXIT_INPUT_ERROR and "32-bit float" in result.output
    assert scene.read_bytes() == before


# --------------------------------------------------------------------------------------------------------------------
# 6. A memory guard that knows the real limit


def test_memory_limit_is_the_smallest_of_machine_cgroup_and_rlimit_shared_by_jobs(tmp_path):
    (tmp_path / "proc").write_text("0::/ci.slice/job\n")
    (tmp_path / "ci.slice" / "job").mkdir(parents=True)
    (tmp_path / "ci.slice" / "job" / "memory.max").write_text("max\n")
    (tmp_path / "ci.slice" / "memory.max").write_text(f"{2 * 2**30}\n")
    assert workers.cgroup_memory_limit(tmp_path, tmp_path / "proc") == 2 * 2**30
    (tmp_path / "v1proc").write_text("5:cpu,cpuacct:/x\n4:memory:/ci\n")
    (tmp_path / "memory" / "ci").mkdir(parents=True)
    (tmp_path / "memory" / "ci" / "memory.limit_in_bytes").write_text(f"{2**30}\n")
    (tmp_path / "memory" / "memory.limit_in_bytes").write_text("9223372036854771712\n")  # v1's "no limit"
    assert workers.cgroup_memory_limit(tmp_path, tmp_path / "v1proc") == 2**30
    one, _ = workers.memory_limit(1)
    four, where = workers.memory_limit(4)
    assert four == pytest.approx(one / 4, rel=1e-6) and "shared by 4 jobs" in where
    code = ("import resource; resource.setrlimit(resource.RLIMIT_AS, (3 * 2**30, 3 * 2**30)); "
            "from usdfrac.workers import memory_limit; print(*memory_limit(1), sep='|')")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    limit, where = out.stdout.strip().split("|")
    assert int(limit) < 0.75 * 3 * 2**30 and "RLIMIT_AS" in where, out.stderr


def test_a_prim_too_large_for_rlimit_as_is_refused_not_killed(tmp_path):
    """Under ulimit -v, a prim whose estimate exceeds what the limit leaves is refused (too-large, exit 1)
    before any work, instead of dying of MemoryError."""
    scene = props_scene(tmp_path / "scene.usda", names=("Big",), cells=4096, shape=Manifold.sphere(1.0, 240))
    (prim,), _ = usdfrac.discover.discover(Usd.Stage.Open(str(scene)))
    probe = ("import re, sys, usdfrac; from pxr import Usd; usdfrac.discover.discover(Usd.Stage.Open(sys.argv[1])); "
             "print(re.search(r'VmSize:\\s+(\\d+)', open('/proc/self/status').read())[1])")
    mapped = int(subprocess.run([sys.executable, "-c", probe, str(scene)], cwd=ROOT, capture_output=True, text=True,
                              timeout=120).stdout) * 1024
    cap = mapped + pipeline.estimate_memory(prim)  # what a run maps when it checks, and less than 4/3 estimate
    result = subprocess.run(CLI + ["process", str(scene), "--dry-run"], cwd=ROOT, capture_output=True, text=True,
                            timeout=120, preexec_fn=lambda: resource.setrlimit(resource.RLIMIT_AS, (cap, cap)))
    assert result.returncode == EXIT_PRIM_FAILED, result.stderr
    assert "[too-large]" in result.stderr and "RLIMIT_AS" in result.stderr, result.stderr
    assert usdfrac.process(scene, dry_run=True, memory_limit=16 * 2**30).exit_code == EXIT_OK


# --------------------------------------------------------------------------------------------------------------------
# 7. Exclusive writers


def test_concurrent_tags_lose_no_update(tmp_path):
    names = ("A", "B", "C", "D")
    scene = props_scene(tmp_path / "scene.usda", names=names)
    stage = Usd.Stage.Open(str(scene))
    for name in names:
        stage.GetPrimAtPath(f"/World/{name}").RemoveProperty("usdfrac:density")
    stage.Save()
    del stage  # or Usd.Stage.Open below would serve this process's copy of the layer
    children = [subprocess.Popen(CLI + ["tag", str(scene), f"/World/{name}", "--density", str(100 + i)], cwd=ROOT,
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE) for i, name in enumerate(names)]
    for child in children:
        child.communicate(timeout=120)
        assert child.returncode == 0
    stage = Usd.Stage.Open(str(scene))
    assert [stage.GetPrimAtPath(f"/World/{n}").GetAttribute("usdfrac:density").Get() for n in names] == \
        [100, 101, 102, 103]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scene.usda"]


def test_a_second_writer_of_one_output_waits_then_fails_clearly(tmp_path):
    scene = props_scene(tmp_path / "scene.usda", names=("A",))
    folder = tmp_path / "scene.fractured_payloads"
    folder.mkdir()
    held = threading.Event()
    release = threading.Event()

    def other_run():
        with files.locked(folder):
            held.set()
            release.wait(30)

    holder = threading.Thread(target=other_run)
    holder.start()
    try:
        held.wait(10)
        started = time.monotonic()
        with pytest.raises(files.LockTimeout, match="another process has been writing"):
            usdfrac.process(scene, lock_timeout=0.5)
        assert 0.4 < time.monotonic() - started < 10
        assert not (tmp_path / "scene.fractured.usda").exists()
        threading.Timer(0.5, release.set).start()  # the other run finishes: this one waits its turn
        assert usdfrac.process(scene, lock_timeout=10).exit_code == EXIT_OK
    finally:
        release.set()
        holder.join()


def test_a_second_tag_of_one_file_waits_then_fails_clearly(tmp_path):
    scene = props_scene(tmp_path / "scene.usda", names=("A",))
    before = scene.read_bytes()
    with files.locked(scene):  # another tag is editing the file
        with pytest.raises(files.LockTimeout, match="another process has been writing this scene"):
            author.tag(str(scene), "/World/A", group_count=3, lock_timeout=0.3)
    assert scene.read_bytes() == before
    assert author.tag(str(scene), "/World/A", group_count=3, lock_timeout=0.3) == str(files.real(scene))


def test_the_sweep_removes_only_our_own_leftovers(tmp_path):
    scene = props_scene(tmp_path / "scene.usda", names=("A",))
    folder = tmp_path / "scene.fractured_payloads"
    folder.mkdir()
    ours = [folder / files.temporary_path(folder / "World_A_x.seed_0.usdc").name,
            files.temporary_path(tmp_path / "scene.fractured.usda")]
    others = [tmp_path / ".scene.fractured.1234.tmp", folder / ".x.99.tmp", tmp_path / ".notes.usdfrac.txt",
              files.temporary_path(tmp_path / "other.fractured.usda")]  # another output's, maybe live
    for path in ours + others:
        path.write_text("partial")
    assert usdfrac.process(scene).exit_code == EXIT_OK
    assert not any(path.exists() for path in ours) and all(path.exists() for path in others)
    leftover = files.temporary_path(scene)  # a tag killed while it wrote the scene
    leftover.write_text("partial")
    assert run("tag", scene, "/World/A", "--groups", 2).exit_code == 0
    assert not leftover.exists() and all(path.exists() for path in others)
    name = files.temporary_path(tmp_path / "scene.usda").name
    assert re.fullmatch(rf"\.scene\.usdfrac-[0-9a-f]{{16}}-{os.getpid()}\.tmp\.usda", name), name


# --------------------------------------------------------------------------------------------------------------------
# 8. tag in place keeps the file


@pytest.mark.parametrize("text", [True, False])
def test_tag_in_place_keeps_mode_symlink_hardlinks_and_format(tmp_path, text):
    scene = props_scene(tmp_path / "source.usda", names=("A",))
    real = tmp_path / "real" / "scene.usd"  # .usd can be text or binary: it stays what it was
    real.parent.mkdir()
    Sdf.Layer.FindOrOpen(str(scene)).Export(str(real), args={"format": "usda" if text else "usdc"})
    os.chmod(real, 0o640)
    os.link(real, tmp_path / "hardlink.usd")
    (tmp_path / "link.usd").symlink_to(real)
    inode = real.stat().st_ino
    result = run("tag", tmp_path / "link.usd", "/World/A", "--groups", 3)
    assert result.exit_code == 0, result.output
    assert (tmp_path / "link.usd").is_symlink() and os.readlink(tmp_path / "link.usd") == str(real)
    assert stat.S_IMODE(real.stat().st_mode) == 0o640 and real.stat().st_ino == inode
    assert (tmp_path / "hardlink.usd").read_bytes() == real.read_bytes()
    assert real.read_bytes().startswith(b"#usda") == text
    assert Usd.Stage.Open(str(tmp_path / "hardlink.usd")).GetPrimAtPath("/World/A").GetAttribute(
        "usdfrac:groupCount").Get() == 3
    single = tmp_path / "single.usda"
    shutil.copy(scene, single)
    os.chmod(single, 0o600)
    assert run("tag", single, "/World/A", "--groups", 3).exit_code == 0
    assert stat.S_IMODE(single.stat().st_mode) == 0o600
    assert not [p for p in tmp_path.rglob("*") if ".tmp" in p.name]


# --------------------------------------------------------------------------------------------------------------------
# 9. Small fixes


def test_a_small_object_far_from_the_origin_is_a_clear_error_not_a_crash(tmp_path):
    """A 1-unit prop 3e6 units from its prim's origin: float32 points there are 0.25 apart, so no cut of it can
    be authored. The prim fails with a message that says why and what to do; the run does not crash."""
    points, triangles = manifold_arrays(Manifold.cube([1, 1, 1], center=True))
    stage = new_stage(tmp_path / "scene.usda")
    prop = UsdGeom.Xform.Define(stage, "/World/Prop").GetPrim()
    tag_prim(prop, cellCount=8, groupCount=2, clustering="kmeans")
    add_mesh(stage, "/World/Prop/Geom", points + [3e6, 0, 0], triangles)
    near = UsdGeom.Xform.Define(stage, "/World/Near").GetPrim()  # the same prop, its offset in its transform
    tag_prim(near, cellCount=8, groupCount=2, clustering="kmeans")
    UsdGeom.Xformable(near).AddTranslateOp().Set((3e6, 0, 0))
    add_mesh(stage, "/World/Near/Geom", points, triangles)
    stage.Save()
    report = usdfrac.process(tmp_path / "scene.usda")
    assert report.exit_code == EXIT_PRIM_FAILED, report.to_json()
    far, near = sorted(report.prims, key=lambda r: r.prim != "/World/Prop")
    (issue,) = far.issues
    assert issue.code == "invalid-fragment" and "too far out for float32" in issue.message
    assert near.status == "done" and near.pieces == 8


@pytest.mark.parametrize("where", ["root", "sublayer", "reference", "clip"])
def test_a_layer_that_is_not_a_regular_file_is_refused(tmp_path, where):
    fifo = tmp_path / "fifo.usda"
    os.mkfifo(fifo)
    scene = fifo
    if where != "root":  # written with Sdf: a stage would compose the FIFO, and hang
        layer = Sdf.Layer.CreateNew(str(tmp_path / "scene.usda"))
        spec = Sdf.CreatePrimInLayer(layer, "/World/X")
        if where == "sublayer":
            layer.subLayerPaths.append("./fifo.usda")
        elif where == "reference":
            spec.referenceList.Prepend(Sdf.Reference("./fifo.usda"))
        else:
            spec.SetInfo("clips", {"default": {"assetPaths": Sdf.AssetPathArray([Sdf.AssetPath("./fifo.usda")]),
                                               "primPath": "/X", "active": Vt.Vec2dArray([(0, 0)]),
                                               "times": Vt.Vec2dArray([(0, 0)])}})
        layer.Save()
        scene = tmp_path / "scene.usda"
    for command in (["process", str(scene)], ["inspect", str(scene)]):
        result = subprocess.run(CLI + command, cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert result.returncode == EXIT_INPUT_ERROR, result.stderr
        assert "is a FIFO, not a regular file" in result.stderr and "fifo.usda" in result.stderr


def test_stale_payloads_of_removed_seeds_and_prims_are_deleted(tmp_path):
    scene = props_scene(tmp_path / "scene.usda", names=("A", "B"), seeds=(0, 1))
    folder = tmp_path / "scene.fractured_payloads"
    assert usdfrac.process(scene).exit_code == EXIT_OK
    assert len(list(folder.iterdir())) == 6  # per prim: two seeds and the intact payload
    mine = folder / "notes.txt"
    mine.write_text("the user's")
    stage = Usd.Stage.Open(str(scene))
    stage.GetPrimAtPath("/World/B").RemoveAppliedSchema("UsdFracFractureAPI")
    stage.GetPrimAtPath("/World/A").GetAttribute("usdfrac:seeds").Set(Vt.IntArray([1]))
    stage.Save()
    report = usdfrac.process(scene)
    assert report.exit_code == EXIT_OK
    assert sorted(p.name for p in folder.iterdir()) == sorted([Path(p).name for p in report.prims[0].outputs]
                                                              + ["notes.txt"])


def test_dependency_versions_are_in_the_cache_key(monkeypatch):
    from usdfrac import cache
    from usdfrac.discover import StageInfo

    info = StageInfo(1.0, 1.0, "Y")
    before = cache.payload_key("source", cache.run_context(info, "kmeans"), 0)
    versions = dict(cache.dependency_versions(), manifold3d="99.0")
    monkeypatch.setattr(cache, "dependency_versions", lambda: versions)
    assert cache.payload_key("source", cache.run_context(info, "kmeans"), 0) != before


def test_training_checkpoints_load_without_running_pickled_code(tmp_path):
    """A crafted checkpoint that would run code when unpickled is refused; a real one loads."""
    import pickle

    import torch

    sys.path.insert(0, str(ROOT / "training"))
    from usdfrac_training.train import _atomic_save, load_checkpoint

    marker = tmp_path / "ran"

    class Payload:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    torch.save({"model": {}, "evil": Payload()}, tmp_path / "crafted.pt")
    with pytest.raises(pickle.UnpicklingError):
        load_checkpoint(tmp_path / "crafted.pt")
    assert not marker.exists()
    _atomic_save({"step": 3, "history": [{"loss": np.float64(0.5)}], "model": {"w": torch.ones(2)}},
                 tmp_path / "real.pt")
    loaded = load_checkpoint(tmp_path / "real.pt")
    assert loaded["step"] == 3 and loaded["history"][0]["loss"] == 0.5 and loaded["model"]["w"].sum() == 2
