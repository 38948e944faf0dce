"""Image positions in metres for ground truth by distance: UTM in file names, or a CSV of positions.

- **File names** (VPR-methods-evaluation / gmberton's dataset layout): ``@UTM_east@UTM_north@...@.jpg``;
  the east and north fields are the 2nd and 3rd ``@``-separated fields of the file name
  (``name.split("@")[1:3]``), as ``test_dataset.py`` reads them.
- **CSV** (``--gt-positions FILE.csv``): one row per image, ``name,x,y`` (metres; UTM east/north or any
  local metric frame). A header row may name the columns (``name``/``image``/``file``, ``x``/``east``/
  ``utm_east``/``easting``, ``y``/``north``/``utm_north``/``northing``, any order, extra columns ignored).
  A row's name is matched to an image as ``folder/file`` (its parent folder's name and file name), else
  the file name, else the file stem, so one file can hold the positions of both folders.

:func:`hbvpr.vpr.groundtruth.gt_from_positions` turns the positions into ground truth.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import HbvprError
from ..fileio import csv_records

_NAME_COLUMNS = ("name", "image", "file", "filename", "path")
_X_COLUMNS = ("x", "east", "utm_east", "easting", "e")
_Y_COLUMNS = ("y", "north", "utm_north", "northing", "n")


def utm_from_names(paths) -> np.ndarray:
    """Return float64 [n, 2] (east, north) parsed from ``@UTM_east@UTM_north@`` in each file name."""
    out = np.zeros((len(paths), 2), dtype=np.float64)
    for i, p in enumerate(paths):
        fields = Path(p).name.split("@")
        try:
            out[i] = float(fields[1]), float(fields[2])
        except (IndexError, ValueError):
            raise HbvprError(
                f"{Path(p).name}: no UTM position in the file name (expected '@UTM_east@UTM_north@...', as in "
                "VPR-methods-evaluation; or give --gt-positions FILE.csv)") from None
        if not np.all(np.isfinite(out[i])):
            raise HbvprError(f"{Path(p).name}: UTM position is not finite")
    return out


def _columns(row: list[str], path: Path) -> tuple[int, int, int] | None:
    cells = [c.strip().lower() for c in row]

    def find(names):
        return next((i for i, c in enumerate(cells) if c in names), None)

    cols = find(_NAME_COLUMNS), find(_X_COLUMNS), find(_Y_COLUMNS)
    if all(c is None for c in cols):
        return None
    if any(c is None for c in cols):
        raise HbvprError(f"positions {path} line 1: a header needs a name column ({', '.join(_NAME_COLUMNS)}), "
                         f"an x column ({', '.join(_X_COLUMNS)}) and a y column ({', '.join(_Y_COLUMNS)})")
    return cols


def read_positions_csv(path) -> dict[str, tuple[float, float]]:
    """Return {name: (x, y)} from a positions CSV (format in the module docstring)."""
    path = Path(path)
    if not path.is_file():
        raise HbvprError(f"positions file not found: {path}")
    table: dict[str, tuple[float, float]] = {}
    cols = (0, 1, 2)
    first = True
    for lineno, row in csv_records(path, "positions"):
        if first:
            first = False
            header = _columns(row, path)
            if header is not None:
                cols = header
                continue
        if len(row) <= max(cols):
            raise HbvprError(f"positions {path} line {lineno}: expected name,x,y")
        try:
            xy = float(row[cols[1]]), float(row[cols[2]])
        except ValueError:
            raise HbvprError(f"positions {path} line {lineno}: x and y must be numbers (metres), got "
                             f"{row[cols[1]].strip()[:40]!r}, {row[cols[2]].strip()[:40]!r}") from None
        if not all(np.isfinite(xy)):
            raise HbvprError(f"positions {path} line {lineno}: position is not finite")
        table[row[cols[0]].strip()] = xy
    return table


def positions_for(paths, table: dict[str, tuple[float, float]], source: str) -> np.ndarray:
    """Return float64 [n, 2] positions of ``paths`` looked up in ``table`` (folder/name, name, then stem)."""
    out = np.zeros((len(paths), 2), dtype=np.float64)
    for i, p in enumerate(paths):
        p = Path(p)
        for key in (f"{p.parent.name}/{p.name}", p.name, p.stem):
            if key in table:
                out[i] = table[key]
                break
        else:
            raise HbvprError(f"positions {source} has no row for image {p.parent.name}/{p.name} "
                             f"(looked up as '{p.parent.name}/{p.name}', '{p.name}' and '{p.stem}')")
    return out


def image_positions(query_paths, ref_paths, positions_csv=None) -> tuple[np.ndarray, np.ndarray]:
    """Return (query_xy [n_query, 2], ref_xy [n_ref, 2]) from ``positions_csv`` or from UTM file names."""
    if positions_csv is None:
        return utm_from_names(query_paths), utm_from_names(ref_paths)
    table = read_positions_csv(positions_csv)
    return positions_for(query_paths, table, str(positions_csv)), positions_for(ref_paths, table, str(positions_csv))
