"""Pipeline: orchestration of the stages for whole scenes, with the cache, jobs and the report.

    discover -> (cache lookup) -> extract -> fracture -> cluster -> collection -> author -> (cache store)

A scene is planned in this process: discovery reads the tagged prims' meshes as plain arrays, and
each prim's payload keys (usdfrac.cache) are computed from them, so a prim whose payloads are
cached needs no further work at all. The misses of every scene go through one scheduler; workers
(processes, for jobs > 1) get plain arrays and send back plain arrays, and all USD authoring
happens here, in the parent. The fine pieces are cut once per prim (they do not depend on the
seed); each seed groups them differently. Payload files and the output layer depend only on
their inputs, never on the order prims finish in, so output bytes do not depend on the job count.
"""
from __future__ import annotations

import contextlib
import fnmatch
import hashlib
import logging
import os
import platform
import re
import sys
import time as clock
import traceback
import types
from concurrent.futures import as_completed
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np

from . import __version__, cache, files, workers
from .cache import SITE_SEED
from .schema import uses_model
from .report import (ERROR, WARNING, BatchReport, InputError, Issue, PrimError, PrimResult, Report,
                     sha256_file)

log = logging.getLogger(__name__)

SCENE_SUFFIXES = (".usd", ".usda", ".usdc", ".usdz")


def default_output(scene: Path) -> Path:
    """props.usda -> props.fractured.usda beside it."""
    return scene.with_name(f"{scene.stem}.fractured.usda")


def payload_folder(output: Path) -> Path:
    """props.fractured.usda -> props.fractured_payloads/ beside it."""
    return output.with_name(f"{output.stem}_payloads")


def snapshot_path(output: Path) -> Path:
    """props.fractured.usda -> props.fractured_source.usda: an open stage's unsaved root layer."""
    return output.with_name(f"{output.stem}_source.usda")


def tool_versions() -> dict:
    return {"usdfrac": __version__, "python": platform.python_version(), **cache.dependency_versions()}


# Peak memory of a prim's job: the interpreter with its libraries (pxr, manifold3d, numpy, scipy; torch
# too for neural clustering), plus bytes per input triangle (reading, extraction, the solid) and per cell
# (its cut faces, contacts and authored meshes). benchmarks/memory.py measured, over 20 spheres of 512 to
# 131k triangles and 8 to 4096 cells: base 171 MiB (kmeans) or 382 MiB (neural), about 750 bytes per input
# triangle and 23-28 KiB per cell (little more with levels = 2). These constants keep a 1.1-1.6x margin.
BASE_BYTES = 200 * 2**20
NEURAL_BASE_BYTES = 420 * 2**20
BYTES_PER_TRIANGLE = 1024
BYTES_PER_CELL = 40 * 2**10


def estimate_memory(prim) -> int:
    """Estimated peak bytes of fracturing one tagged prim, from its triangle count and parameters."""
    params = prim.params
    base = NEURAL_BASE_BYTES if uses_model(params.clustering) else BASE_BYTES
    return int(base + BYTES_PER_TRIANGLE * _triangle_count(prim) + BYTES_PER_CELL * params.cell_count * params.levels)


def _triangle_count(prim) -> int:
    """Triangles extraction will make: refining a catmullClark mesh turns each face corner into a quad."""
    def count(mesh) -> int:
        if mesh.subdivision_scheme == "catmullClark" and prim.params.subdivision == "refined":
            return 2 * len(mesh.face_indices)
        return int(np.maximum(mesh.face_counts - 2, 0).sum())

    return sum(count(mesh) for mesh in prim.meshes)


def _too_large(prim, limit: int, where: str) -> str:
    triangles = _triangle_count(prim)
    return (f"needs an estimated {estimate_memory(prim) / 2**30:.1f} GiB ({triangles:,} triangles, "
            f"usdfrac:cellCount = {prim.params.cell_count}), more than {where} ({limit / 2**30:.1f} GiB); "
            "lower usdfrac:cellCount, decimate the mesh, run fewer jobs, or raise the limit (--max-memory)")


@dataclass
class ScenePlan:
    """One scene between discovery and its output layer."""

    stage: object  # Usd.Stage
    source_layer: object  # Sdf.Layer the output sublayers: the root layer, or its snapshot
    output: Path
    info: object  # discover.StageInfo
    report: Report
    dry_run: bool
    same: dict[str, list]  # first prim's path -> the tagged prims that are the same asset
    owned: dict[str, list[Issue]]  # issues found in discovery, by tagged prim
    keys: dict[str, tuple[str, dict[int, str]]] = field(default_factory=dict)  # prim path -> cache.prim_keys
    outputs: list = field(default_factory=list)  # author.PrimOutput of each done or cached prim
    lock: contextlib.ExitStack = field(default_factory=contextlib.ExitStack)  # the output's, until it is written

    @property
    def folder(self) -> Path:
        return payload_folder(self.output)


@dataclass(frozen=True)
class Settings:
    """The run's options that every scene shares."""

    seeds: tuple[int, ...] | None = None
    dry_run: bool = False
    time: float | None = None
    force: bool = False
    strict: bool = False
    memory_limit: int | None = None
    jobs: int = 1
    report_path: Path | None = None  # where the caller writes the report: checked with the outputs
    lock_timeout: float = files.LOCK_TIMEOUT
    cache_dir: Path | None = None  # None: no cache
    physics_scene: bool = False  # add /PhysicsScene to each output layer
    on_prim: Callable[[Report, PrimResult], None] = lambda report, result: None
    say: Callable[[str], None] = lambda message: None


def process(scene, *, output: str | Path | None = None, seeds: Sequence[int] | None = None,
            dry_run: bool = False, jobs: int = 1, time: float | None = None, force: bool = False,
            strict: bool = False, memory_limit: int | None = None, cache: bool = True,
            cache_dir: str | Path | None = None, physics_scene: bool = False,
            report_path: str | Path | None = None, lock_timeout: float = 10.0,
            progress: Callable[[str], None] | None = None,
            on_prim: Callable[[Report, PrimResult], None] | None = None, executor=None) -> Report:
    """Fracture every tagged prim of `scene` (a path or an open Usd.Stage) and author the result.

    `strict` turns mesh repair off for every prim (as usdfrac:repair = "strict" does for one).
    A prim whose estimated peak memory exceeds `memory_limit` bytes (default: 3/4 of this
    machine's memory) is refused before any work starts. Payloads are looked up in and stored to
    `cache_dir` (default: usdfrac.cache.default_cache_dir()) unless `cache` is False; `force`
    rebuilds them all. `jobs` > 1 fractures prims in worker processes (safe from a script
    without a main guard and from a DCC's embedded Python); `executor` (a concurrent.futures
    Executor, e.g. from dask_executor) runs them there instead. `on_prim(report, result)` is called as
    each prim finishes. `physics_scene` adds /PhysicsScene (Earth gravity in stage units) to the output
    layer, for previews and tests. `report_path` names where the caller will write the report, so that
    it is checked with the other outputs before any work: no path written may be a layer the stage uses.
    A second run into the same output waits up to `lock_timeout` seconds for the first.

    Returns a Report (its `exit_code` says what happened); never calls sys.exit. Raises
    InputError when the scene cannot be opened or the options are unusable.
    """
    settings = _settings(seeds, dry_run, time, force, strict, memory_limit, cache, cache_dir, physics_scene,
                         progress, on_prim, jobs=jobs, report_path=report_path, lock_timeout=lock_timeout)
    plan = plan_scene(scene, output, settings)
    scheduler = Scheduler(settings, jobs=jobs, expected=len(pending_prims(plan)), executor=executor)
    try:
        scheduler.add(plan)
        scheduler.finish()  # writes the output layer
    finally:
        scheduler.close()
        plan.lock.close()
    return plan.report


def process_many(inputs: Sequence[str | Path], *, output: str | Path | None = None,
                 include: Sequence[str] = (), exclude: Sequence[str] = (), shard: tuple[int, int] | None = None,
                 seeds: Sequence[int] | None = None, dry_run: bool = False, jobs: int = 1,
                 time: float | None = None, force: bool = False, strict: bool = False,
                 memory_limit: int | None = None, cache: bool = True, cache_dir: str | Path | None = None,
                 physics_scene: bool = False, report_path: str | Path | None = None, lock_timeout: float = 10.0,
                 progress: Callable[[str], None] | None = None,
                 on_prim: Callable[[Report, PrimResult], None] | None = None, executor=None) -> BatchReport:
    """Fracture a library: scene files and folders (searched recursively for USD files, filtered by
    the `include` and `exclude` globs on their paths relative to the folder). Every scene's prims
    go through one scheduler. With `output`, outputs go to that folder mirroring the input tree;
    without it, each beside its scene. `shard` = (i, n) keeps the i-th of n deterministic parts
    (1 <= i <= n), so n runners together write exactly what one runner would. `executor` as for
    `process`.

    Returns a BatchReport: one Report per scene, and the scenes that could not be opened (exit 2).
    Raises InputError when the options are unusable or nothing matches.
    """
    settings = _settings(seeds, dry_run, time, force, strict, memory_limit, cache, cache_dir, physics_scene,
                         progress, on_prim, jobs=jobs, report_path=report_path, lock_timeout=lock_timeout)
    scenes = select_shard(expand_inputs(inputs, include=include, exclude=exclude), shard)
    outputs = mirrored_outputs(scenes, output)
    batch = BatchReport(shard=f"{shard[0]}/{shard[1]}" if shard else None)
    plans = []
    scheduler = Scheduler(settings, jobs=jobs, executor=executor)
    try:
        for (scene, _), scene_output in zip(scenes, outputs):
            try:
                plans.append(plan_scene(scene, scene_output, settings))
            except InputError as error:  # one unreadable file: the others still go through
                batch.errors.append({"scene": str(scene), "message": str(error)})
                continue
            scheduler.add(plans[-1])  # its prims start while the next scene is read
        scheduler.finish()  # writes the output layers
    finally:
        scheduler.close()
        for plan in plans:
            plan.lock.close()
    batch.reports = [plan.report for plan in plans]
    return batch


def _settings(seeds, dry_run, time, force, strict, memory_limit, use_cache, cache_dir, physics_scene, progress,
              on_prim, *, jobs, report_path, lock_timeout):
    from . import discover

    if not isinstance(jobs, int) or jobs < 1:
        raise InputError(f"jobs must be an integer of at least 1 (got {jobs!r})")
    if seeds is not None:
        seeds = tuple(int(seed) for seed in seeds)
        if any(not 0 <= seed <= discover.MAX_SEED for seed in seeds):
            raise InputError(f"seeds must be integers in 0..{discover.MAX_SEED} (got {list(seeds)})")
    folder = (Path(cache_dir) if cache_dir is not None else cache.default_cache_dir()) if use_cache else None
    report = Path(report_path) if report_path not in (None, "-") else None
    return Settings(seeds, dry_run, time, force, strict, memory_limit, jobs, report, lock_timeout, folder,
                    physics_scene, on_prim or (lambda report, result: None), progress or (lambda message: None))


# ---------------------------------------------------------------------------------------------------------
# Libraries of files: which scenes, and where their outputs go


def expand_inputs(inputs: Iterable[str | Path], *, include: Sequence[str] = (),
                  exclude: Sequence[str] = ()) -> list[tuple[Path, Path]]:
    """(scene, its path relative to the folder it was found in) for every input: a file as given,
    a folder searched recursively for USD files that `include` (any glob, default all) and not
    `exclude`, matched against the relative path and the file name. usdfrac's own outputs are
    skipped. Sorted and without duplicates."""
    found: dict[Path, Path] = {}
    for item in inputs:
        path = Path(item)
        if path.is_dir():
            for scene in sorted(path.rglob("*")):
                relative = scene.relative_to(path)
                if (scene.is_file() and scene.suffix.lower() in SCENE_SUFFIXES and not _is_ours(relative)
                        and _selected(relative, include, exclude)):
                    found.setdefault(scene.resolve(), relative)
        elif path.is_file():
            found.setdefault(path.resolve(), Path(path.name))
        else:
            raise InputError(f"{path}: no such file or folder")
    if not found:
        raise InputError(f"no USD files in {', '.join(str(i) for i in inputs)}"
                         + (" that match the --include/--exclude globs" if include or exclude else ""))
    return sorted(found.items())


def _is_ours(relative: Path) -> bool:
    """A file usdfrac wrote: an output layer, a source snapshot, or anything in a payload folder."""
    return (relative.name.endswith(".fractured.usda") or relative.name.endswith(".fractured_source.usda")
            or any(part.endswith("_payloads") for part in relative.parts[:-1]))


def _selected(relative: Path, include: Sequence[str], exclude: Sequence[str]) -> bool:
    def matches(pattern: str) -> bool:
        return fnmatch.fnmatch(relative.as_posix(), pattern) or fnmatch.fnmatch(relative.name, pattern)

    return (not include or any(map(matches, include))) and not any(map(matches, exclude))


def select_shard(scenes: list[tuple[Path, Path]], shard: tuple[int, int] | None) -> list[tuple[Path, Path]]:
    """Shard i of n (1-based): every n-th scene of the sorted list, starting at the i-th. A whole scene
    stays in one shard, since its output layer names all its prims."""
    if shard is None:
        return scenes
    index, count = shard
    if not (isinstance(index, int) and isinstance(count, int) and 1 <= index <= count):
        raise InputError(f"shard must be I/N with 1 <= I <= N (got {index}/{count})")
    return scenes[index - 1::count]


def mirrored_outputs(scenes: list[tuple[Path, Path]], output: str | Path | None) -> list[Path]:
    """Each scene's output layer: beside it without `output`; else under the folder `output`, at
    the scene's path relative to the common folder of the inputs (a folder input itself, or a
    file input's folder), so the input tree is mirrored."""
    if output is None:
        return [default_output(scene) for scene, _ in scenes]
    roots = [scene.parents[len(relative.parts) - 1] for scene, relative in scenes]
    common = Path(os.path.commonpath(roots))
    return [Path(output) / default_output(scene.relative_to(common)) for scene, _ in scenes]


# ---------------------------------------------------------------------------------------------------------
# One scene: open, discover, look up the cache (all here, in the parent)


def open_scene(scene, output: str | Path | None, *, dry_run: bool, report: Path | None = None):
    """(stage, the layer the output sublayers, output path, report inputs) for a path or an open stage.

    An open stage whose root layer is anonymous or has unsaved edits is fractured as it is in memory:
    its root layer is exported beside the output, as a snapshot that the output sublayers and the
    report hashes (discover.open_scene refuses what cannot be carried over)."""
    from . import author, discover

    opened = discover.open_scene(scene)
    if opened.path is None and output is None:
        raise InputError("the stage's root layer is anonymous (never saved): pass output= to say where to write; "
                         "its in-memory content is exported beside the output")
    output_path = Path(output) if output is not None else default_output(Path(opened.path))
    check_outputs(opened.stage, output_path, report, dry_run=dry_run)
    source = opened.stage.GetRootLayer()
    if opened.in_memory:
        snapshot = snapshot_path(output_path)
        text = author.snapshot_text(source, snapshot.parent)
        inputs = [{"path": str(snapshot), "sha256": hashlib.sha256(text.encode()).hexdigest(),
                   "inMemory": opened.path or source.identifier}]
        if not dry_run:
            source = author.write_snapshot(text, snapshot)
    else:
        inputs = [{"path": opened.path, "sha256": sha256_file(opened.path)}]
    inputs += [{"path": path, "sha256": sha256_file(path)} for path in opened.files]
    return opened.stage, source, output_path, inputs


def check_outputs(stage, output: Path, report: Path | None, *, dry_run: bool) -> None:
    """Before any work: every path the run will write (output layer, payload folder, report) is neither a
    layer the stage uses nor holds one, its format can be written, and its folder exists or can be made."""
    from . import discover

    files.check_writable_format(output, "output")
    if report is not None and files.real(report).is_dir():
        raise InputError(f"the report {report} is a folder; give a file name")
    folder = payload_folder(output)
    writes = {"output": output, "payload folder": folder, "report": report, "source snapshot": snapshot_path(output)}
    files.check_writes(writes, discover.layer_files(stage), folders=["payload folder"])
    if report is not None:
        files.prepare_folder(report, "report")
    if not dry_run:
        files.prepare_folder(output, "output")
        if folder.exists() and not folder.is_dir():
            raise InputError(f"the payload folder {folder} is a file; move it or choose another output")


def plan_scene(scene, output, settings: Settings) -> ScenePlan:
    """Open and discover one scene, and resolve every prim that needs no work: failed in discovery,
    too large, or all its payloads cached (restored into the output's payload folder here)."""
    from pxr import Usd

    from . import discover

    stage, source, output_path, inputs = open_scene(scene, output, dry_run=settings.dry_run,
                                                    report=settings.report_path)
    report = Report(tool=tool_versions(), output=str(output_path), inputs=inputs)
    info = discover.stage_info(stage)
    time_code = Usd.TimeCode.Default() if settings.time is None else Usd.TimeCode(settings.time)
    tagged, issues = discover.discover(stage, time=time_code, seeds=settings.seeds)
    if settings.strict:
        tagged = [replace(prim, params=replace(prim.params, repair="strict")) for prim in tagged]
    owned, failed = _sort_issues(issues, [prim.path for prim in tagged])
    report.issues = owned.pop("", [])
    for path, found in failed.items():
        _finish(settings, report, PrimResult(prim=path, status="failed", issues=found))
    if settings.memory_limit is not None:
        limit, where = settings.memory_limit, "the memory limit"
    else:
        limit, where = workers.memory_limit(max(1, min(settings.jobs, len(tagged))))
    for prim in [prim for prim in tagged if limit and estimate_memory(prim) > limit]:
        issue = Issue(ERROR, "too-large", prim.path, _too_large(prim, limit, where))
        _finish(settings, report, PrimResult(prim=prim.path, status="failed", parameters=prim.params.as_dict(),
                                             issues=owned.get(prim.path, []) + [issue]))
        tagged.remove(prim)
    keys = {prim.path: cache.prim_keys(prim, info) for prim in tagged}
    plan = ScenePlan(stage, source, output_path, info, report, settings.dry_run, _same_assets(tagged, keys), owned,
                     keys)
    if not settings.dry_run:  # one writer per output at a time: a second run waits for it, then gives up
        plan.folder.mkdir(parents=True, exist_ok=True)
        plan.lock.enter_context(files.locked(plan.folder, timeout=settings.lock_timeout,
                                             what="output's payload folder"))
        files.sweep_temporaries(plan.folder, locked=True)
        files.sweep_temporaries(output_path.parent, targets=[output_path], locked=True)
    for first in [members[0] for members in plan.same.values()]:
        result = PrimResult(prim=first.path, parameters=first.params.as_dict(), content_hash=keys[first.path][0])
        if _restore_cached(plan, first, result, settings):
            complete_prim(plan, first, result, settings)
    settings.say(f"{scene if not isinstance(scene, Usd.Stage) else output_path}: {len(tagged)} tagged prim(s), "
                 f"{len(pending_prims(plan))} to fracture")
    return plan


def _restore_cached(plan: ScenePlan, prim, result: PrimResult, settings: Settings) -> bool:
    """Fill `result` from the cache when every seed's payload is there (copied into the payload
    folder unless already identical); False on any miss."""
    from . import author

    if settings.cache_dir is None:
        result.cache = "off"
        return False
    entries = {} if settings.force else {seed: cache.lookup(settings.cache_dir, key)
                                         for seed, key in plan.keys[prim.path][1].items()}
    if settings.force or not all(entries.values()):
        result.cache = "miss"
        return False
    result.cache = "hit"
    payloads = payload_files(plan, prim)
    first = entries[prim.params.seeds[0]].record
    result.pieces = int(first["pieces"])
    result.issues = [_rebase(Issue(**issue), first["prim"], prim.path) for issue in first.get("issues", [])]
    for seed in prim.params.seeds:
        record = entries[seed].record
        result.groups[author.variant_name(seed)] = int(record["groups"])
        if record.get("dust"):
            result.dust[author.variant_name(seed)] = dict(record["dust"])
    result.outputs = [str(path) for path in payloads.values()]
    if settings.dry_run:
        result.status = "planned"
        return True
    try:
        for seed, entry in entries.items():
            cache.restore(entry, payloads[seed])
    except FileNotFoundError:
        if all(entry.payload.exists() for entry in entries.values()):
            raise
        # pruned since the lookup (`usdfrac cache` beside this build): a miss, fractured afresh
        log.info("%s: its cache entry was removed while it was restored; fracturing it", prim.path)
        result.cache = "miss"
        return False
    except OSError as error:
        result.status = "failed"
        result.issues.append(Issue(ERROR, "write-failed", prim.path, f"could not write its payloads: {error}"))
        return True
    result.status = "cached"
    return True


def _rebase(issue: Issue, old: str, new: str) -> Issue:
    """An issue found on prim `old`, said of prim `new` (the same asset at another path)."""
    if old == new:
        return issue

    def rebase(text: str) -> str:
        return text.replace(old + "/", new + "/")

    return replace(issue, prim=new if issue.prim == old else rebase(issue.prim), message=rebase(issue.message))


def payload_files(plan: ScenePlan, prim) -> dict[int | None, Path]:
    """The prim's payload file per seed, and under None its intact payload (rigid body and colliders)."""
    from . import author

    return {seed: plan.folder / author.payload_file_name(prim.path, seed) for seed in (*prim.params.seeds, None)}


def pending_prims(plan: ScenePlan) -> list:
    """The first prim of each asset whose result is not known yet (it needs a worker)."""
    done = {result.prim for result in plan.report.prims}
    return [members[0] for members in plan.same.values() if members[0].path not in done]


# ---------------------------------------------------------------------------------------------------------
# The scheduler: every scene's pending prims, serially or in worker processes


class Scheduler:
    """One queue for the pending prims of every scene. `add` a plan as soon as it is discovered: its
    prims start while the next scene is read. Results are authored here, in the parent, as they come
    back, and a scene's output layer is written (and its stage let go) once its last prim is in, so a
    large library streams through. At most `window` prims are out at a time: memory stays bounded.

    jobs > 1 runs prims in worker processes, started at the first miss (a fully cached run starts
    none); `executor` (any concurrent.futures.Executor, e.g. a Dask cluster's, see executor_for)
    runs them there instead."""

    def __init__(self, settings: Settings, *, jobs: int, expected: int | None = None, executor=None):
        self.settings, self.jobs, self.expected = settings, jobs, expected
        self.executor, self.own_pool = executor, executor is None
        self.futures: dict = {}  # future -> (plan, prim)
        self.remaining: dict[int, int] = {}  # id(plan) -> its prims not yet authored
        # Twice the workers: none waits for its next prim, and few results wait in memory.
        self.window = 2 * getattr(executor, "usdfrac_slots", jobs)
        # Fracture modes are cached beside the payloads, unless --force asks to compute everything again.
        self.modes_cache = None if settings.force else settings.cache_dir

    def add(self, plan: ScenePlan) -> None:
        tasks = sorted(pending_prims(plan), key=lambda prim: -_triangle_count(prim))  # long jobs first
        parallel = self.executor is not None or (self.jobs > 1 and (self.expected is None or len(tasks) > 1))
        if tasks and parallel:
            self.remaining[id(plan)] = len(tasks)
            for prim in tasks:
                while len(self.futures) >= self.window:
                    self._collect(self._next_done())
                self._submit(plan, prim)
        else:
            for prim in tasks:
                self.settings.say(f"fracturing {prim.path}")
                _author(plan, prim, compute_prim(prim, plan.info, plan.dry_run, self.modes_cache), self.settings)
            finish_scene(plan, self.settings)
        if not self.own_pool:  # ours hands finished prims out through next_done only, each once
            for future in [future for future in self.futures if future.done()]:
                self._collect(future)

    def _submit(self, plan: ScenePlan, prim) -> None:
        if not self.own_pool:
            # a foreign executor's workers may run elsewhere, where this cache folder is not theirs
            self.futures[self.executor.submit(compute_prim, prim, plan.info, plan.dry_run)] = (plan, prim)
            return
        if self.executor is None:
            count = min(self.jobs, self.expected or self.jobs)
            threads = max(1, (os.cpu_count() or 1) // count)
            self.executor = workers.WorkerPool(compute_prim, jobs=count, on_death=_worker_died,
                                               starting=lambda: _clean_spawn(threads=threads))
        self.futures[self.executor.submit(prim, plan.info, plan.dry_run, self.modes_cache)] = (plan, prim)

    def _next_done(self):
        """The next finished prim's future: from our workers, or from a foreign executor."""
        return self.executor.next_done() if self.own_pool else next(as_completed(self.futures))

    def finish(self) -> None:
        """Author every result still out, then stop the workers."""
        try:
            while self.futures:
                self._collect(self._next_done())
        finally:
            self.close()

    def close(self) -> None:
        """Stop the workers (ours within seconds, however they are busy)."""
        if self.own_pool and self.executor is not None:
            self.executor.shutdown()
            self.executor = None

    def _collect(self, future) -> None:
        plan, prim = self.futures.pop(future)
        _author(plan, prim, future.result(), self.settings)
        self.remaining[id(plan)] -= 1
        if not self.remaining[id(plan)]:
            del self.remaining[id(plan)]
            finish_scene(plan, self.settings)


_THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")  # workers do no USD work


@contextlib.contextmanager
def _clean_spawn(*, threads: int):
    """While worker processes start (spawn): run a real Python, not the main module.

    spawn's children re-run the parent's main module (multiprocessing.spawn._fixup_main_from_path or
    _from_name), so a script without a `__main__` guard would call process() again in every worker;
    forkserver's server (it preloads `__main__`) and children do the same. The children are told about the main module while they
    start, so for that moment `__main__` is a bare module and there is nothing to re-run: the worker
    entry (compute_prim) lives in usdfrac, which the children import by name. sys.executable may be
    a DCC (Maya, Houdini), so the children run worker_python(). Thread counts for BLAS, OpenMP
    (torch) go in their environment: each worker gets its share of the cores (manifold3d's TBB has
    no such setting)."""
    from multiprocessing import spawn

    python = worker_python()
    main, executable = sys.modules["__main__"], spawn.get_executable()
    unset = [name for name in _THREAD_VARIABLES if name not in os.environ]  # a user's own setting is kept
    sys.modules["__main__"] = types.ModuleType("__main__")
    spawn.set_executable(python)
    os.environ.update({name: str(threads) for name in unset})
    try:
        yield
    finally:
        sys.modules["__main__"] = main
        spawn.set_executable(executable)
        for name in unset:
            os.environ.pop(name, None)


_PYTHON_NAME = re.compile(r"^(python|pythonw|mayapy|hython)(\d+(\.\d+)?)?(\.exe)?$", re.IGNORECASE)


def worker_python() -> str:
    """A Python interpreter for worker processes: $USDFRAC_PYTHON, else multiprocessing's executable
    (sys.executable unless the host set another) when it is a Python, else the interpreter of this
    Python's installation (sys.executable is the host application inside a DCC). InputError when
    there is none."""
    from multiprocessing import spawn

    chosen = os.environ.get("USDFRAC_PYTHON")
    if chosen:
        return chosen
    for candidate in (os.fsdecode(spawn.get_executable() or ""), sys.executable):  # bytes once set, on POSIX
        if candidate and _PYTHON_NAME.match(Path(candidate).name) and os.access(candidate, os.X_OK):
            return candidate
    version = f"{sys.version_info.major}.{sys.version_info.minor}"
    folders = [Path(sys.exec_prefix) / "bin", Path(sys.exec_prefix), Path(sys.executable).parent]
    names = [f"python{version}", f"python{sys.version_info.major}", "python", "python.exe"]
    for candidate in [getattr(sys, "_base_executable", "")] + [str(f / n) for f in folders for n in names]:
        if candidate and _PYTHON_NAME.match(Path(candidate).name) and os.access(candidate, os.X_OK):
            return candidate
    raise InputError(f"jobs > 1 needs a Python interpreter for its workers and {sys.executable} is not one: "
                     "set USDFRAC_PYTHON to this application's Python (e.g. mayapy, hython), or use jobs=1")


@contextlib.contextmanager
def dask_executor(address: str):
    """A Dask cluster's executor for process(executor=...), connected to the scheduler at `address`
    (e.g. tcp://10.0.0.5:8786) for the duration of the `with`. Workers get plain arrays and send back
    plain arrays (all USD authoring and every file stay here), so they need usdfrac and the same
    dependency versions installed, but no shared files. Needs the `distributed` extra."""
    try:
        from distributed import Client
    except ImportError:
        raise InputError("a Dask cluster needs the distributed extra: pip install 'usdfrac[distributed]'") from None
    try:
        client = Client(address, timeout=30)
    except (OSError, TimeoutError, ValueError) as error:
        raise InputError(f"cannot reach the Dask scheduler at {address}: {error}") from None
    try:
        executor = client.get_executor(pure=False)  # each prim once, even where two look alike
        executor.usdfrac_slots = max(1, sum(worker.get("nthreads", 1)
                                            for worker in client.scheduler_info()["workers"].values()))
        yield executor
    finally:
        client.close()


# ---------------------------------------------------------------------------------------------------------
# One prim: the heavy work (in a worker) on plain arrays, then USD authoring (in the parent)


@dataclass
class Computed:
    """What compute_prim sends back: plain arrays, authored to USD by the parent."""

    result: PrimResult
    fracture: object = None  # fracture.Fracture
    collections: dict = field(default_factory=dict)  # seed -> collection.GeometryCollection
    intact: object = None  # collection.IntactBody: the whole object's mass and compound collider
    merged_groups: dict = field(default_factory=dict)  # seed -> groups the clustering merged for being too small


def compute_prim(prim, info, dry_run: bool, modes_cache: Path | None = None) -> Computed:
    """Extract, fracture, cluster and build the collections of one tagged prim (the worker entry:
    plain arrays in, plain arrays out, no USD). A dry run stops after extract. The clustering's fracture
    modes are looked up in and stored to the cache folder `modes_cache` (None: not cached). Never raises but
    InputError (unusable model weights: the whole run stops with exit code 2)."""
    from .cluster import cluster_groupings, group_count_shortfall
    from .collection import build_collection, intact_body, object_volume, piece_colliders
    from .extract import extract
    from .fracture import fracture, sample_sites

    params = prim.params
    result = PrimResult(prim=prim.path, parameters=params.as_dict())
    timings = result.timings
    try:
        started = clock.perf_counter()
        solid, repairs = extract(prim.meshes, prim=prim.path, repair=params.repair == "repair",
                                 subdivision=params.subdivision)
        result.issues += [Issue(WARNING, r.code, prim.path, r.message) for r in repairs]
        timings["extract"] = clock.perf_counter() - started
        if dry_run:
            result.status = "planned"
            return Computed(result)
        started = clock.perf_counter()
        pieces = fracture(solid, sample_sites(solid, params.cell_count, seed=SITE_SEED))
        timings["fracture"] = clock.perf_counter() - started
        started = clock.perf_counter()
        with cache.modes_cache_in(modes_cache):
            groupings = cluster_groupings(pieces, params.group_count, method=params.clustering, seeds=params.seeds,
                                          min_fragment_size=params.min_fragment_size)
        labels = {seed: grouping.labels for seed, grouping in groupings.items()}
        timings["cluster"] = clock.perf_counter() - started
        started = clock.perf_counter()
        colliders = piece_colliders(pieces)  # shared by every seed and the intact body
        units = {"meters_per_unit": info.meters_per_unit, "kilograms_per_unit": info.kilograms_per_unit}
        # The prim's own physics:mass, where it has one, shared by its fragments in proportion to their volume.
        density = params.density if params.mass is None else \
            params.mass / (object_volume(pieces) * info.meters_per_unit ** 3)
        collections = {seed: build_collection(pieces, labels[seed], seed=seed, density=density,
                                              levels=params.levels, strength=params.strength,
                                              min_fragment_size=params.min_fragment_size, colliders=colliders,
                                              **units)
                       for seed in params.seeds}
        for seed, collection in collections.items():
            check_fragments(collection, pieces, prim=prim.path, seed=seed)
        short = {seed: len(c.groups) for seed, c in collections.items() if len(c.groups) != params.group_count}
        if short:  # the contact graph did not allow exactly K (usdfrac.cluster.hold_group_count)
            reason = group_count_shortfall(params.group_count, next(iter(short.values())), len(pieces.pieces))
            got = ", ".join(f"seed_{seed} has {count}" for seed, count in short.items())
            result.issues.append(Issue(WARNING, "group-count", prim.path,
                                       f"asked for {params.group_count} groups, {got}: {reason}"))
        fallen = [seed for seed, grouping in groupings.items() if grouping.fallback]
        if fallen:  # `volume-impacts` (or `physics`' even seeds) could not use its volume mesh
            result.issues.append(Issue(WARNING, "volume-mesh", prim.path, ", ".join(f"seed_{s}" for s in fallen)
                                       + f": {groupings[fallen[0]].fallback}"))
        timings["collection"] = clock.perf_counter() - started
        result.pieces = len(pieces.pieces)
        result.status = "done"
        return Computed(result, pieces, collections, intact_body(pieces, colliders, density=density, **units),
                        {seed: grouping.merged_groups for seed, grouping in groupings.items()})
    except PrimError as error:
        result.status = "failed"
        result.issues.append(error.issue)
    except InputError:
        raise
    except MemoryError:  # RLIMIT_AS or a cgroup limit reached in spite of the estimate
        result.status = "failed"
        result.issues.append(Issue(ERROR, "out-of-memory", prim.path, "ran out of memory while fracturing it; "
                                   "lower usdfrac:cellCount, decimate the mesh or run fewer jobs"))
    except Exception as error:  # a bug: keep going with the other prims, report it as internal
        workers.raise_if_interrupted(error)
        log.debug("internal error on %s", prim.path, exc_info=True)
        result.status = "failed"
        result.issues.append(Issue(ERROR, "internal-error", prim.path,
                                   f"{type(error).__name__}: {error}\n{traceback.format_exc(limit=5)}"))
    return Computed(result)


def _worker_died(task, how: str) -> Computed:
    """The result of a prim whose worker process died (killed, out of memory): an error on that prim."""
    prim = task[0]
    result = PrimResult(prim=prim.path, status="failed", parameters=prim.params.as_dict())
    result.issues.append(Issue(ERROR, "worker-died", prim.path, f"the worker process fracturing it {how}; "
                               "nothing of it was written (a rerun retries it, or lower -j or --max-memory)"))
    return Computed(result)


def _author(plan: ScenePlan, prim, computed: Computed, settings: Settings) -> None:
    """Write a computed prim's payloads, store them in the cache, and complete it."""
    from . import author

    result = computed.result
    result.content_hash, keys = plan.keys[prim.path]
    result.cache = "off" if settings.cache_dir is None else "miss"
    payloads = payload_files(plan, prim)
    if result.status == "planned":
        result.outputs = [str(payloads[seed]) for seed in prim.params.seeds]
    elif result.status == "done":
        params = prim.params
        checksum = cache.model_checksum(params.clustering)
        started = clock.perf_counter()
        try:
            for seed in params.seeds:
                collection = computed.collections[seed]
                variant = author.variant_name(seed)
                result.dust[variant] = {"mergedGroups": computed.merged_groups[seed] + collection.merged_groups,
                                        "droppedBonds": collection.dropped_bonds,
                                        "foldedBonds": collection.folded_bonds}
                author.write_payload(collection, computed.fracture, payloads[seed], params=params, info=plan.info,
                                     payload=author.PayloadInfo(keys[seed], seed, params.clustering, checksum,
                                                                result.dust[variant], prop=prim.path.rsplit("/", 1)[-1]))
                result.groups[variant] = len(collection.groups)
            author.write_intact_payload(computed.intact, payloads[None], params=params, info=plan.info,
                                        content_hash=keys[None], pieces=result.pieces)
        except OSError as error:  # a full disk, a read-only folder: what was written before stays whole
            result.status = "failed"
            result.issues.append(Issue(ERROR, "write-failed", prim.path, f"could not write its payloads: {error}"))
        result.timings["author"] = clock.perf_counter() - started
        result.outputs = [str(path) for path in payloads.values()]
        if result.status == "done" and settings.cache_dir is not None:
            issues = [vars(issue) for issue in result.issues]
            for seed in params.seeds:
                variant = author.variant_name(seed)
                cache.store(settings.cache_dir, keys[seed], payloads[seed], pieces=result.pieces,
                            groups=result.groups[variant], prim=prim.path, issues=issues,
                            dust=result.dust.get(variant, {}))
            cache.store(settings.cache_dir, keys[None], payloads[None], pieces=result.pieces, groups=1,
                        prim=prim.path, issues=issues, dust={})
    complete_prim(plan, prim, result, settings)


def complete_prim(plan: ScenePlan, first, result: PrimResult, settings: Settings) -> None:
    """Record the result of the first prim of an asset for it and every prim that shares it."""
    from . import author

    output = None
    if result.status in ("done", "cached"):
        payloads = payload_files(plan, first)
        output = author.PrimOutput(first.path, [(seed, payloads[seed]) for seed in first.params.seeds],
                                   [mesh.path for mesh in first.meshes], first.exterior_material,
                                   first.params.interior_material, payloads[None], first.display_color,
                                   first.rigid_body, first.held)
    members = plan.same[first.path]
    # All shares from the first's own result, before each gets its discovery issues: a member took the first's too.
    for member, (member_result, member_output) in zip(members, [_share(result, output, first, m) for m in members]):
        member_result.issues = plan.owned.get(member.path, []) + member_result.issues
        if member_output is not None:
            plan.outputs.append(member_output)
        _finish(settings, plan.report, member_result)


def _finish(settings: Settings, report: Report, result: PrimResult) -> None:
    report.prims.append(result)
    settings.on_prim(report, result)


def finish_scene(plan: ScenePlan, settings: Settings) -> Report:
    """Write the scene's output layer from its done and cached prims; the report, prims sorted."""
    from . import author

    report = plan.report
    report.prims.sort(key=lambda r: r.prim)
    if not plan.dry_run and plan.outputs:
        before = author.referenced_files(plan.output)
        try:
            author.write_output_layer(plan.source_layer, plan.output, plan.outputs, info=plan.info, stage=plan.stage,
                                      physics_scene=settings.physics_scene)
            settings.say(f"wrote {plan.output}")
            if report.exit_code == 0:  # payloads of removed seeds or prims go; a failed run keeps what it had
                remove_stale_payloads(plan.folder, before - author.referenced_files(plan.output))
        except OSError as error:  # the previous output layer, if any, is still whole
            report.issues.append(Issue(ERROR, "write-failed", "", f"could not write {plan.output}: {error}"))
    plan.lock.close()
    plan.stage = plan.source_layer = None  # a library streams: the scene's stage and meshes can go
    plan.same, plan.outputs = {}, []
    return report


def remove_stale_payloads(folder: Path, candidates) -> list[Path]:
    """Delete the payloads the previous output layer used and the new one does not (removed seeds or prims):
    only files in this output's payload folder with our payload naming."""
    from .author import PAYLOAD_NAME

    removed = []
    real_folder = files.real(folder)
    for path in sorted(candidates):
        if path.parent == real_folder and PAYLOAD_NAME.match(path.name) and path.is_file():
            path.unlink(missing_ok=True)
            removed.append(path)
    if removed:
        log.info("removed %d payloads the output no longer uses from %s", len(removed), folder)
    return removed


def _same_assets(tagged, keys: dict[str, tuple]) -> dict[str, list]:
    """Tagged prims grouped by content and seeds, under the first of each group (the one fractured)."""
    groups: dict[tuple, list] = {}
    for prim in tagged:
        groups.setdefault((keys[prim.path][0], prim.params.seeds), []).append(prim)
    return {members[0].path: members for members in groups.values()}


def _share(result: PrimResult, output, first, member):
    """`member`'s result and output layer entry when it is the same asset as `first`: the same
    payload files, its own meshes hidden and its own materials bound; status "shared"."""
    if member is first:
        return result, output

    issues = [_rebase(issue, first.path, member.path) for issue in result.issues]
    status = "shared" if result.status in ("done", "cached") else result.status
    shared = replace(result, prim=member.path, status=status, issues=issues, timings={})
    if output is None:
        return shared, None
    return shared, replace(output, prim=member.path, hidden=[mesh.path for mesh in member.meshes],
                           exterior_material=member.exterior_material, display_color=member.display_color,
                           rigid_body=member.rigid_body, held=member.held,
                           interior_material=member.params.interior_material)


def _sort_issues(issues: list[Issue], tagged: list[str]) -> tuple[dict[str, list[Issue]], dict[str, list[Issue]]]:
    """Issues by the tagged prim they concern (a mesh's issue goes to its tagged ancestor; "" holds
    stage-level warnings), and the errors of prims that could not even be discovered."""
    owned: dict[str, list[Issue]] = {}
    failed: dict[str, list[Issue]] = {}
    for issue in issues:
        owner = next((path for path in tagged if issue.prim == path or issue.prim.startswith(path + "/")), None)
        if owner is not None:
            owned.setdefault(owner, []).append(issue)
        elif issue.severity == ERROR:
            failed.setdefault(issue.prim, []).append(issue)
        else:
            owned.setdefault("", []).append(issue)
    return owned, failed


def check_fragments(collection, pieces, *, prim: str, seed: int) -> None:
    """PrimError (invalid-fragment) naming each mesh about to be authored that is not a closed, oriented 2-manifold
    without degenerate faces in float32, or whose volume is not its pieces' (usdfrac.solid.mesh_defects)."""
    from .solid import mesh_defects

    found = []
    for g, group in enumerate(collection.groups):
        group_name = f"Group_{g:03d}"  # as author.group_name (no USD import here: this runs in the workers)
        meshes = ([(group_name, group.mesh, sum(pieces.pieces[i].volume for i in group.pieces))]
                  if group.mesh is not None else
                  [(f"{group_name}/Pieces/Piece_{i:04d}", pieces.pieces[i], pieces.pieces[i].volume)
                   for i in group.pieces])
        found += [f"{name}: {', '.join(problems)}" for name, mesh, volume in meshes
                  if (problems := mesh_defects(mesh.positions, mesh.triangles, volume=volume))]
    if found:
        points = pieces.sites  # they span the solid (its pieces may have collapsed altogether)
        far, size = float(np.abs(points).max()), float(np.ptp(points, axis=0).max())
        hint = (f"its points lie up to {far:.4g} from its origin at a size of {size:.4g}, too far out for float32 "
                "points to hold its cuts: move the points near the prim's origin (the offset into its transform)"
                if far > 100 * size else "please report this with the JSON report")
        raise PrimError("invalid-fragment", prim, f"seed {seed}: {len(found)} meshes would be authored broken and "
                        f"were not written: {'; '.join(found[:4])}{' …' if len(found) > 4 else ''}; {hint}")
