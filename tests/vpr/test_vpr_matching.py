"""Matching: cosine, exact Hamming, blocked top-k == dense, bounded memory, ties, own similarity."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest

from hbvpr.errors import HbvprError
from hbvpr.vpr.groundtruth import from_tolerance
from hbvpr.vpr.matching import (cosine_similarity, hamming_distance, match, match_blocked, pack_signs,
                                _Similarity)
from hbvpr.vpr.metrics import compute_metrics


def test_cosine_matches_float64_reference():
    rng = np.random.default_rng(0)
    q, r = rng.normal(size=(7, 33)), rng.normal(size=(11, 33)) * 5
    ref = (q / np.linalg.norm(q, axis=1, keepdims=True)) @ (r / np.linalg.norm(r, axis=1, keepdims=True)).T
    s = cosine_similarity(q, r)
    assert s.dtype == np.float32
    np.testing.assert_allclose(s, ref, atol=1e-6)


def test_pack_signs_layout():
    desc = np.array([[-1.0, 2, -3, 4, 5, 6, 7, 8, -9]])
    bits = pack_signs(desc)
    assert bits.dtype == np.uint8 and bits.shape == (1, 2)
    assert bits.tolist() == [[0b00000101, 0b00000001]]  # bit c%8 of byte c//8 = negative, LSB first
    assert pack_signs(np.ones((3, 9216))).shape == (3, 1152)  # 1,152 bytes per 9216-D descriptor


def test_hamming_is_exact():
    rng = np.random.default_rng(1)
    q, r = rng.normal(size=(9, 9216)), rng.normal(size=(13, 9216))
    qb, rb = pack_signs(q), pack_signs(r)
    naive = np.array([[np.count_nonzero((a < 0) != (b < 0)) for b in r] for a in q])
    np.testing.assert_array_equal(hamming_distance(qb, rb, 9216), naive)
    m = match(qb, rb, metric="hamming", n_bits=9216)
    np.testing.assert_array_equal(m.best_index, np.argmin(naive, axis=1))
    np.testing.assert_allclose(m.similarity, 1 - 2 * naive / 9216, atol=1e-7)


def test_hamming_odd_bit_count_ignores_padding():
    q = np.array([[-1.0, 1, 1]])
    r = np.array([[1.0, 1, 1], [-1, 1, 1]])
    assert hamming_distance(pack_signs(q), pack_signs(r), 3).tolist() == [[1, 0]]


def test_ties_go_to_lowest_index_dense_and_blocked():
    q = np.array([[1.0, 0], [0, 1]])
    r = np.array([[0, 1.0], [1, 0], [1, 0], [0, 1]])
    for matcher in ("dense", "blocked"):
        m = match(q, r, matcher=matcher, block_rows=1, block_cols=1, k=3)
        assert m.best_index.tolist() == [1, 0]
    m = match(q, r, matcher="blocked", block_rows=1, block_cols=1, k=3)
    assert m.topk_index.tolist() == [[1, 2, 0], [0, 3, 1]]


@pytest.mark.parametrize("metric", ["cosine", "hamming"])
def test_blocked_equals_dense(metric):
    rng = np.random.default_rng(2)
    # integer-valued descriptors make every dot product exact, whatever the BLAS blocking
    q = rng.integers(-3, 4, size=(150, 64)).astype(np.float32)
    r = rng.integers(-3, 4, size=(333, 64)).astype(np.float32)
    if metric == "hamming":
        q, r = pack_signs(q), pack_signs(r)
    dense = match(q, r, metric=metric, n_bits=64, matcher="dense")
    blocked = match(q, r, metric=metric, n_bits=64, matcher="blocked", block_rows=37, block_cols=50, k=20)
    np.testing.assert_array_equal(blocked.best_index, dense.best_index)
    np.testing.assert_allclose(blocked.best_score, dense.best_score, rtol=1e-6)
    order = np.lexsort((np.broadcast_to(np.arange(333), dense.similarity.shape), -dense.similarity), axis=-1)
    ref_topk_scores = np.take_along_axis(dense.similarity, order[:, :20], 1)
    np.testing.assert_allclose(blocked.topk_score, ref_topk_scores, rtol=1e-6)
    gt = from_tolerance(np.arange(150) * 2, np.arange(333), 3)
    a = compute_metrics(dense.best_index, dense.best_score, gt, similarity=dense.similarity)
    b = compute_metrics(blocked.best_index, blocked.best_score, gt, topk_index=blocked.topk_index)
    assert a.tp_pct == b.tp_pct and a.ep == pytest.approx(b.ep) and a.auc == pytest.approx(b.auc)
    for n in ("1", "5", "10", "20"):
        assert a.recall_at[n] == pytest.approx(b.recall_at[n], abs=1.5 / 150)  # ties at the k-th place


def _peak_bytes(n_ref):
    rng = np.random.default_rng(3)
    q = rng.normal(size=(256, 32)).astype(np.float32)
    r = rng.normal(size=(n_ref, 32)).astype(np.float32)
    sim = _Similarity(q, r, "cosine")
    tracemalloc.start()
    tracemalloc.reset_peak()
    m = match_blocked(sim, k=20, block_rows=64, block_cols=1024)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert m.topk_index.shape == (256, 20)
    return peak


def test_blocked_memory_is_bounded():
    small, large = _peak_bytes(4_096), _peak_bytes(65_536)
    dense_large = 256 * 65_536 * 4
    assert large < dense_large / 10, (small, large)
    assert large < 2 * small + (1 << 20), (small, large)  # does not grow with the map


def test_describer_similarity_callable():
    q = np.array([[0.0, 1], [5, 5]])
    r = np.array([[5.0, 4], [0, 1.5], [9, 9]])
    f = lambda a, b: -np.abs(a[:, None] - b[None]).sum(2)  # noqa: E731
    for matcher in ("dense", "blocked"):
        m = match(q, r, metric=f, matcher=matcher, block_rows=1, block_cols=2)
        assert m.best_index.tolist() == [1, 0]
    with pytest.raises(HbvprError, match="returned shape"):
        match(q, r, metric=lambda a, b: np.zeros((1, 1)))


def test_bad_inputs():
    with pytest.raises(HbvprError, match="nothing to match"):
        match(np.zeros((0, 3)), np.ones((2, 3)))
    with pytest.raises(HbvprError, match="unknown matcher"):
        match(np.ones((1, 3)), np.ones((2, 3)), matcher="magic")
    with pytest.raises(HbvprError, match="NaN"):
        match(np.ones((1, 3)), np.ones((2, 3)), metric=lambda a, b: np.full((len(a), len(b)), np.nan))


def test_faiss_optional():
    faiss = pytest.importorskip("faiss")  # optional dependency (pip install faiss-cpu)
    rng = np.random.default_rng(4)
    q, r = rng.normal(size=(20, 16)).astype(np.float32), rng.normal(size=(100, 16)).astype(np.float32)
    dense = match(q, r, matcher="dense")
    flat = match(q, r, matcher="faiss-flat")
    np.testing.assert_array_equal(flat.best_index, dense.best_index)
    qb, rb = pack_signs(rng.normal(size=(20, 64))), pack_signs(rng.normal(size=(100, 64)))
    d = match(qb, rb, metric="hamming", n_bits=64, matcher="dense")
    f = match(qb, rb, metric="hamming", n_bits=64, matcher="faiss-flat")
    np.testing.assert_allclose(f.best_score, d.best_score)
    for metric, a, b in (("cosine", q, r), ("hamming", qb, rb)):
        exact = match(a, b, metric=metric, n_bits=64, matcher="dense")
        hnsw = match(a, b, metric=metric, n_bits=64, matcher="faiss-hnsw")
        assert hnsw.topk_index.shape == (20, 20)
        # approximate search: on a 100-item map it finds the exact best score for nearly every query
        assert np.mean(np.isclose(hnsw.best_score, exact.best_score)) >= 0.9
    assert faiss is not None
