"""Per-place metadata from a CSV file (``--meta poses.csv``): pose/GPS columns joined to the frames.

The CSV has a header. Rows are joined to frames by the first key column present: ``path``/``file``/
``filename``/``image``/``name`` (matched against the frame's file path, its file name or its stem), or
``frame``/``index`` (the video frame index, or the frame's position for image files); without a key
column, row i belongs to frame i (the counts must agree). Values that parse as numbers are stored as
numbers (e.g. ``x``, ``y``, ``z``, ``lat``, ``lon``, ``yaw``), others as text. A frame without a row is an error.
"""

from __future__ import annotations

import csv
from pathlib import Path

from ..errors import HbvprError

PATH_KEYS = ("path", "file", "filename", "image", "name")
INDEX_KEYS = ("frame", "index")


def _value(text: str):
    text = text.strip()
    try:
        return int(text)
    except ValueError:
        pass
    try:
        return float(text)
    except ValueError:
        return text


class MetaTable:
    """A loaded metadata CSV; ``row_for(frame_meta, position) -> dict`` of the frame's extra columns."""

    def __init__(self, path):
        path = Path(path)
        try:
            with open(path, newline="", encoding="utf-8") as fh:
                reader = csv.DictReader(fh)
                fields = [f.strip() for f in (reader.fieldnames or [])]
                rows = [{k.strip(): v for k, v in r.items() if k is not None} for r in reader]
        except (OSError, UnicodeDecodeError, csv.Error) as exc:
            raise HbvprError(f"cannot read metadata CSV {path}: {getattr(exc, 'strerror', None) or exc}") from None
        if not fields:
            raise HbvprError(f"metadata CSV {path} has no header row")
        self.path = path
        lower = {f.lower(): f for f in fields}
        self.path_key = next((lower[k] for k in PATH_KEYS if k in lower), None)
        self.index_key = None if self.path_key else next((lower[k] for k in INDEX_KEYS if k in lower), None)
        key = self.path_key or self.index_key
        self.rows = [{k: _value(v or "") for k, v in r.items() if k != key} for r in rows]
        self._by_key = {}
        if key:
            for r, raw in zip(self.rows, rows):
                self._by_key[(raw.get(key) or "").strip()] = r

    def row_for(self, frame_meta: dict, position: int) -> dict:
        """Return the extra columns of the frame at ``position`` with metadata ``frame_meta``."""
        if self.path_key:
            p = frame_meta.get("path") or ""
            for cand in (p, Path(p).name, Path(p).stem):
                if cand in self._by_key:
                    return dict(self._by_key[cand])
            raise HbvprError(f"metadata CSV {self.path} has no row for {p}")
        if self.index_key:
            idx = frame_meta.get("frame", position)
            if str(idx) in self._by_key:
                return dict(self._by_key[str(idx)])
            raise HbvprError(f"metadata CSV {self.path} has no row for frame {idx}")
        if position >= len(self.rows):
            raise HbvprError(f"metadata CSV {self.path} has {len(self.rows)} rows, fewer than the frames")
        return dict(self.rows[position])
