"""Files: how usdfrac writes without losing or corrupting anyone's data.

- Temporary names: every file is written to a hidden temporary beside its target, then renamed into place.
  The temporary's name carries a random token and the pid, so two writers never share one, and a sweep can
  recognise exactly our own leftovers (never another tool's `.x.<pid>.tmp`).
- Locks: an advisory lock (flock) on what a run writes; a second writer waits, then fails with a clear message.
- Write guards: no path that will be written may be, or hold, a layer the stage uses.
- Layer files must be regular files: a FIFO or a device as a layer would hang or never end inside USD.

No pxr here: the USD-facing parts (which layers a stage uses) live in discover and author.
"""
from __future__ import annotations

import contextlib
import errno
import logging
import os
import re
import secrets
import shutil
import stat
import time
from pathlib import Path
from typing import Iterable, Iterator

from .report import InputError

try:
    import fcntl
except ImportError:  # Windows: no advisory locks (README, "Data safety")
    fcntl = None

log = logging.getLogger(__name__)

# Layer formats usdfrac can write (the output layer, `tag -o`); .usdz packages are read-only to USD.
WRITABLE_FORMATS = (".usda", ".usdc", ".usd")
# How long a second writer waits for the lock of a file usdfrac is writing before it gives up.
LOCK_TIMEOUT = 30.0
# A temporary of ours that no lock covers is removed only when this old: its writer is surely gone.
ORPHAN_AGE = 3600.0


# --------------------------------------------------------------------------------------------------------------------
# Temporary names and the sweep of leftovers


def temporary_path(path: Path) -> Path:
    """A hidden name beside `path`, unique to this write: `.<name>.usdfrac-<token>-<pid>.tmp<suffix>`.
    The suffix stays last: USD picks the file format from it."""
    return path.with_name(f".{path.stem}.usdfrac-{secrets.token_hex(8)}-{os.getpid()}.tmp{path.suffix}")


def _temporary_pattern(target: Path) -> re.Pattern:
    return re.compile(rf"^\.{re.escape(target.stem)}\.usdfrac-[0-9a-f]{{16}}-\d+\.tmp{re.escape(target.suffix)}$")


_ANY_TEMPORARY = re.compile(r"^\..+\.usdfrac-[0-9a-f]{16}-\d+\.tmp(\.\w+)?$")


def sweep_temporaries(folder: Path, *, targets: Iterable[Path] | None = None, locked: bool = False) -> list[Path]:
    """Remove leftovers of killed usdfrac writes (SIGKILL, power loss) in `folder`: only names of our exact
    pattern, of the given `targets` (or any of ours when None). `locked` says the caller holds the lock that
    every writer of those targets takes, so none of them is being written now; otherwise only temporaries
    older than ORPHAN_AGE go. Returns what was removed."""
    if not folder.is_dir():
        return []
    patterns = [_temporary_pattern(target) for target in targets] if targets is not None else [_ANY_TEMPORARY]
    removed = []
    now = time.time()
    for path in sorted(folder.iterdir()):
        if not any(pattern.match(path.name) for pattern in patterns):
            continue
        try:
            info = path.lstat()
            if stat.S_ISREG(info.st_mode) and (locked or now - info.st_mtime > ORPHAN_AGE):
                path.unlink()
                removed.append(path)
        except FileNotFoundError:
            pass
    if removed:
        log.info("removed %d temporary files of an interrupted run in %s", len(removed), folder)
    return removed


def write_atomically(path: Path, data: bytes, *, mode: int | None = None) -> None:
    """Write bytes to a temporary beside `path`, flush them to disk, then rename: readers see the old
    file or the new one, never half of one."""
    temporary = temporary_path(path)
    try:
        with open(temporary, "xb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        if mode is not None:
            os.chmod(temporary, mode)
        os.replace(temporary, path)
    finally:
        temporary.unlink(missing_ok=True)


def copy_atomically(source: Path, path: Path) -> None:
    """Copy `source` to a temporary beside `path`, flush it to disk, then rename (as write_atomically)."""
    temporary = temporary_path(path)
    try:
        shutil.copyfile(source, temporary)
        with open(temporary, "rb+") as handle:
            os.fsync(handle.fileno())
        os.replace(temporary, path)
    finally:
        temporary.unlink(missing_ok=True)


# --------------------------------------------------------------------------------------------------------------------
# Locks


class LockTimeout(InputError):
    """Another writer holds the lock: exit code 2, nothing written."""


@contextlib.contextmanager
def locked(path: Path, *, timeout: float = LOCK_TIMEOUT, what: str = "file") -> Iterator[None]:
    """Hold an exclusive advisory lock (flock) on the existing file or folder `path`.

    A writer that replaces a file by rename locks the old inode; one waiting for it then finds a new file at
    `path` and locks that instead, so every writer of `path` is serialised whatever the renames. Waits up to
    `timeout` seconds, then raises LockTimeout. Where flock does not exist (Windows) it locks nothing."""
    if fcntl is None:
        yield
        return
    deadline = time.monotonic() + timeout
    while True:
        try:
            descriptor = os.open(path, os.O_RDONLY | (os.O_DIRECTORY if path.is_dir() else 0))
        except OSError as error:
            raise InputError(f"cannot open {path} to lock it: {error.strerror}") from None
        try:
            while True:
                try:
                    fcntl.flock(descriptor, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    break
                except OSError as error:
                    if error.errno not in (errno.EAGAIN, errno.EACCES):  # ENOLCK: a file system without locks
                        log.warning("cannot lock %s (%s); going on without the lock", path, error.strerror)
                        break
                    if time.monotonic() > deadline:
                        raise LockTimeout(f"{path}: another process has been writing this {what} for over "
                                          f"{timeout:g} s (an advisory lock is held on it); wait for it to "
                                          "finish, or choose another output") from None
                    time.sleep(0.05)
            try:
                same = os.path.samestat(os.fstat(descriptor), os.stat(path))
            except FileNotFoundError:
                same = False
            if same:
                yield
                return
        finally:
            os.close(descriptor)  # closing releases the lock


# --------------------------------------------------------------------------------------------------------------------
# Guards before any work


def real(path: str | Path) -> Path:
    """The absolute path with every symlink resolved (what is actually read or written)."""
    return Path(os.path.realpath(os.path.abspath(path)))


def check_writable_format(path: Path, what: str) -> None:
    if path.suffix.lower() not in WRITABLE_FORMATS:
        raise InputError(f"{what} {path}: usdfrac writes {', '.join(WRITABLE_FORMATS)} layers, not "
                         f"{path.suffix or 'a file without an extension'}")


def check_writes(writes: dict[str, Path | None], layers: Iterable[str], *, folders: Iterable[str] = ()) -> None:
    """Raise InputError naming both paths if a file that will be written is a layer the stage uses (or the
    same file as another write), or if a folder that will be written into (`folders`: keys of `writes`)
    holds one. Paths are compared with their symlinks resolved."""
    folders = set(folders)
    targets = {what: real(path) for what, path in writes.items() if path is not None}
    for layer in sorted(set(layers)):
        used = real(layer)
        for what, target in targets.items():
            if used == target or (what in folders and target in used.parents):
                where = "is" if used == target else "holds"
                raise InputError(f"the {what} {writes[what]} {where} {layer}, a layer the scene uses; writing "
                                 "it would overwrite the input: choose another path")
    names = sorted(targets)
    for i, first in enumerate(names):
        for second in names[i + 1:]:
            if targets[first] == targets[second]:
                raise InputError(f"the {first} and the {second} are the same file ({writes[first]}); "
                                 "choose different paths")


def check_regular_file(path: str | Path, what: str = "layer") -> None:
    """Refuse what is not a regular file (a FIFO, a device, a folder): USD would block or read forever."""
    try:
        info = os.stat(path)
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except OSError as error:
        raise InputError(f"cannot read {path}: {error.strerror}") from None
    if not stat.S_ISREG(info.st_mode):
        kind = ("a FIFO" if stat.S_ISFIFO(info.st_mode) else "a folder" if stat.S_ISDIR(info.st_mode)
                else "a device" if stat.S_ISCHR(info.st_mode) or stat.S_ISBLK(info.st_mode)
                else "a socket" if stat.S_ISSOCK(info.st_mode) else "not a regular file")
        raise InputError(f"{what} {path} is {kind}, not a regular file; usdfrac reads layers only from regular files")


def prepare_folder(path: Path, what: str) -> None:
    """Create the folder a file will be written into (and check it can be written), before any work."""
    folder = path.parent
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise InputError(f"cannot create the folder of the {what} {path}: {error.strerror}") from None
    if not os.access(folder, os.W_OK | os.X_OK):
        raise InputError(f"cannot write the {what} {path}: its folder {folder} is not writable")


def usd_reasons(error: BaseException) -> list[str]:
    """What went wrong, from USD's Tf.ErrorException: its messages without the C++ frames around them, a text
    layer's parse error as its line, column, what was found and where (not the grammar rule's template name)."""
    text = " ".join(str(error).split())
    # "Error in 'Function' at line N in file F : 'what went wrong'", once per level of USD's call stack
    reasons = []
    for reason in dict.fromkeys(r.strip() for r in re.findall(r" : '(.*?)'(?= Error in |$)", text)) or [text]:
        parse = re.fullmatch(r".*?:(\d+):(\d+): (.*?) at ('.*') in (<[^>]*>)", reason)
        if parse:
            line, column, what, found, where = parse.groups()
            what = "parse error" if what.startswith("parse error matching") else what
            reason = f"line {line}, column {column}: {what} at {found} in {where}"
        reasons.append(re.sub(r"pxrInternal_v\d+_\d+__pxrReserved__::", "", reason))
    return reasons


def write_error(path: Path, error: BaseException) -> OSError:
    """An OSError for a failed write, whatever raised it (USD raises its own Tf.ErrorException)."""
    if isinstance(error, OSError):
        return error
    lowered = str(error).lower()
    code = errno.ENOSPC if "space" in lowered else errno.EFBIG if "too large" in lowered else errno.EIO
    return OSError(code, f"USD could not write it: {'; '.join(usd_reasons(error)[:2])}", str(path))


# --------------------------------------------------------------------------------------------------------------------
# Editing a file in place (tag) without changing what it is


def replace_keeping_file(path: Path, new_file: Path) -> None:
    """Put the complete file `new_file` (a temporary beside `path`) in place of `path`, keeping what the
    file is: its mode bits and owner, and its hardlinks.

    A file with one link is replaced by rename (atomic: readers see the old or the new file). A file with
    several hardlinks is rewritten through its own inode instead, so every link sees the new content: not
    atomic for readers (they may see a partial file for the moment of the copy), but the complete new content
    sits in `new_file` until the copy is flushed, and the lock keeps other usdfrac writers out. The caller
    resolves symlinks first, so a link keeps pointing at its (updated) target."""
    info = os.stat(path)
    if info.st_nlink > 1:
        with open(new_file, "rb") as source, open(path, "r+b") as target:
            shutil.copyfileobj(source, target)
            target.truncate()
            target.flush()
            os.fsync(target.fileno())
        new_file.unlink()
        return
    os.chmod(new_file, stat.S_IMODE(info.st_mode))
    with contextlib.suppress(PermissionError):  # only root can give a file away; then the owner is ours
        os.chown(new_file, info.st_uid, info.st_gid)
    os.replace(new_file, path)
