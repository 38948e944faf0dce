"""Querying a map with a stream of frames: top-k per frame, single-image or causal sequence scores.

Single image (``sequence=1``): ``Map.search_bits`` through a search backend (the map's stored one or
``exact``, or the one named).
Sequence (``sequence=L > 1``): each frame's whole similarity row is pushed into
``vpr.sequence.OnlineSequence`` (causal, the rows of ``sequence_similarity(S, L, mode="causal")``) and the
top-k of its sequence scores is returned (frames in traversal order), ties to the lower id.
"""

from __future__ import annotations

import time

import numpy as np

from . import search
from ..vpr.hamming import similarity_from_distance
from .config import MapQueryConfig
from .describe import iter_described


def query_stream(m, frames, k: int = MapQueryConfig.k, sequence: int = MapQueryConfig.sequence,
                 backend: str | None = None, params=None):
    """Yield (frame_meta, scores float32 [k'], ids int64 [k'], describe_ms, search_ms) per frame, in order.

    ``backend``/``params``: ``Map.search_backend`` / ``SearchParams`` of the single-image search (the
    sequence score needs whole rows: exact only).
    ``search_ms`` excludes the one-off warm-up (kernel compile/load), which runs before the first frame's search.
    """
    MapQueryConfig(k=k, sequence=sequence).check()  # ConfigError naming k or sequence
    online = None
    if sequence > 1 and backend not in (None, "auto", "exact"):
        from ..errors import HbvprError

        raise HbvprError(f"backend {backend!r}: the sequence score needs whole similarity rows, which only the "
                         "exact backend computes")
    if sequence > 1:
        from ..vpr.sequence import OnlineSequence

        online = OnlineSequence(len(m), sequence)
    t0 = time.perf_counter()
    warm = False
    for codes, _desc, rows in iter_described(m.describer, frames):
        describe_ms = (time.perf_counter() - t0) * 1e3 / len(rows)
        if not warm:  # compiling/loading the numba kernels is not the first query's search time
            _warm_up(m, codes[:1], k, sequence)
            warm = True
        for i, row in enumerate(rows):
            t1 = time.perf_counter()
            if sequence <= 1:
                scores, ids = m.search_bits(codes[i : i + 1], k, backend=backend or "auto", params=params)
                scores, ids = scores[0], ids[0]
            else:
                row_s = similarity_from_distance(m.hamming_row(codes[i]), m.n_bits)
                with search.numba_threads(m.threads):
                    seq = online.push(row_s)
                ids = topk_indices(seq, k)
                scores = seq[ids]
            yield row, scores, ids, describe_ms, (time.perf_counter() - t1) * 1e3
        t0 = time.perf_counter()


def _warm_up(m, code_bits: np.ndarray, k: int, sequence: int) -> None:
    """Run the search path once on ``code_bits`` uint8 [1, W] and throw the result away."""
    if len(m) == 0:
        return
    if sequence <= 1:
        m.search_bits(code_bits, k)
        return
    from ..vpr.sequence import OnlineSequence

    row_s = search.similarity_from_distance(m.hamming_row(code_bits[0]), m.n_bits)
    with search.numba_threads(m.threads):
        OnlineSequence(len(m), sequence).push(row_s)


def topk_indices(values: np.ndarray, k: int) -> np.ndarray:
    """Return int64 indices of the k largest values, descending, ties to the lower index."""
    k = min(int(k), len(values))
    if k <= 0:
        return np.zeros(0, np.int64)
    order = np.argsort(-values, kind="stable")[:k] if k * 8 >= len(values) else None
    if order is None:
        part = np.argpartition(-values, k - 1)[:k]
        kth = values[part].min()
        cand = np.flatnonzero(values >= kth)
        order = cand[np.argsort(-values[cand], kind="stable")][:k]
    return order.astype(np.int64)
