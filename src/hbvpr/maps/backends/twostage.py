"""``twostage``: a cascade of exact short-code scans, then an exact full-length re-rank of the best R places.

Short code: ``short_bits`` (a multiple of 64, default 1,024) bits chosen from the full code by variance
rank: over the codes given to ``build``, or the whole attached map (all of them, or ``train_n`` evenly
spaced), bit b's frequency p_b of ones; the bits with the largest ``p_b (1 - p_b)`` are kept (ties to the
lower bit), in rank order (largest variance first). The selection is learned once at build and kept with
the backend (``to_bytes``), so places added later get the same short code. The first ``head_bits``
(default 256) of it are stored column-major (``vpr.hamming_topr.columns``: the stage-1 scan streams
32 bytes per place and vectorizes), the rest (the tail) row-major.

Search of query q (``k`` results, ``R = max(k, rerank)``, ``C = max(R, candidates)``):
1. ``d_h(q, r) = hamming(head(q), head(r))`` over every place; the C smallest (ties to the lower
   position; ``vpr.hamming_topr.topr_columns``);
2. for those C: ``d_s = d_h + hamming(tail(q), tail(r))`` (the whole short code); the R smallest (ties to
   the lower position; skipped when there is no tail: stage 1 keeps R);
3. their full codes' exact Hamming distances; the k best by (hamming asc, id asc).
Exact when C and R are the number of places; otherwise a place is missed when its head distance is not
among the C smallest or its short distance not among the R smallest of those (recall against ``exact``
rises with C and R: ``hbvpr benchmark --map-search`` reports the curve).
Full codes for step 3 come from the map's segments (``attach``) or, used on its own, from a copy.
Memory: ``short_bits / 8`` bytes per place (+ 8 for the ids; + the full codes when not attached).
"""

from __future__ import annotations

import time

import numpy as np
from numba import njit, prange

from ...errors import HbvprError
from ...vpr import hamming, hamming_topr
from .base import (LocalBackend, SearchParams, check_codes, check_ids, check_k, npz_arrays, npz_bytes,
                   order_results, pad_results)


@njit(parallel=True, cache=True)
def _gather_bits(codes, byte_index, shift, out):
    """out[i, j] bit b = bit (j*8+b) of the selection of code i: ``(codes[i, byte_index[t]] >> shift[t]) & 1``."""
    for i in prange(codes.shape[0]):
        for j in range(out.shape[1]):
            v = 0
            for b in range(8):
                t = j * 8 + b
                v |= ((codes[i, byte_index[t]] >> shift[t]) & 1) << b
            out[i, j] = v


@njit(cache=True)
def _byte_counts(codes, rows, counts):
    """counts[j, v] += number of the given rows whose byte j is v."""
    for r in range(rows.shape[0]):
        i = rows[r]
        for j in range(codes.shape[1]):
            counts[j, codes[i, j]] += 1


def variance_ranked_bits(codes_bits, short_bits: int, train_n: int | None) -> np.ndarray:
    """Return int64 [short_bits]: the bits of largest ``p (1 - p)``, largest first (ties to the lower bit).

    ``codes_bits``: uint8 [n, W] or a list of such blocks (a map's segments). p_b = the fraction of ones of
    bit b over ``train_n`` evenly spaced codes of each block in proportion (None: all of them), counted per
    byte value (``_byte_counts``); ties to the lower bit.
    """
    blocks = [codes_bits] if isinstance(codes_bits, np.ndarray) else list(codes_bits)
    total = sum(len(b) for b in blocks)
    width = blocks[0].shape[1]
    counts = np.zeros((width, 256), np.int64)
    used = 0
    for block in blocks:
        n = len(block)
        take = n if train_n is None else max(1, min(n, round(int(train_n) * n / max(total, 1))))
        if n == 0:
            continue
        rows = np.unique(np.linspace(0, n - 1, take).astype(np.int64))
        _byte_counts(block if block.flags.c_contiguous else np.ascontiguousarray(block), rows, counts)
        used += len(rows)
    bit_of_value = (np.arange(256)[:, None] >> np.arange(8)[None, :]) & 1  # [256, 8]
    ones = (counts @ bit_of_value).reshape(-1)  # [W * 8], bit 8j + b (LSB first)
    p = ones / max(used, 1)
    score = p * (1.0 - p)
    order = np.lexsort((np.arange(len(score)), -score))  # largest variance first, ties to the lower bit
    return order[:short_bits].astype(np.int64)


class TwoStageBackend(LocalBackend):
    """Short-code cascade + exact re-rank (see the module docstring)."""

    kind = "twostage"
    DEFAULTS = {"short_bits": 1024, "head_bits": 256, "candidates": 16384, "rerank": 256, "train_n": None}

    def __init__(self, n_bits: int, short_bits: int | None = None, rerank: int | None = None,
                 train_n: int | None = None, head_bits: int | None = None, candidates: int | None = None):
        self.n_bits = int(n_bits)
        given = {"short_bits": short_bits, "rerank": rerank, "train_n": train_n, "head_bits": head_bits,
                 "candidates": candidates}
        self.params = {**self.DEFAULTS, **{k: int(v) for k, v in given.items() if v is not None}}
        if head_bits is None:
            self.params["head_bits"] = min(self.DEFAULTS["head_bits"], self.params["short_bits"])
        self._check_params()
        self.bits = None  # int64 [short_bits]: the selected bit positions, largest variance first
        hw, tail = self.params["head_bits"] // 64, (self.params["short_bits"] - self.params["head_bits"]) // 8
        self._head = np.zeros((hw, 0), np.uint64)  # column-major head words [head_bits / 64, capacity]
        self._tail = np.zeros((0, tail), np.uint8)
        self._ids = np.zeros(0, np.int64)
        self._codes = np.zeros((0, self.n_bits // 8), np.uint8)
        self._n = 0
        self._source = None
        self.build_s = 0.0

    def _check_params(self) -> None:
        p = self.params
        if p["train_n"] is not None and p["train_n"] < 1:
            raise HbvprError(f"twostage train_n must be >= 1 (or None: every place), got {p['train_n']}")
        sb, hb = p["short_bits"], p["head_bits"]
        if sb < 64 or sb % 64 or sb > self.n_bits:
            raise HbvprError(f"twostage short_bits must be a multiple of 64 in [64, {self.n_bits}], got {sb}")
        if hb < 64 or hb % 64 or hb > sb:
            raise HbvprError(f"twostage head_bits must be a multiple of 64 in [64, short_bits {sb}], got {hb}")
        for name in ("rerank", "candidates"):
            if p[name] < 1:
                raise HbvprError(f"twostage {name} must be >= 1, got {p[name]}")

    def attach(self, source) -> None:
        """Re-rank with ``source.codes(ids)`` (ids = positions) instead of a copy of the full codes."""
        self._source = source

    def short_codes(self, codes_bits: np.ndarray) -> np.ndarray:
        """Return uint8 [n, short_bits / 8]: the selected bits of codes uint8 [n, n_bits / 8] in rank order, LSB first."""
        if self.bits is None:
            raise HbvprError("the twostage backend has no bit selection yet: build it first")
        out = np.empty((len(codes_bits), len(self.bits) // 8), np.uint8)
        if len(codes_bits):
            _gather_bits(np.ascontiguousarray(codes_bits), self.bits >> 3, (self.bits & 7).astype(np.uint8), out)
        return out

    def build(self, codes_bits: np.ndarray, ids: np.ndarray) -> None:
        """Learn the bit selection from ``codes_bits`` uint8 [n, n_bits / 8], then index them under ``ids``."""
        t0 = time.perf_counter()
        codes_bits = check_codes(codes_bits, self.n_bits)
        learn_from = codes_bits if self._source is None else [blk for _, blk in self._source.code_blocks()]
        self.bits = variance_ranked_bits(learn_from, self.params["short_bits"], self.params["train_n"])
        self._n = 0
        self.add(codes_bits, ids)
        self.build_s = time.perf_counter() - t0

    def _grow(self, need: int) -> None:
        if need > len(self._ids):
            cap = max(need, 2 * len(self._ids), 1024)
            head = np.zeros((self._head.shape[0], cap), np.uint64)
            head[:, : self._n] = self._head[:, : self._n]
            self._head = head
            for name in ("_tail", "_ids") + (("_codes",) if self._source is None else ()):
                old = getattr(self, name)
                new = np.zeros((cap, *old.shape[1:]), old.dtype)
                new[: self._n] = old[: self._n]
                setattr(self, name, new)

    def add(self, codes_bits: np.ndarray, ids: np.ndarray) -> None:
        """Insert codes uint8 [n, n_bits / 8] under ids int64 [n] (the first call learns the selection)."""
        codes_bits = check_codes(codes_bits, self.n_bits)
        ids = check_ids(ids, len(codes_bits))
        if self.bits is None:
            self.build(codes_bits, ids)
            return
        need = self._n + len(codes_bits)
        self._grow(need)
        hb = self.params["head_bits"] // 8
        for a in range(0, len(codes_bits), 65536):
            short = self.short_codes(codes_bits[a : a + 65536])
            at = self._n + a
            self._head[:, at : at + len(short)] = hamming_topr.columns(short[:, :hb])
            self._tail[at : at + len(short)] = short[:, hb:]
        self._ids[self._n : need] = ids
        if self._source is None:
            self._codes[self._n : need] = codes_bits
        self._n = need

    def _full(self, pos: np.ndarray) -> np.ndarray:
        if self._source is not None:
            return self._source.codes(pos)
        return self._codes[pos]

    def _depths(self, k: int, params: SearchParams | None) -> tuple[int, int]:
        """Return (C, R) for this call: per-call ``rerank`` / ``candidates`` over the defaults, capped at n."""
        out = []
        for name in ("rerank", "candidates"):
            value = getattr(params, name, None) if params is not None else None
            value = self.params[name] if value is None else int(value)
            if value < 1:
                raise HbvprError(f"twostage {name} must be >= 1, got {value}")
            out.append(value)
        r = min(max(k, out[0]), self._n)
        return min(max(r, out[1]), self._n), r

    def search(self, query_bits: np.ndarray, k: int, params: SearchParams | None = None):
        """Return (ids int64 [q, k], hamming int64 [q, k]) by (hamming asc, id asc); missing: -1, n_bits + 1."""
        query_bits = check_codes(query_bits, self.n_bits, "queries")
        k = check_k(k)
        c, r = self._depths(k, params)
        q = len(query_bits)
        if r == 0:
            return pad_results(np.zeros((q, 0), np.int64), np.zeros((q, 0), np.int64), k, self.n_bits)
        short = self.short_codes(query_bits)
        hb = self.params["head_bits"] // 8
        has_tail = self._tail.shape[1] > 0
        cand, cand_d = hamming_topr.topr_columns(short[:, :hb].view(np.uint64), self._head, self._n,
                                                 c if has_tail else r)
        out_i = np.empty((q, r), np.int64)
        out_d = np.empty((q, r), np.int64)
        for qi in range(q):
            pos = cand[qi]
            if has_tail:
                d_short = cand_d[qi] + hamming_topr.hamming_at(short[qi, hb:], self._tail, pos)
                pos = hamming_topr.smallest_r(pos, d_short, r, self.params["short_bits"])
            out_i[qi] = self._ids[pos]
            out_d[qi] = hamming.hamming_row(query_bits[qi], self._full(pos))
        return order_results(out_i, out_d, k, self.n_bits)

    def to_bytes(self) -> bytes:
        """Return the selection, head and tail codes and ids (+ the full codes when not attached to a map)."""
        arrays = {"bits": np.zeros(0, np.int64) if self.bits is None else self.bits,
                  "head": self._head[:, : self._n], "tail": self._tail[: self._n], "ids": self._ids[: self._n]}
        if self._source is None:
            arrays["codes"] = self._codes[: self._n]
        return npz_bytes(**arrays)

    @classmethod
    def from_bytes(cls, data: bytes, n_bits: int, **params) -> "TwoStageBackend":
        """Return the backend saved by ``to_bytes`` (attach it to its map when it holds no full codes)."""
        out = cls(n_bits, **params)
        arrays = npz_arrays(data, ("bits", "head", "tail", "ids"), cls.kind)
        bits, ids = arrays["bits"].astype(np.int64), arrays["ids"].astype(np.int64)
        head, tail = np.ascontiguousarray(arrays["head"], np.uint64), np.ascontiguousarray(arrays["tail"], np.uint8)
        p = out.params
        if len(bits) != p["short_bits"] or head.shape != (p["head_bits"] // 64, len(ids)) or \
                tail.shape != (len(ids), (p["short_bits"] - p["head_bits"]) // 8) or \
                (len(bits) and (bits.min() < 0 or bits.max() >= n_bits or len(np.unique(bits)) != len(bits))):
            raise HbvprError("the twostage backend data do not fit its parameters (corrupt map?)")
        out.bits, out._head, out._tail, out._ids, out._n = bits, head, tail, ids, len(ids)
        try:
            out._codes = npz_arrays(data, ("codes",), cls.kind)["codes"]
        except HbvprError:
            out._codes = np.zeros((0, n_bits // 8), np.uint8)
        return out

    def stats(self) -> dict:
        """Return {"kind", "n", "build_s", "memory_bytes" (short codes + ids [+ full copy]), "params"}."""
        held = self._n * (self.params["short_bits"] // 8 + 8)
        if self._source is None:
            held += self._n * self.n_bits // 8
        return {"kind": self.kind, "n": self._n, "build_s": self.build_s, "memory_bytes": int(held),
                "params": dict(self.params)}
