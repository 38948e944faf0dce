"""faiss binary indexes as map backends (``pip install 'hbvpr[faiss]'``, faiss-cpu).

- ``faiss-flat``: ``IndexBinaryFlat`` (exact: faiss's own popcount scan);
- ``faiss-hnsw``: ``IndexBinaryHNSW`` (approximate graph; ``M`` links per node, ``ef_construction``;
  ``ef`` = candidate list size per query, ``SearchParams.ef`` or the build-time ``ef_search``);
- ``faiss-ivf``: ``IndexBinaryIVF`` (approximate: places go to the nearest of ``nlist`` centroids trained by
  faiss's k-means on ``train_n`` places; a query scans the ``nprobe`` nearest lists, ``SearchParams.nprobe``
  or the build-time default). ``nlist`` default: ``clip(4 * sqrt(n), 16, 4096)`` at build.

faiss numbers places 0, 1, ... in insertion order; the backend maps them to the given ids. Results are
re-ordered by (hamming asc, id asc) so ties do not depend on faiss. The index is kept with the map as
``faiss.serialize_index_binary`` bytes (+ the ids), so a reopened map searches without rebuilding.
faiss's OpenMP threads: the ``threads`` option (None: faiss's default).
"""

from __future__ import annotations

import time

import numpy as np

from ...errors import HbvprError
from .base import LocalBackend, SearchParams, check_codes, check_ids, check_k, npz_arrays, npz_bytes, order_results

ADD_BLOCK = 65536


def _faiss():
    try:
        import faiss
    except ImportError:
        raise HbvprError("faiss is not installed: pip install 'hbvpr[faiss]' (faiss-cpu)") from None
    return faiss


class omp_threads:
    """Context: faiss's OpenMP thread count set to ``threads``, restored after (None: unchanged)."""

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


class _FaissBackend(LocalBackend):
    """Common parts: id mapping, blocked adds, search re-ordering, serialisation."""

    DEFAULTS: dict = {}

    def __init__(self, n_bits: int, threads: int | None = None, **params):
        unknown = set(params) - set(self.DEFAULTS)
        if unknown:
            raise HbvprError(f"map backend {self.kind!r}: unknown options {sorted(unknown)} "
                             f"(known: {', '.join(self.DEFAULTS) or 'none'})")
        self.n_bits, self.threads = int(n_bits), threads
        self.params = {**self.DEFAULTS, **{k: v for k, v in params.items() if v is not None}}
        self.index = None
        self._ids = np.zeros(0, np.int64)
        self.build_s = 0.0

    def _new_index(self, codes_bits: np.ndarray):
        raise NotImplementedError

    def build(self, codes_bits: np.ndarray, ids: np.ndarray) -> None:
        """Replace the contents with codes uint8 [n, n_bits / 8] under ids int64 [n] (trains IVF)."""
        t0 = time.perf_counter()
        codes_bits = check_codes(codes_bits, self.n_bits)
        ids = check_ids(ids, len(codes_bits))
        with omp_threads(self.threads):
            self.index = self._new_index(codes_bits)
        self._ids = np.zeros(0, np.int64)
        self.add(codes_bits, ids)
        self.build_s = time.perf_counter() - t0

    def add(self, codes_bits: np.ndarray, ids: np.ndarray) -> None:
        """Insert codes uint8 [n, n_bits / 8] under ids int64 [n]."""
        codes_bits = check_codes(codes_bits, self.n_bits)
        ids = check_ids(ids, len(codes_bits))
        if self.index is None:
            self.build(codes_bits, ids)
            return
        with omp_threads(self.threads):
            for s in range(0, len(codes_bits), ADD_BLOCK):
                self.index.add(np.ascontiguousarray(codes_bits[s : s + ADD_BLOCK]))
        self._ids = np.concatenate([self._ids, ids])

    def _set_search_params(self, params: SearchParams) -> None:
        """Set the per-call knobs (the subclass's own: ef, nprobe)."""

    def search(self, query_bits: np.ndarray, k: int, params: SearchParams | None = None):
        """Return (ids int64 [q, k], hamming int64 [q, k]) by (hamming asc, id asc); missing: -1, n_bits + 1."""
        query_bits = check_codes(query_bits, self.n_bits, "queries")
        k = check_k(k)
        n = len(self._ids)
        if n == 0 or self.index is None:
            return order_results(np.full((len(query_bits), 0), -1), np.zeros((len(query_bits), 0)), k, self.n_bits)
        self._set_search_params(params or SearchParams())
        with omp_threads(self.threads):
            dist, pos = self.index.search(query_bits, min(k, n))
        ids = np.where(pos >= 0, self._ids[np.clip(pos, 0, n - 1)], -1)
        return order_results(ids, dist.astype(np.int64), k, self.n_bits)

    def to_bytes(self) -> bytes:
        """Return ``serialize_index_binary`` bytes and the ids as an .npz."""
        blob = np.zeros(0, np.uint8) if self.index is None else \
            np.asarray(_faiss().serialize_index_binary(self.index), np.uint8)
        return npz_bytes(index=blob, ids=self._ids)

    @classmethod
    def from_bytes(cls, data: bytes, n_bits: int, **params):
        """Return the backend saved by ``to_bytes``; HbvprError if faiss cannot read it."""
        out = cls(n_bits, **params)
        data = bytes(data)
        if not data.startswith(b"PK"):  # maps written before the backends: raw faiss bytes, ids 0..n-1
            arrays = {"index": np.frombuffer(data, np.uint8), "ids": None}
        else:
            arrays = npz_arrays(data, ("index", "ids"), cls.kind)
        if len(arrays["index"]):
            try:
                out.index = _faiss().deserialize_index_binary(arrays["index"])
            except RuntimeError as exc:
                raise HbvprError(f"the map's {cls.kind} index cannot be read: {exc}") from None
            if arrays["ids"] is None:
                arrays["ids"] = np.arange(out.index.ntotal, dtype=np.int64)
            if out.index.ntotal != len(arrays["ids"]) or out.index.d != n_bits:
                raise HbvprError(f"the map's {cls.kind} index holds {out.index.ntotal} codes of {out.index.d} "
                                 f"bits, expected {len(arrays['ids'])} of {n_bits}")
        out._ids = arrays["ids"].astype(np.int64)
        return out

    def stats(self) -> dict:
        """Return {"kind", "n", "build_s", "memory_bytes" (codes + graph/lists, estimated), "params"}."""
        return {"kind": self.kind, "n": int(len(self._ids)), "build_s": self.build_s,
                "memory_bytes": int(len(self._ids) * (self.n_bits // 8 + 8) + self._extra_bytes()),
                "params": dict(self.params)}

    def _extra_bytes(self) -> int:
        return 0


class FaissFlatBackend(_FaissBackend):
    """``IndexBinaryFlat`` (exact)."""

    kind = "faiss-flat"

    def _new_index(self, codes_bits):
        return _faiss().IndexBinaryFlat(self.n_bits)


class FaissHNSWBackend(_FaissBackend):
    """``IndexBinaryHNSW`` (approximate; see the module docstring)."""

    kind = "faiss-hnsw"
    DEFAULTS = {"M": 32, "ef_construction": 64, "ef_search": 128}

    def _new_index(self, codes_bits):
        index = _faiss().IndexBinaryHNSW(self.n_bits, int(self.params["M"]))
        index.hnsw.efConstruction = int(self.params["ef_construction"])
        return index

    def _set_search_params(self, params: SearchParams) -> None:
        self.index.hnsw.efSearch = int(params.ef or self.params["ef_search"])

    def _extra_bytes(self) -> int:
        return len(self._ids) * int(self.params["M"]) * 2 * 4  # level-0 links (2M int32 each)


class FaissIVFBackend(_FaissBackend):
    """``IndexBinaryIVF`` (approximate; see the module docstring)."""

    kind = "faiss-ivf"
    DEFAULTS = {"nlist": None, "nprobe": 16, "train_n": 65536, "seed": 0}

    def _new_index(self, codes_bits):
        faiss = _faiss()
        n = len(codes_bits)
        nlist = self.params["nlist"] or int(np.clip(4 * np.sqrt(max(n, 1)), 16, 4096))
        nlist = max(1, min(int(nlist), n))
        self.params["nlist"] = nlist
        quantizer = faiss.IndexBinaryFlat(self.n_bits)
        index = faiss.IndexBinaryIVF(quantizer, self.n_bits, nlist)
        index.own_fields = True
        quantizer.this.disown()
        rng = np.random.default_rng(int(self.params["seed"]))
        take = min(n, max(int(self.params["train_n"]), nlist))
        sample = codes_bits if take == n else codes_bits[np.sort(rng.choice(n, take, replace=False))]
        index.train(np.ascontiguousarray(sample))
        return index

    def _set_search_params(self, params: SearchParams) -> None:
        self.index.nprobe = int(params.nprobe or self.params["nprobe"])
