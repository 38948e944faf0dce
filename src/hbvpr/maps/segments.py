"""``SegmentStore``: a map's places (codes, optional floats, metadata) in segments plus a growing buffer.

Places have ids 0, 1, 2, ... in the order they were added. Saved places live in read-only (usually
memory-mapped) ``Segment`` s, one per save/append; new places go to an in-memory buffer until
``seal_pending`` turns it into a segment (after persistence wrote it). This is the interface ``persist``
uses to read and rebuild a map; ``map.Map`` is the facade users see.
"""

from __future__ import annotations

import numpy as np

from ..errors import HbvprError


class Segment:
    """Places ``first_id .. first_id + n - 1``: codes uint8 [n, W], floats float32 [n, D] or None, metadata.

    ``meta_rows``: one dict per place, or None with ``meta_loader()`` returning the metadata columns
    ``{name: [value per place]}`` on first use (read lazily from the map file).
    """

    def __init__(self, first_id: int, codes, floats=None, meta_rows=None, meta_loader=None):
        self.first_id, self.codes, self.floats = int(first_id), codes, floats
        self._rows, self._loader = meta_rows, meta_loader

    @property
    def n(self) -> int:
        """Number of places."""
        return len(self.codes)

    def rows(self) -> list:
        """Return the metadata dicts, one per place (loaded on first use)."""
        if self._rows is None:
            columns = self._loader() if self._loader is not None else {}
            names = list(columns)
            self._rows = [{k: columns[k][i] for k in names if columns[k][i] is not None} for i in range(self.n)]
        return self._rows


class SegmentStore:
    """Segments + a growing buffer of places with ``code_bytes``-byte codes (see the module docstring)."""

    def __init__(self, code_bytes: int, float_descriptors: bool = False):
        self.code_bytes, self.float_descriptors = int(code_bytes), bool(float_descriptors)
        self.segments: list[Segment] = []
        self._codes = np.zeros((0, self.code_bytes), np.uint8)
        self._floats = None
        self._meta: list[dict] = []
        self._n = 0

    def __len__(self) -> int:
        return sum(s.n for s in self.segments) + self._n

    @property
    def n_pending(self) -> int:
        """Number of places in the buffer (added since the last ``seal_pending``)."""
        return self._n

    def append_segment(self, segment: Segment) -> None:
        """Add a saved segment after the others; HbvprError when the buffer is not empty or ids do not follow."""
        if self._n:
            raise HbvprError("cannot add a segment while unsaved places are buffered")
        if segment.first_id != len(self):
            raise HbvprError(f"segment starts at place {segment.first_id}, expected {len(self)}")
        if segment.codes.ndim != 2 or segment.codes.shape[1] != self.code_bytes:
            raise HbvprError(f"segment codes must be uint8 [n, {self.code_bytes}], got {segment.codes.shape}")
        self.segments.append(segment)

    def add(self, codes_bits: np.ndarray, floats: np.ndarray | None, meta: list[dict]) -> np.ndarray:
        """Buffer places: codes uint8 [n, W], floats float32 [n, D] (float maps), one dict each; return ids."""
        n = len(codes_bits)
        need = self._n + n
        if need > len(self._codes):
            cap = max(need, 2 * len(self._codes), 64)
            grown = np.zeros((cap, self.code_bytes), np.uint8)
            grown[: self._n] = self._codes[: self._n]
            self._codes = grown
            if self.float_descriptors:
                gf = np.zeros((cap, floats.shape[1]), np.float32)
                if self._floats is not None:
                    gf[: self._n] = self._floats[: self._n]
                self._floats = gf
        first = len(self)
        self._codes[self._n : need] = codes_bits
        if self.float_descriptors:
            self._floats[self._n : need] = floats
        self._meta.extend(meta)
        self._n = need
        return np.arange(first, first + n, dtype=np.int64)

    def pending(self):
        """Return (first_id, codes, floats, rows) of the buffered places, or None when there are none."""
        if self._n == 0:
            return None
        floats = self._floats[: self._n] if self.float_descriptors else None
        return len(self) - self._n, self._codes[: self._n], floats, self._meta[: self._n]

    def seal_pending(self) -> None:
        """Turn the buffered places into an (in-memory) segment (after they were written to the file)."""
        pend = self.pending()
        if pend is not None:
            first, codes, floats, rows = pend
            seg = Segment(first, codes.copy(), None if floats is None else floats.copy(), list(rows))
            self._codes = np.zeros((0, self.code_bytes), np.uint8)
            self._floats, self._meta, self._n = None, [], 0
            self.segments.append(seg)

    def code_blocks(self, start: int = 0, stop: int | None = None):
        """Yield (first_id, codes uint8 [n, W]) blocks covering places [start, stop) in id order."""
        stop = len(self) if stop is None else min(int(stop), len(self))
        first = 0
        for seg in self.segments:
            first = seg.first_id
            if first >= stop:
                return
            a = max(0, start - first)
            if a < seg.n:
                yield first + a, seg.codes[a : stop - first]
        first = len(self) - self._n
        if stop > first:
            a = max(0, start - first)
            if a < stop - first:
                yield first + a, self._codes[a : stop - first]

    def codes(self, ids) -> np.ndarray:
        """Return uint8 [len(ids), W]: the codes of the given place ids (each 0 <= id < len)."""
        ids = np.asarray(ids, np.int64)
        out = np.empty((len(ids), self.code_bytes), np.uint8)
        for first, block in self.code_blocks():
            sel = (ids >= first) & (ids < first + len(block))
            out[sel] = block[ids[sel] - first]
        return out

    def meta(self, place_id: int) -> dict:
        """Return a copy of one place's metadata dict; HbvprError when there is no such place."""
        place_id = int(place_id)
        if not 0 <= place_id < len(self):
            raise HbvprError(f"no place {place_id} in a map of {len(self)} places")
        for seg in self.segments:
            if place_id < seg.first_id + seg.n:
                return dict(seg.rows()[place_id - seg.first_id])
        return dict(self._meta[place_id - (len(self) - self._n)])
