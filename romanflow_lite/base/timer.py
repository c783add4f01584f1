"""The package's one timer: wall time of zero-argument calls, interleaved, as medians.

    out = time_calls({"cached": lambda: flow.inverse(z, ctx), "naive": ...}, repeats=20)
    out["cached"]["median_ms"], out["cached"]["iqr_ms"]

Untimed warm-up rounds first (allocator, caches, lazy initialisation), then `repeats` rounds;
round r calls the functions in their order rotated by r, so none is always first after another's
work, and on a shared machine every compared path meets the same load. Each sample is one call,
start to return: the call must block until its result exists (numpy arrays and CPU tensors do).
"""
from __future__ import annotations

import time
from typing import Callable, Mapping, Sequence

import numpy as np


def summarize(samples_s: Sequence[float]) -> dict:
    """Median and quartiles (ms) of per-call times in seconds: the median is robust to the
    slow outliers a shared machine produces; the IQR says how much a single call varies."""
    if len(samples_s) == 0:
        raise ValueError("summarize: no timings")
    q1, med, q3 = (1e3 * float(v) for v in np.percentile(np.asarray(samples_s), [25, 50, 75]))
    return {"median_ms": med, "q1_ms": q1, "q3_ms": q3, "iqr_ms": q3 - q1, "repeats": len(samples_s)}


def time_calls(calls: Mapping[str, Callable[[], object]], repeats: int, warmup: int = 3,
               clock: Callable[[], float] = time.perf_counter) -> dict[str, dict]:
    """{name: summarize(per-call times)} of each zero-argument call, timed interleaved."""
    if not calls:
        raise ValueError("time_calls: nothing to time")
    if not (isinstance(repeats, int) and repeats >= 1):
        raise ValueError(f"time_calls: repeats must be an integer >= 1, got {repeats!r}")
    if not (isinstance(warmup, int) and warmup >= 0):
        raise ValueError(f"time_calls: warmup must be an integer >= 0, got {warmup!r}")
    names = list(calls)
    for name in names:
        if not callable(calls[name]):
            raise TypeError(f"time_calls: {name!r} is not callable")
    samples: dict[str, list[float]] = {name: [] for name in names}
    for r in range(warmup + repeats):
        k = r % len(names)
        for name in names[k:] + names[:k]:
            t0 = clock()
            calls[name]()
            if r >= warmup:
                samples[name].append(clock() - t0)
    return {name: summarize(samples[name]) for name in names}


def median_ms(fn: Callable[[], object], repeats: int, warmup: int = 3) -> float:
    """The median wall time of fn() in ms (time_calls of one call)."""
    return time_calls({"fn": fn}, repeats, warmup)["fn"]["median_ms"]
