"""Pipeline: orchestration of the stages for a whole stage, with caching, jobs and the report.

    discover -> extract -> fracture -> cluster -> collection -> author

The fine pieces are cut once per prim (they do not depend on the seed); each seed groups them
differently. Payloads are cached by a content hash of everything that determines them, so a CI
re-run rebuilds only what changed. Work per prim is independent and may run in worker processes;
results are gathered in prim order, so output bytes do not depend on the number of jobs.
"""
from __future__ import annotations

import functools
import hashlib
import json
import logging
import platform
import time as clock
import traceback
from dataclasses import replace
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from . import __version__, files, workers
from .report import ERROR, WARNING, Issue, InputError, PrimError, PrimResult, Report, sha256_file

log = logging.getLogger(__name__)

SITE_SEED = 0  # the fine tessellation is fixed per prim content; seeds vary the grouping


def default_output(scene: Path) -> Path:
    """props.usda -> props.fractured.usda beside it."""
    return scene.with_name(f"{scene.stem}.fractured.usda")


def payload_folder(output: Path) -> Path:
    """props.fractured.usda -> props.fractured_payloads/ beside it."""
    return output.with_name(f"{output.stem}_payloads")


def tool_versions() -> dict:
    """usdfrac's, Python's and the dependencies' versions (in the report, and in the cache key)."""
    return dict(_installed_versions())


@functools.lru_cache(maxsize=1)  # looked up once per process, not once per prim
def _installed_versions() -> dict:
    from importlib.metadata import PackageNotFoundError, version

    versions = {"usdfrac": __version__, "python": platform.python_version()}
    for package in ("usd-core", "manifold3d", "numpy", "scipy", "torch"):
        try:
            versions[package] = version(package)
        except PackageNotFoundError:
            versions[package] = None
    return versions


def cache_versions(clustering: str) -> dict:
    """The versions a payload's bytes depend on, for its cache key: a new manifold3d, usd-core, numpy or
    scipy can cut or write differently, so its payloads are rebuilt (torch only matters to neural)."""
    versions = {name: value for name, value in tool_versions().items() if name != "python"}
    if clustering != "neural":
        versions.pop("torch")
    return versions


def content_hash(solid, params, seed: int, model_checksum: str) -> str:
    """Hash of everything that determines one payload file."""
    digest = hashlib.sha256()
    digest.update(json.dumps({"versions": cache_versions(params.clustering),
                              "params": {**params.as_dict(), "seeds": None},
                              "seed": seed, "siteSeed": SITE_SEED, "model": model_checksum},
                             sort_keys=True).encode())
    for array in (solid.positions, solid.triangles, solid.corner_uvs, solid.corner_normals):
        if array is not None:
            digest.update(np.ascontiguousarray(array).tobytes())
    return digest.hexdigest()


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
    base = NEURAL_BASE_BYTES if params.clustering == "neural" else BASE_BYTES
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


def process(scene, *, output: str | Path | None = None, seeds: Sequence[int] | None = None,
            dry_run: bool = False, jobs: int = 1, time: float | None = None, force: bool = False,
            strict: bool = False, memory_limit: int | None = None, report_path: str | Path | None = None,
            lock_timeout: float = 10.0, progress: Callable[[str], None] | None = None) -> Report:
    """Fracture every tagged prim of `scene` (a path or an open Usd.Stage) and author the result.

    `strict` turns mesh repair off for every prim (as usdfrac:repair = "strict" does for one).
    A prim whose estimated peak memory exceeds `memory_limit` bytes (default: 3/4 of the memory this run
    may use, shared by the jobs) is refused before any work starts. `report_path` names where the caller
    will write the report, so that it is checked with the other outputs before any work.

    Returns a Report (its `exit_code` says what happened); never calls sys.exit. Raises InputError when the
    scene cannot be opened or the options are unusable: an output that would overwrite a layer the scene
    uses, an unwritable format or folder, another run writing the same output for over `lock_timeout` s.
    """
    from pxr import Usd

    from . import discover

    say = progress or (lambda message: None)
    stage, scene_path = _open(scene, output)
    if jobs < 1:
        raise InputError(f"jobs must be at least 1 (got {jobs})")
    if seeds is not None and any(not 0 <= int(seed) <= discover.MAX_SEED for seed in seeds):
        raise InputError(f"seeds must be integers in 0..{discover.MAX_SEED} (got {list(seeds)})")
    output_path = Path(output) if output is not None else default_output(scene_path)
    folder = payload_folder(output_path)
    report_file = Path(report_path) if report_path not in (None, "-") else None
    check_outputs(stage, output_path, folder, report_file, dry_run=dry_run)

    report = Report(tool=tool_versions(), output=str(output_path))
    for layer in sorted(stage.GetUsedLayers(), key=lambda l: l.identifier):
        if layer.realPath and Path(layer.realPath).is_file():
            report.inputs.append({"path": layer.realPath, "sha256": sha256_file(layer.realPath)})
    info = discover.stage_info(stage)
    time_code = Usd.TimeCode.Default() if time is None else Usd.TimeCode(time)
    tagged, issues = discover.discover(stage, time=time_code, seeds=tuple(seeds) if seeds else None)
    if strict:
        tagged = [replace(prim, params=replace(prim.params, repair="strict")) for prim in tagged]
    owned, failed = _sort_issues(issues, [prim.path for prim in tagged])
    report.issues = owned.pop("", [])
    report.prims = [PrimResult(prim=path, status="failed", issues=found) for path, found in failed.items()]
    if memory_limit is not None:
        limit, where = memory_limit, "the memory limit"
    else:
        limit, where = workers.memory_limit(max(1, min(jobs, len(tagged))))
    for prim in [prim for prim in tagged if limit and estimate_memory(prim) > limit]:
        issue = Issue(ERROR, "too-large", prim.path, _too_large(prim, limit, where))
        report.prims.append(PrimResult(prim=prim.path, status="failed", parameters=prim.params.as_dict(),
                                       issues=owned.get(prim.path, []) + [issue]))
        tagged.remove(prim)
    say(f"{len(tagged)} tagged prim(s) to fracture")
    run = dict(report=report, info=info, output_path=output_path, folder=folder, jobs=jobs, force=force, say=say)
    if dry_run:
        _fracture_all(stage, tagged, owned, dry_run=True, **run)
        return report
    folder.mkdir(parents=True, exist_ok=True)
    # One writer per output at a time: a second run into the same output waits, then gives up.
    with files.locked(folder, timeout=lock_timeout, what="output's payload folder"):
        files.sweep_temporaries(folder, locked=True)
        files.sweep_temporaries(output_path.parent, targets=[output_path], locked=True)
        _fracture_all(stage, tagged, owned, dry_run=False, **run)
    return report


def _open(scene, output):
    """(stage, path of its root layer or None) for a path or an open stage."""
    from pxr import Usd

    from . import discover

    if isinstance(scene, Usd.Stage):
        root = scene.GetRootLayer()
        if root.anonymous and output is None:
            raise InputError("the stage's root layer is anonymous: pass output= to say where to write")
        return scene, (Path(root.realPath) if root.realPath else None)
    scene_path = Path(scene)
    if not scene_path.exists():
        raise InputError(f"{scene_path}: no such file")
    return discover.open_stage(str(scene_path)), scene_path


def check_outputs(stage, output: Path, folder: Path, report: Path | None, *, dry_run: bool) -> None:
    """Before any work: every path the run will write (output layer, payload folder, report) is neither a
    layer the stage uses nor holds one, its format can be written, and its folder exists or can be made."""
    from . import discover

    files.check_writable_format(output, "output")
    if report is not None and files.real(report).is_dir():
        raise InputError(f"the report {report} is a folder; give a file name")
    writes = {"output": output, "payload folder": folder, "report": report}
    files.check_writes(writes, discover.layer_files(stage), folders=["payload folder"])
    if report is not None:
        files.prepare_folder(report, "report")
    if not dry_run:
        files.prepare_folder(output, "output")
        if folder.exists() and not folder.is_dir():
            raise InputError(f"the payload folder {folder} is a file; move it or choose another output")


def _fracture_all(stage, tagged, owned, *, report: Report, info, output_path: Path, folder: Path, dry_run: bool,
                  jobs: int, force: bool, say) -> None:
    """Fracture the prims (in worker processes when jobs > 1), collect their results in prim order, write
    the output layer and remove the payloads it no longer uses."""
    from . import author

    # One asset referenced many times is fractured once: the others share its payloads.
    same = _same_assets(tagged)
    tagged = [prim for prim in tagged if prim.path in same]
    recorded = {} if dry_run else author.recorded_payloads(output_path)
    tasks = [(prim, info, folder, dry_run, force, _recorded_for(prim, folder, recorded)) for prim in tagged]
    if jobs > 1 and len(tasks) > 1:
        outcomes = workers.run_in_workers(_process_prim, tasks, jobs=jobs, on_death=_worker_died)
    else:
        outcomes = []
        for task in tasks:
            say(f"fracturing {task[0].path}")
            outcomes.append(_process_prim(*task))
    prim_outputs = []
    for prim, (result, prim_output) in zip(tagged, outcomes):
        for member in same[prim.path]:
            member_result, member_output = _share(result, prim_output, prim, member)
            member_result.issues = owned.get(member.path, []) + member_result.issues
            report.prims.append(member_result)
            if member_output is not None:
                prim_outputs.append(member_output)
    report.prims.sort(key=lambda r: r.prim)
    if dry_run or not prim_outputs:
        return
    before = author.referenced_files(output_path)
    try:
        author.write_output_layer(stage.GetRootLayer(), output_path, prim_outputs, info=info)
        say(f"wrote {output_path}")
    except OSError as error:  # the previous output layer, if any, is still whole
        report.issues.append(Issue(ERROR, "write-failed", "", f"could not write {output_path}: {error}"))
        return
    if report.exit_code == 0:
        remove_stale_payloads(folder, before - author.referenced_files(output_path))


def _recorded_for(prim, folder: Path, recorded: dict[str, str]) -> dict[str, str]:
    """The recorded sha256 of this prim's payloads only (each task carries just its own)."""
    from .author import payload_file_name

    paths = (str(files.real(folder / payload_file_name(prim.path, seed))) for seed in prim.params.seeds)
    return {path: recorded[path] for path in paths if path in recorded}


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


def _worker_died(task, how: str):
    """The result of a prim whose worker process died (killed, out of memory): an error on that prim."""
    prim = task[0]
    result = PrimResult(prim=prim.path, status="failed", parameters=prim.params.as_dict())
    result.issues.append(Issue(ERROR, "worker-died", prim.path, f"the worker process fracturing it {how}; "
                               "nothing of it was written (a rerun retries it, or lower -j or --max-memory)"))
    return result, None


def source_hash(prim) -> str:
    """Hash of what a tagged prim's payloads are made from, independent of where it sits: its
    meshes in its own frame and its parameters (the interior material is bound outside them)."""
    digest = hashlib.sha256()
    params = {**prim.params.as_dict(), "interiorMaterial": None}
    digest.update(json.dumps(params, sort_keys=True).encode())
    for mesh in prim.meshes:
        digest.update(json.dumps([mesh.left_handed, mesh.subdivision_scheme, len(mesh.points),
                                  len(mesh.face_counts)]).encode())
        for array in (mesh.points, mesh.face_counts, mesh.face_indices, mesh.uvs, mesh.normals):
            digest.update(b"-" if array is None else np.ascontiguousarray(array).tobytes())
    return digest.hexdigest()


def _same_assets(tagged) -> dict[str, list]:
    """Tagged prims grouped by source_hash, under the first of each group (the one fractured)."""
    groups: dict[str, list] = {}
    for prim in tagged:
        groups.setdefault(source_hash(prim), []).append(prim)
    return {members[0].path: members for members in groups.values()}


def _share(result: PrimResult, output, first, member):
    """`member`'s result and output layer entry when it is the same asset as `first`: the same
    payload files, its own meshes hidden and its own materials bound; status "shared"."""
    if member is first:
        return result, output

    def rebase(text: str) -> str:
        return text.replace(first.path + "/", member.path + "/")

    issues = [replace(issue, prim=member.path if issue.prim == first.path else rebase(issue.prim),
                      message=rebase(issue.message)) for issue in result.issues]
    status = "shared" if result.status in ("done", "cached") else result.status
    shared = replace(result, prim=member.path, status=status, issues=issues, timings={})
    if output is None:
        return shared, None
    return shared, replace(output, prim=member.path, hidden=[mesh.path for mesh in member.meshes],
                           exterior_material=member.exterior_material,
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


def _process_prim(prim, info, folder: Path, dry_run: bool, force: bool, recorded: dict[str, str]):
    """One tagged prim, end to end. `recorded` holds the sha256 of each payload (by real path) that the
    previous output layer recorded. Returns (PrimResult, PrimOutput or None); never raises but InputError."""
    from . import author
    from .cluster import cluster_seeds, model_checksum
    from .collection import build_collection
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
        checksum = model_checksum(params.clustering)
        hashes = {seed: content_hash(solid, params, seed, checksum) for seed in params.seeds}
        result.content_hash = content_hash(solid, replace(params, seeds=()), -1, checksum)
        payloads = {seed: folder / author.payload_file_name(prim.path, seed) for seed in params.seeds}
        if dry_run:
            result.status = "planned"
            result.outputs = [str(payloads[seed]) for seed in params.seeds]
            return result, None
        records = {} if force else cached_records(payloads, hashes, recorded)
        if records:
            result.status = "cached"
            groups = {seed: records[seed]["groups"] for seed in params.seeds}
            result.pieces = records[params.seeds[0]]["pieces"]
        else:
            started = clock.perf_counter()
            pieces = fracture(solid, sample_sites(solid, params.cell_count, seed=SITE_SEED))
            timings["fracture"] = clock.perf_counter() - started
            started = clock.perf_counter()
            labels = cluster_seeds(pieces, params.group_count, method=params.clustering, seeds=params.seeds)
            timings["cluster"] = clock.perf_counter() - started
            groups = {}
            started = clock.perf_counter()
            for seed in params.seeds:
                collection = build_collection(pieces, labels[seed], seed=seed, density=params.density,
                                              meters_per_unit=info.meters_per_unit,
                                              kilograms_per_unit=info.kilograms_per_unit, levels=params.levels)
                author.write_payload(collection, pieces, payloads[seed], params=params, info=info,
                                     payload=author.PayloadInfo(hashes[seed], seed, params.clustering, checksum))
                groups[seed] = len(collection.groups)
            timings["author"] = clock.perf_counter() - started
            result.pieces = len(pieces.pieces)
            result.status = "done"
        result.groups = {author.variant_name(seed): count for seed, count in groups.items()}
        result.outputs = [str(payloads[seed]) for seed in params.seeds]
        hidden = [mesh.path for mesh in prim.meshes]
        return result, author.PrimOutput(prim.path, [(s, payloads[s]) for s in params.seeds], hidden,
                                         prim.exterior_material, params.interior_material)
    except PrimError as error:
        result.status = "failed"
        result.issues.append(error.issue)
    except InputError:  # unusable model weights: the whole run stops with exit code 2
        raise
    except OSError as error:  # a full disk, a read-only folder: what was written before stays whole
        result.status = "failed"
        result.issues.append(Issue(ERROR, "write-failed", prim.path, f"could not write its payloads: {error}"))
    except MemoryError:  # RLIMIT_AS or a cgroup limit reached in spite of the estimate
        result.status = "failed"
        result.issues.append(Issue(ERROR, "out-of-memory", prim.path, "ran out of memory while fracturing it; "
                                   "lower usdfrac:cellCount, decimate the mesh or run fewer jobs"))
    except Exception as error:  # a bug: keep going with the other prims, report it as internal
        log.debug("internal error on %s", prim.path, exc_info=True)
        result.status = "failed"
        result.issues.append(Issue(ERROR, "internal-error", prim.path,
                                   f"{type(error).__name__}: {error}\n{traceback.format_exc(limit=5)}"))
    return result, None



def cached_records(payloads: dict[int, Path], hashes: dict[int, str], recorded: dict[str, str]) -> dict[int, dict]:
    """{seed: cache record} when every seed's payload can be reused: the file's bytes match the sha256 the
    output layer recorded for it and its record carries this content hash; {} otherwise (rebuild them)."""
    from . import author

    records = {}
    for seed, path in payloads.items():
        record = author.verified_record(path, recorded.get(str(files.real(path))))
        if record is None or record["contentHash"] != hashes[seed]:
            return {}
        records[seed] = record
    return records
