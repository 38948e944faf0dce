"""Per-place metadata from a CSV file (``--meta poses.csv``): pose/GPS columns joined to the frames.

The CSV (UTF-8, a byte-order mark is allowed) has a header. Rows are joined to frames by the first key
column present: ``path``/``file``/``filename``/``image``/``name`` (matched against the frame's file path, its
file name or its stem), or ``frame``/``index`` (the video frame index, or the frame's position for image
files); without a key column, row i belongs to frame i. Either way each frame has exactly one row: a frame
without a row, a row matched by two frames and a key given twice are errors. By key, a file may hold rows
for frames the selection skips (``--every``, ``--start``/``--stop``: a pose file of the whole route); by row
order the counts must agree, checked when the stream ends (``finish``), before anything is written.

Values that parse as numbers are stored as numbers (e.g. ``x``, ``y``, ``z``, ``lat``, ``lon``, ``yaw``),
others as text. Refused, naming the line and column: a non-finite number (``nan``, ``inf``, ``1e999``), an
integer outside int64, a control character (NUL, tab, newline inside a quoted field, ...), a line whose
cell count differs from the header's. Column names must be unique and may not be one of ``RESERVED`` (the
metadata hbvpr writes itself: ``path``, ``video``, ``frame``, ``timestamp_s``, ... ; a key column is not
stored, so ``path`` or ``frame`` may be the key). The file's size is bounded by ``limits.max_array_bytes``
(``--max-array-bytes``): parsed rows take about ``MEMORY_PER_FILE_BYTE`` times the file's bytes in memory.
"""

from __future__ import annotations

import csv
import math
import os
import re
from pathlib import Path

from .. import limits
from ..errors import HbvprError, printable
from ..fileio import bounded_lines

PATH_KEYS = ("path", "file", "filename", "image", "name")
INDEX_KEYS = ("frame", "index")
RESERVED = ("path", "video", "frame", "timestamp_s", "topic", "stamp_ns", "id", "score", "hits", "status",
            "correct", "candidate", "match_path", "latency_ms", "describe_ms", "search_ms")
MEMORY_PER_FILE_BYTE = 16  # measured: a 1M-row path,x,y CSV of 28 MiB peaks at 0.30 GB parsed (10.7 x its bytes)
_CONTROL = re.compile(r"[\x00-\x1f\x7f]")
_INT64 = 1 << 63


class MetaTable:
    """A loaded metadata CSV; ``row_for(frame_meta, position) -> dict`` of the frame's extra columns, then
    ``finish(n_frames)`` once the stream has ended (by row order: the counts must agree)."""

    def __init__(self, path):
        self.path = Path(path)
        self._check_size()
        self.rows: list[tuple] = []
        self._lines: list[int] = []
        self._by_key: dict[str, int] = {}
        self._user: dict[int, str] = {}
        try:
            with open(self.path, newline="", encoding="utf-8-sig") as fh:
                self._load(csv.reader(bounded_lines(fh, f"metadata CSV {self.path}")))
        except OSError as exc:
            raise HbvprError(f"cannot read metadata CSV {self.path}: {exc.strerror or exc}") from None
        except UnicodeDecodeError:
            raise HbvprError(f"metadata CSV {self.path} is not UTF-8 text") from None
        except csv.Error as exc:
            raise HbvprError(f"metadata CSV {self.path} is not a readable CSV file: {exc}") from None

    def _load(self, reader) -> None:
        """Read the header and the rows (converted as they are read: one parsed copy in memory)."""
        header = self._header([h.strip() for h in next(reader, [])])
        lower = {f.lower(): f for f in header}
        self.path_key = next((lower[k] for k in PATH_KEYS if k in lower), None)
        self.index_key = None if self.path_key else next((lower[k] for k in INDEX_KEYS if k in lower), None)
        key = self.path_key or self.index_key
        reserved = [f for f in header if f.lower() in RESERVED and f != key]
        if reserved:
            raise HbvprError(f"metadata CSV {self.path}: column {reserved[0]!r} is reserved (hbvpr stores "
                             f"{', '.join(RESERVED[:4])}, ... itself); rename it")
        k = header.index(key) if key else None
        self.columns = tuple(f for i, f in enumerate(header) if i != k)
        for cells in reader:
            if not cells or not "".join(cells).strip():
                continue
            lineno = reader.line_num
            if len(cells) != len(header):
                raise HbvprError(f"metadata CSV {self.path} line {lineno}: {len(cells)} cells, the header has "
                                 f"{len(header)}")
            if key:
                self._add_key(cells[k].strip(), key, lineno)
            self.rows.append(tuple(_value(c, lineno, col, self.path)
                                   for i, (c, col) in enumerate(zip(cells, header)) if i != k))
            self._lines.append(lineno)

    def _add_key(self, name: str, key: str, lineno: int) -> None:
        if name in self._by_key:
            raise HbvprError(f"metadata CSV {self.path} line {lineno}: {key} {printable(name, 80)!r} "
                             f"is also on line {self._lines[self._by_key[name]]}")
        self._by_key[name] = len(self.rows)

    def _check_size(self) -> None:
        try:
            size = os.stat(self.path).st_size
        except OSError as exc:
            raise HbvprError(f"cannot read metadata CSV {self.path}: {exc.strerror or exc}") from None
        lim = limits.current().max_array_bytes
        if size * MEMORY_PER_FILE_BYTE > lim:
            raise HbvprError(f"metadata CSV {self.path} is {limits.format_bytes(size)}: parsed, about "
                             f"{limits.format_bytes(size * MEMORY_PER_FILE_BYTE)}, above the limit of "
                             f"{limits.format_bytes(lim)} (max_array_bytes; --max-array-bytes or "
                             "HBVPR_MAX_ARRAY_BYTES)")

    def _header(self, header: list[str]) -> list[str]:
        """Return the header's column names; HbvprError for none, an unprintable or a repeated name."""
        if not header or not any(header):
            raise HbvprError(f"metadata CSV {self.path} has no header row")
        for i, name in enumerate(header):
            if not name or _CONTROL.search(name):
                raise HbvprError(f"metadata CSV {self.path} line 1: column {i + 1} has no printable name "
                                 f"({printable(name, 40)!r})")
            if name in header[:i]:
                raise HbvprError(f"metadata CSV {self.path} line 1: column {name!r} is given twice")
        return header

    def _take(self, i: int, frame: str) -> dict:
        if i in self._user:
            raise HbvprError(f"metadata CSV {self.path} line {self._lines[i]} matches two frames: "
                             f"{self._user[i]} and {frame}")
        self._user[i] = frame
        return dict(zip(self.columns, self.rows[i]))

    def row_for(self, frame_meta: dict, position: int) -> dict:
        """Return the extra columns of the frame at ``position`` with metadata ``frame_meta``."""
        if self.path_key:
            p = frame_meta.get("path") or ""
            for cand in (p, Path(p).name, Path(p).stem):
                if cand in self._by_key:
                    return self._take(self._by_key[cand], p)
            raise HbvprError(f"metadata CSV {self.path} has no row for {p}")
        if self.index_key:
            idx = frame_meta.get("frame", position)
            if str(idx) in self._by_key:
                return self._take(self._by_key[str(idx)], f"frame {idx}")
            raise HbvprError(f"metadata CSV {self.path} has no row for frame {idx}")
        if position >= len(self.rows):
            raise HbvprError(f"metadata CSV {self.path} has {len(self.rows)} rows, fewer than the frames")
        return self._take(position, f"frame {position}")

    def finish(self, n_frames: int) -> None:
        """Raise HbvprError when rows are joined by order and the stream's ``n_frames`` differ from the rows."""
        if not (self.path_key or self.index_key) and n_frames != len(self.rows):
            raise HbvprError(f"metadata CSV {self.path} has {len(self.rows)} rows for {n_frames} frames (without "
                             "a path/file/name or frame column, row i belongs to frame i: the counts must agree)")


def _value(text: str, lineno: int, column: str, path: Path):
    """Return a cell as int, float or text; HbvprError naming the line and column for a value refused."""
    if _CONTROL.search(text):
        raise HbvprError(f"metadata CSV {path} line {lineno}, column {column!r}: control character "
                         f"{printable(text, 40)!r}")
    text = text.strip()
    try:
        value = int(text)
    except ValueError:
        pass
    else:
        if not -_INT64 <= value < _INT64:
            raise HbvprError(f"metadata CSV {path} line {lineno}, column {column!r}: {text[:40]} is out of range "
                             "(integers must fit int64)")
        return value
    try:
        value = float(text)
    except ValueError:
        return text
    if not math.isfinite(value):
        raise HbvprError(f"metadata CSV {path} line {lineno}, column {column!r}: {text[:40]!r} is not a finite "
                         "number")
    return value
