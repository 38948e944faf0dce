"""The sequence step (hbvpr.vpr.sequence): slow reference, causality, online = offline, blocked = dense, errors."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from hbvpr.errors import HbvprError
from hbvpr.vpr import groundtruth as gtmod
from hbvpr.vpr.sequence import (OnlineSequence, apply_sequence, check_route_order, contrast_normalise,
                                sequence_config, sequence_matches_blocked, sequence_similarity)

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import naive  # noqa: E402

CASES = [  # (length, mode, contrast, velocities)
    (1, "causal", None, (1.0,)),
    (3, "causal", None, (1.0,)),
    (5, "causal", 4, (0.8, 1.0, 1.2)),
    (7, "causal", 6, (0.5, 1.5)),
    (4, "centred", None, (1.0,)),
    (5, "centred", 5, (0.8, 0.9, 1.0, 1.1, 1.2)),
    (6, "centred", 10, (1.0, 2.0)),
    (40, "causal", 3, (1.0,)),  # longer than the query list
]


def _random(n_q, n_r, seed):
    return np.random.default_rng(seed).uniform(-1, 1, (n_q, n_r)).astype(np.float32)


@pytest.mark.parametrize("length,mode,contrast,velocities", CASES)
def test_equals_slow_reference(length, mode, contrast, velocities):
    S = _random(23, 31, length)
    got = sequence_similarity(S, length, mode=mode, contrast=contrast, velocities=velocities)
    ref = naive.sequence_similarity(S, length, mode, contrast, velocities)
    assert got.dtype == np.float32 and got.shape == S.shape
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-6)


def test_hand_worked_example():
    # 3 queries x 4 refs, causal L=2, v=1: S_seq[q, r] = mean(S[q-1, r-1], S[q, r]) where both exist
    S = np.array([[1, 2, 3, 4], [5, 6, 7, 8], [9, 10, 11, 12]], np.float32)
    got = sequence_similarity(S, 2)
    want = np.array([[1, 2, 3, 4], [5, (1 + 6) / 2, (2 + 7) / 2, (3 + 8) / 2], [9, (5 + 10) / 2, (6 + 11) / 2,
                                                                               (7 + 12) / 2]], np.float32)
    np.testing.assert_array_equal(got, want)
    # contrast R=2 (window r-1..r+1), row 0 = [1, 2, 3, 4]: r=0 window [1,2] -> (1-1.5)/0.7071
    c = contrast_normalise(S[:1], 2)[0]
    np.testing.assert_allclose(c, [-np.sqrt(0.5), 0.0, 0.0, np.sqrt(0.5)], atol=1e-12)
    # velocity 0.5, L=3 causal: offsets floor(j/2) - floor(1) = [-1, -1, 0]
    assert sequence_config(3, velocities=(0.5,)).shifts().tolist() == [[-1, -1, 0]]
    assert sequence_config(5, mode="centred", velocities=(1.2,)).shifts().tolist() == [[-2, -1, 0, 1, 2]]
    assert sequence_config(11, velocities=(0.8,)).shifts()[0, 0] == -8  # floor(10 * 0.8)


def test_constant_window_gives_zero():
    S = np.ones((2, 6), np.float32)
    S[1, 3] = 2.0
    c = contrast_normalise(S, 2)
    assert np.all(c[0] == 0) and c[1, 0] == 0 and c[1, 3] > 0


def test_length_one_is_identity():
    S = _random(9, 13, 0)
    np.testing.assert_array_equal(sequence_similarity(S, 1), S)


@pytest.mark.parametrize("length,mode,contrast,velocities", [c for c in CASES if c[1] == "causal"])
def test_causality(length, mode, contrast, velocities):
    rng = np.random.default_rng(length)
    S = _random(30, 25, 100 + length)
    base = sequence_similarity(S, length, mode=mode, contrast=contrast, velocities=velocities)
    for q in (0, 4, 17, 28):
        T = S.copy()
        T[q + 1:] = rng.uniform(-3, 3, T[q + 1:].shape)
        got = sequence_similarity(T, length, mode=mode, contrast=contrast, velocities=velocities)
        np.testing.assert_array_equal(got[:q + 1], base[:q + 1])
        if q + 1 < len(S):
            assert not np.array_equal(got[q + 1:], base[q + 1:])


def test_centred_is_not_causal():
    S = _random(20, 15, 5)
    T = S.copy()
    T[10] += 1.0
    a = sequence_similarity(S, 5, mode="centred")
    b = sequence_similarity(T, 5, mode="centred")
    assert not np.array_equal(a[8], b[8])  # row 8's window is 6..10


@pytest.mark.parametrize("length,contrast,velocities", [(1, None, (1.0,)), (5, 4, (0.8, 1.0, 1.2)),
                                                        (12, None, (0.7, 1.3)), (40, 3, (1.0,))])
def test_online_equals_offline(length, contrast, velocities):
    S = _random(33, 21, 7)
    offline = sequence_similarity(S, length, contrast=contrast, velocities=velocities)
    online = OnlineSequence(21, length, contrast=contrast, velocities=velocities)
    rows = np.stack([online.push(row) for row in S])
    np.testing.assert_array_equal(rows, offline)
    assert online.n_pushed == 33


@pytest.mark.parametrize("length,mode,contrast,velocities", CASES)
def test_blocked_equals_dense(length, mode, contrast, velocities):
    S = _random(37, 45, 11)
    cfg = sequence_config(length, mode=mode, contrast=contrast, velocities=velocities)
    dense = apply_sequence(S, cfg)
    calls = []

    def block(qa, qb, ra, rb):
        calls.append((qb - qa, rb - ra))
        return S[qa:qb, ra:rb]

    m = sequence_matches_blocked(block, 37, 45, cfg, k=5, block_rows=8, block_cols=10)
    np.testing.assert_array_equal(m.best_index, np.argmax(dense, axis=1))
    np.testing.assert_array_equal(m.best_score, dense[np.arange(37), m.best_index].astype(np.float64))
    want = np.sort(dense, axis=1)[:, ::-1][:, :5].astype(np.float64)
    np.testing.assert_array_equal(m.topk_score, want)
    if length < 10:
        assert max(c[1] for c in calls) < 45  # tiles, not the whole map


@pytest.mark.parametrize("kwargs,match", [
    (dict(length=0), "integer >= 1"), (dict(length=-3), "integer >= 1"), (dict(length=2.5), "integer >= 1"),
    (dict(length=True), "integer >= 1"), (dict(length=3, mode="forward"), "unknown sequence mode"),
    (dict(length=3, contrast=1), "contrast window must be"), (dict(length=3, contrast=2.0), "contrast window"),
    (dict(length=3, contrast=100), "larger than the map"), (dict(length=3, velocities=(0.0,)), "> 0"),
    (dict(length=3, velocities=(-1.0, 1.0)), "> 0"), (dict(length=3, velocities=()), "> 0"),
    (dict(length=3, velocities=(float("nan"),)), "> 0"), (dict(length=3, velocities="1,x"), "comma-separated"),
])
def test_bad_arguments(kwargs, match):
    S = _random(10, 12, 0)
    length = kwargs.pop("length")
    with pytest.raises(HbvprError, match=match):
        sequence_similarity(S, length, **kwargs)


def test_bad_similarity():
    with pytest.raises(HbvprError, match="NaN"):
        sequence_similarity(np.array([[0.0, np.nan]]), 2)
    with pytest.raises(HbvprError, match="2-D"):
        sequence_similarity(np.zeros(5), 2)
    with pytest.raises(HbvprError, match="numeric"):
        sequence_similarity(np.array([["a", "b"]]), 2)
    online = OnlineSequence(4, 3)
    with pytest.raises(HbvprError, match="one row of 4"):
        online.push(np.zeros(5))


def test_velocities_string_and_centered_alias():
    cfg = sequence_config(4, mode="centered", velocities="0.8, 1.0,1.2")
    assert cfg.mode == "centred" and cfg.velocities == (0.8, 1.0, 1.2)
    assert cfg.as_dict() == {"length": 4, "mode": "centred", "contrast": None, "velocities": [0.8, 1.0, 1.2]}


def test_route_order_check():
    ordered = gtmod.from_tolerance(np.arange(200), np.arange(200), 1)
    check_route_order(ordered)
    skipped = gtmod.from_tolerance(np.arange(0, 400, 5), np.arange(400), 2)  # every 5th frame: speed 5
    with pytest.raises(HbvprError, match="velocities up to 1"):
        check_route_order(skipped)
    check_route_order(skipped, max_velocity=5.0)
    check_route_order(gtmod.from_tolerance(np.arange(0, 400, 3), np.arange(400), 2))  # every 3rd: within 3
    perm = np.random.default_rng(0).permutation(200)
    shuffled = gtmod.from_tolerance(perm, np.arange(200), 1)
    with pytest.raises(HbvprError, match="traversal order"):
        check_route_order(shuffled)


@pytest.mark.slow
def test_nordland_size_is_fast():
    import time

    S = np.random.default_rng(1).uniform(-1, 1, (3576, 3576)).astype(np.float32)
    cfg = sequence_config(20, contrast=10)
    apply_sequence(S[:50, :60], cfg)  # compile / load
    t0 = time.process_time()  # CPU seconds of all threads: hardly depends on other processes' load
    apply_sequence(S, cfg)
    cpu_s = time.process_time() - t0
    assert cpu_s < 5.0  # ~0.3-0.8 s measured; the 1 s wall criterion is measured in a quiet window (README)
