"""Pipeline: orchestration of the stages for a whole stage, with caching, jobs and the report.

    discover -> extract -> fracture -> cluster -> collection -> author

The fine pieces are cut once per prim (they do not depend on the seed); each seed groups them
differently. Payloads are cached by a content hash of everything that determines them, so a CI
re-run rebuilds only what changed. Work per prim is independent and may run in worker processes;
results are gathered in prim order, so output bytes do not depend on the number of jobs.
"""
from __future__ import annotations

import hashlib
import json
import logging
import multiprocessing
import os
import platform
import re
import time as clock
import traceback
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from . import __version__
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
    from importlib.metadata import PackageNotFoundError, version

    versions = {"usdfrac": __version__, "python": platform.python_version()}
    for package in ("usd-core", "manifold3d", "numpy", "scipy", "torch"):
        try:
            versions[package] = version(package)
        except PackageNotFoundError:
            versions[package] = None
    return versions


def content_hash(solid, params, seed: int, model_checksum: str) -> str:
    """Hash of everything that determines one payload file."""
    digest = hashlib.sha256()
    digest.update(json.dumps({"usdfrac": __version__, "params": {**params.as_dict(), "seeds": None},
                              "seed": seed, "siteSeed": SITE_SEED, "model": model_checksum},
                             sort_keys=True).encode())
    for array in (solid.positions, solid.triangles, solid.corner_uvs, solid.corner_normals):
        if array is not None:
            digest.update(np.ascontiguousarray(array).tobytes())
    return digest.hexdigest()


# Peak memory of a prim's job per output triangle (input plus cut faces): 375-430 bytes measured end
# to end (usdfrac.process, spheres of 45k-180k triangles, 256-512 cells, 2 seeds; manifold3d 3.5.5);
# 1 KiB keeps a 2.5x margin.
BYTES_PER_TRIANGLE = 1024


def estimate_memory(prim) -> int:
    """Estimated peak bytes of fracturing one tagged prim, from its triangle count and parameters."""
    params = prim.params
    triangles = _triangle_count(prim)
    # Cut faces grow with the number of cells and with the mesh's resolution across each cut.
    output = triangles + params.cell_count * (60 + 1.5 * triangles ** 0.5)
    return int(BYTES_PER_TRIANGLE * output * params.levels)  # levels = 2 also authors every fine piece


def _triangle_count(prim) -> int:
    """Triangles extraction will make: refining a catmullClark mesh turns each face corner into a quad."""
    def count(mesh) -> int:
        if mesh.subdivision_scheme == "catmullClark" and prim.params.subdivision == "refined":
            return 2 * len(mesh.face_indices)
        return int(np.maximum(mesh.face_counts - 2, 0).sum())

    return sum(count(mesh) for mesh in prim.meshes)


def default_memory_limit() -> int | None:
    """Three quarters of this machine's physical memory, or None where that cannot be read."""
    try:
        return int(0.75 * os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (AttributeError, OSError, ValueError):
        return None


def _too_large(prim, limit: int, default: bool) -> str:
    triangles = _triangle_count(prim)
    where = "3/4 of this machine's memory" if default else "the memory limit"
    return (f"needs an estimated {estimate_memory(prim) / 2**30:.1f} GiB ({triangles:,} triangles, "
            f"usdfrac:cellCount = {prim.params.cell_count}), more than {where} ({limit / 2**30:.1f} GiB); "
            "lower usdfrac:cellCount, decimate the mesh, or raise the limit (--max-memory)")


_TEMPORARY = re.compile(r"^\..+\.(?P<pid>\d+)\.tmp(\.\w+)?$")  # author.atomic_export, Report.write


def sweep_temporaries(folder: Path) -> list[Path]:
    """Remove the temporary files that a killed run (SIGKILL, power loss) left in `folder`: only
    names of our own pattern whose process is gone. Returns what was removed."""
    removed = []
    for path in sorted(folder.glob(".*.tmp*")) if folder.is_dir() else []:
        match = _TEMPORARY.match(path.name)
        if match and path.is_file() and not _alive(int(match["pid"])):
            path.unlink(missing_ok=True)
            removed.append(path)
    if removed:
        log.info("removed %d temporary files of an interrupted run in %s", len(removed), folder)
    return removed


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OSError):  # exists but not ours, or cannot tell: leave its files alone
        return True
    return True


def process(scene, *, output: str | Path | None = None, seeds: Sequence[int] | None = None,
            dry_run: bool = False, jobs: int = 1, time: float | None = None, force: bool = False,
            strict: bool = False, memory_limit: int | None = None,
            progress: Callable[[str], None] | None = None) -> Report:
    """Fracture every tagged prim of `scene` (a path or an open Usd.Stage) and author the result.

    `strict` turns mesh repair off for every prim (as usdfrac:repair = "strict" does for one).
    A prim whose estimated peak memory exceeds `memory_limit` bytes (default: 3/4 of this
    machine's memory) is refused before any work starts.

    Returns a Report (its `exit_code` says what happened); never calls sys.exit. Raises
    InputError when the scene cannot be opened or the options are unusable.
    """
    from pxr import Usd

    from . import author, discover

    say = progress or (lambda message: None)
    if isinstance(scene, Usd.Stage):
        stage = scene
        root = stage.GetRootLayer()
        if root.anonymous and output is None:
            raise InputError("the stage's root layer is anonymous: pass output= to say where to write")
        scene_path = Path(root.realPath) if root.realPath else None
    else:
        scene_path = Path(scene)
        if not scene_path.exists():
            raise InputError(f"{scene_path}: no such file")
        stage = discover.open_stage(str(scene_path))
    if jobs < 1:
        raise InputError(f"jobs must be at least 1 (got {jobs})")
    output_path = Path(output) if output is not None else default_output(scene_path)
    if scene_path is not None and output_path.resolve() == scene_path.resolve():
        raise InputError(f"output {output_path} would overwrite the input; choose another path")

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
    limit = memory_limit if memory_limit is not None else default_memory_limit()
    for prim in [prim for prim in tagged if limit and estimate_memory(prim) > limit]:
        issue = Issue(ERROR, "too-large", prim.path, _too_large(prim, limit, memory_limit is None))
        report.prims.append(PrimResult(prim=prim.path, status="failed", parameters=prim.params.as_dict(),
                                       issues=owned.get(prim.path, []) + [issue]))
        tagged.remove(prim)
    say(f"{len(tagged)} tagged prim(s) to fracture")

    folder = payload_folder(output_path)
    if not dry_run:
        for stale in (folder, output_path.parent):
            sweep_temporaries(stale)
    # One asset referenced many times is fractured once: the others share its payloads.
    same = _same_assets(tagged)
    tagged = [prim for prim in tagged if prim.path in same]
    tasks = [(prim, info, folder, dry_run, force) for prim in tagged]
    if jobs > 1 and len(tasks) > 1:
        # spawn, not fork: forking a process whose TBB and USD threads are running can deadlock.
        context = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=min(jobs, len(tasks)), mp_context=context) as pool:
            outcomes = list(pool.map(_process_prim, *zip(*tasks)))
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
    if not dry_run and prim_outputs:
        try:
            author.write_output_layer(stage.GetRootLayer(), output_path, prim_outputs, info=info)
            say(f"wrote {output_path}")
        except OSError as error:  # the previous output layer, if any, is still whole
            report.issues.append(Issue(ERROR, "write-failed", "", f"could not write {output_path}: {error}"))
    return report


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


def _process_prim(prim, info, folder: Path, dry_run: bool, force: bool):
    """One tagged prim, end to end. Returns (PrimResult, PrimOutput or None); never raises."""
    from . import author
    from .cluster import cluster_groupings, group_count_shortfall, model_checksum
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
        files = {seed: folder / author.payload_file_name(prim.path, seed) for seed in params.seeds}
        if dry_run:
            result.status = "planned"
            result.outputs = [str(files[seed]) for seed in params.seeds]
            return result, None
        records = {seed: author.read_payload_record(files[seed]) for seed in params.seeds}
        if not force and all(records[s].get("contentHash") == hashes[s] for s in params.seeds):
            result.status = "cached"
            groups = {seed: int(records[seed]["groups"]) for seed in params.seeds}
            result.dust = {author.variant_name(s): dict(records[s].get("dust", {})) for s in params.seeds}
            result.pieces = int(records[params.seeds[0]]["pieces"])
        else:
            started = clock.perf_counter()
            pieces = fracture(solid, sample_sites(solid, params.cell_count, seed=SITE_SEED))
            timings["fracture"] = clock.perf_counter() - started
            started = clock.perf_counter()
            groupings = cluster_groupings(pieces, params.group_count, method=params.clustering, seeds=params.seeds,
                                          min_fragment_size=params.min_fragment_size)
            labels = {seed: grouping.labels for seed, grouping in groupings.items()}
            for seed, grouping in groupings.items():
                result.dust.setdefault(author.variant_name(seed), {})["mergedGroups"] = grouping.merged_groups
            timings["cluster"] = clock.perf_counter() - started
            groups = {}
            started = clock.perf_counter()
            for seed in params.seeds:
                collection = build_collection(pieces, labels[seed], seed=seed, density=params.density,
                                              meters_per_unit=info.meters_per_unit,
                                              kilograms_per_unit=info.kilograms_per_unit, levels=params.levels)
                author.write_payload(collection, pieces, files[seed], params=params, info=info,
                                     payload=author.PayloadInfo(hashes[seed], seed, params.clustering, checksum,
                                                                dust=result.dust[author.variant_name(seed)]))
                groups[seed] = len(collection.groups)
            timings["author"] = clock.perf_counter() - started
            result.pieces = len(pieces.pieces)
            result.status = "done"
        result.groups = {author.variant_name(seed): count for seed, count in groups.items()}
        short = {variant: count for variant, count in result.groups.items() if count != params.group_count}
        if short:  # the contact graph did not allow exactly K (usdfrac.cluster.hold_group_count)
            reason = group_count_shortfall(params.group_count, next(iter(short.values())), result.pieces)
            got = ", ".join(f"{variant} has {count}" for variant, count in short.items())
            result.issues.append(Issue(WARNING, "group-count", prim.path,
                                       f"asked for {params.group_count} groups, {got}: {reason}"))
        result.outputs = [str(files[seed]) for seed in params.seeds]
        hidden = [mesh.path for mesh in prim.meshes]
        return result, author.PrimOutput(prim.path, [(s, files[s]) for s in params.seeds], hidden,
                                         prim.exterior_material, params.interior_material)
    except PrimError as error:
        result.status = "failed"
        result.issues.append(error.issue)
    except InputError:  # unusable model weights: the whole run stops with exit code 2
        raise
    except OSError as error:  # a full disk, a read-only folder: what was written before stays whole
        result.status = "failed"
        result.issues.append(Issue(ERROR, "write-failed", prim.path, f"could not write its payloads: {error}"))
    except Exception as error:  # a bug: keep going with the other prims, report it as internal
        log.debug("internal error on %s", prim.path, exc_info=True)
        result.status = "failed"
        result.issues.append(Issue(ERROR, "internal-error", prim.path,
                                   f"{type(error).__name__}: {error}\n{traceback.format_exc(limit=5)}"))
    return result, None

