"""The timing loop: time zero-argument callables round-robin, in blocks, with the garbage collector paused.

Per series (:class:`Series`): ``warmup`` untimed calls, then up to ``repeats`` timed calls
(``time.perf_counter_ns`` around the call only; inputs are made before), a series stopping early once
``max_seconds`` of its call time are spent (never fewer than ``MIN_REPEATS`` calls) and, with
``min_seconds``, going on until its calls took that long. Several series are timed interleaved in blocks
of ``BLOCK_CALLS`` consecutive calls after one untimed cache-refill call, so a shared machine's load
drifts hit every series alike while each is timed warm. The energy meter, when given, brackets each
timed call. What is timed and how the rows are made: :mod:`hbvpr.bench.benchmark`.
"""

from __future__ import annotations

import gc
import time
from dataclasses import dataclass, field
from typing import Callable

from .config import check_repeats
from .energy import EnergySource

__all__ = ["BLOCK_CALLS", "MIN_REPEATS", "Series", "Timing", "time_calls", "time_interleaved"]

MIN_REPEATS = 3


@dataclass
class Timing:
    """Raw result of timing one callable: call times in ms, per-call layer times, energy reading."""

    samples_ms: list[float]
    layer_samples: list[list[dict]]
    power_w: float | None


@dataclass
class Series:
    """One callable being timed: its samples so far, its layer times, and the energy its calls used."""

    call: Callable[[], object]
    layer_times: Callable[[], list[dict] | None] | None = None
    samples_ms: list[float] = field(default_factory=list)
    layer_samples: list[list[dict]] = field(default_factory=list)
    energy_j: float = 0.0
    energy_s: float = 0.0
    self_timed: bool = False
    """True when ``call`` returns its own duration in ms (a worker process's ``perf_counter_ns`` bracket
    around the work, e.g. LCE in another Python): that is the sample, not the parent's bracket."""

    def finished(self, repeats: int, max_seconds: float, min_seconds: float = 0.0) -> bool:
        """True after ``repeats`` calls and ``min_seconds`` of call time, or after ``max_seconds`` of call
        time and at least MIN_REPEATS calls (``min_seconds`` spreads a fast call's samples over time, so
        one burst of load on a shared host does not decide its median)."""
        n = len(self.samples_ms)
        spent_s = sum(self.samples_ms) / 1e3
        if n >= min(MIN_REPEATS, repeats) and spent_s > max_seconds:
            return True
        return n >= repeats and spent_s >= min(min_seconds, max_seconds)

    def timing(self) -> Timing:
        """Return the Timing; power = energy of the timed calls / their duration (None without a meter)."""
        power_w = self.energy_j / self.energy_s if self.energy_s > 0 else None
        return Timing(list(self.samples_ms), list(self.layer_samples), power_w)


BLOCK_CALLS = 5


def time_interleaved(series: list[Series], warmup: int, repeats: int, max_seconds: float,
                     energy: EnergySource | None = None, min_seconds: float = 0.0) -> list[Timing]:
    """Time several callables round-robin: each round runs a block of calls of every unfinished series.

    A block is one untimed call (it refills the caches the previous series evicted; skipped with a
    single series) followed by up to ``BLOCK_CALLS`` timed calls, so each model is timed in its steady
    state, as LCE's ``benchmark_model`` times repeated calls, while load drifts still hit every model.

    Interleaving makes background-load drifts hit every model alike, so ratios between series of one
    round are fair on a shared machine. Per series: ``warmup`` untimed calls first (stopping after
    ``max_seconds / 2``, at least one), then timed calls until :meth:`Series.finished` (``repeats``
    calls and ``min_seconds`` of call time, or the ``max_seconds`` budget).
    ``perf_counter_ns`` brackets the call only (a ``self_timed`` series' call returns that bracket,
    measured in its worker process); ``layer_times()`` is read after it; the energy
    meter, when given, brackets each timed call. Python's garbage collector is paused during the
    rounds (as ``timeit`` does).
    """
    check_repeats(repeats, warmup)
    for s in series:
        begin = time.perf_counter_ns()
        for _ in range(warmup):
            s.call()
            if (time.perf_counter_ns() - begin) / 1e9 > max_seconds / 2:
                break
    meter = energy.meter if energy is not None else None
    gc_was_enabled = gc.isenabled()
    gc.collect()
    gc.disable()
    try:
        pending = list(series)
        while pending:
            for s in pending:
                if len(series) > 1:
                    s.call()  # untimed: refills the caches the previous series evicted
                for _ in range(BLOCK_CALLS):
                    if s.finished(repeats, max_seconds, min_seconds):
                        break
                    if meter is not None:
                        meter.start()
                    t0 = time.perf_counter_ns()
                    out = s.call()
                    t1 = time.perf_counter_ns()
                    if meter is not None:
                        reading = meter.stop()
                        s.energy_j += reading.energy_j
                        s.energy_s += reading.duration_s
                    s.samples_ms.append(float(out) if s.self_timed else (t1 - t0) / 1e6)
                    if s.layer_times is not None:
                        lt = s.layer_times()
                        if lt:
                            s.layer_samples.append(lt)
            pending = [s for s in pending if not s.finished(repeats, max_seconds, min_seconds)]
    finally:
        if gc_was_enabled:
            gc.enable()
    return [s.timing() for s in series]


def time_calls(
    call: Callable[[], object],
    warmup: int,
    repeats: int,
    max_seconds: float,
    layer_times: Callable[[], list[dict] | None] | None = None,
    energy: EnergySource | None = None,
) -> Timing:
    """Time one callable (see :func:`time_interleaved`, of which this is the one-series case)."""
    return time_interleaved([Series(call, layer_times)], warmup, repeats, max_seconds, energy)[0]
