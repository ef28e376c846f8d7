"""Wall-clock measurement for the benchmarks: repeated, interleaved, summarized robustly.

The benchmark machine is shared and noisy, so every figure is a median over repeats with
its spread, and competing implementations are timed round-robin in the same loop so that a
burst of load hits all of them alike; the reported ratio is then a fair comparison.
"""

from __future__ import annotations

import cProfile
import gc
import io
import pstats
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["Timing", "calls_for", "interleaved", "profile_top", "timed", "timed_once"]


@dataclass(frozen=True)
class Timing:
    """Seconds per call of ``repeats`` repeats, each the mean of ``number`` back-to-back calls.

    Attributes
    ----------
    seconds : tuple of float, length ``repeats``
        Mean seconds per call in each repeat.
    number : int
        Calls per repeat (several for microsecond calls, so the clock resolution is moot).
    """

    seconds: tuple[float, ...]
    number: int

    @property
    def repeats(self) -> int:
        """Number of repeats."""
        return len(self.seconds)

    @property
    def median(self) -> float:
        """Median seconds per call."""
        return float(np.median(self.seconds))

    @property
    def q1(self) -> float:
        """First quartile of the seconds per call."""
        return float(np.percentile(self.seconds, 25))

    @property
    def q3(self) -> float:
        """Third quartile of the seconds per call."""
        return float(np.percentile(self.seconds, 75))

    @property
    def min(self) -> float:
        """Fastest repeat."""
        return float(np.min(self.seconds))

    @property
    def max(self) -> float:
        """Slowest repeat."""
        return float(np.max(self.seconds))

    def as_dict(self) -> dict[str, Any]:
        """The summary and the raw repeats, for JSON."""
        return {
            "median_s": self.median,
            "q1_s": self.q1,
            "q3_s": self.q3,
            "min_s": self.min,
            "max_s": self.max,
            "repeats": self.repeats,
            "number": self.number,
            "raw_s": list(self.seconds),
        }


def _run(fn: Callable[[], Any], number: int) -> float:
    start = time.perf_counter()
    for _ in range(number):
        fn()
    return (time.perf_counter() - start) / number


def calls_for(fn: Callable[[], Any], budget_s: float, cap: int = 10_000) -> int:
    """How many back-to-back calls of ``fn`` fill about ``budget_s`` seconds (at least 1)."""
    one = _run(fn, 1)  # also the warm-up call: imports, caches, first allocations
    if one < budget_s:  # a second look, unless one call already fills the budget
        one = min(one, _run(fn, 1))
    return int(max(1, min(cap, budget_s / max(one, 1e-9))))


def interleaved(
    fns: Mapping[str, Callable[[], Any]], repeats: int, budget_s: float = 0.02, number: int | None = None
) -> dict[str, Timing]:
    """Time several callables round-robin: repeat ``r`` runs each of them once, in turn.

    Parameters
    ----------
    fns : mapping name -> zero-argument callable
    repeats : int
        Repeats per callable (>= 1).
    budget_s : float
        Target seconds per repeat of each callable; sets its calls per repeat.
    number : int, optional
        Calls per repeat for every callable, overriding ``budget_s``.

    Returns
    -------
    dict name -> Timing
    """
    numbers = {name: number or calls_for(fn, budget_s) for name, fn in fns.items()}
    samples: dict[str, list[float]] = {name: [] for name in fns}
    enabled = gc.isenabled()
    gc.collect()
    gc.disable()  # as timeit does: a collection landing in one repeat is noise, not cost
    try:
        for _ in range(repeats):
            for name, fn in fns.items():
                samples[name].append(_run(fn, numbers[name]))
    finally:
        if enabled:
            gc.enable()
    return {name: Timing(tuple(samples[name]), numbers[name]) for name in fns}


def timed(fn: Callable[[], Any], repeats: int, budget_s: float = 0.02, number: int | None = None) -> Timing:
    """Time one callable (see :func:`interleaved`)."""
    return interleaved({"fn": fn}, repeats, budget_s, number)["fn"]


def timed_once(fn: Callable[[], Any]) -> tuple[float, Any]:
    """Seconds of one call of ``fn`` and its return value (for calls too slow to repeat)."""
    start = time.perf_counter()
    out = fn()
    return time.perf_counter() - start, out


def profile_top(fn: Callable[[], Any], calls: int = 20, top: int = 8) -> list[dict[str, Any]]:
    """The functions that dominate ``calls`` calls of ``fn``, by own (total) time.

    Returns
    -------
    list of dict
        ``function`` (file:line(name)), ``ncalls``, ``tottime_s`` and ``cumtime_s`` per
        call of ``fn``, the largest own time first.
    """
    prof = cProfile.Profile()
    prof.enable()
    for _ in range(calls):
        fn()
    prof.disable()
    stats = pstats.Stats(prof, stream=io.StringIO())
    rows = []
    for (file, line, name), (_cc, nc, tt, ct, _callers) in stats.stats.items():  # type: ignore[attr-defined]
        short = file.split("site-packages/")[-1].split("/work/main/")[-1]
        rows.append(
            {
                "function": f"{short}:{line}({name})",
                "ncalls": nc / calls,
                "tottime_s": tt / calls,
                "cumtime_s": ct / calls,
            }
        )
    rows.sort(key=lambda r: -r["tottime_s"])
    return rows[:top]
