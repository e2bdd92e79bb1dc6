"""Timing shared by the benchmark scripts: medians, so one hiccup of a noisy machine does not decide."""
from __future__ import annotations

import time

import numpy as np


def timed(run, repeats: int, *, warmup: int = 0, enough: float = np.inf) -> tuple[float, float]:
    """(median wall seconds, median CPU seconds of this process) of `repeats` calls of `run`, after `warmup` calls
    that are not counted (the first call warms up allocators and caches). A call longer than `enough` seconds ends
    the repeats (a slow baseline is measured once)."""
    for _ in range(warmup):
        run()
    walls, cpus = [], []
    for _ in range(repeats):
        wall, cpu = time.perf_counter(), time.process_time()
        run()
        walls.append(time.perf_counter() - wall)
        cpus.append(time.process_time() - cpu)
        if walls[-1] > enough:
            break
    return float(np.median(walls)), float(np.median(cpus))
