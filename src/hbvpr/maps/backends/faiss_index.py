"""faiss binary indexes as map backends (``pip install 'hbvpr[faiss]'``, faiss-cpu).

- ``faiss-flat``: ``IndexBinaryFlat`` (exact: faiss's own popcount scan);
- ``faiss-hnsw``: ``IndexBinaryHNSW`` (approximate graph; ``M`` links per node, ``ef_construction``;
  ``ef`` = candidate list size per query, ``SearchParams.ef`` or the build-time ``ef_search``);
- ``faiss-ivf``: ``IndexBinaryIVF`` (approximate: places go to the nearest of ``nlist`` centroids, trained
  by Hamming k-means on ``train_n`` places (default 16 per list); a query scans the ``nprobe`` nearest
  lists, ``SearchParams.nprobe`` or the build-time default). ``nlist`` default: ``clip(sqrt(n) / 2, 16,
  4096)`` at build (1M places: 500 lists).

faiss numbers places 0, 1, ... in insertion order; the backend maps them to the given ids. Results are
re-ordered by (hamming asc, id asc) so ties do not depend on faiss. The index is kept with the map as
``faiss.serialize_index_binary`` bytes (+ the ids), so a reopened map searches without rebuilding.
faiss's OpenMP threads: the ``threads`` option (None: faiss's default).
"""

from __future__ import annotations

import time

import numpy as np

from ...errors import HbvprError
from ...vpr import hamming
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
        """Insert codes uint8 [n, n_bits / 8] under ids int64 [n] (the first call builds the index)."""
        codes_bits = check_codes(codes_bits, self.n_bits)
        ids = check_ids(ids, len(codes_bits))
        if self.index is None:
            self.build(codes_bits, ids)
            return
        self._add_checked(codes_bits, ids)

    def _add_checked(self, codes_bits: np.ndarray, ids: np.ndarray) -> None:
        """Insert checked codes into the built index (the subclass's own placement: IVF lists)."""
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
    """``IndexBinaryIVF`` (approximate; see the module docstring).

    The coarse quantizer is trained and applied with the one Hamming kernel rather than faiss's float
    k-means (which runs on 9,216-dimensional floats): ``kmeans_iters`` Lloyd steps in Hamming space on
    ``train_n`` evenly spaced places (start: ``nlist`` of them; assign each to its nearest centroid by
    ``vpr.hamming.topk``, ties to the lower centroid; a centroid's bit = the majority bit of its places,
    ties to 0; empty lists keep their centroid). Places are then assigned by the same kernel and handed to
    faiss with ``add_core`` (precomputed lists); queries probe the ``nprobe`` nearest lists in faiss.
    """

    kind = "faiss-ivf"
    DEFAULTS = {"nlist": None, "nprobe": 16, "train_n": None, "kmeans_iters": 4}

    def _new_index(self, codes_bits):
        faiss = _faiss()
        n = len(codes_bits)
        nlist = self.params["nlist"] or int(np.clip(np.sqrt(max(n, 1)) / 2, 16, 4096))
        nlist = max(1, min(int(nlist), n))
        self.params["nlist"] = nlist
        train_n = min(n, int(self.params["train_n"] or 16 * nlist))
        self.params["train_n"] = train_n
        sample = np.ascontiguousarray(codes_bits[np.linspace(0, n - 1, train_n).astype(np.int64)])
        centroids = hamming_kmeans(sample, nlist, int(self.params["kmeans_iters"]))
        quantizer = faiss.IndexBinaryFlat(self.n_bits)
        quantizer.add(centroids)
        index = faiss.IndexBinaryIVF(quantizer, self.n_bits, nlist)
        index.own_fields = True
        quantizer.this.disown()
        index.is_trained = True
        self._centroids = centroids
        return index

    def _add_checked(self, codes_bits: np.ndarray, ids: np.ndarray) -> None:
        """Insert checked codes into their nearest lists (the one Hamming kernel assigns them)."""
        faiss = _faiss()
        centroids = self._quantizer_codes()
        for s in range(0, len(codes_bits), ADD_BLOCK):
            part = np.ascontiguousarray(codes_bits[s : s + ADD_BLOCK])
            _, assign = hamming.topk(part, centroids, 1)
            assign = np.ascontiguousarray(assign[:, 0], np.int64)
            pos = np.arange(self.index.ntotal, self.index.ntotal + len(part), dtype=np.int64)
            self.index.add_core(len(part), faiss.swig_ptr(part), faiss.swig_ptr(pos), faiss.swig_ptr(assign))
        self._ids = np.concatenate([self._ids, ids])

    def _quantizer_codes(self) -> np.ndarray:
        if getattr(self, "_centroids", None) is None:
            faiss = _faiss()
            q = faiss.downcast_IndexBinary(self.index.quantizer)
            self._centroids = faiss.vector_to_array(q.xb).reshape(q.ntotal, self.n_bits // 8)
        return self._centroids

    def _set_search_params(self, params: SearchParams) -> None:
        self.index.nprobe = int(params.nprobe or self.params["nprobe"])


def hamming_kmeans(sample_bits: np.ndarray, n_centroids: int, iters: int) -> np.ndarray:
    """Return uint8 [n_centroids, W]: Lloyd's k-means in Hamming space (majority bits; ``FaissIVFBackend``)."""
    n, w = sample_bits.shape
    centroids = np.ascontiguousarray(sample_bits[np.linspace(0, n - 1, n_centroids).astype(np.int64)])
    for _ in range(int(iters)):
        _, assign = hamming.topk(sample_bits, centroids, 1)
        assign = assign[:, 0]
        ones = np.zeros((n_centroids, w * 8), np.int64)
        counts = np.bincount(assign, minlength=n_centroids)
        for a in range(0, n, 4096):
            part, lab = sample_bits[a : a + 4096], assign[a : a + 4096]
            order = np.argsort(lab, kind="stable")
            bits = np.unpackbits(part[order], axis=1, bitorder="little")
            labels, starts = np.unique(lab[order], return_index=True)
            ones[labels] += np.add.reduceat(bits, starts, axis=0, dtype=np.int64)
        keep = counts > 0
        majority = (2 * ones[keep] > counts[keep, None]).astype(np.uint8)
        centroids[keep] = np.packbits(majority, axis=1, bitorder="little")
    return centroids
