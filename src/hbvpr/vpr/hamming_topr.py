"""Top-R selection over short codes (twostage's stages), with the popcount of :mod:`hbvpr.vpr.hamming`.

- :func:`topr_columns`: the R nearest of n short codes stored column-major (uint64 words [w, >= n]: word
  t of every place contiguous, so the distance loop over places vectorizes: AVX2 ctpop by nibble
  tables). Places go in blocks of ``SCAN_BLOCK``: their distances into a block buffer, then those below
  the R-th smallest kept at the last cut (or all while fewer than R are kept) enter a buffer (branch-free:
  every place is written, the count grows when it is below); a buffer that could not take another block
  is cut back to its R best by a histogram of its distances (those below the R-th smallest t, then those
  at t in index order: ties to the lower index). O(n) per query, no n-long row.
- :func:`hamming_at`: distances of one query to the codes at listed rows (row-major), no gathered copy.
- :func:`smallest_r`: the R smallest of a candidate list by (distance, position), by the same histogram.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from ..errors import HbvprError
from .hamming import _popcount64

SCAN_BLOCK = 2048  # places per block of distances (16 KiB of int64: stays in L1)
MAX_SHORT_BITS = 65534  # distances index a histogram of this many + 2 bins


@njit(cache=True)
def _compact(buf_i, buf_d, m, r, max_d, hist):
    """Keep the r smallest of buf[:m] by (distance, position), in position order; return (count, threshold)."""
    for t in range(max_d + 2):
        hist[t] = 0
    for j in range(m):
        hist[buf_d[j]] += 1
    below = 0
    t = 0
    while t <= max_d and below + hist[t] < r:
        below += hist[t]
        t += 1
    ties = r - below
    out = 0
    for j in range(m):
        d = buf_d[j]
        if d < t or (d == t and ties > 0):
            if d == t:
                ties -= 1
            buf_i[out] = buf_i[j]
            buf_d[out] = d
            out += 1
    return out, (t if out >= r else max_d + 1)


@njit(cache=True, inline="always")
def _block_dists(q, cols, a, e, d):
    """d[j - a] = hamming(q, column-major code j) for j in [a, e): groups of 4 words, then single words."""
    n_w = cols.shape[0]
    g = 0
    if n_w >= 4:
        q0, q1, q2, q3 = q[0], q[1], q[2], q[3]
        c0, c1, c2, c3 = cols[0], cols[1], cols[2], cols[3]
        for j in range(a, e):
            d[j - a] = (_popcount64(q0 ^ c0[j]) + _popcount64(q1 ^ c1[j]) + _popcount64(q2 ^ c2[j])
                        + _popcount64(q3 ^ c3[j]))
        g = 4
    else:
        for j in range(a, e):
            d[j - a] = 0
    while g + 4 <= n_w:
        q0, q1, q2, q3 = q[g], q[g + 1], q[g + 2], q[g + 3]
        c0, c1, c2, c3 = cols[g], cols[g + 1], cols[g + 2], cols[g + 3]
        for j in range(a, e):
            d[j - a] += (_popcount64(q0 ^ c0[j]) + _popcount64(q1 ^ c1[j]) + _popcount64(q2 ^ c2[j])
                         + _popcount64(q3 ^ c3[j]))
        g += 4
    while g < n_w:
        qw = q[g]
        cw = cols[g]
        for j in range(a, e):
            d[j - a] += _popcount64(qw ^ cw[j])
        g += 1


@njit(parallel=True, cache=True)
def _topr_cols(queries, cols, n, r, max_d, bufs_i, bufs_d, out_i, out_d):
    cap = bufs_i.shape[1]  # 4 r + SCAN_BLOCK: a block always fits after a compaction
    for qi in prange(queries.shape[0]):
        q = queries[qi]
        buf_i = bufs_i[qi]
        buf_d = bufs_d[qi]
        hist = np.zeros(max_d + 2, np.int64)
        d = np.empty(SCAN_BLOCK, np.int64)
        m = 0
        thr = max_d + 1  # the r-th smallest distance kept at the last compaction
        for a in range(0, n, SCAN_BLOCK):
            e = min(n, a + SCAN_BLOCK)
            _block_dists(q, cols, a, e, d)
            if m + SCAN_BLOCK > cap:
                m, thr = _compact(buf_i, buf_d, m, r, max_d, hist)
            t = thr if m >= r else max_d + 1
            for j in range(e - a):  # branch-free append: written always, kept when below t
                x = d[j]
                buf_i[m] = a + j
                buf_d[m] = x
                m += x < t
        m, thr = _compact(buf_i, buf_d, m, r, max_d, hist)
        for j in range(r):
            if j < m:
                out_i[qi, j] = buf_i[j]
                out_d[qi, j] = buf_d[j]
            else:
                out_i[qi, j] = -1
                out_d[qi, j] = max_d + 1


def columns(codes_bits: np.ndarray) -> np.ndarray:
    """Return uint64 [W / 8, n]: packed codes uint8 [n, W] (W a multiple of 8) column-major (a copy)."""
    arr = np.ascontiguousarray(np.asarray(codes_bits, np.uint8))
    return np.ascontiguousarray(arr.view(np.uint64).T)


def topr_columns(query_words: np.ndarray, cols: np.ndarray, n: int, r: int) -> tuple[np.ndarray, np.ndarray]:
    """Return (index int64 [Q, R], dist int32 [Q, R]): the R nearest of the first n column-major codes.

    ``query_words`` uint64 [Q, w], ``cols`` uint64 [w, >= n] (:func:`columns`). The set is that of
    ``hamming.topk`` (distance, then lower index); within it places are in index order. Missing places
    (R > n) are index -1, distance ``64 w + 1``.
    """
    queries = np.ascontiguousarray(query_words, np.uint64)
    n_w = cols.shape[0]
    if queries.ndim != 2 or queries.shape[1] != n_w or n > cols.shape[1]:
        raise HbvprError(f"topr_columns: queries uint64 [Q, {n_w}] and n <= {cols.shape[1]} expected")
    if n_w * 64 > MAX_SHORT_BITS:
        raise HbvprError(f"topr_columns is for short codes (at most {MAX_SHORT_BITS} bits), got {n_w * 64}")
    r = int(r)
    out_i = np.empty((len(queries), r), np.int64)
    out_d = np.empty((len(queries), r), np.int32)
    if len(queries) and r > 0:
        bufs_i = np.empty((len(queries), 4 * r + SCAN_BLOCK), np.int64)
        bufs_d = np.empty((len(queries), 4 * r + SCAN_BLOCK), np.int32)
        _topr_cols(queries, cols, int(n), r, n_w * 64, bufs_i, bufs_d, out_i, out_d)
    return out_i, out_d


@njit(cache=True)
def _at(q, codes, pos, out):
    for j in range(pos.shape[0]):
        i = pos[j]
        d = 0
        for w in range(codes.shape[1]):
            d += _popcount64(q[w] ^ codes[i, w])
        out[j] = d


def hamming_at(query_bits: np.ndarray, codes_bits: np.ndarray, pos: np.ndarray) -> np.ndarray:
    """Return int64 [len(pos)]: ``hamming(query, codes[pos[j]])``; query uint8 [W], codes uint8 [n, W], W % 8 == 0."""
    codes = np.ascontiguousarray(codes_bits, np.uint8).view(np.uint64)
    q = np.ascontiguousarray(query_bits, np.uint8).reshape(-1).view(np.uint64)
    pos = np.ascontiguousarray(pos, np.int64)
    out = np.empty(len(pos), np.int64)
    if len(pos):
        if pos.min() < 0 or pos.max() >= len(codes):
            raise HbvprError(f"hamming_at: positions must be in [0, {len(codes)})")
        _at(q, codes, pos, out)
    return out


@njit(cache=True)
def _smallest(pos, dist, r, max_d):
    buf_i = pos.copy()
    buf_d = dist.copy()
    hist = np.zeros(max_d + 2, np.int64)
    m, _ = _compact(buf_i, buf_d, len(pos), r, max_d, hist)
    return buf_i[:m]


def smallest_r(pos: np.ndarray, dist: np.ndarray, r: int, max_d: int) -> np.ndarray:
    """Return int64 [min(r, m)]: the entries of ``pos`` int64 [m] (ascending) with the r smallest (dist, pos).

    ``dist`` int64 [m] in [0, max_d]; the result keeps ``pos``'s order.
    """
    pos = np.ascontiguousarray(pos, np.int64)
    dist = np.ascontiguousarray(dist, np.int64)
    if len(pos) == 0:
        return pos
    return _smallest(pos, dist, int(r), int(max_d))
