"""``Map``: a persistent place map (codes, optional floats, metadata, model identity, threshold, backend).

>>> m = Map.create("HB12-FN", threads=1)
>>> ids = m.add(["a.jpg", rgb_uint8])                 # paths, RGB uint8 arrays or source Frames
>>> hits = m.query(rgb_uint8, k=5)                    # [Match(id, score, meta), ...], best first
>>> m.save("office.hbmap"); m = Map.open("office.hbmap"); m.add(more); m.append_to()

The facade over three parts: the places (``segments.SegmentStore``: ids 0, 1, 2, ... in the order added,
saved places memory-mapped, new ones buffered until ``append_to``), the describer (``describe``), and
search through a backend (``maps.backends``: the map's stored one, or ``exact`` attached to the places).
Scores are the binary similarity ``1 - 2 * hamming / D`` (``vpr.hamming``). Persistence: ``persist``.
"""

from __future__ import annotations

import inspect
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import HbvprError
from ..vpr.hamming import similarity_from_distance
from . import backends
from .backends.base import SearchParams
from .config import MapBuildConfig, MapQueryConfig
from ..vpr.describers.base import descriptor_dim
from .describe import check_identity, identity_of, iter_described, load_describer
from .segments import SegmentStore


@dataclass
class Match:
    """One search hit: place ``id``, ``score`` (similarity, higher = more similar), ``meta`` dict."""

    id: int
    score: float
    meta: dict


class Map:
    """A place map (see the module docstring). Create with ``Map.create`` or ``Map.open``.

    Public state that ``persist`` reads and sets: ``places`` (the SegmentStore), ``n_saved`` (places already
    in the file at ``path``), ``settings_changed`` (threshold or backend changed since the last write).
    """

    def __init__(self, identity: dict, n_bits: int, *, threads: int = MapBuildConfig.threads,
                 float_descriptors: bool = MapBuildConfig.float_descriptors, describer=None,
                 path: Path | None = None):
        self.identity, self.n_bits, self.threads = identity, int(n_bits), int(threads)
        self.code_bytes = -(-self.n_bits // 64) * 8
        self.float_descriptors = bool(float_descriptors)
        self.path = path
        self.threshold: float | None = None
        self.calibration: dict | None = None
        self.places = SegmentStore(self.code_bytes, self.float_descriptors)
        self.n_saved = 0
        self.settings_changed = False
        self.backend = None  # the stored search backend (maps.backends), None = exact scan of the places
        self._describer = describer
        self._in_memory: dict = {}  # backends made for a search by name, not stored: kind -> Backend

    # -- construction ---------------------------------------------------------------------------------
    @classmethod
    def create(cls, model: str = MapBuildConfig.model, threads: int = MapBuildConfig.threads,
               float_descriptors: bool = MapBuildConfig.float_descriptors) -> "Map":
        """Return an empty map for ``model`` (a BNN name or model file; defaults: ``config.MapBuildConfig``)."""
        describer = load_describer(model, threads)
        n_bits = descriptor_dim(describer)
        return cls(identity_of(describer), n_bits, threads=threads, float_descriptors=float_descriptors,
                   describer=describer)

    @classmethod
    def open(cls, path, threads: int = MapBuildConfig.threads, verify: bool | None = None) -> "Map":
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
        return len(self.places)

    @property
    def n_places(self) -> int:
        """Number of places."""
        return len(self.places)

    def code_blocks(self, stop: int | None = None):
        """Yield (first_id, codes uint8 [n, W]) blocks covering places [0, stop) in id order."""
        return self.places.code_blocks(0, stop)

    def codes(self, ids) -> np.ndarray:
        """Return uint8 [len(ids), W]: the codes of the given place ids."""
        return self.places.codes(ids)

    def meta(self, place_id: int) -> dict:
        """Return the metadata dict of one place (``path`` or ``video`` + ``frame``, ``timestamp_s``, ...)."""
        return self.places.meta(place_id)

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
        return self.places.add(codes_bits, floats, meta)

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
    def search_backend(self, kind: str | None = None, **options):
        """Return the backend for ``kind``, holding every place (new ones are added first).

        None or "auto": the stored backend, else ``exact``; the stored backend's kind: it; "exact": the
        exact scan of the places; another kind: one built in memory over the places on first use (kept
        for the map's lifetime, not saved: ``build_index`` stores one). ``options``: the backend's own
        (a backend with options is always made anew).
        """
        if kind in (None, "auto"):
            kind = self.backend.kind if self.backend is not None else "exact"
        if self.backend is not None and kind == self.backend.kind and not options:
            backend = self.backend
        elif kind in self._in_memory and not options:
            backend = self._in_memory[kind]
        else:
            backend = self._new_backend(kind, options)
            if not options:
                self._in_memory[kind] = backend
        if hasattr(backend, "threads"):
            backend.threads = self.threads
        return self._sync(backend)

    def _new_backend(self, kind: str, options: dict):
        cls = backends.backend_class(kind)
        if "threads" in inspect.signature(cls).parameters:
            options = {"threads": self.threads, **options}
        backend = backends.get_backend(kind, self.code_bytes * 8, **options)
        if hasattr(backend, "attach"):
            backend.attach(self.places)
        return backend

    def use_backend(self, kind: str, **options):
        """Make backend ``kind`` with ``options`` (e.g. a remote one's address) for searches by that name."""
        self._in_memory[kind] = self._new_backend(kind, options)
        return self.search_backend(kind)

    def forget_backends(self) -> None:
        """Drop the stored backend and those made in memory (the map then searches exactly)."""
        self.backend = None
        self._in_memory.clear()
        self.settings_changed = True

    def _sync(self, backend):
        """Add the places the backend lacks. An empty one is built: one reading the map in place (``attach``:
        exact, twostage, which learns from every segment itself) on the first segment, then the rest added;
        one keeping its own copy (faiss) over all places in one call (the segments concatenated), so what
        it learns (faiss-ivf's lists) comes from the whole map."""
        have, n = int(backend.stats()["n"]), len(self)
        if have > n:
            raise HbvprError(f"the map's {backend.kind} backend holds {have} places, more than the map's {n}")
        if have == 0 and n > 0:
            blocks = [block for _, block in self.places.code_blocks()]
            if len(blocks) > 1 and not hasattr(backend, "attach"):
                blocks = [np.concatenate(blocks)]
            backend.build(blocks[0], np.arange(len(blocks[0]), dtype=np.int64))
            have = len(blocks[0])
        for first, block in self.places.code_blocks(have):
            backend.add(block, np.arange(first, first + len(block), dtype=np.int64))
        return backend

    def search(self, query_bits: np.ndarray, k: int = MapQueryConfig.k, stop: int | None = None,
               backend: str | None = None, params: SearchParams | None = None):
        """Return (ids int64 [n_q, k], hamming int64 [n_q, k]) of packed queries uint8 [n_q, W].

        Ordered by (hamming asc, id asc); missing places: id -1, hamming ``n_bits + 1`` (``backends.base``).
        ``stop``: only places with id < stop are candidates. ``backend``: see ``search_backend``.
        """
        query_bits = np.atleast_2d(np.asarray(query_bits, np.uint8))
        n = len(self)
        stop = n if stop is None else max(0, min(int(stop), n))
        b = self.search_backend(backend)
        from .search import numba_threads

        with numba_threads(self.threads):
            ids, dist = b.search(query_bits, int(k) + (n - stop), params)
        if stop < n:
            from .backends.base import order_results

            keep = ids < stop
            ids, dist = order_results(np.where(keep, ids, -1), dist, int(k), self.code_bytes * 8)
        return ids, dist

    def search_bits(self, query_bits: np.ndarray, k: int = MapQueryConfig.k, stop: int | None = None,
                    backend: str = "auto", params: SearchParams | None = None):
        """Return (scores float32 [n_q, k'], ids int64 [n_q, k']) of packed queries uint8 [n_q, W].

        k' = min(k, candidates): the places ``search`` found (no padding); ``score = 1 - 2 hamming / D``.
        """
        ids, dist = self.search(query_bits, k, stop, backend, params)
        found = int((ids >= 0).sum(1).max()) if ids.size else 0
        ids, dist = ids[:, :found], dist[:, :found]
        return similarity_from_distance(dist, self.n_bits), ids

    def hamming_row(self, query_bits: np.ndarray, stop: int | None = None, out=None) -> np.ndarray:
        """Return int32 [stop]: Hamming distances of one packed query to places [0, stop) (the whole row)."""
        from ..vpr.hamming import hamming_row
        from .search import numba_threads

        stop = len(self) if stop is None else min(int(stop), len(self))
        out = np.empty(stop, np.int32) if out is None else out[:stop]
        with numba_threads(self.threads):
            for first, block in self.code_blocks(stop):
                hamming_row(query_bits, block, out[first : first + len(block)])
        return out

    def query(self, image, k: int = MapQueryConfig.k, backend: str | None = None) -> list[Match]:
        """Return the k best places for one image (path, RGB uint8 array or Frame), best first."""
        codes, _, _ = next(iter(self.describe([image])))
        scores, ids = self.search_bits(codes, k, backend=backend)
        return [Match(int(i), float(s), self.meta(int(i))) for s, i in zip(scores[0], ids[0])]

    # -- settings and persistence ----------------------------------------------------------------------
    def set_threshold(self, threshold: float, calibration: dict | None = None) -> None:
        """Store the loop-closure threshold (and the calibration that chose it) with the map."""
        self.threshold = float(threshold)
        self.calibration = calibration
        self.settings_changed = True

    def build_index(self, kind: str = "faiss-hnsw", **options) -> None:
        """Build backend ``kind`` over all places and store it with the map (on save/append); "exact": none."""
        if kind == "exact":
            self.backend = None
        else:
            self.backend = None
            self._in_memory.pop(kind, None)
            self.backend = self._sync(self._new_backend(kind, options))
        self.settings_changed = True

    def index_state(self):
        """Return (kind, params, n, data bytes) of the stored backend (all places added first), or None."""
        if self.backend is None:
            return None
        self._sync(self.backend)
        data = self.backend.to_bytes() if hasattr(self.backend, "to_bytes") else _saved_bytes(self.backend)
        stats = self.backend.stats()
        return self.backend.kind, dict(stats.get("params") or {}), int(stats["n"]), data

    def restore_index(self, kind: str, params: dict, n: int, data: bytes) -> None:
        """Set the stored backend from ``index_state`` output (read from the map file)."""
        cls = backends.backend_class(kind)
        backend = cls.from_bytes(data, self.code_bytes * 8, **params) if hasattr(cls, "from_bytes") else \
            _loaded(cls, data, self.code_bytes * 8)
        if hasattr(backend, "attach"):
            backend.attach(self.places)
        if int(backend.stats()["n"]) != int(n):
            raise HbvprError(f"the map's {kind} backend holds {backend.stats()['n']} places, expected {n}")
        self.backend = backend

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
                "index": self.backend.kind if self.backend is not None else "exact",
                "segments": len(self.places.segments) + (1 if self.places.n_pending else 0)}


def _saved_bytes(backend) -> bytes:
    """Return what ``backend.save`` writes (backends without ``to_bytes``, e.g. a remote handle)."""
    import tempfile

    with tempfile.TemporaryDirectory(prefix="hbvpr-backend-") as tmp:
        backend.save(Path(tmp) / "backend")
        written = list(Path(tmp).iterdir())  # the backend may have added a suffix (numpy's .npz)
        if len(written) != 1 or not written[0].is_file():
            raise HbvprError(f"the {backend.kind} backend's save() wrote {len(written)} files, expected one")
        return written[0].read_bytes()


def _loaded(cls, data: bytes, n_bits: int):
    """Return ``cls.load`` of ``data`` written to a temporary file (backends without ``from_bytes``)."""
    import tempfile

    with tempfile.TemporaryDirectory(prefix="hbvpr-backend-") as tmp:
        path = Path(tmp) / "backend"
        path.write_bytes(data)
        return cls.load(path, n_bits)
