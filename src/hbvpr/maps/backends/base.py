"""The map search-backend protocol: ``Backend`` (build / add / search / save / load / stats) and ``SearchParams``.

A backend holds packed codes ``uint8 [n, n_bits / 8]`` (LSB-first sign bits, ``n_bits`` a multiple of 64)
under int64 place ids and answers k-nearest-neighbour queries by Hamming distance. ``search`` takes Q
queries at once and returns ``(ids int64 [Q, k], hamming int64 [Q, k])`` ordered by (hamming ascending,
id ascending); where fewer than k places exist (or an approximate backend finds fewer) the missing places
are ``ids = -1``, ``hamming = n_bits + 1`` (``pad_results``). Exact backends ("exact", "twostage" with a
large enough ``rerank``, "faiss-flat") return the same lists; approximate ones ("faiss-hnsw",
"faiss-ivf") may miss neighbours. Backends are made by name through ``maps.backends.get_backend``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from ...errors import HbvprError


@dataclass(frozen=True)
class SearchParams:
    """Per-call search parameters; None = the backend's default (ignored by backends without the knob)."""

    ef: int | None = None  # HNSW search breadth (candidate list size)
    nprobe: int | None = None  # IVF lists visited per query
    rerank: int | None = None  # twostage: candidates re-ranked exactly at full length
    candidates: int | None = None  # twostage: places kept by the head scan (stage 1)


@runtime_checkable
class Backend(Protocol):
    """A Hamming k-NN index over packed codes (see the module docstring)."""

    kind: str  # registry name: "exact", "faiss-hnsw", ...
    n_bits: int  # code length in bits

    def build(self, codes_bits: np.ndarray, ids: np.ndarray) -> None:
        """Replace the contents with codes uint8 [n, n_bits / 8] under ids int64 [n]."""
        ...

    def add(self, codes_bits: np.ndarray, ids: np.ndarray) -> None:
        """Insert codes uint8 [n, n_bits / 8] under ids int64 [n] (ids not yet present)."""
        ...

    def search(self, query_bits: np.ndarray, k: int,
               params: SearchParams | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Return (ids int64 [q, k], hamming int64 [q, k]) of queries uint8 [q, n_bits / 8] (module docstring)."""
        ...

    def save(self, path) -> None:
        """Write the backend to ``path`` (a remote backend writes only its handle description)."""
        ...

    @classmethod
    def load(cls, path, n_bits: int) -> "Backend":
        """Return the backend written by ``save``."""
        ...

    def stats(self) -> dict:
        """Return {"kind", "n", "build_s", "memory_bytes", ...}."""
        ...


def check_codes(codes_bits: np.ndarray, n_bits: int, what: str = "codes") -> np.ndarray:
    """Return ``codes_bits`` as C-contiguous uint8 [n, n_bits / 8]; HbvprError naming ``what`` otherwise."""
    arr = np.asarray(codes_bits)
    if arr.ndim == 1:
        arr = arr[None, :]
    if arr.dtype != np.uint8 or arr.ndim != 2 or arr.shape[1] * 8 != n_bits:
        raise HbvprError(f"{what} must be uint8 [n, {n_bits // 8}] packed codes, got {arr.dtype} {arr.shape}")
    return np.ascontiguousarray(arr)


def check_ids(ids: np.ndarray, n: int) -> np.ndarray:
    """Return ``ids`` as int64 [n]; HbvprError when the count differs or an id is negative."""
    arr = np.asarray(ids)
    if arr.ndim != 1 or len(arr) != n or (arr.size and arr.dtype.kind not in "iu"):
        raise HbvprError(f"ids must be int64 [{n}], got {arr.dtype} {arr.shape}")
    arr = arr.astype(np.int64, copy=False)
    if arr.size and int(arr.min()) < 0:
        raise HbvprError("place ids must be >= 0")
    return arr


def check_k(k) -> int:
    """Return ``k`` as an int >= 1; HbvprError otherwise."""
    if not isinstance(k, (int, np.integer)) or isinstance(k, bool) or int(k) < 1:
        raise HbvprError(f"k must be an integer >= 1, got {k!r}")
    return int(k)


def pad_results(ids: np.ndarray, hamming: np.ndarray, k: int, n_bits: int) -> tuple[np.ndarray, np.ndarray]:
    """Return (ids int64 [q, k], hamming int64 [q, k]) padded on the right with -1 / ``n_bits + 1``."""
    q, have = ids.shape
    if have >= k:
        return ids[:, :k].astype(np.int64, copy=False), hamming[:, :k].astype(np.int64, copy=False)
    out_i = np.full((q, k), -1, np.int64)
    out_d = np.full((q, k), n_bits + 1, np.int64)
    out_i[:, :have], out_d[:, :have] = ids, hamming
    return out_i, out_d


def order_results(ids: np.ndarray, hamming: np.ndarray, k: int, n_bits: int) -> tuple[np.ndarray, np.ndarray]:
    """Return the k best of candidate lists (ids int64 [q, c], hamming [q, c]) by (hamming asc, id asc), padded.

    Entries with id -1 are dropped (they sort last: their hamming is set to ``n_bits + 1``).
    """
    ids = np.asarray(ids, np.int64)
    hamming = np.where(ids < 0, n_bits + 1, np.asarray(hamming, np.int64))
    big = np.iinfo(np.int64).max
    order = np.lexsort((np.where(ids < 0, big, ids), hamming), axis=-1)[:, :k]
    out_i = np.take_along_axis(ids, order, 1)
    out_d = np.take_along_axis(hamming, order, 1)
    out_i = np.where(out_d > n_bits, -1, out_i)
    return pad_results(out_i, out_d, k, n_bits)


class LocalBackend:
    """Shared parts of the in-process backends: ``save``/``load`` through ``to_bytes``/``from_bytes``.

    Additions to the protocol that ``map.Map`` uses when a backend has them (all optional):
    ``params`` (dict: the build options, stored in the map's manifest), ``to_bytes()`` /
    ``from_bytes(data, n_bits, **params)`` (the map file embeds the bytes instead of a separate file),
    ``attach(source)`` (the backend reads full-length codes from the map's own segments instead of
    keeping a copy: ``source.code_blocks(start, stop)`` yields (first_id, codes) with ids = positions,
    ``source.codes(ids)`` gathers).
    """

    kind = "local"
    n_bits = 0
    params: dict = {}

    def to_bytes(self) -> bytes:
        """Return the backend's state as bytes (``from_bytes`` reads them back)."""
        raise NotImplementedError

    @classmethod
    def from_bytes(cls, data: bytes, n_bits: int, **params):
        """Return the backend saved by ``to_bytes``."""
        raise NotImplementedError

    def save(self, path) -> None:
        """Write ``to_bytes()`` to ``path`` atomically."""
        from ...fileio import write_bytes

        write_bytes(path, self.to_bytes())

    @classmethod
    def load(cls, path, n_bits: int, **params):
        """Return the backend written by ``save``; HbvprError when the file cannot be read."""
        try:
            with open(path, "rb") as fh:
                data = fh.read()
        except OSError as exc:
            raise HbvprError(f"cannot read the {cls.kind} backend file {path}: {exc.strerror or exc}") from None
        return cls.from_bytes(data, int(n_bits), **params)


def npz_bytes(**arrays) -> bytes:
    """Return arrays as the bytes of an uncompressed .npz (no pickles)."""
    import io

    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def npz_arrays(data: bytes, names: tuple, what: str) -> dict:
    """Return the named arrays of ``npz_bytes`` output; HbvprError naming ``what`` when they are missing."""
    import io
    import zipfile

    try:
        with np.load(io.BytesIO(bytes(data)), allow_pickle=False) as z:
            return {n: z[n] for n in names}
    except (KeyError, ValueError, OSError, zipfile.BadZipFile) as exc:
        raise HbvprError(f"the {what} backend data cannot be read: {exc}") from None
