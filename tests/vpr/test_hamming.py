"""The one Hamming kernel (vpr/hamming.py) against the slow reference: rows, top-k, top-R, padding."""

from __future__ import annotations

import numpy as np
import pytest
from naive import hamming as naive_hamming

from hbvpr.errors import HbvprError
from hbvpr.vpr import hamming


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


def test_topr_small_takes_the_r_nearest_in_index_order():
    codes = _codes(500, 64, 7)
    q = codes[[0, 250]]
    ref = naive_hamming(q, codes)
    idx, dist = hamming.topr_small(q, codes, 40)
    for r in range(2):
        want = np.sort(np.lexsort((np.arange(500), ref[r]))[:40])
        np.testing.assert_array_equal(idx[r], want)
        np.testing.assert_array_equal(dist[r], ref[r][want])
    idx, dist = hamming.topr_small(q, codes[:5], 8)  # R > n: padded
    assert idx[:, 5:].tolist() == [[-1] * 3] * 2 and (dist[:, 5:] == 64 * 8 + 1).all()
    with pytest.raises(HbvprError, match="short codes"):
        hamming.topr_small(q[:, :8].repeat(1100, axis=1), codes[:, :8].repeat(1100, axis=1), 3)


def test_odd_code_sizes_are_padded_with_zero_bytes():
    a = np.array([[0b101, 0xFF, 1]], np.uint8)
    b = np.array([[0b001, 0x0F, 1]], np.uint8)
    pa, pb = hamming.pad_to_words(a), hamming.pad_to_words(b)
    assert pa.shape == (1, 8) and hamming.hamming_rows(pa, pb).tolist() == [[5]]
    assert hamming.similarity_from_distance(np.array([5]), 24)[0] == np.float32(14) / np.float32(24)
