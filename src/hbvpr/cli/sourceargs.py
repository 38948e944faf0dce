"""Source arguments shared by every command that reads a SOURCE (folder, glob, list file, video, ...)."""

from __future__ import annotations

import json
from pathlib import Path

from ..errors import HbvprError
from ._options import add_config_options, config_from_args


def add_source_arguments(p) -> None:
    """Add the fields of ``SourceOptions`` (``--every``, ``--start``, ``--stop``, ``--topic``, ``--positions-topic``,
    ``--skip-bad-images``) and ``--quiet`` to a parser."""
    from ..vpr.sources.base import SOURCE_GROUP, SourceOptions

    groups = add_config_options(p, SourceOptions)
    groups[SOURCE_GROUP].add_argument("--quiet", "-q", action="store_true", help="no progress bar")


def open_source_from_args(spec, args):
    """Open SOURCE with the selection options of ``args`` (a progress bar unless ``--quiet``)."""
    from ..vpr.sources import SourceOptions, open_source

    return open_source(spec, config_from_args(SourceOptions, args, progress=not args.quiet))


def frames_from_args(spec, args, what: str, meta_csv: Path | None = None):
    """Return (source, frame iterator with progress bar and the --meta CSV columns joined)."""
    from ..maps.describe import frame_meta
    from ..vpr.sources import iter_frames

    source = open_source_from_args(spec, args)
    frames = iter_frames(source, progress=not args.quiet, what=what)
    if meta_csv is None:
        return source, frames
    from ..maps.meta import MetaTable

    table = MetaTable(meta_csv)

    def joined():
        n = 0
        for frame in frames:
            frame.meta.update(table.row_for(frame_meta(frame, frame.index), frame.index))
            n = frame.index + 1  # frames skipped as unreadable keep their rows
            yield frame
        table.finish(n)  # by row order the counts must agree: checked before anything is written

    return source, joined()


def write_json(path: Path, obj) -> None:
    """Write ``obj`` as indented JSON atomically; HbvprError if it cannot be written."""
    from ..fileio import atomic_write

    with atomic_write(path, "JSON output") as fh:
        fh.write(json.dumps(obj, indent=2, allow_nan=False, default=_plain).encode())


def _plain(value):
    import numpy as np

    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating):
        return float(value)
    raise HbvprError(f"cannot write {type(value).__name__} to JSON")
