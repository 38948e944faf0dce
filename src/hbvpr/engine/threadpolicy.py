"""Choose how a small batch (N < threads) runs: split over the threads (prange plan) or on one thread.

Why: a prange region ends at a barrier, so a split call is only as fast as its slowest thread. When
another process holds a core, the OS runs our second thread only in its time slices (several ms on a
busy 2-core machine): each of the ~5 regions of a forward then waits for it, and batch-1 latency at
2 threads rose 30x above 1 thread's (measured: 1.25 ms vs 46-56 ms, p90 21-24 ms with two spinning
processes beside it). A single-threaded run never waits for another thread.

``SplitPolicy`` keeps the recent latencies of both ways and runs the faster one; every ``probe_every``
calls it runs the other way, so it notices when a core frees up (or gets taken) again; each probe
that loses doubles the gap to the next one (up to ``max_gap`` calls: a split probe on a busy machine
can take 100x a normal call), a probe that wins resets it. A probe of either way is a short burst
whose first call is not counted, because the first call after a switch pays for the switch: after a
spell on one thread the second core is idle and its first split call is slow (measured on this VM:
~1.9 ms, then ~0.65 ms, against 0.9 ms on one thread), and after split calls the pool's worker keeps
spinning at its barrier for a while (libgomp: GOMP_SPINCOUNT, ~300,000 pauses) so a one-thread call
right after them shares its core's time with that spin when every core is busy. That is the likely
reason (modelled in tests/engine/test_engine_threadpolicy.py, not traced on the machine) why, with
two spinning processes beside it (Zen 3, 2 cores: split 7.6 ms, one thread 3.6 ms), the policy kept
splitting in 2 of 3 runs: each one-call probe of one thread came right after a split call. Two split calls in a
row slower than ``slow_factor`` x the single-thread estimate (or one slower than twice that) switch at
once; one such call alone is often the shared host's noise. So with a core taken the engine runs at
one thread's speed except for the rare probe, and with both cores free it splits.
"""

from __future__ import annotations

import statistics
from collections import deque

SPLIT = "split"
SERIAL = "serial"


class SplitPolicy:
    """Pick ``SPLIT`` or ``SERIAL`` per call from the last ``window`` latencies (ms) of each.

    A probe of the other way is a burst of ``burst`` calls; the first is a warm-up, not recorded (a split
    warm-up already ``2 * slow_factor`` x the one-thread estimate stops the burst: a core is taken). The
    probed way wins when the median of the rest is at most ``return_factor`` x the current way's estimate
    (split) or below it (one thread); then the window of the probed way is the burst's times.
    """

    def __init__(self, window: int = 5, probe_every: int = 16, slow_factor: float = 2.0, max_gap: int = 256,
                 burst: int = 4, return_factor: float = 1.1):
        if window < 1 or probe_every < 2 or slow_factor <= 1 or max_gap < probe_every or burst < 1 \
                or return_factor <= 0:
            raise ValueError("SplitPolicy: window >= 1, probe_every >= 2, slow_factor > 1, max_gap >= probe_every, "
                             "burst >= 1, return_factor > 0")
        self.window, self.probe_every, self.slow_factor, self.max_gap = window, probe_every, slow_factor, max_gap
        self.burst, self.return_factor = burst, return_factor
        self._gap = probe_every
        self._ms = {SPLIT: deque(maxlen=window), SERIAL: deque(maxlen=window)}
        self._current = SPLIT
        self._since_probe = 0
        self._burst_mode = None  # the way the current probe burst runs (None: no burst)
        self._burst_left = 0  # calls left in the current probe burst
        self._burst_ms: list[float] = []
        self._slow_streak = 0  # consecutive split calls slower than slow_factor x the one-thread estimate

    def estimate(self, mode: str) -> float | None:
        """Median of the recent latencies of ``mode`` (ms), None before its first call."""
        times = self._ms[mode]
        return statistics.median(times) if times else None

    def choose(self) -> str:
        """Return the way to run the next call."""
        if self._burst_left:
            return self._burst_mode
        other = SERIAL if self._current == SPLIT else SPLIT
        if not self._ms[self._current]:
            return self._current
        if not self._ms[other] or self._since_probe >= self._gap:
            self._burst_mode, self._burst_left, self._burst_ms = other, self.burst, []
        return self._burst_mode if self._burst_left else self._current

    def _end_probe(self, won: bool) -> None:
        self._burst_left, self._since_probe = 0, 0
        if won:
            self._current, self._gap = self._burst_mode, self.probe_every
        else:
            self._gap = min(2 * self._gap, self.max_gap)

    def _record_burst(self, ms: float) -> None:
        """One call of a probe burst (see the class docstring)."""
        mode, ref = self._burst_mode, self.estimate(self._current)
        first = self._burst_left == self.burst
        self._burst_left -= 1
        taken = mode == SPLIT and ms > (2 if first and self.burst > 1 else 1) * self.slow_factor * ref
        if taken:  # slow even for a warm-up: a core is taken
            self._ms[SPLIT].clear()
            self._ms[SPLIT].append(float(ms))
            self._end_probe(False)
            return
        if first and self.burst > 1:
            return
        self._burst_ms.append(float(ms))
        if self._burst_left:
            return
        new = statistics.median(self._burst_ms)
        self._ms[mode].clear()
        self._ms[mode].extend(self._burst_ms)
        self._end_probe(new <= self.return_factor * ref if mode == SPLIT else new < ref)

    def record(self, mode: str, ms: float) -> None:
        """Record the latency of a call run as ``mode`` and update the preferred way."""
        if self._burst_left and mode == self._burst_mode:
            self._record_burst(ms)
            return
        other = SERIAL if mode == SPLIT else SPLIT
        if self._ms[mode] and ms * self.slow_factor < self.estimate(mode):
            self._ms[mode].clear()  # much faster than before (a core freed up): the old times are stale
        self._ms[mode].append(float(ms))
        self._since_probe += 1
        serial = self.estimate(SERIAL)
        slow = mode == SPLIT and serial is not None and ms > self.slow_factor * serial
        self._slow_streak = self._slow_streak + 1 if slow else 0
        if slow and (self._slow_streak >= 2 or ms > 2 * self.slow_factor * serial):
            # a core is taken now (two slow split calls in a row, or one far slower: one slow call alone is
            # often the host's noise here): older fast split times no longer hold
            self._ms[SPLIT].clear()
            self._ms[SPLIT].append(float(ms))
            self._current = SERIAL
        elif mode == self._current and self._ms[other]:
            self._current = mode if self.estimate(mode) <= self.estimate(other) else other

    @property
    def current(self) -> str:
        """The way currently preferred."""
        return self._current
