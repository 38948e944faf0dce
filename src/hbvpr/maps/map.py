"""``Map``: a persistent place map (codes, optional floats, metadata, model identity, threshold, index).

>>> m = Map.create("HB12-FN", threads=1)
>>> ids = m.add(["a.jpg", rgb_uint8])                 # paths, RGB uint8 arrays or source Frames
>>> hits = m.query(rgb_uint8, k=5)                    # [Match(id, score, meta), ...], best first
>>> m.save("office.hbmap"); m = Map.open("office.hbmap"); m.add(more); m.append_to()

Places have ids 0, 1, 2, ... in the order they were added. Scores are the binary similarity
``1 - 2 * hamming / D`` (``search.py``). Saved places live in read-only memory-mapped segments (one per
save/append); new places in a growing in-memory buffer until ``append_to`` writes them as a new segment.
"""

from __future__ import annotations

import datetime
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import HbvprError
from . import search
from ..vpr.describers.base import descriptor_dim
from .describe import check_identity, identity_of, iter_described, load_describer

INDEX_KINDS = ("exact", "faiss-hnsw", "faiss-flat")


@dataclass
class Match:
    """One search hit: place ``id``, ``score`` (similarity, higher = more similar), ``meta`` dict."""

    id: int
    score: float
    meta: dict


class _Segment:
    """Places ``first_id .. first_id + n - 1``: codes uint8 [n, W], floats float32 [n, D] or None, metadata."""

    def __init__(self, first_id: int, codes, floats=None, meta_rows=None, meta_loader=None):
        self.first_id, self.codes, self.floats = first_id, codes, floats
        self._rows, self._loader = meta_rows, meta_loader

    @property
    def n(self) -> int:
        return len(self.codes)

    def rows(self) -> list:
        if self._rows is None:
            columns = self._loader()
            names = list(columns)
            self._rows = [{k: columns[k][i] for k in names if columns[k][i] is not None} for i in range(self.n)]
        return self._rows


class Map:
    """A place map (see the module docstring). Create with ``Map.create`` or ``Map.open``."""

    def __init__(self, identity: dict, n_bits: int, *, threads: int = 1, float_descriptors: bool = False,
                 describer=None, path: Path | None = None):
        self.identity, self.n_bits, self.threads = identity, int(n_bits), int(threads)
        self.code_bytes = -(-self.n_bits // 64) * 8
        self.float_descriptors = bool(float_descriptors)
        self.path = path
        self.threshold: float | None = None
        self.calibration: dict | None = None
        self._describer = describer
        self._segments: list[_Segment] = []
        self._n_saved = 0  # places already in the file at self.path
        self._buf_codes = np.zeros((0, self.code_bytes), np.uint8)
        self._buf_floats = None
        self._buf_meta: list[dict] = []
        self._buf_n = 0
        self.index = None  # a maps.index.FaissIndex or None
        self._dirty_settings = False

    # -- construction ---------------------------------------------------------------------------------
    @classmethod
    def create(cls, model: str = "HB12-FN", threads: int = 1, float_descriptors: bool = False) -> "Map":
        """Return an empty map for ``model`` (a BNN name or model file)."""
        describer = load_describer(model, threads)
        n_bits = descriptor_dim(describer)
        return cls(identity_of(describer), n_bits, threads=threads, float_descriptors=float_descriptors,
                   describer=describer)

    @classmethod
    def open(cls, path, threads: int = 1, verify: bool | None = None) -> "Map":
        """Open a ``.hbmap`` file (codes memory-mapped; see ``store`` for what ``verify`` checks)."""
        from .persist import open_map

        return open_map(cls, Path(path), threads, verify)

    # -- describing -----------------------------------------------------------------------------------
    @property
    def describer(self):
        """The model's describer, loaded on first use and checked against the map's model identity."""
        if self._describer is None:
            describer = load_describer(self.identity.get("name") or self.identity["model"], self.threads)
            check_identity(self.identity, describer, self.path or "(in memory)")
            self._describer = describer
        return self._describer

    def describe(self, images):
        """Yield (codes uint8 [b, W], floats float32 [b, D], meta rows) for images, in batches."""
        return iter_described(self.describer, images)

    # -- contents -------------------------------------------------------------------------------------
    def __len__(self) -> int:
        return sum(s.n for s in self._segments) + self._buf_n

    @property
    def n_places(self) -> int:
        """Number of places."""
        return len(self)

    def code_blocks(self, stop: int | None = None):
        """Yield (first_id, codes uint8 [n, W]) blocks covering places [0, stop) in id order."""
        stop = len(self) if stop is None else min(int(stop), len(self))
        for seg in self._segments:
            if seg.first_id >= stop:
                return
            yield seg.first_id, seg.codes[: stop - seg.first_id]
        first = len(self) - self._buf_n
        if stop > first:
            yield first, self._buf_codes[: stop - first]

    def codes(self, ids) -> np.ndarray:
        """Return uint8 [len(ids), W]: the codes of the given place ids."""
        ids = np.asarray(ids, np.int64)
        out = np.empty((len(ids), self.code_bytes), np.uint8)
        for first, block in self.code_blocks():
            sel = (ids >= first) & (ids < first + len(block))
            out[sel] = block[ids[sel] - first]
        return out

    def meta(self, place_id: int) -> dict:
        """Return the metadata dict of one place (``path`` or ``video`` + ``frame``, ``timestamp_s``, ...)."""
        place_id = int(place_id)
        if not 0 <= place_id < len(self):
            raise HbvprError(f"no place {place_id} in a map of {len(self)} places")
        for seg in self._segments:
            if place_id < seg.first_id + seg.n:
                return dict(seg.rows()[place_id - seg.first_id])
        return dict(self._buf_meta[place_id - (len(self) - self._buf_n)])

    def add_codes(self, codes_bits: np.ndarray, floats: np.ndarray | None = None, meta=None) -> np.ndarray:
        """Append places from packed codes uint8 [n, W] (+ float32 [n, D]); return their ids int64 [n]."""
        codes_bits = np.asarray(codes_bits, np.uint8)
        if codes_bits.ndim != 2 or codes_bits.shape[1] != self.code_bytes:
            raise HbvprError(f"codes must be uint8 [n, {self.code_bytes}], got {codes_bits.shape}")
        n = len(codes_bits)
        meta = [{} for _ in range(n)] if meta is None else [dict(m) for m in meta]
        if len(meta) != n:
            raise HbvprError(f"{len(meta)} metadata rows for {n} places")
        if self.float_descriptors and floats is None:
            raise HbvprError("this map stores float descriptors: add_codes needs floats")
        need = self._buf_n + n
        if need > len(self._buf_codes):
            cap = max(need, 2 * len(self._buf_codes), 64)
            grown = np.zeros((cap, self.code_bytes), np.uint8)
            grown[: self._buf_n] = self._buf_codes[: self._buf_n]
            self._buf_codes = grown
            if self.float_descriptors:
                gf = np.zeros((cap, floats.shape[1]), np.float32)
                if self._buf_floats is not None:
                    gf[: self._buf_n] = self._buf_floats[: self._buf_n]
                self._buf_floats = gf
        first = len(self)
        self._buf_codes[self._buf_n : need] = codes_bits
        if self.float_descriptors:
            self._buf_floats[self._buf_n : need] = floats
        self._buf_meta.extend(meta)
        self._buf_n = need
        return np.arange(first, first + n, dtype=np.int64)

    def add(self, images, meta=None, progress: bool = False) -> np.ndarray:
        """Describe and append images (paths, RGB uint8 arrays, Frames or a source); return ids int64 [n].

        ``meta``: None or one dict per image, merged over the frame's own metadata.
        """
        from ..vpr.sources import iter_frames

        if hasattr(images, "label") and hasattr(images, "close"):
            images = iter_frames(images, progress=progress, what="describing")
        extra = None if meta is None else list(meta)
        ids, done = [], 0
        for codes, desc, rows in self.describe(images):
            if extra is not None:
                for i, row in enumerate(rows):
                    if done + i >= len(extra):
                        raise HbvprError(f"{len(extra)} metadata rows for more images")
                    row.update(extra[done + i])
            ids.append(self.add_codes(codes, desc if self.float_descriptors else None, rows))
            done += len(rows)
        if extra is not None and done != len(extra):
            raise HbvprError(f"{len(extra)} metadata rows for {done} images")
        if not ids:
            raise HbvprError("no images to add")
        return np.concatenate(ids)

    # -- search ---------------------------------------------------------------------------------------
    def search_bits(self, query_bits: np.ndarray, k: int = 5, stop: int | None = None, backend: str = "auto"):
        """Return (scores float32 [n_q, k'], ids int64 [n_q, k']) of packed queries uint8 [n_q, W].

        ``stop``: only places with id < stop are candidates. ``backend``: "exact" (numba), "faiss-hnsw" or
        "faiss-flat" (the map's index, which must exist), "auto" = the map's index if any, else exact.
        """
        query_bits = np.atleast_2d(np.asarray(query_bits, np.uint8))
        stop = len(self) if stop is None else min(int(stop), len(self))
        if backend == "auto":
            backend = self.index.kind if self.index is not None else "exact"
        if backend != "exact":
            if self.index is None or self.index.kind != backend:
                raise HbvprError(f"this map has no {backend} index (build it with --index {backend})")
            self.index.sync(self)
            dist, ids = self.index.search(query_bits, k, stop, self.threads)
        else:
            dist, ids = self._exact(query_bits, k, stop)
        return search.similarity_from_distance(dist, self.n_bits), ids

    def _exact(self, query_bits, k, stop):
        parts_d, parts_i = [], []
        with search.numba_threads(self.threads):
            for first, block in self.code_blocks(stop):
                d, i = search.topk(query_bits, block, k)
                parts_d.append(d)
                parts_i.append(i + first)
        if not parts_d:
            return np.zeros((len(query_bits), 0), np.int32), np.zeros((len(query_bits), 0), np.int64)
        d, i = np.concatenate(parts_d, 1), np.concatenate(parts_i, 1)
        order = np.argsort(d, axis=1, kind="stable")[:, : min(k, d.shape[1])]
        return np.take_along_axis(d, order, 1), np.take_along_axis(i, order, 1)

    def hamming_row(self, query_bits: np.ndarray, stop: int | None = None, out=None) -> np.ndarray:
        """Return int32 [stop]: Hamming distances of one packed query to places [0, stop)."""
        stop = len(self) if stop is None else min(int(stop), len(self))
        out = np.empty(stop, np.int32) if out is None else out[:stop]
        with search.numba_threads(self.threads):
            for first, block in self.code_blocks(stop):
                search.hamming_row(query_bits, block, out[first : first + len(block)])
        return out

    def query(self, image, k: int = 5) -> list[Match]:
        """Return the k best places for one image (path, RGB uint8 array or Frame), best first."""
        codes, _, _ = next(iter(self.describe([image])))
        scores, ids = self.search_bits(codes, k)
        return [Match(int(i), float(s), self.meta(int(i))) for s, i in zip(scores[0], ids[0])]

    # -- settings and persistence ----------------------------------------------------------------------
    def set_threshold(self, threshold: float, calibration: dict | None = None) -> None:
        """Store the loop-closure threshold (and the calibration that chose it) with the map."""
        self.threshold = float(threshold)
        self.calibration = calibration
        self._dirty_settings = True

    def build_index(self, kind: str = "faiss-hnsw", **params) -> None:
        """Build a faiss binary index over all places (persisted with the map on save/append)."""
        if kind == "exact":
            self.index = None
        elif kind in INDEX_KINDS:
            from .index import FaissIndex

            self.index = FaissIndex.build(kind, self, **params)
        else:
            raise HbvprError(f"unknown index {kind!r} (choose from {', '.join(INDEX_KINDS)})")
        self._dirty_settings = True

    def save(self, path) -> None:
        """Write the whole map to a new ``.hbmap`` file (atomically replacing ``path``)."""
        from .persist import save_map

        save_map(self, Path(path))

    def append_to(self, path=None) -> None:
        """Append the places added since open/save to ``path`` (default: the file it was opened from)."""
        from .persist import append_map

        append_map(self, Path(path) if path is not None else self.path)

    def info(self) -> dict:
        """Return a summary: places, model identity, bytes per place, threshold, index, segments."""
        return {"path": str(self.path) if self.path else None, "places": len(self), "model": self.identity,
                "n_bits": self.n_bits, "code_bytes": self.code_bytes, "float_descriptors": self.float_descriptors,
                "threshold": self.threshold, "calibration": self.calibration,
                "index": self.index.kind if self.index is not None else "exact",
                "segments": len(self._segments) + (1 if self._buf_n else 0)}


def now_iso() -> str:
    """Return the current UTC time as ISO 8601 (for the manifest)."""
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
