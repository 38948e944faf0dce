"""Exact Hamming search and the loop closer's causal sequence scores against slow references."""

from __future__ import annotations

import numpy as np
import pytest
from maps_helpers import synthetic_map
from naive import hamming as naive_hamming

from hbvpr.vpr import hamming
from hbvpr.maps.loop import LoopCloser
from hbvpr.vpr.sequence import sequence_similarity


def _naive_topk(q, codes, k, n_bits):
    d = naive_hamming(q, codes)
    order = np.argsort(d, axis=1, kind="stable")[:, :k]
    return np.take_along_axis(d, order, 1), order


@pytest.mark.parametrize("n, block", [(1, 1024), (999, 64), (5000, 1024), (3000, 7)])
def test_topk_equals_naive_with_ties(n, block):
    rng = np.random.default_rng(n)
    codes = rng.integers(0, 256, (n, 1152), dtype=np.uint8)
    codes[n // 2 :: 3] = codes[0]  # many exact ties: lower index first
    q = np.concatenate([codes[:2] ^ (rng.random((2, 1152)) < 0.02).astype(np.uint8), codes[:1]])
    d, i = hamming.topk(q, codes, 7, block=block)
    nd, ni = _naive_topk(q, codes, 7, 9216)
    np.testing.assert_array_equal(d, nd)
    np.testing.assert_array_equal(i, ni)


def test_map_search_spans_segments_and_stop(tmp_path):
    m = synthetic_map(400, seed=1)
    m.save(tmp_path / "a.hbmap")
    from hbvpr.maps.map import Map

    o = Map.open(tmp_path / "a.hbmap", threads=2)
    o.add_codes(synthetic_map(300, seed=2).codes(np.arange(300)))
    all_codes = o.codes(np.arange(700))
    q = all_codes[[5, 450, 699]]
    scores, ids = o.search_bits(q, k=4)
    nd, ni = _naive_topk(q, all_codes, 4, 9216)
    np.testing.assert_array_equal(ids, ni)
    np.testing.assert_array_equal(scores, ((9216 - 2 * nd) / 9216).astype(np.float32))
    _, ids_stop = o.search_bits(q, k=1, stop=450)
    assert ids_stop[1, 0] != 450 and ids_stop.max() < 450
    np.testing.assert_array_equal(o.hamming_row(q[0]), naive_hamming(q[:1], all_codes)[0])


@pytest.mark.parametrize("length", [1, 2, 5, 20])
def test_loop_closer_sequence_scores_equal_offline_causal(length):
    """A growing map: the online scores of step t equal row t of sequence_similarity(S, L, causal)."""
    rng = np.random.default_rng(length)
    n_frames = 60
    base = rng.integers(0, 256, (n_frames, 1152), dtype=np.uint8)
    m = synthetic_map(0)
    closer = LoopCloser(m, threshold=2.0, exclude_recent=3, sequence=length, contrast=0)
    S_full = (9216 - 2 * naive_hamming(base, base)).astype(np.float32) / np.float32(9216)
    offline = sequence_similarity(S_full, length, mode="causal")
    for t in range(n_frames):
        closer.step_codes(base[t])
        if t == 0:
            continue
        np.testing.assert_array_equal(closer.last_scores[:t], offline[t, :t])


@pytest.mark.parametrize("length, contrast", [(1, 4), (3, 10), (20, 10), (7, 2)])
def test_loop_closer_with_contrast_equals_offline_on_a_fixed_map(length, contrast):
    """add=False (the map does not grow): online rows = sequence_similarity(S, L, causal, contrast=R)."""
    rng = np.random.default_rng(contrast)
    m = synthetic_map(80, seed=length)
    frames = m.codes(rng.integers(0, 80, 40)) ^ (rng.random((40, 1152)) < 0.2).astype(np.uint8)
    closer = LoopCloser(m, threshold=9.0, exclude_recent=0, sequence=length, contrast=contrast, add=False)
    S = (9216 - 2 * naive_hamming(frames, m.codes(np.arange(80)))).astype(np.float32) / np.float32(9216)
    offline = sequence_similarity(S, length, mode="causal", contrast=contrast)
    for t in range(40):
        closer.step_codes(frames[t])
        np.testing.assert_array_equal(closer.last_scores[:80], offline[t])


def test_decisions_follow_the_rules():
    m = synthetic_map(0)
    rng = np.random.default_rng(0)
    codes = rng.integers(0, 256, (12, 1152), dtype=np.uint8)
    closer = LoopCloser(m, threshold=0.9, exclude_recent=2, sequence=1, contrast=0)
    statuses = [closer.step_codes(c).status for c in codes[:5]]
    assert statuses[:3] == ["new_place"] * 3  # nothing old enough yet (ids < n - 2)
    assert statuses[3:] == ["low_score"] * 2  # random codes: similarity ~0
    ev = closer.step_codes(codes[0])  # revisit place 0 (old enough)
    assert (ev.status, ev.id, ev.score) == ("loop", 0, 1.0)
    ev = closer.step_codes(codes[5].copy())  # the same as place 5 = a recent place
    ev = closer.step_codes(codes[5].copy())
    assert ev.status == "too_recent"
    seq = LoopCloser(synthetic_map(0), threshold=0.9, exclude_recent=2, sequence=3, contrast=0)
    for c in codes[:6]:
        seq.step_codes(c)
    ev = seq.step_codes(codes[3])  # single image matches place 3 (candidates 2..3), the frames before do not
    assert ev.status == "inconsistent" and ev.single_score == 1.0 and ev.score < 0.9
