"""``exact``: a full scan of every code with the one Hamming kernel (``vpr.hamming.topk``), no index.

Results are exact: the k smallest Hamming distances, ties to the lower id. Q queries are answered in one
pass over the codes (query tiles, early abandoning: see ``vpr.hamming``). Attached to a map
(``attach``), the backend scans the map's own segments in place (memory-mapped, no copy); on its own it
keeps a copy of the codes it was given. Nothing is stored with a map (``to_bytes`` of an attached backend
is empty).
"""

from __future__ import annotations

import time

import numpy as np

from ...vpr import hamming
from .base import LocalBackend, SearchParams, check_codes, check_ids, check_k, npz_arrays, npz_bytes, order_results


class ExactBackend(LocalBackend):
    """Exact Hamming k-NN by a scan (see the module docstring)."""

    kind = "exact"

    def __init__(self, n_bits: int):
        self.n_bits, self.params = int(n_bits), {}
        self._source = None
        self._n = 0
        self._codes = np.zeros((0, self.n_bits // 8), np.uint8)
        self._ids = np.zeros(0, np.int64)
        self.build_s = 0.0

    def attach(self, source) -> None:
        """Scan ``source``'s codes (ids = positions) instead of a copy; build/add then only count places."""
        self._source = source

    def build(self, codes_bits: np.ndarray, ids: np.ndarray) -> None:
        """Replace the contents with codes uint8 [n, n_bits / 8] under ids int64 [n]."""
        t0 = time.perf_counter()
        self._n = 0
        self._codes, self._ids = self._codes[:0], self._ids[:0]
        self.add(codes_bits, ids)
        self.build_s = time.perf_counter() - t0

    def add(self, codes_bits: np.ndarray, ids: np.ndarray) -> None:
        """Insert codes uint8 [n, n_bits / 8] under ids int64 [n]."""
        codes_bits = check_codes(codes_bits, self.n_bits)
        ids = check_ids(ids, len(codes_bits))
        need = self._n + len(codes_bits)
        if self._source is None:
            if need > len(self._codes):  # grow by doubling: adding one place at a time stays O(n) overall
                cap = max(need, 2 * len(self._codes), 64)
                codes, all_ids = np.zeros((cap, self.n_bits // 8), np.uint8), np.zeros(cap, np.int64)
                codes[: self._n], all_ids[: self._n] = self._codes[: self._n], self._ids[: self._n]
                self._codes, self._ids = codes, all_ids
            self._codes[self._n : need], self._ids[self._n : need] = codes_bits, ids
        self._n = need

    def _blocks(self):
        if self._source is None:
            yield self._ids[: self._n], self._codes[: self._n]
            return
        for first, block in self._source.code_blocks(0, self._n):
            yield first, block

    def search(self, query_bits: np.ndarray, k: int, params: SearchParams | None = None):
        """Return (ids int64 [q, k], hamming int64 [q, k]) by (hamming asc, id asc); missing: -1, n_bits + 1."""
        query_bits = check_codes(query_bits, self.n_bits, "queries")
        k = check_k(k)
        parts_i, parts_d = [np.full((len(query_bits), 0), -1, np.int64)], [np.zeros((len(query_bits), 0), np.int64)]
        for first, block in self._blocks():
            if len(block) == 0:
                continue
            d, i = hamming.topk(query_bits, block, k)
            parts_i.append(first[i] if isinstance(first, np.ndarray) else i + first)
            parts_d.append(d.astype(np.int64))
        return order_results(np.concatenate(parts_i, 1), np.concatenate(parts_d, 1), k, self.n_bits)

    def to_bytes(self) -> bytes:
        """Return the codes and ids (nothing for an attached backend: the map holds the codes)."""
        if self._source is not None:
            return b""
        return npz_bytes(codes=self._codes[: self._n], ids=self._ids[: self._n])

    @classmethod
    def from_bytes(cls, data: bytes, n_bits: int, **params) -> "ExactBackend":
        """Return the backend saved by ``to_bytes`` (empty bytes: an empty backend, to ``attach``)."""
        out = cls(n_bits)
        if data:
            arrays = npz_arrays(data, ("codes", "ids"), cls.kind)
            out.add(arrays["codes"], arrays["ids"])
        return out

    def stats(self) -> dict:
        """Return {"kind", "n", "build_s", "memory_bytes"} (memory: the copy held, 0 when attached)."""
        held = 0 if self._source is not None else self._n * (self.n_bits // 8 + 8)
        return {"kind": self.kind, "n": self._n, "build_s": self.build_s, "memory_bytes": int(held), "params": {}}
