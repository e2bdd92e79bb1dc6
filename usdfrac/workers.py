"""Workers: prims processed in parallel worker processes that never outlive the run, and the memory they
may use.

A small pool of our own (rather than concurrent.futures) because a run must stay in control of its
workers: Ctrl-C or SIGTERM stops them within seconds, a worker that dies (killed, out of memory) costs only
the prim it was working on, and a worker whose parent dies (SIGKILL) dies with it instead of writing on.
"""
from __future__ import annotations

import contextlib
import ctypes
import logging
import multiprocessing
import multiprocessing.connection
import os
import signal
import sys
import threading
import time
from collections import deque
from concurrent.futures import Future
from multiprocessing import resource_tracker
from pathlib import Path
from typing import Any, Callable

log = logging.getLogger(__name__)

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
_MASKABLE = hasattr(signal, "pthread_sigmask")  # POSIX
STOP_GRACE = 3.0  # seconds a stopped worker has to clean up before it is killed


class Interrupted(BaseException):
    """SIGTERM or SIGINT: unwinds the run (so `finally` removes temporary files) past the `except Exception`
    that keeps one prim's bug from stopping the others. args[0] is the signal number."""


STOPS_RECEIVED: list[int] = []  # the stop signals raise_interrupted has handled in this process


def raise_interrupted(number, frame):
    # Not KeyboardInterrupt: Python re-kills itself with SIGINT at exit when one passed through
    # code run by exec (as pxr and torch imports do), which would hide the exit code.
    STOPS_RECEIVED.append(number)
    raise Interrupted(number)


def raise_if_interrupted(error: BaseException) -> None:
    """Raise Interrupted, from `error`, if a stop signal has arrived: a library may replace the Interrupted raised
    inside its code by an error of its own (numpy's structured-array comparison turns it into a TypeError), which
    would otherwise pass for a bug and let the run go on or end as an internal error."""
    if STOPS_RECEIVED:
        raise Interrupted(STOPS_RECEIVED[0]) from error


# --------------------------------------------------------------------------------------------------------------------
# Worker processes


def die_with_parent(parent_pid: int) -> None:
    """Make this process die when `parent_pid` does: the kernel's parent-death signal on Linux, and a
    watchdog thread elsewhere (and for the moment before prctl took effect)."""
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            PR_SET_PDEATHSIG = 1
            libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
        except (OSError, AttributeError):
            log.debug("prctl(PR_SET_PDEATHSIG) unavailable; the watchdog thread alone guards the parent")

    def watch():
        while True:
            if os.getppid() != parent_pid:
                os._exit(1)
            time.sleep(0.5)

    if os.getppid() != parent_pid:  # it died before prctl took effect
        os._exit(1)
    threading.Thread(target=watch, name="usdfrac-parent-watchdog", daemon=True).start()


def _worker_main(connection, parent_pid: int, function: Callable) -> None:
    """A worker: run `function(*task)` for each (index, task) received, send back (index, result, error)."""
    die_with_parent(parent_pid)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the whole group: the parent decides
    signal.signal(signal.SIGTERM, raise_interrupted)
    try:
        if _MASKABLE:
            signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)  # blocked by the parent while it started us
        while True:
            try:
                message = connection.recv()
            except EOFError:
                return
            if message is None:
                return
            index, task = message
            try:
                result, error = function(*task), None
            except Exception as raised:  # the parent raises it (an InputError stops the whole run)
                raise_if_interrupted(raised)
                result, error = None, raised
            connection.send((index, result, error))
    except Interrupted as stop:  # `finally` blocks have removed the temporaries on the way here
        os._exit(128 + stop.args[0])


@contextlib.contextmanager
def _signals_deferred():
    """Hold SIGINT and SIGTERM's Python handlers until the block ends, then run them. (A process-wide signal
    reaches the handler through any thread, whatever the main thread's signal mask.) Main thread only."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught: list[int] = []
    previous = {number: signal.signal(number, lambda n, frame: caught.append(n)) for number in STOP_SIGNALS}
    try:
        yield
    finally:
        for number, handler in previous.items():
            signal.signal(number, handler)
        for number in caught[:1]:
            handler = previous[number]
            if callable(handler):
                handler(number, None)
            elif handler == signal.SIG_DFL:
                signal.raise_signal(number)


class _Worker:
    def __init__(self, context, function: Callable, started: list):
        ours, theirs = context.Pipe()
        self.connection = ours
        self.process = context.Process(target=_worker_main, args=(theirs, os.getpid(), function), daemon=True)
        self.index: int | None = None  # the task it is working on
        # The child inherits this signal mask: a Ctrl-C during its start-up waits until it ignores SIGINT. Python's
        # resource tracker, started with the first spawned child, unblocks SIGINT and SIGTERM once it is up
        # (SIG_UNBLOCK, not the mask it found), so it is started first: else the first worker started unblocked and a
        # Ctrl-C while it imported killed it, and the run reported a dead worker.
        if context.get_start_method() != "fork":
            resource_tracker.ensure_running()
        blocked = signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS) if _MASKABLE else None
        try:
            with _signals_deferred():  # an interrupted start would leave the child reading half its set-up
                self.process.start()
                started.append(self)  # so that it is stopped with the others
        finally:
            if _MASKABLE:
                signal.pthread_sigmask(signal.SIG_SETMASK, blocked)
            theirs.close()  # so that its death reads as EOF here

    def give(self, index: int, task) -> bool:
        self.index = index
        try:
            self.connection.send((index, task))
            return True
        except (BrokenPipeError, ConnectionResetError, EOFError):
            return False

    def exit_status(self) -> str:
        self.process.join(STOP_GRACE)
        code = self.process.exitcode
        if code is None:
            return "stopped responding"
        if code < 0:
            try:
                return f"was killed by {signal.Signals(-code).name}" + (" (out of memory?)" if code == -9 else "")
            except ValueError:
                return f"was killed by signal {-code}"
        return f"exited with status {code}"

    def stop(self) -> None:
        """No more tasks: it exits by itself."""
        try:
            self.connection.send(None)
        except OSError:
            pass
        self.connection.close()


class WorkerPool:
    """Spawned worker processes fed one task at a time, for a scheduler that streams prims:
    `submit(*task)` returns a Future, `next_done()` blocks (in the calling thread, so a signal's handler
    runs there) until one is done. A task whose worker dies gets `on_death(task, how)` as its result and
    the others go on in a new worker; `shutdown()` stops them all within STOP_GRACE seconds. `starting`
    is a context manager entered around every worker's start (e.g. to fix up spawn's main module)."""

    def __init__(self, function: Callable, *, jobs: int, on_death: Callable[[tuple, str], Any],
                 starting: Callable[[], contextlib.AbstractContextManager] = contextlib.nullcontext):
        self.function, self.jobs, self.on_death, self.starting = function, jobs, on_death, starting
        self.context = multiprocessing.get_context("spawn")  # never fork a process whose TBB/USD threads run
        self.pending: deque = deque()  # (future, task) not yet given to a worker
        self.busy: dict[Any, tuple[_Worker, Future, tuple]] = {}  # connection -> its worker and task
        self.idle: list[_Worker] = []
        self.done: deque = deque()
        self.started: list[_Worker] = []

    def submit(self, *task) -> Future:
        future = Future()
        self.pending.append((future, task))
        self._dispatch()
        return future

    def _dispatch(self) -> None:
        while self.pending and (self.idle or len(self.busy) < self.jobs):
            fresh = not self.idle
            if fresh:
                with self.starting():
                    worker = _Worker(self.context, self.function, self.started)
            else:
                worker = self.idle.pop()
            future, task = self.pending.popleft()
            if worker.give(0, task):
                self.busy[worker.connection] = (worker, future, task)
            elif fresh:  # a new worker that cannot even take its task: that death is the task's
                self._died(worker, future, task)
            else:  # an idle worker died between tasks: this task never ran, so a new worker takes it
                worker.exit_status()
                self.pending.appendleft((future, task))

    def _died(self, worker: _Worker, future: Future, task: tuple) -> None:
        how = worker.exit_status()
        log.warning("a worker %s while it worked on %s", how, task[0])
        future.set_result(self.on_death(task, how))
        self.done.append(future)

    def next_done(self) -> Future:
        """The next finished task's future (its result, or the exception `function` raised)."""
        while not self.done:
            if not self.busy:
                raise RuntimeError("next_done() with no task submitted")
            for connection in multiprocessing.connection.wait(list(self.busy)):
                worker, future, task = self.busy.pop(connection)
                try:
                    _, result, error = connection.recv()
                except (EOFError, OSError):
                    self._died(worker, future, task)
                    continue
                if error is not None:
                    future.set_exception(error)
                else:
                    future.set_result(result)
                self.done.append(future)
                self.idle.append(worker)
            self._dispatch()
        return self.done.popleft()

    def shutdown(self) -> None:
        for worker in self.idle:
            worker.stop()
        _stop_all(self.started, running=[worker for worker, _, _ in self.busy.values()])
        self.busy, self.idle, self.pending = {}, [], deque()


def _stop_all(started: list[_Worker], *, running: list[_Worker]) -> None:
    """SIGTERM the workers still working (each removes its temporaries and exits), SIGKILL those that have
    not exited after STOP_GRACE seconds; reap them all."""
    for worker in running:
        if worker.process.is_alive():
            worker.process.terminate()
    deadline = time.monotonic() + STOP_GRACE
    for worker in started:
        worker.process.join(max(0.0, deadline - time.monotonic()))
        if worker.process.is_alive():
            worker.process.kill()
            worker.process.join(1.0)
        try:
            worker.connection.close()
        except OSError:
            pass


# --------------------------------------------------------------------------------------------------------------------
# Memory


def physical_memory() -> int | None:
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (AttributeError, OSError, ValueError):
        return None


def cgroup_memory_limit(root: Path = Path("/sys/fs/cgroup"), proc_self: Path = Path("/proc/self/cgroup")) -> int | None:
    """The memory limit of this process's cgroup (v2 memory.max, or v1 memory.limit_in_bytes), the smallest
    along its path up to the root; None when there is none or it cannot be read."""
    limits = []
    try:
        lines = proc_self.read_text().splitlines()
    except OSError:
        lines = []
    for line in lines:
        hierarchy, controllers, path = (line.split(":", 2) + ["", ""])[:3]
        if hierarchy == "0" and controllers == "":  # v2
            base, name = root, "memory.max"
        elif "memory" in controllers.split(","):  # v1
            base, name = root / "memory", "memory.limit_in_bytes"
        else:
            continue
        folder = base / path.lstrip("/")
        while True:
            limits.append(_read_limit(folder / name))
            if folder == base or base not in folder.parents:
                break
            folder = folder.parent
    limits.append(_read_limit(root / "memory.max"))  # inside a container the cgroup's own root
    found = [limit for limit in limits if limit]
    return min(found) if found else None


def _read_limit(path: Path) -> int | None:
    try:
        text = path.read_text().strip()
    except OSError:
        return None
    if not text.isdigit():
        return None  # "max"
    value = int(text)
    return value if value < 1 << 60 else None  # v1 says "no limit" with a huge number


def address_space_limit() -> int | None:
    """What RLIMIT_AS (ulimit -v) leaves of address space beyond what this process already maps; every
    worker inherits the same limit and starts from about the same size."""
    try:
        import resource
    except ImportError:  # Windows
        return None
    soft, _ = resource.getrlimit(resource.RLIMIT_AS)
    if soft == resource.RLIM_INFINITY:
        return None
    try:
        status = Path("/proc/self/status").read_text()
        used = next(int(line.split()[1]) * 1024 for line in status.splitlines() if line.startswith("VmSize:"))
    except (OSError, StopIteration, ValueError):
        used = 0
    return max(soft - used, 0)


def memory_limit(jobs: int = 1, *, fraction: float = 0.75) -> tuple[int | None, str]:
    """The estimated peak bytes one prim's job may use, and where that limit comes from: `fraction` of the
    smallest of physical memory and the cgroup limit, divided among the jobs that run at once, and no more
    than RLIMIT_AS allows one process."""
    shared = {"this machine's memory": physical_memory(), "the cgroup's memory limit": cgroup_memory_limit()}
    shared = {name: value for name, value in shared.items() if value}
    candidates = {}
    if shared:
        name = min(shared, key=shared.get)
        per_job = f" shared by {jobs} jobs" if jobs > 1 else ""
        candidates[f"{fraction:.0%} of {name}{per_job}"] = int(fraction * shared[name] / jobs)
    address_space = address_space_limit()
    if address_space is not None:
        candidates[f"{fraction:.0%} of what RLIMIT_AS (ulimit -v) leaves"] = int(fraction * address_space)
    if not candidates:
        return None, ""
    where = min(candidates, key=candidates.get)
    return candidates[where], where
