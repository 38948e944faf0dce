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


def test_splits_while_splitting_is_faster_probing_one_thread_rarely():
    p = SplitPolicy(window=5, probe_every=16, max_gap=64)
    modes = _run(p, lambda m, i: 0.7 if m == SPLIT else 1.0, 300)
    assert modes[:2] == [SPLIT, SERIAL]  # both ways timed once
    probes = [i for i, m in enumerate(modes) if m == SERIAL][1:]
    assert probes[:3] == [18, 18 + 33, 18 + 33 + 65]  # each losing probe doubles the gap: 16, 32, 64 calls
    assert all(b - a == 65 for a, b in zip(probes[2:], probes[3:])) and p.current == SPLIT


def test_falls_back_to_one_thread_at_once_when_a_core_is_taken_and_returns_when_it_frees():
    p = SplitPolicy(window=5, probe_every=16)
    busy = range(40, 200)  # another process holds a core: a split call waits for the descheduled thread

    def ms(mode, i):
        if mode == SERIAL:
            return 1.25
        return 46.0 if i in busy else 0.8
    modes = _run(p, ms, 600)
    during = modes[41:200]
    assert modes[40] == SPLIT and modes[41] == SERIAL  # the first slow split switches
    assert during.count(SPLIT) <= 6  # only the probes split, ever more rarely (gaps 16, 32, 64, ...)
    slow = sorted(46.0 if m == SPLIT else 1.25 for m in during)
    assert slow[int(0.9 * len(slow))] == 1.25  # p90 at one thread's time
    back = modes.index(SPLIT, 200)
    assert modes[-40:] == [SPLIT] * 40  # core free again: back to splitting after a probe or two
    assert back < 200 + 256 - 40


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
