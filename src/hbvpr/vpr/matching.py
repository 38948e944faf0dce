"""Matching queries to references: cosine, exact Hamming on packed sign bits, blocked top-k, optional faiss.

Similarities are [n_query, n_ref], higher = more similar; the best match is the argmax with ties broken
toward the lowest reference index, top-k lists are ordered by (score descending, index ascending).

- **cosine**: ``S = normalize(Q) @ normalize(R).T`` in float32 (BLAS), ``normalize(x) = x / ||x||_2``.
- **hamming** (``--binary``): descriptors are reduced to sign bits, bit 1 = negative (the ``_bits``
  convention of engine/packing.py; LSB first, so 32 bytes read as little-endian int32 words put channel c
  at word c//32, bit c%32). 9216 bits = 1152 bytes per image instead of 36,864 for float32.
  ``S = f32(D - 2 * hamming) / f32(D)`` in [-1, 1] (= ``x . y / D`` with x, y in {-1, +1}^D, exact in
  float32), the distances from the one Hamming kernel, ``vpr.hamming`` (XOR + popcount on 64-bit words).
- **blocked**: the map is processed in [block_rows x block_cols] tiles; only the best index/score and a
  running top-k per query are kept, so memory is O(block_rows * block_cols + n_query * k), never the
  dense matrix.
- **faiss** (``pip install faiss-cpu``): ``IndexFlatIP``/``IndexHNSWFlat`` on normalized floats or
  ``IndexBinaryFlat``/``IndexBinaryHNSW`` on the bits; faiss orders ties its own way, HNSW is approximate.
"""

from __future__ import annotations

import itertools
import threading
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..errors import ConfigError, HbvprError
from ..util import l2_normalize_rows, usable_cpus

DENSE_LIMIT_ELEMENTS = 1 << 25  # dense matrix kept up to 32 M entries (128 MB float32)
DEFAULT_TOPK = 20
MATCHERS = ("auto", "dense", "blocked", "faiss-flat", "faiss-hnsw")
DEFAULT_MATCHER = "auto"  # match()'s and EvaluateConfig.matcher's default
PARALLEL_MIN_ROWS = 256  # dense matching splits the query rows over threads in bands of at least this


@dataclass
class Matches:
    """Matching output: best match per query, optional top-k and (small maps) the dense matrix.

    ``best_index`` int64 [n_q]; ``best_score`` float64 [n_q]; ``topk_index`` int64 [n_q, k] or None;
    ``topk_score`` float64 [n_q, k] or None; ``similarity`` [n_q, n_ref] or None; ``match_s`` seconds.
    """

    best_index: np.ndarray
    best_score: np.ndarray
    topk_index: np.ndarray | None = None
    topk_score: np.ndarray | None = None
    similarity: np.ndarray | None = None
    match_s: float = 0.0


def l2_normalize(x: np.ndarray) -> np.ndarray:
    """Return float32 [N, D] rows divided by their L2 norm (zero rows stay zero).

    Rows already of unit norm (|sum x^2 - 1| <= 1e-5, e.g. the describers' own output) are returned as is.
    """
    x = np.asarray(x, dtype=np.float32)
    if x.ndim != 2:
        raise HbvprError(f"descriptors must be 2-D [N, D], got shape {x.shape}")
    if np.all(np.abs(np.einsum("ij,ij->i", x, x, dtype=np.float64) - 1.0) <= 1e-5):
        return x
    return l2_normalize_rows(x)


def cosine_similarity(query: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Return float32 [n_q, n_r] cosine similarity ``normalize(query) @ normalize(ref).T``."""
    return l2_normalize(query) @ l2_normalize(ref).T


def pack_signs(desc: np.ndarray) -> np.ndarray:
    """Return uint8 [N, ceil(D/8)] sign bits of float [N, D] (bit 1 = negative, LSB first, pad bits 0)."""
    desc = np.asarray(desc)
    if desc.ndim != 2:
        raise HbvprError(f"descriptors must be 2-D [N, D], got shape {desc.shape}")
    return np.packbits(desc < 0, axis=1, bitorder="little")


def unpack_signs(bits: np.ndarray, n_bits: int) -> np.ndarray:
    """Return float32 [N, n_bits] in {-1, +1} from packed sign bits uint8 [N, ceil(n_bits/8)]."""
    b = np.unpackbits(bits, axis=1, count=n_bits, bitorder="little").astype(np.float32)
    return 1.0 - 2.0 * b


def hamming_distance(query_bits: np.ndarray, ref_bits: np.ndarray, n_bits: int) -> np.ndarray:
    """Return int64 [n_q, n_r] exact Hamming distances between packed sign descriptors (pad bits 0).

    The one Hamming kernel (``vpr.hamming``) on the codes padded with zero bytes to whole 64-bit words.
    """
    from .hamming import hamming_rows, pad_to_words

    return hamming_rows(pad_to_words(query_bits), pad_to_words(ref_bits)).astype(np.int64)


class _Similarity:
    """A block similarity function over prepared query/ref arrays: ``block(qi, ri) -> [len(qi), len(ri)]``."""

    def __init__(self, query, ref, metric: str | Callable, n_bits: int | None = None):
        self.metric = metric
        if callable(metric):
            self.query, self.ref = query, ref
        elif metric == "cosine":
            self.query, self.ref = l2_normalize(query), l2_normalize(ref)
        elif metric == "hamming":
            if n_bits is None:
                raise HbvprError("hamming matching needs the number of bits")
            from .hamming import pad_to_words

            self.query, self.ref, self.n_bits = pad_to_words(query), pad_to_words(ref), int(n_bits)
        else:
            raise HbvprError(f"unknown similarity {metric!r} (cosine, hamming or a describer's similarity)")
        self.n_query, self.n_ref = len(query), len(ref)

    def block(self, qa: int, qb: int, ra: int, rb: int, ref_block=None) -> np.ndarray:
        r = self.ref[ra:rb] if ref_block is None else ref_block
        if callable(self.metric):
            out = np.asarray(self.metric(self.query[qa:qb], r), dtype=np.float64)
            if out.shape != (qb - qa, rb - ra):
                raise HbvprError(f"describer similarity returned shape {out.shape}, expected {(qb - qa, rb - ra)}")
            return out
        if self.metric == "cosine":
            return self.query[qa:qb] @ r.T
        from .hamming import hamming_rows, similarity_from_distance

        return similarity_from_distance(hamming_rows(self.query[qa:qb], r), self.n_bits)

    def ref_block(self, ra: int, rb: int):
        """Return the ref block prepared once per column tile."""
        return self.ref[ra:rb]


def _merge_topk(idx_a, score_a, idx_b, score_b, k: int):
    idx = np.concatenate([idx_a, idx_b], axis=1)
    score = np.concatenate([score_a, score_b], axis=1)
    order = np.lexsort((idx, -score), axis=-1)[:, :k]
    return np.take_along_axis(idx, order, 1), np.take_along_axis(score, order, 1)


def topk_from_similarity(sim: np.ndarray, k: int, base: int = 0):
    """Return (index int64 [n, k'], score float64 [n, k']) of the k largest per row, k' = min(k, n_cols)."""
    n_cols = sim.shape[1]
    kk = min(k, n_cols)
    if kk < n_cols:
        part = np.argpartition(-sim, kk - 1, axis=1)[:, :kk]
    else:
        part = np.broadcast_to(np.arange(n_cols), sim.shape).copy()
    score = np.take_along_axis(sim, part, 1).astype(np.float64)
    idx = part.astype(np.int64) + base
    order = np.lexsort((idx, -score), axis=-1)
    return np.take_along_axis(idx, order, 1), np.take_along_axis(score, order, 1)


class TileMatches:
    """Best match and top-k of an [n_query, n_ref] similarity, gathered tile by tile (``add``, then ``matches``).

    Ties go to the lower reference index: earlier (lower-index) column tiles win (strict ``>``) and the
    top-k merge sorts by (score desc, index asc). Memory O(n_query * k).
    """

    def __init__(self, n_query: int, n_ref: int, k: int):
        self.kk = min(k, n_ref)
        self.best_index = np.zeros(n_query, np.int64)
        self.best_score = np.full(n_query, -np.inf)
        self.topk_index = np.full((n_query, self.kk), n_ref, np.int64)
        self.topk_score = np.full((n_query, self.kk), -np.inf)

    def add(self, tile: np.ndarray, qa: int, ra: int) -> None:
        """Fold the scores of queries qa.. x references ra.. (float [rows, cols]) into the running result."""
        qb = qa + tile.shape[0]
        arg = np.argmax(tile, axis=1)
        val = tile[np.arange(qb - qa), arg].astype(np.float64)
        better = val > self.best_score[qa:qb]
        self.best_score[qa:qb] = np.where(better, val, self.best_score[qa:qb])
        self.best_index[qa:qb] = np.where(better, arg + ra, self.best_index[qa:qb])
        bi, bs = topk_from_similarity(tile, self.kk, ra)
        self.topk_index[qa:qb], self.topk_score[qa:qb] = _merge_topk(
            self.topk_index[qa:qb], self.topk_score[qa:qb], bi, bs, self.kk)

    def matches(self) -> Matches:
        """Return the gathered ``Matches``."""
        return Matches(self.best_index, self.best_score, self.topk_index, self.topk_score)


def match_blocked(sim: _Similarity, *, k: int = DEFAULT_TOPK, block_rows: int = 1024,
                  block_cols: int = 4096) -> Matches:
    """Return best matches and top-k by tiles, memory O(block_rows * block_cols + n_query * k)."""
    n_q, n_r = sim.n_query, sim.n_ref
    result = TileMatches(n_q, n_r, k)
    for ra in range(0, n_r, block_cols):
        rb = min(ra + block_cols, n_r)
        rblock = sim.ref_block(ra, rb)
        for qa in range(0, n_q, block_rows):
            qb = min(qa + block_rows, n_q)
            blk = sim.block(qa, qb, ra, rb, rblock)
            _check_finite(blk)
            result.add(blk, qa, ra)
    return result.matches()


def _check_finite(block: np.ndarray) -> None:
    if not np.all(np.isfinite(block)):
        raise HbvprError("similarity contains NaN or infinite values")


def matches_from_similarity(similarity: np.ndarray) -> Matches:
    """Return best matches of a dense [n_q, n_ref] similarity (argmax, ties to the lowest index)."""
    s = np.asarray(similarity)
    if s.ndim != 2 or s.shape[0] == 0 or s.shape[1] == 0:
        raise HbvprError(f"similarity must be a non-empty 2-D array [n_query, n_ref], got shape {s.shape}")
    if s.dtype.kind not in "fiub":
        raise HbvprError(f"similarity must be numeric, got dtype {s.dtype}")
    _check_finite(s)
    best = np.argmax(s, axis=1).astype(np.int64)
    return Matches(best, s[np.arange(len(s)), best].astype(np.float64), similarity=s)


def _faiss_match(query, ref, *, binary: bool, n_bits: int | None, hnsw: bool, k: int) -> Matches:
    try:
        import faiss
    except ImportError:
        raise HbvprError("the faiss matcher needs faiss: pip install faiss-cpu") from None
    kk = min(k, len(ref))
    if binary:
        d_bits = ref.shape[1] * 8
        index = faiss.IndexBinaryHNSW(d_bits, 32) if hnsw else faiss.IndexBinaryFlat(d_bits)
        index.add(np.ascontiguousarray(ref))
        dist, idx = index.search(np.ascontiguousarray(query), kk)
        score = 1.0 - 2.0 * dist.astype(np.float64) / float(n_bits)
    else:
        q, r = l2_normalize(query), l2_normalize(ref)
        if hnsw:
            index = faiss.IndexHNSWFlat(r.shape[1], 32, faiss.METRIC_INNER_PRODUCT)
        else:
            index = faiss.IndexFlatIP(r.shape[1])
        index.add(r)
        score, idx = index.search(q, kk)
        score = score.astype(np.float64)
    idx = idx.astype(np.int64)
    return Matches(idx[:, 0].copy(), score[:, 0].copy(), idx, score)


def dense_similarity(sim: _Similarity, threads: int | None = None) -> np.ndarray:
    """Return the dense [n_q, n_r] similarity of a cosine/hamming ``_Similarity``, rows split over threads.

    The query rows are cut into ``n_q // PARALLEL_MIN_ROWS`` bands (at least ``PARALLEL_MIN_ROWS`` rows
    each; one band below ``2 * PARALLEL_MIN_ROWS``) that depend on ``n_q`` only, and each band is one
    single-threaded BLAS call ``S[a:b] = Q[a:b] @ R.T`` written in place; ``threads`` Python threads take
    the bands in turn (a thread slowed by other work just takes fewer). So the result is bit-identical
    for every thread count, since the same calls are made; against one GEMM over all rows it agrees to
    float32 rounding only (BLAS may block a call of other height differently; hamming stays exact: its
    dot products are integers below 2**24). No BLAS thread pool is left spinning afterwards (it would
    slow the engine's timed calls) and a band never waits on another (no stall when another process
    holds a core).
    """
    n_q, n_r = sim.n_query, sim.n_ref
    threads = usable_cpus() if threads is None else max(1, int(threads))
    ref_block = sim.ref_block(0, n_r)
    bands = max(1, n_q // PARALLEL_MIN_ROWS)
    if sim.metric == "hamming":  # one numba kernel call, parallel over places (integers: any split is exact)
        from .hamming import numba_threads

        with numba_threads(threads):
            return sim.block(0, n_q, 0, n_r, ref_block)
    if bands == 1 or callable(sim.metric):
        return sim.block(0, n_q, 0, n_r, ref_block)
    from threadpoolctl import threadpool_limits

    workers_n = min(threads, bands)
    bounds = [n_q * i // bands for i in range(bands + 1)]
    out = np.empty((n_q, n_r), np.float32)
    errors: list[BaseException] = []
    claim = itertools.count()  # next(claim) is atomic under the GIL: each thread takes the next band

    def work() -> None:
        try:
            while not errors and (i := next(claim)) < bands:
                out[bounds[i]:bounds[i + 1]] = sim.block(bounds[i], bounds[i + 1], 0, n_r, ref_block)
        except BaseException as exc:  # noqa: BLE001 - re-raised in the caller
            errors.append(exc)

    with threadpool_limits(limits=1, user_api="blas"):
        workers = [threading.Thread(target=work, name=f"hbvpr-match-{i}") for i in range(1, workers_n)]
        for w in workers:
            w.start()
        work()
        for w in workers:
            w.join()
    if errors:
        raise errors[0]
    return out


def match(query, ref, *, metric: str | Callable = "cosine", n_bits: int | None = None,
          matcher: str = DEFAULT_MATCHER, k: int = DEFAULT_TOPK, block_rows: int = 1024, block_cols: int = 4096,
          threads: int | None = None) -> Matches:
    """Match query descriptors [n_q, D] against ref descriptors [n_r, D]; return :class:`Matches`.

    ``metric``: "cosine" (float descriptors), "hamming" (uint8 packed bits from :func:`pack_signs`,
    ``n_bits`` = D) or a callable ``f(query [b, D], ref [c, D]) -> [b, c]`` (e.g. CoHOG's matcher).
    ``matcher``: "auto" (dense up to ``DENSE_LIMIT_ELEMENTS`` entries, else blocked), "dense", "blocked",
    "faiss-flat", "faiss-hnsw". ``threads``: dense matching's row bands (default: the usable CPUs).
    """
    if matcher not in MATCHERS:
        raise HbvprError(f"unknown matcher {matcher!r} (choose from {', '.join(MATCHERS)})")
    if len(query) == 0 or len(ref) == 0:
        raise HbvprError("nothing to match: no query or no reference descriptors")
    t0 = time.perf_counter()
    if matcher.startswith("faiss"):
        if callable(metric):
            raise ConfigError("faiss cannot run a describer's own similarity (use matcher auto)", "matcher")
        out = _faiss_match(query, ref, binary=metric == "hamming", n_bits=n_bits, hnsw=matcher == "faiss-hnsw", k=k)
    else:
        sim = _Similarity(query, ref, metric, n_bits)
        dense = matcher == "dense" or (matcher == "auto" and len(query) * len(ref) <= DENSE_LIMIT_ELEMENTS)
        if dense:
            out = matches_from_similarity(dense_similarity(sim, threads))
        else:
            out = match_blocked(sim, k=k, block_rows=block_rows, block_cols=block_cols)
    out.match_s = time.perf_counter() - t0
    return out
