"""faiss binary indexes over a map's codes (``pip install 'hbvpr[faiss]'``), persisted with the map.

- ``faiss-flat``: ``IndexBinaryFlat`` (exact, faiss's own popcount kernels; ties ordered by faiss);
- ``faiss-hnsw``: ``IndexBinaryHNSW`` (approximate; ``M`` links per node, ``ef_construction``,
  ``ef_search`` = candidate list size per query: larger = slower, higher recall).

The index covers places ``0 .. n-1``; places added later are inserted on the next search or save
(``sync``). Saved as ``faiss.serialize_index_binary`` bytes in the map file (crc32-checked), so a
reopened map searches without rebuilding. Distances are Hamming distances (int32).
"""

from __future__ import annotations

import numpy as np

from ..errors import HbvprError

DEFAULT_PARAMS = {"faiss-hnsw": {"M": 32, "ef_construction": 64, "ef_search": 128}, "faiss-flat": {}}
ADD_BLOCK = 65536


def _faiss():
    try:
        import faiss
    except ImportError:
        raise HbvprError("faiss is not installed: pip install 'hbvpr[faiss]' (faiss-cpu)") from None
    return faiss


class FaissIndex:
    """A faiss binary index over a map's first ``n`` places (see the module docstring)."""

    def __init__(self, kind: str, params: dict, index, n: int):
        self.kind, self.params, self.index, self.n = kind, dict(params), index, int(n)

    @classmethod
    def build(cls, kind: str, m, **params) -> "FaissIndex":
        """Return an index of ``kind`` over all places of map ``m``."""
        if kind not in DEFAULT_PARAMS:
            raise HbvprError(f"unknown faiss index {kind!r} (faiss-hnsw, faiss-flat)")
        faiss = _faiss()
        full = {**DEFAULT_PARAMS[kind], **params}
        d = m.code_bytes * 8
        if kind == "faiss-hnsw":
            index = faiss.IndexBinaryHNSW(d, int(full["M"]))
            index.hnsw.efConstruction = int(full["ef_construction"])
            index.hnsw.efSearch = int(full["ef_search"])
        else:
            index = faiss.IndexBinaryFlat(d)
        out = cls(kind, full, index, 0)
        with _omp_threads(m.threads):
            out.sync(m)
        return out

    def sync(self, m) -> None:
        """Insert the map's places ``self.n .. len(m) - 1`` (codes in id order)."""
        if self.n > len(m):
            raise HbvprError(f"the {self.kind} index covers {self.n} places, more than the map's {len(m)}")
        for first, block in m.code_blocks():
            a = max(self.n - first, 0)
            for s in range(a, len(block), ADD_BLOCK):
                part = np.ascontiguousarray(block[s : s + ADD_BLOCK])
                self.index.add(part)
                self.n += len(part)

    def search(self, query_bits: np.ndarray, k: int, stop: int, threads: int):
        """Return (dist int32 [n_q, k'], ids int64 [n_q, k']) among places < stop (k' <= k)."""
        extra = max(0, self.n - int(stop))
        kk = min(self.n, int(k) + extra)
        if kk <= 0:
            return np.zeros((len(query_bits), 0), np.int32), np.zeros((len(query_bits), 0), np.int64)
        with _omp_threads(threads):
            dist, ids = self.index.search(np.ascontiguousarray(query_bits, np.uint8), kk)
        if extra == 0:
            return dist[:, :k].astype(np.int32), ids[:, :k].astype(np.int64)
        out_d = np.zeros((len(ids), k), np.int32)
        out_i = np.full((len(ids), k), -1, np.int64)
        for q in range(len(ids)):
            keep = (ids[q] >= 0) & (ids[q] < stop)
            got = min(k, int(keep.sum()))
            out_d[q, :got], out_i[q, :got] = dist[q][keep][:got], ids[q][keep][:got]
        return out_d, out_i

    def serialize(self) -> np.ndarray:
        """Return the index as uint8 bytes (``faiss.serialize_index_binary``)."""
        return np.asarray(_faiss().serialize_index_binary(self.index), np.uint8)

    @classmethod
    def deserialize(cls, kind: str, params: dict, n: int, data: bytes) -> "FaissIndex":
        """Return the index saved by ``serialize``; HbvprError if faiss cannot read it."""
        faiss = _faiss()
        try:
            index = faiss.deserialize_index_binary(np.frombuffer(data, np.uint8))
        except RuntimeError as exc:
            raise HbvprError(f"the map's {kind} index cannot be read: {exc}") from None
        if index.ntotal != n:
            raise HbvprError(f"the map's {kind} index holds {index.ntotal} places, expected {n}")
        if kind == "faiss-hnsw":
            index.hnsw.efSearch = int(params.get("ef_search", DEFAULT_PARAMS[kind]["ef_search"]))
        return cls(kind, params, index, n)


class _omp_threads:
    """Context: faiss's OpenMP thread count set to ``threads``, restored after."""

    def __init__(self, threads: int | None):
        self.threads = threads

    def __enter__(self):
        faiss = _faiss()
        self.previous = faiss.omp_get_max_threads()
        if self.threads:
            faiss.omp_set_num_threads(int(self.threads))
        return self

    def __exit__(self, *exc):
        _faiss().omp_set_num_threads(self.previous)
        return False
