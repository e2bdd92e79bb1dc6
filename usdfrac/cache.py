"""Cache: payload files keyed by what determines them, looked up before any heavy work.

The key of one payload (one tagged prim, one seed) hashes the source meshes as read from USD, the
resolved parameters, the seed, the stage units, the usdfrac and dependency versions and the model's
checksum as its card records it. All of these are known right after discovery, so a fully cached
run does no extract, no fracture and never imports torch.

Layout (content-addressed: one asset placed in many scenes or files is cut once):

    <cache dir>/payloads/<key[:2]>/<key>.usdc   the payload layer, byte for byte as written to the output
    <cache dir>/payloads/<key[:2]>/<key>.json   its record: sha256 and size of the .usdc, pieces, groups,
                                                the prim's compute issues (replayed on a hit)
    <cache dir>/modes/<key[:2]>/<key>.npz       the fracture modes of one cell graph (a prim's pieces, or its
                                                volume mesh), with the SHA-256 of their bytes

A payload misses whenever a parameter changes, but the fracture modes (most of the default clustering's time)
depend on the graph alone: another groupCount, more seeds or a new minFragmentSize reuse them.

The record is written last, each file atomically (temporary name, then rename), so a record
only exists beside a whole payload. `verify` is the one check a record passes before use; an
entry that fails it is a miss and is overwritten by the rebuild.

This module imports neither pxr nor torch itself.
"""
from __future__ import annotations

import contextlib
import contextvars
import functools
import hashlib
import io
import json
import logging
import os
import time
import zipfile
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from . import __version__, files
from .report import sha256_file
from .schema import uses_model

log = logging.getLogger(__name__)

CACHE_FORMAT = 1  # bump when the layout or the record changes
SITE_SEED = 0  # the fine tessellation is fixed per prim content; seeds vary the grouping
DEPENDENCIES = ("usd-core", "manifold3d", "libigl", "numpy", "scipy", "highspy", "torch")


def default_cache_dir() -> Path:
    """$XDG_CACHE_HOME/usdfrac, else ~/.cache/usdfrac (%LOCALAPPDATA%\\usdfrac on Windows)."""
    base = os.environ.get("XDG_CACHE_HOME") or (os.environ.get("LOCALAPPDATA") if os.name == "nt" else None)
    return Path(base) / "usdfrac" if base else Path.home() / ".cache" / "usdfrac"


@functools.lru_cache(maxsize=1)
def dependency_versions() -> dict[str, str | None]:
    """Installed versions of what shapes the payload bytes, from package metadata (no imports)."""
    from importlib.metadata import PackageNotFoundError, version

    versions = {}
    for package in DEPENDENCIES:
        try:
            versions[package] = version(package)
        except PackageNotFoundError:
            versions[package] = None
    return versions


@functools.lru_cache(maxsize=1)
def _card_checksum() -> str:
    card = json.loads((resources.files("usdfrac") / "model" / "model.json").read_text())
    return str(card["sha256"])


def model_checksum(clustering: str) -> str:
    """The shipped weights' SHA-256 as their card records it when `clustering` uses them, else "".
    The weights themselves are checked against the card when they are loaded (on a miss)."""
    if not uses_model(clustering):
        return ""
    try:
        return _card_checksum()
    except (OSError, ValueError, KeyError, TypeError):
        return "unreadable-card"  # a miss; loading the model then stops the run with exit code 2


def source_hash(prim) -> str:
    """Hash of what a tagged prim's payloads are made from, independent of where it sits: its meshes
    in its own frame and its parameters, less the seeds (one key per seed) and the interior material
    (bound outside the payload)."""
    digest = hashlib.sha256()
    params = {**prim.params.as_dict(), "seeds": None, "interiorMaterial": None}
    digest.update(json.dumps(params, sort_keys=True).encode())
    for mesh in prim.meshes:
        digest.update(json.dumps([mesh.left_handed, mesh.subdivision_scheme, len(mesh.points),
                                  len(mesh.face_counts), mesh.implicit]).encode())
        for array in (mesh.points, mesh.face_counts, mesh.face_indices, mesh.uvs, mesh.normals):
            digest.update(b"-" if array is None else np.ascontiguousarray(array).tobytes())
    return digest.hexdigest()


def run_context(info, clustering: str) -> dict:
    """What besides the prim determines its payloads: versions, model, stage units, site seed."""
    return {"format": CACHE_FORMAT, "usdfrac": __version__, "dependencies": dependency_versions(),
            "model": model_checksum(clustering), "siteSeed": SITE_SEED,
            "stage": {"metersPerUnit": info.meters_per_unit, "kilogramsPerUnit": info.kilograms_per_unit,
                      "upAxis": info.up_axis}}


def payload_key(source: str, context: dict, seed: int | None) -> str:
    """The cache key of one payload (`seed`), or of the prim as a whole (seed None: the report's hash)."""
    text = json.dumps({"source": source, "context": context, "seed": seed}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()


def prim_keys(prim, info) -> tuple[str, dict[int | None, str]]:
    """(the prim's hash for the report, {seed: payload key}); None keys the intact payload, which depends on
    everything but the seed: the prim's hash."""
    source, context = source_hash(prim), run_context(info, prim.params.clustering)
    prim_hash = payload_key(source, context, None)
    return prim_hash, {**{seed: payload_key(source, context, seed) for seed in prim.params.seeds}, None: prim_hash}


@dataclass(frozen=True)
class Entry:
    """A cache entry that passed `verify`."""

    payload: Path
    record: dict  # {"key", "sha256", "size", "pieces", "groups", "prim", "issues", "dust"}


def _paths(cache_dir: Path, key: str) -> tuple[Path, Path]:
    folder = Path(cache_dir) / "payloads" / key[:2]
    return folder / f"{key}.usdc", folder / f"{key}.json"


def lookup(cache_dir: Path, key: str) -> Entry | None:
    """The verified entry for `key`, or None (absent, unreadable or corrupt: a miss)."""
    payload, record_path = _paths(cache_dir, key)
    try:
        record = json.loads(record_path.read_text())
    except (OSError, ValueError):
        return None
    if not _well_formed(record, key) or not verify(payload, record):
        if record_path.exists():
            log.warning("cache entry %s is corrupt; rebuilding it", key[:12])
        return None
    _mark_used(record_path)
    return Entry(payload, record)


def _mark_used(path: Path) -> None:
    """Note a hit in the file's modification time: `prune` removes the entries used longest ago first."""
    try:
        os.utime(path)
    except OSError:  # a read-only cache still serves hits
        pass


def _well_formed(record, key: str) -> bool:
    """A record of this key with the fields a hit reads, of the right types."""
    issue_fields = {"severity", "code", "prim", "message"}
    return (isinstance(record, dict) and record.get("key") == key and isinstance(record.get("pieces"), int)
            and isinstance(record.get("groups"), int) and isinstance(record.get("prim"), str)
            and isinstance(record.get("dust", {}), dict) and isinstance(record.get("issues"), list)
            and all(isinstance(issue, dict) and set(issue) == issue_fields for issue in record["issues"]))


def verify(payload: Path, record: dict) -> bool:
    """Whether `payload` is the file `record` describes (size, then SHA-256 of its bytes)."""
    try:
        if payload.stat().st_size != record.get("size"):
            return False
        return sha256_file(payload) == record.get("sha256")
    except OSError:
        return False


def store(cache_dir: Path, key: str, payload: Path, *, pieces: int, groups: int, prim: str,
          issues: list[dict], dust: dict) -> None:
    """Copy a freshly written payload into the cache with its record. A cache that cannot be
    written (read-only, full) only costs the next run its hit: warn and go on."""
    target, record_path = _paths(cache_dir, key)
    record = {"key": key, "sha256": sha256_file(payload), "size": payload.stat().st_size, "pieces": pieces,
              "groups": groups, "prim": prim, "issues": issues, "dust": dust}
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        files.copy_atomically(payload, target)
        files.write_atomically(record_path, json.dumps(record, sort_keys=True, default=_plain).encode())
    except OSError as error:
        log.warning("could not store %s in the cache %s: %s", payload.name, cache_dir, error)


def _plain(value):
    """numpy scalars (counts from the stages) as the Python numbers they hold."""
    if hasattr(value, "item"):
        return value.item()
    raise TypeError(f"{type(value).__name__} is not JSON serializable")


def restore(entry: Entry, target: Path) -> None:
    """Make `target` a copy of the cached payload, unless it already is one (left untouched)."""
    if target.exists() and verify(target, entry.record):
        return
    target.parent.mkdir(parents=True, exist_ok=True)
    files.copy_atomically(entry.payload, target)


# The folder of the modes cache while a prim is computed (`modes_cache_in`), None: no cache.
_MODES_FOLDER: contextvars.ContextVar[Path | None] = contextvars.ContextVar("usdfrac_modes_folder", default=None)


@contextlib.contextmanager
def modes_cache_in(cache_dir: Path | None):
    """Within the block, fracture modes are looked up in and stored to `cache_dir` (None: neither)."""
    token = _MODES_FOLDER.set(None if cache_dir is None else Path(cache_dir) / "modes")
    try:
        yield
    finally:
        _MODES_FOLDER.reset(token)


def modes_file(arrays, settings: dict) -> Path | None:
    """The modes cache's file for a cell graph (its arrays and the solver's settings), keyed by their SHA-256 and
    the versions; None outside `modes_cache_in`."""
    folder = _MODES_FOLDER.get()
    if folder is None:
        return None
    digest = hashlib.sha256(json.dumps({"format": CACHE_FORMAT, "usdfrac": __version__, **settings,
                                        "dependencies": dependency_versions()}, sort_keys=True).encode())
    for array in arrays:
        array = np.ascontiguousarray(array)
        digest.update(f"{array.dtype.str}{array.shape}".encode() + array.tobytes())
    key = digest.hexdigest()
    return folder / key[:2] / f"{key}.npz"


def load_modes(path: Path | None, cells: int) -> np.ndarray | None:
    """The cached (k, cells) modes in `path`, or None (no cache, absent, unreadable or corrupt: a miss)."""
    if path is None:
        return None
    try:
        with np.load(path, allow_pickle=False) as stored:
            values, digest = stored["values"], str(stored["sha256"])
    except FileNotFoundError:
        return None
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as error:
        log.warning("cached fracture modes %s are unreadable (%s); computing them again", path.stem[:12], error)
        return None
    if values.dtype != np.float64 or values.ndim != 2 or values.shape[1] != cells \
            or hashlib.sha256(values.tobytes()).hexdigest() != digest:
        log.warning("cached fracture modes %s are corrupt; computing them again", path.stem[:12])
        return None
    _mark_used(path)
    return values


def store_modes(path: Path | None, values: np.ndarray) -> None:
    """Cache `values` in `path` (nothing without one); a cache that cannot be written only costs the next run."""
    if path is None:
        return
    values = np.ascontiguousarray(values, dtype=np.float64)
    buffer = io.BytesIO()
    np.savez(buffer, values=values, sha256=np.array(hashlib.sha256(values.tobytes()).hexdigest()))
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        files.write_atomically(path, buffer.getvalue())
    except OSError as error:
        log.warning("could not store fracture modes in the cache %s: %s", path.parent.parent.parent, error)


@dataclass(frozen=True)
class CacheUse:
    """What a cache folder holds (`usage`) or what `prune` removed from it: entries (a payload with its record,
    or one graph's modes) and their bytes."""

    entries: int
    size: int


def _entries(cache_dir: Path) -> list[tuple[float, int, list[Path]]]:
    """Every entry of the cache as (last use, bytes, its files): a payload and its record, a modes file, or the
    leftovers of an interrupted write (a payload without its record, a temporary) as one entry each."""
    found = []
    payloads = Path(cache_dir) / "payloads"
    for record in payloads.glob("*/*.json"):
        found.append([record, record.with_suffix(".usdc")])
    recorded = {p for pair in found for p in pair}
    found += [[p] for p in payloads.glob("*/*") if p not in recorded]
    found += [[p] for p in (Path(cache_dir) / "modes").glob("*/*")]
    entries = []
    for paths in found:
        stats = [(path, path.stat()) for path in paths if path.is_file()]
        if stats:
            entries.append((max(st.st_mtime for _, st in stats), sum(st.st_size for _, st in stats),
                            [path for path, _ in stats]))
    return sorted(entries, key=lambda entry: (entry[0], str(entry[2][0])))


def usage(cache_dir: Path) -> CacheUse:
    """The entries and bytes the cache folder holds."""
    entries = _entries(cache_dir)
    return CacheUse(len(entries), sum(size for _, size, _ in entries))


def prune(cache_dir: Path, *, max_size: int | None = None, unused_for: float | None = None,
          dry_run: bool = False, now: float | None = None) -> CacheUse:
    """Remove the entries not used (written or hit) for `unused_for` seconds, then the least recently used until
    the folder holds at most `max_size` bytes; what was (`dry_run`: would be) removed. A record goes before its
    payload, so no record is ever left without one; a build restoring an entry as it is removed takes it for a
    miss (pipeline._restore_cached)."""
    entries = _entries(cache_dir)
    now = time.time() if now is None else now
    total = sum(size for _, size, _ in entries)
    removed = removed_size = 0
    for used, size, paths in entries:  # the least recently used first
        stale = unused_for is not None and now - used > unused_for
        if not stale and (max_size is None or total <= max_size):
            break
        if not dry_run:
            for path in sorted(paths, key=lambda path: path.suffix != ".json"):
                path.unlink(missing_ok=True)
            with contextlib.suppress(OSError):  # its key-prefix folder, once empty
                paths[0].parent.rmdir()
        total -= size
        removed, removed_size = removed + 1, removed_size + size
    return CacheUse(removed, removed_size)
