"""Exact Hamming search over packed codes in numba: one query row, blocked top-k, causal sequence scores.

Codes are uint8 [n, code_bytes] (``code_bytes`` a multiple of 8, LSB-first sign bits, pad bits 0) read as
uint64 words [n, code_bytes / 8]; ``hamming = sum popcount(q_w XOR c_w)`` (LLVM ctpop, POPCNT/VPOPCNTQ).
Similarity ``S = f32(D - 2 * hamming) / f32(D)`` in [-1, 1] (D = number of bits), the same float32 value
as ``vpr.matching``'s binary similarity, so ranks and scores equal ``hbvpr evaluate --binary``.

- :func:`topk`: places are split into blocks of ``BLOCK_PLACES``; each block keeps its own k best per
  query (prange over blocks, no allocation per place), then the blocks' lists are merged; memory
  O(n_query * n_blocks * k), never [n_query, n]. Ties go to the lower place index.
- :func:`similarity_row`: S of one query against places [0, n) (prange over places), for the sequence
  step, which needs whole rows.
- :func:`causal_sequence_scores`: ``seq[r] = mean_{i < m, i <= r} S_{t-i}[r-i]`` over the last ``m``
  rows (m = min(L, frames seen)); equals ``vpr.sequence.sequence_similarity(S, L, mode="causal")`` row t.
"""

from __future__ import annotations

import contextlib

import numpy as np
from llvmlite import ir
from numba import config as numba_config
from numba import njit, prange, types
from numba.extending import intrinsic

BLOCK_PLACES = 1024
_FAR = np.int32(2**31 - 1)


@intrinsic
def _popcount64(typingctx, x):
    """Return popcount of a 64-bit integer as int64 (LLVM ctpop)."""
    if not isinstance(x, types.Integer):
        return None
    sig = types.int64(x)

    def codegen(context, builder, signature, args):
        v = args[0]
        if x.bitwidth < 64:
            v = builder.zext(v, ir.IntType(64))
        return builder.ctpop(v)

    return sig, codegen


if numba_config.DISABLE_JIT:  # pure-Python fallback

    def _popcount64(x):  # noqa: F811
        """Return popcount of x as int."""
        return bin(int(x) & 0xFFFFFFFFFFFFFFFF).count("1")


@njit(cache=True, inline="always")
def _dist(q, codes, i):
    d = 0
    for w in range(codes.shape[1]):
        d += _popcount64(q[w] ^ codes[i, w])
    return d


@njit(parallel=True, cache=True)
def _hamming_row(q, codes, out):
    for i in prange(codes.shape[0]):
        out[i] = _dist(q, codes, i)


@njit(parallel=True, cache=True)
def _topk_blocks(queries, codes, block, out_d, out_i):
    n = codes.shape[0]
    k = out_d.shape[2]
    for b in prange(out_d.shape[1]):
        a = b * block
        e = min(n, a + block)
        for qi in range(queries.shape[0]):
            q = queries[qi]
            dd = out_d[qi, b]
            ii = out_i[qi, b]
            for j in range(k):
                dd[j] = 2147483647
                ii[j] = -1
            for i in range(a, e):
                d = _dist(q, codes, i)
                if d < dd[k - 1]:
                    j = k - 1
                    while j > 0 and dd[j - 1] > d:
                        dd[j] = dd[j - 1]
                        ii[j] = ii[j - 1]
                        j -= 1
                    dd[j] = d
                    ii[j] = i


@njit(parallel=True, cache=True)
def _sequence_scores(ring, newest, m, n, out):
    length = ring.shape[0]
    n_chunks = max(1, min(64, n // 2048))
    for ch in prange(n_chunks):
        a = n * ch // n_chunks
        e = n * (ch + 1) // n_chunks
        acc = np.zeros(e - a, np.float64)
        for j in range(m):  # oldest frame first, as vpr.sequence sums j = 0 .. L-1
            i = m - 1 - j
            src = ring[(newest - i) % length]
            for r in range(max(a, i), e):  # contiguous: place r of this frame's row is r - i
                acc[r - a] += src[r - i]
        for r in range(a, e):
            out[r] = np.float32(acc[r - a] / min(m, r + 1))


def as_words(codes_bits: np.ndarray) -> np.ndarray:
    """Return uint64 words [n, code_bytes / 8] viewing packed codes uint8 [n, code_bytes] (no copy if possible)."""
    arr = np.ascontiguousarray(np.asarray(codes_bits, dtype=np.uint8))
    if arr.ndim == 1:
        arr = arr[None, :]
    return arr.view(np.uint64)


@contextlib.contextmanager
def numba_threads(threads: int | None):
    """Run numba parallel regions inside on ``threads`` threads (None: leave as is)."""
    if threads is None:
        yield
        return
    import numba

    previous = numba.get_num_threads()
    numba.set_num_threads(max(1, min(int(threads), numba.config.NUMBA_NUM_THREADS)))
    try:
        yield
    finally:
        numba.set_num_threads(previous)


def hamming_row(query_bits: np.ndarray, codes_bits: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """Return int32 [n]: Hamming distances of one packed query uint8 [code_bytes] to codes uint8 [n, code_bytes]."""
    codes = as_words(codes_bits)
    q = as_words(query_bits)[0]
    out = np.empty(len(codes), np.int32) if out is None else out
    _hamming_row(q, codes, out)
    return out


def similarity_from_distance(dist: np.ndarray, n_bits: int) -> np.ndarray:
    """Return float32 ``S = f32(D - 2 * dist) / f32(D)`` for int Hamming distances ``dist``."""
    return (np.float32(n_bits) - np.float32(2.0) * dist.astype(np.float32)) / np.float32(n_bits)


def topk(query_bits: np.ndarray, codes_bits: np.ndarray, k: int, block: int = BLOCK_PLACES):
    """Return (dist int32 [n_q, k'], index int64 [n_q, k']) of the k nearest codes, k' = min(k, n).

    ``query_bits`` uint8 [n_q, code_bytes], ``codes_bits`` uint8 [n, code_bytes]; ordered by distance
    ascending, ties by index ascending (blocked, see the module docstring).
    """
    queries = as_words(query_bits)
    codes = as_words(codes_bits)
    n = len(codes)
    k_eff = min(int(k), n)
    if k_eff <= 0 or len(queries) == 0:
        return np.zeros((len(queries), 0), np.int32), np.zeros((len(queries), 0), np.int64)
    n_blocks = -(-n // block)
    out_d = np.empty((len(queries), n_blocks, k_eff), np.int32)
    out_i = np.empty((len(queries), n_blocks, k_eff), np.int64)
    _topk_blocks(queries, codes, block, out_d, out_i)
    out_d = out_d.reshape(len(queries), -1)
    out_i = out_i.reshape(len(queries), -1)
    order = np.argsort(out_d, axis=1, kind="stable")[:, :k_eff]  # blocks in index order: stable = ties by index
    return np.take_along_axis(out_d, order, 1), np.take_along_axis(out_i, order, 1)


def causal_sequence_scores(ring: np.ndarray, newest: int, m: int, n: int, out: np.ndarray | None = None):
    """Return float32 [n]: causal sequence scores of places [0, n) from the last ``m`` similarity rows.

    ``ring`` float64 [L, capacity]: row ``(newest - i) % L`` holds the (contrast-normalised) similarity row
    of the frame i steps back (i < m).
    ``out[r] = f32((sum_{i=0}^{min(m, r+1)-1} ring[newest - i][r - i]) / min(m, r+1))``, summed in float64
    from the oldest frame to the newest: the arithmetic of ``vpr.sequence`` (causal, velocity 1, no
    contrast), so the scores are bit-identical to ``sequence_similarity(S, L, mode="causal")`` row t.
    """
    out = np.empty(n, np.float32) if out is None else out
    _sequence_scores(ring, int(newest), int(m), int(n), out)
    return out
