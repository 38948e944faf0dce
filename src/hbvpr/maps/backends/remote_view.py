"""``RemoteMapView``: a ``Map`` whose published places are searched in a remote backend (Milvus).

The view stands in for a ``Map`` wherever one is searched (``map query``'s ``query_stream``, ``LoopCloser``,
``calibrate``): places ``0 .. n_remote - 1`` are the remote collection's (``backend.search``), places a
run adds after them (``loop`` and ``calibrate`` add every frame) live in the local map and are scanned
exactly (``vpr.hamming.hamming_row`` / ``topk``); every other attribute is the local map's.

- ``search_bits``: the remote top-k merged with the local top-k by (hamming, id): exact when the backend
  is (Milvus ``flat``).
- ``hamming_row``: whole rows (the sequence score and contrast normalisation need every place): the
  remote part is read in pages of at most ``MAX_TOPK`` (Milvus's top-k cap) consecutive ids, one search
  per page with ``k`` = the page's size and the filter ``a <= id < b``, so any number of published
  places; an approximate backend that misses a place of a page is an HbvprError, never a silently
  wrong row.
- ``meta``: metadata rows of published places come from the collection (fetched in batches, cached).

``growing=True`` (loop, calibrate): the local map must hold the published places (same count), so the
ids of the places the run adds follow the collection's.
"""

from __future__ import annotations

import numpy as np

from ...errors import HbvprError
from ...vpr.hamming import hamming_row, similarity_from_distance, topk
from ..search import numba_threads

META_BATCH = 1024


class RemoteMapView:
    """A local map ``m`` with its first ``n_remote`` places searched in ``backend`` (module docstring)."""

    def __init__(self, m, backend, growing: bool = False):
        self._map, self.backend = m, backend
        backend.identity = dict(m.identity) if backend.identity is None else backend.identity
        backend.check()
        self.n_remote = int(backend.stats()["n"])
        if growing and self.n_remote != len(m):
            raise HbvprError(f"{backend.where()} holds {self.n_remote} places, the map {len(m)}: publish this map "
                             "(hbvpr map publish --replace) before running it against the collection")
        self.growing = bool(growing)
        self._meta: dict[int, dict] = {}

    def __getattr__(self, name):
        return getattr(self._map, name)

    def __len__(self) -> int:
        return self.n_remote + (len(self._map) - self.n_remote if self.growing else 0)

    @property
    def n_places(self) -> int:
        """Number of places (published + added by this run)."""
        return len(self)

    def _local_blocks(self, start: int, stop: int):
        """Yield (first_id, codes) of the local places [start, stop)."""
        return self._map.places.code_blocks(start, stop)

    def search_bits(self, query_bits: np.ndarray, k: int = 5, stop: int | None = None, backend: str = "auto",
                    params=None):
        """Return (scores float32 [n_q, k'], ids int64 [n_q, k']) among places < stop, as ``Map.search_bits``."""
        query_bits = np.atleast_2d(np.asarray(query_bits, np.uint8))
        stop = len(self) if stop is None else min(int(stop), len(self))
        remote = min(stop, self.n_remote)
        parts_i, parts_d = [], []
        if remote > 0:
            ids, dist = self.backend.search(query_bits, k, params, stop=remote if remote < self.n_remote else None)
            parts_i.append(ids)
            parts_d.append(dist)
        with numba_threads(self._map.threads):
            for first, block in self._local_blocks(self.n_remote, stop):
                d, i = topk(query_bits, block, k)
                parts_i.append(i + first)
                parts_d.append(d.astype(np.int64))
        if not parts_i:
            return np.zeros((len(query_bits), 0), np.float32), np.zeros((len(query_bits), 0), np.int64)
        ids, dist = np.concatenate(parts_i, 1), np.concatenate(parts_d, 1)
        big = np.iinfo(np.int64).max
        order = np.lexsort((np.where(ids < 0, big, ids), np.where(ids < 0, big, dist)), axis=-1)
        ids, dist = np.take_along_axis(ids, order, 1), np.take_along_axis(dist, order, 1)
        width = min(int(k), int((ids >= 0).sum(axis=1).min()))  # an approximate backend may find fewer
        return similarity_from_distance(dist[:, :width], self._map.n_bits), ids[:, :width]

    def hamming_row(self, query_bits: np.ndarray, stop: int | None = None, out=None) -> np.ndarray:
        """Return int32 [stop]: Hamming distances of one packed query to places [0, stop) (module docstring)."""
        from . import milvus

        stop = len(self) if stop is None else min(int(stop), len(self))
        out = np.empty(stop, np.int32) if out is None else out[:stop]
        remote = min(stop, self.n_remote)
        query = np.asarray(query_bits, np.uint8)[None, :]
        for a in range(0, remote, milvus.MAX_TOPK):  # pages of ids: Milvus returns at most MAX_TOPK per search
            b = min(remote, a + milvus.MAX_TOPK)
            ids, dist = self.backend.search(query, b - a, start=a, stop=b)
            found = ids[0] >= 0
            got = ids[0][found]
            if len(got) != b - a or len(np.unique(got)) != b - a or got.min() < a or got.max() >= b:
                raise HbvprError(f"{self.backend.where()} returned {len(got)} of the {b - a} places with ids "
                                 f"{a}-{b - 1} (an approximate index, or places missing from the collection)")
            out[got] = dist[0][found]
        with numba_threads(self._map.threads):
            for first, block in self._local_blocks(self.n_remote, stop):
                hamming_row(query_bits, block, out[first : first + len(block)])
        return out

    def meta(self, place_id: int) -> dict:
        """Return the metadata dict of one place (published places: from the collection)."""
        place_id = int(place_id)
        if not 0 <= place_id < len(self):
            raise HbvprError(f"no place {place_id} in a map of {len(self)} places")
        if place_id >= self.n_remote:
            return self._map.meta(place_id)
        if place_id not in self._meta:
            ids = np.arange(place_id, min(place_id + META_BATCH, self.n_remote), dtype=np.int64)
            self._meta.update(zip(ids.tolist(), self.backend.meta(ids)))
        return dict(self._meta[place_id])
