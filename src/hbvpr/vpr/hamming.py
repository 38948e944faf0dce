"""The one Hamming kernel: packed sign codes, distances, batched top-k and top-R selection, in numba.

Codes are uint8 [n, code_bytes] (``code_bytes`` a multiple of 8, LSB-first sign bits, pad bits 0) read as
uint64 words [n, code_bytes / 8]; ``hamming = sum_w popcount(q_w XOR c_w)`` (LLVM ctpop). Similarity
``S = f32(D - 2 * hamming) / f32(D)`` in [-1, 1] (D = number of bits): exact in float32 (integers below
2**24), so ranks and scores are those of ``x . y / D`` with x, y in {-1, +1}^D.

Every Hamming distance in hbvpr comes from here: evaluate's binary matching (``vpr.matching``: dense and
blocked), the map backends ``exact``, ``twostage`` and ``faiss-ivf``'s quantizer (``maps.backends``), the
loop closer's rows. (faiss's own indexes, ``--matcher faiss-*`` and the faiss backends' list scans, use
faiss's kernels.)

- :func:`topk`: Q queries at once; places are split into blocks of ``BLOCK_PLACES`` (prange over blocks);
  inside a block the queries go in tiles of 4 against each place, so a place's code is read once per 4
  queries from L1 and the block once per tile from L2: the codes stream from memory once per call, not
  once per query. Each (query, block) keeps its k best (no allocation per place), then the blocks' lists
  are merged. Memory O(Q * n_blocks * k). Order: distance ascending, ties to the lower index.
  Early abandoning (exact): a place's partial distances are compared with the tile's k-th best after
  ``ABANDON_FIRST_WORDS`` words and then every ``ABANDON_STEP_WORDS`` (a query outside a tile: every
  ``ABANDON_WORDS_ONE``); when every query of the tile
  already has a partial distance >= its k-th best, the place cannot enter any list and the rest of its
  code is skipped. The word loops vectorize (LLVM lowers ctpop on AVX2 to nibble-table ``vpshufb``).
- :func:`topk` with 8 or more queries on an AVX2 build (``topk_kernel``: the ``nibble`` kernel): tiles
  of ``NIBBLE_TILE`` = 8 queries against each place by ``hamming_nibble.tile_hamming`` (the queries'
  nibbles split once per call, a place's 256 bits split once per tile, 8 byte accumulators in
  registers: two XORs, two ``vpshufb`` and two byte adds per (query, 256 bits)); the first abandoning
  check of a tile comes after the vector where uniform codes would pass its worst k-th best plus
  1/``NIBBLE_MARGIN`` (vector ``(worst + worst // 16) // 128 + 1``), then every ``NIBBLE_STEP_VECS`` vectors;
  the queries left over (Q mod 8) go as above. Same visiting order and insertion rule, so the same
  result (ids, distances, tie order) as the generic kernel. Batch 1 stays on the generic scan (it is
  memory-bound).
- top-R selection over short codes (twostage's stages) is in :mod:`hbvpr.vpr.hamming_topr` (same
  popcount).
- :func:`hamming_rows`: the dense [Q, n] distances (query tiles as above).
"""

from __future__ import annotations

import contextlib

import numba
import numpy as np
from llvmlite import ir
from numba import config as numba_config
from numba import njit, prange, types
from numba.extending import intrinsic

from ..engine.kernels.isa import build_isa
from ..errors import HbvprError
from .hamming_nibble import MAX_RUN, split_queries, tile_hamming

_NEVER = 2147483647  # a threshold no distance reaches: no early abandoning
BLOCK_PLACES = 256  # 256 x 1,152 bytes = 288 KiB: a block of 9,216-bit codes stays in a 512 KiB L2
QUERY_TILE = 4
TOPK_CHUNKS = 64  # top-k: at most this many runs of places (one per thread), each with its own k best
ABANDON_FIRST_WORDS = 40  # top-k: a place's partial distance is checked against the k-th best after 2,560 bits,
ABANDON_STEP_WORDS = 16  # then every 1,024 bits (multiples of 8 words: two AVX2 vectors, the loops vectorize)
NIBBLE_TILE = 8  # queries per register block of the AVX2 kernel (8 byte accumulators + 6 fit in 16 ymm)
NIBBLE_MARGIN = 16  # nibble kernel: first check after the vector where uniform codes pass the worst k-th best + 1/16
NIBBLE_STEP_VECS = 4  # then every 4 x 256 bits
ABANDON_WORDS_ONE = 48  # a query outside a tile: checked every 3,072 bits (memory-bound: fewer checks are faster)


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


@njit(cache=True, inline="always")
def _dist4(queries, t, codes, i, th0, th1, th2, th3):
    d0 = 0
    d1 = 0
    d2 = 0
    d3 = 0
    n_w = codes.shape[1]
    a = 0
    e = ABANDON_FIRST_WORDS
    while e <= n_w:
        for w in range(a, e):
            c = codes[i, w]
            d0 += _popcount64(queries[t, w] ^ c)
            d1 += _popcount64(queries[t + 1, w] ^ c)
            d2 += _popcount64(queries[t + 2, w] ^ c)
            d3 += _popcount64(queries[t + 3, w] ^ c)
        if d0 >= th0 and d1 >= th1 and d2 >= th2 and d3 >= th3:
            return d0, d1, d2, d3  # no query of the tile can take this place: its partial distances lose
        a = e
        e += ABANDON_STEP_WORDS
    for w in range(a, n_w):
        c = codes[i, w]
        d0 += _popcount64(queries[t, w] ^ c)
        d1 += _popcount64(queries[t + 1, w] ^ c)
        d2 += _popcount64(queries[t + 2, w] ^ c)
        d3 += _popcount64(queries[t + 3, w] ^ c)
    return d0, d1, d2, d3


@njit(cache=True, inline="always")
def _dist_below(q, codes, i, th):
    d = 0
    n_w = codes.shape[1]
    full = n_w - n_w % ABANDON_WORDS_ONE
    for a in range(0, full, ABANDON_WORDS_ONE):
        for w in range(a, a + ABANDON_WORDS_ONE):
            d += _popcount64(q[w] ^ codes[i, w])
        if d >= th:
            return d
    for w in range(full, n_w):
        d += _popcount64(q[w] ^ codes[i, w])
    return d


@njit(cache=True, inline="always")
def _insert(out_d, out_i, q, ch, d, i):
    """Insert distance d of place i into query q's sorted k best of run ch (no array views: no refcounts)."""
    k = out_d.shape[2]
    if d < out_d[q, ch, k - 1]:
        j = k - 1
        while j > 0 and out_d[q, ch, j - 1] > d:
            out_d[q, ch, j] = out_d[q, ch, j - 1]
            out_i[q, ch, j] = out_i[q, ch, j - 1]
            j -= 1
        out_d[q, ch, j] = d
        out_i[q, ch, j] = i


@njit(cache=True, inline="always")
def _topk_rest(queries, codes, a, e, t, ch, out_d, out_i):
    """Scan places [a, e) for queries t.. (tiles of 4, then one by one) into run ch's k best."""
    n_q = queries.shape[0]
    k = out_d.shape[2]
    while t + QUERY_TILE <= n_q:
        for i in range(a, e):
            d0, d1, d2, d3 = _dist4(queries, t, codes, i, out_d[t, ch, k - 1], out_d[t + 1, ch, k - 1],
                                    out_d[t + 2, ch, k - 1], out_d[t + 3, ch, k - 1])
            if d0 < out_d[t, ch, k - 1]:  # compared here: a call passes arrays (reference counts), rarely taken
                _insert(out_d, out_i, t, ch, d0, i)
            if d1 < out_d[t + 1, ch, k - 1]:
                _insert(out_d, out_i, t + 1, ch, d1, i)
            if d2 < out_d[t + 2, ch, k - 1]:
                _insert(out_d, out_i, t + 2, ch, d2, i)
            if d3 < out_d[t + 3, ch, k - 1]:
                _insert(out_d, out_i, t + 3, ch, d3, i)
        t += QUERY_TILE
    for qi in range(t, n_q):
        q = queries[qi]
        for i in range(a, e):
            d = _dist_below(q, codes, i, out_d[qi, ch, k - 1])
            if d < out_d[qi, ch, k - 1]:
                _insert(out_d, out_i, qi, ch, d, i)


@njit(parallel=True, cache=True)
def _topk_chunks(queries, codes, block, out_d, out_i):
    n = codes.shape[0]
    n_q = queries.shape[0]
    n_chunks = out_d.shape[1]
    k = out_d.shape[2]
    for ch in prange(n_chunks):
        for qi in range(n_q):
            for j in range(k):
                out_d[qi, ch, j] = 2147483647
                out_i[qi, ch, j] = -1
        for a in range(n * ch // n_chunks, n * (ch + 1) // n_chunks, block):
            e = min(n * (ch + 1) // n_chunks, a + block)
            _topk_rest(queries, codes, a, e, 0, ch, out_d, out_i)


@njit(parallel=True, cache=True)
def _rows(queries, codes, out):
    n_q = queries.shape[0]
    n_tiles = n_q // QUERY_TILE
    n = codes.shape[0]
    n_chunks = max(1, min(256, n // 256))
    for ch in prange(n_chunks):
        a = n * ch // n_chunks
        e = n * (ch + 1) // n_chunks
        for tt in range(n_tiles):
            t = tt * QUERY_TILE
            for i in range(a, e):
                d0, d1, d2, d3 = _dist4(queries, t, codes, i, _NEVER, _NEVER, _NEVER, _NEVER)
                out[t, i] = d0
                out[t + 1, i] = d1
                out[t + 2, i] = d2
                out[t + 3, i] = d3
        for qi in range(n_tiles * QUERY_TILE, n_q):
            q = queries[qi]
            for i in range(a, e):
                out[qi, i] = _dist(q, codes, i)


@njit(cache=True, inline="always")
def _tile_loses(sums, out_d, t, ch, k):
    """True when every query of the tile has a partial distance >= its k-th best (the place cannot enter)."""
    for j in range(NIBBLE_TILE):
        if sums[j] < out_d[t + j, ch, k - 1]:
            return False
    return True


@njit(cache=True, inline="always")
def _first_check(out_d, t, ch, k, n_vec):
    """Return the vector after which a tile's partial distances are first checked (see ``NIBBLE_MARGIN``)."""
    worst = 0
    for j in range(NIBBLE_TILE):
        worst = max(worst, out_d[t + j, ch, k - 1])
    if worst == _NEVER:
        return n_vec  # a list is not full yet: nothing can be abandoned
    return min(n_vec, max(1, (worst + worst // NIBBLE_MARGIN) // 128 + 1))


@njit(parallel=True, cache=True)
def _topk_chunks_nibble(queries, qsplit, codes, block, out_d, out_i):
    """``_topk_chunks`` with tiles of 8 queries by ``tile_hamming`` (AVX2 nibble lookups)."""
    n = codes.shape[0]
    n_q = queries.shape[0]
    n_chunks = out_d.shape[1]
    k = out_d.shape[2]
    n_w = codes.shape[1]
    n_vec = n_w // 4  # words from 4 n_vec on are not in qsplit: scalar popcounts
    for ch in prange(n_chunks):
        for qi in range(n_q):
            for j in range(k):
                out_d[qi, ch, j] = 2147483647
                out_i[qi, ch, j] = -1
        sums = np.zeros(NIBBLE_TILE, np.int64)
        for a in range(n * ch // n_chunks, n * (ch + 1) // n_chunks, block):
            e = min(n * (ch + 1) // n_chunks, a + block)
            t = 0
            while t + NIBBLE_TILE <= n_q:
                first = _first_check(out_d, t, ch, k, n_vec)  # thresholds only fall: a stale one checks later
                for i in range(a, e):
                    for j in range(NIBBLE_TILE):
                        sums[j] = 0
                    lost = False
                    v = 0
                    check = first
                    while v < n_vec:
                        end = min(n_vec, check, v + MAX_RUN)
                        tile_hamming(qsplit, t, codes, i, v, end, sums, NIBBLE_TILE)
                        v = end
                        if v == check:
                            check += NIBBLE_STEP_VECS
                            if v < n_vec and _tile_loses(sums, out_d, t, ch, k):
                                lost = True  # its partial distances lose: skip the rest of its code
                                break
                    if not lost:
                        for w in range(4 * n_vec, n_w):
                            c = codes[i, w]
                            for j in range(NIBBLE_TILE):
                                sums[j] += _popcount64(queries[t + j, w] ^ c)
                    for j in range(NIBBLE_TILE):
                        if sums[j] < out_d[t + j, ch, k - 1]:
                            _insert(out_d, out_i, t + j, ch, sums[j], i)
                t += NIBBLE_TILE
            _topk_rest(queries, codes, a, e, t, ch, out_d, out_i)


def topk_kernel(n_queries: int, n_words: int) -> str:
    """Return the kernel ``topk`` picks by default: "nibble" (AVX2 builds, >= 8 queries, >= 4 words) or "generic"."""
    if n_queries >= NIBBLE_TILE and n_words >= 4 and not numba_config.DISABLE_JIT and build_isa() == "avx2":
        return "nibble"
    return "generic"


def as_words(codes_bits: np.ndarray) -> np.ndarray:
    """Return uint64 words [n, code_bytes / 8] viewing packed codes uint8 [n, code_bytes] (no copy if possible)."""
    arr = np.ascontiguousarray(np.asarray(codes_bits, dtype=np.uint8))
    if arr.ndim == 1:
        arr = arr[None, :]
    return arr.view(np.uint64)


def pad_to_words(codes_bits: np.ndarray) -> np.ndarray:
    """Return uint8 [n, ceil(W / 8) * 8]: packed codes with zero bytes appended (no copy when W % 8 == 0)."""
    arr = np.asarray(codes_bits, np.uint8)
    if arr.ndim == 1:
        arr = arr[None, :]
    extra = -arr.shape[1] % 8
    return np.pad(arr, ((0, 0), (0, extra))) if extra else arr


@contextlib.contextmanager
def numba_threads(threads: int | None):
    """Run numba parallel regions inside on ``threads`` threads (None: leave as is)."""
    if threads is None:
        yield
        return
    previous = numba.get_num_threads()
    numba.set_num_threads(max(1, min(int(threads), numba.config.NUMBA_NUM_THREADS)))
    try:
        yield
    finally:
        numba.set_num_threads(previous)


def similarity_from_distance(dist: np.ndarray, n_bits: int) -> np.ndarray:
    """Return float32 ``S = f32(D - 2 * dist) / f32(D)`` for int Hamming distances ``dist``."""
    return (np.float32(n_bits) - np.float32(2.0) * dist.astype(np.float32)) / np.float32(n_bits)


def hamming_rows(query_bits: np.ndarray, codes_bits: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """Return int32 [Q, n]: Hamming distances of packed queries uint8 [Q, W] to codes uint8 [n, W]."""
    queries, codes = as_words(query_bits), as_words(codes_bits)
    out = np.empty((len(queries), len(codes)), np.int32) if out is None else out
    if len(queries) and len(codes):
        _rows(queries, codes, out)
    return out


def hamming_row(query_bits: np.ndarray, codes_bits: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """Return int32 [n]: Hamming distances of one packed query uint8 [W] to codes uint8 [n, W]."""
    codes = as_words(codes_bits)
    out = np.empty(len(codes), np.int32) if out is None else out
    if len(codes):
        _rows(as_words(query_bits)[:1], codes, out[None, :])
    return out


def topk(query_bits: np.ndarray, codes_bits: np.ndarray, k: int, block: int = BLOCK_PLACES,
         kernel: str | None = None):
    """Return (dist int32 [Q, k'], index int64 [Q, k']) of the k nearest codes, k' = min(k, n).

    ``query_bits`` uint8 [Q, W], ``codes_bits`` uint8 [n, W]; ordered by distance ascending, ties by
    index ascending (blocked, see the module docstring). ``kernel``: "generic", "nibble" (AVX2 builds
    only) or None (``topk_kernel``); every kernel gives the same result.
    """
    queries, codes = as_words(query_bits), as_words(codes_bits)
    n = len(codes)
    k_eff = min(int(k), n)
    if k_eff <= 0 or len(queries) == 0:
        return np.zeros((len(queries), 0), np.int32), np.zeros((len(queries), 0), np.int64)
    n_chunks = max(1, min(TOPK_CHUNKS, numba.get_num_threads(), n // max(int(block), 4 * k_eff)))
    out_d = np.empty((len(queries), n_chunks, k_eff), np.int32)
    out_i = np.empty((len(queries), n_chunks, k_eff), np.int64)
    kernel = topk_kernel(len(queries), codes.shape[1]) if kernel is None else kernel
    if kernel == "nibble":
        if build_isa() not in ("avx2", "avx512", "avx512-amx") and not numba_config.DISABLE_JIT:
            raise HbvprError(f"hamming.topk: the nibble kernel needs an AVX2 build, this one is {build_isa()}")
        _topk_chunks_nibble(queries, split_queries(queries), codes, int(block), out_d, out_i)
    elif kernel == "generic":
        _topk_chunks(queries, codes, int(block), out_d, out_i)
    else:
        raise HbvprError(f"hamming.topk: unknown kernel {kernel!r} (generic, nibble)")
    out_d = out_d.reshape(len(queries), -1)
    out_i = out_i.reshape(len(queries), -1)
    order = np.argsort(out_d, axis=1, kind="stable")[:, :k_eff]  # chunks in index order: stable = ties by index
    return np.take_along_axis(out_d, order, 1), np.take_along_axis(out_i, order, 1)
