"""Choose how a small batch (N < threads) runs: split over the threads (prange plan) or on one thread.

Why: a prange region ends at a barrier, so a split call is only as fast as its slowest thread. When
another process holds a core, the OS runs our second thread only in its time slices (several ms on a
busy 2-core machine): each of the ~5 regions of a forward then waits for it, and batch-1 latency at
2 threads rose 30x above 1 thread's (measured: 1.25 ms vs 46-56 ms, p90 21-24 ms with two spinning
processes beside it). A single-threaded run never waits for another thread.

``SplitPolicy`` keeps the recent latencies of both ways and runs the faster one; every ``probe_every``
calls it runs the other way once, so it notices when a core frees up (or gets taken) again; each probe
that loses doubles the gap to the next one (up to ``max_gap`` calls: a split probe on a busy machine
can take 100x a normal call), a probe that wins resets it. A split call slower than ``slow_factor`` x
the single-thread estimate switches at once. So with a core taken the
engine runs at one thread's speed except for the rare probe, and with both cores free it splits.
"""

from __future__ import annotations

import statistics
from collections import deque

SPLIT = "split"
SERIAL = "serial"


class SplitPolicy:
    """Pick ``SPLIT`` or ``SERIAL`` per call from the last ``window`` latencies (ms) of each."""

    def __init__(self, window: int = 5, probe_every: int = 16, slow_factor: float = 2.0, max_gap: int = 256):
        if window < 1 or probe_every < 2 or slow_factor <= 1 or max_gap < probe_every:
            raise ValueError("SplitPolicy: window >= 1, probe_every >= 2, slow_factor > 1, max_gap >= probe_every")
        self.window, self.probe_every, self.slow_factor, self.max_gap = window, probe_every, slow_factor, max_gap
        self._gap = probe_every
        self._ms = {SPLIT: deque(maxlen=window), SERIAL: deque(maxlen=window)}
        self._current = SPLIT
        self._since_probe = 0

    def estimate(self, mode: str) -> float | None:
        """Median of the recent latencies of ``mode`` (ms), None before its first call."""
        times = self._ms[mode]
        return statistics.median(times) if times else None

    def choose(self) -> str:
        """Return the way to run the next call."""
        other = SERIAL if self._current == SPLIT else SPLIT
        if not self._ms[self._current]:
            return self._current
        if not self._ms[other] or self._since_probe >= self._gap:
            return other
        return self._current

    def record(self, mode: str, ms: float) -> None:
        """Record the latency of a call run as ``mode`` and update the preferred way."""
        other = SERIAL if mode == SPLIT else SPLIT
        probe = mode != self._current and bool(self._ms[mode]) and bool(self._ms[other])
        if self._ms[mode] and ms * self.slow_factor < self.estimate(mode):
            self._ms[mode].clear()  # much faster than before (a core freed up): the old times are stale
        self._ms[mode].append(float(ms))
        if mode != self._current:
            self._since_probe = 0
        else:
            self._since_probe += 1
        if mode == SPLIT and self._ms[SERIAL] and ms > self.slow_factor * self.estimate(SERIAL):
            self._ms[SPLIT].clear()  # a core is taken now: older fast split times no longer hold
            self._ms[SPLIT].append(float(ms))
            self._current = SERIAL
        else:
            mine, theirs = self.estimate(mode), self.estimate(other)
            if theirs is not None:
                self._current = mode if mine <= theirs else other
        if probe:
            self._gap = self.probe_every if self._current == mode else min(2 * self._gap, self.max_gap)

    @property
    def current(self) -> str:
        """The way currently preferred."""
        return self._current
