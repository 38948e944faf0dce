"""The batch-1 split/serial choice (engine/threadpolicy.py): falls back to one thread when splitting is slow."""

import numpy as np
import pytest

from hbvpr.engine import EngineModel
from hbvpr.engine.threadpolicy import SERIAL, SPLIT, SplitPolicy
from test_engine_runner import hb_like


def _run(policy, ms_of, calls):
    """Drive the policy for ``calls`` calls with latencies ms_of(mode, call); return the modes chosen."""
    modes = []
    for i in range(calls):
        mode = policy.choose()
        policy.record(mode, ms_of(mode, i))
        modes.append(mode)
    return modes


def _runs(modes):
    """Return [(mode, length)] of the consecutive runs in a list of modes."""
    out = []
    for m in modes:
        if out and out[-1][0] == m:
            out[-1][1] += 1
        else:
            out.append([m, 1])
    return [tuple(r) for r in out]


def test_splits_while_splitting_is_faster_probing_one_thread_rarely():
    p = SplitPolicy(window=5, probe_every=16, max_gap=64, burst=4)
    modes = _run(p, lambda m, i: 0.7 if m == SPLIT else 1.0, 300)
    runs = _runs(modes)
    assert runs[0] == (SPLIT, 1) and runs[1] == (SERIAL, 4)  # one split call, then a burst of one thread
    assert all(length == 4 for m, length in runs if m == SERIAL)  # every probe of one thread is a burst of 4
    # each losing probe doubles the gap (the first probe, too): 32, 64, 64, ... split calls between bursts
    assert [length for m, length in runs[2:-1] if m == SPLIT] == [32] + [64] * 3
    assert p.current == SPLIT and modes.count(SERIAL) <= 5 * 4


def test_falls_back_to_one_thread_at_once_when_a_core_is_taken_and_returns_when_it_frees():
    p = SplitPolicy(window=5, probe_every=16)
    busy = range(41, 200)  # another process holds a core: a split call waits for the descheduled thread

    def ms(mode, i):
        if mode == SERIAL:
            return 1.25
        return 46.0 if i in busy else 0.8
    modes = _run(p, ms, 600)
    during = modes[42:200]
    assert modes[41] == SPLIT and modes[42] == SERIAL  # the first far slower split call switches
    assert during.count(SPLIT) <= 6  # only the probes' warm-up calls split, ever more rarely (gaps 16, 32, ...)
    slow = sorted(46.0 if m == SPLIT else 1.25 for m in during)
    assert slow[int(0.9 * len(slow))] == 1.25  # p90 at one thread's time
    back = modes.index(SPLIT, 200)
    assert modes[-40:] == [SPLIT] * 40  # core free again: back to splitting after a probe or two
    assert back < 200 + 256 - 40


def test_a_one_thread_call_right_after_split_calls_does_not_keep_the_split():
    # both cores busy (two spinning processes, Zen 3): a split call takes 7.6 ms against 3.6 ms on one thread,
    # but a one-thread call right after a split call shares its core with the pool worker's barrier spin
    # (libgomp) and takes as long as the split: a one-call probe judged by it kept splitting (median 7.6 ms)
    last = {"mode": None}

    def ms(mode, i):
        after_split = last["mode"] == SPLIT
        last["mode"] = mode
        if mode == SPLIT:
            return (6.8, 7.6, 8.4)[i % 3]
        return 7.9 if after_split else 3.6
    for p in (SplitPolicy(), SplitPolicy(burst=2)):
        last["mode"] = None
        modes, times = [], []
        for i in range(600):
            mode = p.choose()
            t = ms(mode, i)
            p.record(mode, t)
            modes.append(mode)
            times.append(t)
        assert p.current == SERIAL and modes[-100:].count(SPLIT) <= 2
        median, p90 = float(np.median(times)), float(np.percentile(times, 90))
        assert median <= 1.5 * 3.6 and p90 <= 1.5 * 3.6, (median, p90)


def test_a_cold_first_split_call_does_not_lock_in_one_thread():
    # after a while on one thread the second core is idle: the first split call of a probe is slow (wake-up,
    # cold caches), the next ones are fast; the burst drops that warm-up call and returns to splitting
    p = SplitPolicy(window=5, probe_every=16, burst=4)
    last = {"mode": SPLIT}

    def ms(mode, i):
        cold = mode == SPLIT and last["mode"] == SERIAL
        last["mode"] = mode
        if mode == SERIAL:
            return 1.0
        return 1.9 if cold or i == 0 else 0.65
    modes = _run(p, ms, 200)
    assert modes[:2] == [SPLIT, SERIAL] and p.current == SPLIT  # first split call (cold) lost, then won back
    assert modes[-50:].count(SPLIT) >= 45
    # a taken core: even the warm-up call is far slower, and the burst stops after it
    p = SplitPolicy(window=5, probe_every=16, burst=4)
    modes = _run(p, lambda m, i: 1.0 if m == SERIAL else 46.0, 600)
    assert p.current == SERIAL and modes.count(SPLIT) <= 8  # the first timing plus probes at gaps 16, 32, ...


def test_policy_rejects_bad_settings():
    with pytest.raises(ValueError):
        SplitPolicy(window=0)
    with pytest.raises(ValueError):
        SplitPolicy(slow_factor=1.0)
    with pytest.raises(ValueError):
        SplitPolicy(probe_every=16, max_gap=8)
    with pytest.raises(ValueError):
        SplitPolicy(burst=0)


def test_both_ways_give_the_same_batch_1_result_and_threads_reset_the_policy():
    g = hb_like()
    x = np.random.default_rng(3).random((1, *g.input_shape), dtype=np.float32)
    model = EngineModel(g, threads=1)
    ref = model.forward(x)
    model.threads = 2
    seen = set()
    for _ in range(4):
        seen.add(model.split_policy.choose())
        assert np.array_equal(model.forward(x), ref)
    assert seen == {SPLIT, SERIAL}
    policy = model.split_policy
    model.threads = 1
    assert model.split_policy is not policy
