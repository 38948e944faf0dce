"""The one Hamming kernel (vpr/hamming.py, hamming_nibble.py, hamming_topr.py) against the slow reference: rows, top-k, top-R, padding."""

from __future__ import annotations

import numpy as np
import pytest
from numba import config as numba_config
from naive import hamming as naive_hamming

from hbvpr.engine.kernels.isa import build_isa
from hbvpr.errors import HbvprError
from hbvpr.vpr import hamming, hamming_nibble, hamming_topr


def _codes(n, n_bytes, seed):
    rng = np.random.default_rng(seed)
    codes = rng.integers(0, 256, (n, n_bytes), dtype=np.uint8)
    codes[n // 3 :: 5] = codes[0]  # ties
    return codes


@pytest.mark.parametrize("n_q", [1, 3, 4, 9])  # below, at and above a query tile of 4
def test_rows_and_topk_equal_the_reference(n_q):
    codes = _codes(700, 1152, n_q)
    q = np.concatenate([codes[:1], _codes(n_q - 1, 1152, 50 + n_q)]) if n_q > 1 else codes[:1]
    ref = naive_hamming(q, codes)
    np.testing.assert_array_equal(hamming.hamming_rows(q, codes), ref)
    np.testing.assert_array_equal(hamming.hamming_row(q[0], codes), ref[0])
    d, i = hamming.topk(q, codes, 6)
    order = np.lexsort((np.broadcast_to(np.arange(700), ref.shape), ref), axis=1)[:, :6]
    np.testing.assert_array_equal(i, order)
    np.testing.assert_array_equal(d, np.take_along_axis(ref, order, 1))


def test_topr_columns_takes_the_r_nearest_in_index_order():
    codes = _codes(5000, 64, 7)  # several scan blocks, buffer cuts
    q = codes[[0, 2500]]
    ref = naive_hamming(q, codes)
    cols = hamming_topr.columns(codes)
    assert cols.shape == (8, 5000) and cols[3, 17] == codes[17].view(np.uint64)[3]
    for r_keep in (1, 40, 700):
        idx, dist = hamming_topr.topr_columns(q.view(np.uint64), cols, 5000, r_keep)
        for r in range(2):
            want = np.sort(np.lexsort((np.arange(5000), ref[r]))[:r_keep])
            np.testing.assert_array_equal(idx[r], want)
            np.testing.assert_array_equal(dist[r], ref[r][want])
    idx, dist = hamming_topr.topr_columns(q.view(np.uint64), cols, 5, 8)  # R > n: padded
    assert idx[:, 5:].tolist() == [[-1] * 3] * 2 and (dist[:, 5:] == 64 * 8 + 1).all()
    np.testing.assert_array_equal(idx[:, :5], [list(range(5))] * 2)
    three = hamming_topr.columns(codes[:, :24])  # 3 words: the single-word path
    idx, dist = hamming_topr.topr_columns(q[:, :24].view(np.uint64), three, 5000, 30)
    np.testing.assert_array_equal(dist[0], naive_hamming(q[:1, :24], codes[:, :24])[0][idx[0]])
    with pytest.raises(HbvprError, match="short codes"):
        wide = np.zeros((1100, 2), np.uint64)
        hamming_topr.topr_columns(np.zeros((1, 1100), np.uint64), wide, 2, 1)


def test_hamming_at_and_smallest_r():
    codes = _codes(300, 96, 8)
    pos = np.array([299, 3, 150, 3, 0])
    np.testing.assert_array_equal(hamming_topr.hamming_at(codes[5], codes, pos), naive_hamming(codes[5:6], codes)[0][pos])
    got = hamming_topr.smallest_r(np.array([2, 5, 9, 11, 20]), np.array([7, 3, 7, 1, 7]), 3, 768)
    assert got.tolist() == [2, 5, 11]  # 1 and 3, then the lower position of the 7s; positions kept in order
    with pytest.raises(HbvprError, match="positions"):
        hamming_topr.hamming_at(codes[5], codes, np.array([300]))


def test_odd_code_sizes_are_padded_with_zero_bytes():
    a = np.array([[0b101, 0xFF, 1]], np.uint8)
    b = np.array([[0b001, 0x0F, 1]], np.uint8)
    pa, pb = hamming.pad_to_words(a), hamming.pad_to_words(b)
    assert pa.shape == (1, 8) and hamming.hamming_rows(pa, pb).tolist() == [[5]]
    assert hamming.similarity_from_distance(np.array([5]), 24)[0] == np.float32(14) / np.float32(24)


def _near_far(q, n, rng):
    """Codes around queries q uint8 [Q, W]: near copies, copies far in the first half only, and random codes."""
    n_q, n_bytes = q.shape
    codes = rng.integers(0, 256, (n, n_bytes), dtype=np.uint8)
    for j in range(0, n, 7):  # near copies of a query (low k-th best: early checks abandon the random codes)
        flip = rng.random(n_bytes * 8) < rng.uniform(0.05, 0.4)
        codes[j] = q[j % n_q] ^ np.packbits(flip, bitorder="little")
    for j in range(3, n, 11):  # a query's code with a random first half: far at the first checks, near at the end
        codes[j] = q[j % n_q]
        codes[j, : n_bytes // 2] = rng.integers(0, 256, n_bytes // 2, dtype=np.uint8)
    codes[n // 2 :: 13] = codes[n // 2]  # exact ties: the lower index first
    return codes


def _reference_topk(q, codes, k):
    ref = naive_hamming(q, codes)
    order = np.lexsort((np.broadcast_to(np.arange(len(codes)), ref.shape), ref), axis=1)[:, :k]
    return np.take_along_axis(ref, order, 1), order


NIBBLE_OK = build_isa() in ("avx2", "avx512", "avx512-amx")


@pytest.mark.parametrize("kernel", ["generic", pytest.param("nibble", marks=pytest.mark.skipif(
    not NIBBLE_OK, reason="the nibble kernel needs an x86 AVX2 build"))])
@pytest.mark.parametrize("n_q, k, n_bytes", [(8, 1, 1152), (9, 5, 1152), (13, 3, 1160), (16, 40, 1152),
                                             (64, 1, 1152), (20, 2, 40), (8, 7, 24)])
def test_batched_topk_equals_the_reference(kernel, n_q, k, n_bytes):
    """Tiles of 8 (+ 4 + single), tail words (1160 bytes: 145 words; 40: 5), codes shorter than a vector (24)."""
    rng = np.random.default_rng(n_q * 1000 + n_bytes)
    q = rng.integers(0, 256, (n_q, n_bytes), dtype=np.uint8)
    codes = _near_far(q, 1500, rng)
    want_d, want_i = _reference_topk(q, codes, k)
    d, i = hamming.topk(q, codes, k, block=64, kernel=kernel)
    np.testing.assert_array_equal(i, want_i)
    np.testing.assert_array_equal(d, want_d)
    assert d.dtype == np.int32 and i.dtype == np.int64


@pytest.mark.skipif(not NIBBLE_OK, reason="the nibble kernel needs an x86 AVX2 build")
def test_nibble_kernel_threads_duplicates_and_k_over_n():
    rng = np.random.default_rng(5)
    q = rng.integers(0, 256, (24, 1152), dtype=np.uint8)
    codes = _near_far(q, 3000, rng)
    codes[100] = q[3]  # distance 0: every later check of query 3 sits at a threshold of 0
    q[10] = q[11]  # two equal queries in one tile
    with hamming.numba_threads(2):  # several runs of places (one per thread), merged in index order
        d, i = hamming.topk(q, codes, 9, kernel="nibble")
    want_d, want_i = _reference_topk(q, codes, 9)
    np.testing.assert_array_equal(i, want_i)
    np.testing.assert_array_equal(d, want_d)
    assert d[3, 0] == 0 and i[3, 0] == 100
    d, i = hamming.topk(q[:8], codes[:5], 9, kernel="nibble")  # k > n: k' = n
    assert d.shape == (8, 5) and sorted(i[0].tolist()) == list(range(5))


def test_topk_kernel_choice_and_bad_kernel():
    assert hamming.topk_kernel(1, 144) == "generic"  # one query: memory-bound, the generic scan
    jit = not numba_config.DISABLE_JIT  # the pure-Python twin is for coverage, never the default
    assert hamming.topk_kernel(64, 144) == ("nibble" if build_isa() == "avx2" and jit else "generic")
    assert hamming.topk_kernel(64, 3) == "generic"
    with pytest.raises(HbvprError, match="unknown kernel"):
        hamming.topk(np.zeros((1, 8), np.uint8), np.zeros((2, 8), np.uint8), 1, kernel="fast")


def test_other_builds_use_the_generic_kernel(monkeypatch):
    """On aarch64 (and generic x86) builds the default is the generic scan; asking for nibble is a clear error."""
    monkeypatch.setattr(hamming, "build_isa", lambda: "neon")
    assert hamming.topk_kernel(64, 144) == "generic"
    codes = np.random.default_rng(0).integers(0, 256, (50, 64), dtype=np.uint8)
    d, i = hamming.topk(codes[:9], codes, 2)
    assert i[:, 0].tolist() == list(range(9)) and (d[:, 0] == 0).all()
    if not numba_config.DISABLE_JIT:
        with pytest.raises(HbvprError, match="needs an AVX2 build, this one is neon"):
            hamming.topk(codes[:9], codes, 2, kernel="nibble")


def test_split_queries_nibbles():
    words = np.array([[0x0123456789ABCDEF, 1, 2, 0xF0, 7]], np.uint64)
    s = hamming_nibble.split_queries(words)
    assert s.shape == (1, 8)  # the fifth word is left to the scalar tail
    assert s[0, 0] == 0x01030507090B0D0F and s[0, 4] == 0x00020406080A0C0E and s[0, 7] == 0x0F
