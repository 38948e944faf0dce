"""Source arguments shared by every command that reads a SOURCE (folder, glob, list file, video, ...)."""

from __future__ import annotations

import json
from pathlib import Path

from ..errors import HbvprError


def add_source_arguments(p) -> None:
    """Add ``--every``, ``--start``, ``--stop``, ``--topic``, ``--positions-topic``, ``--skip-bad-images``,
    ``--quiet`` to a parser."""
    g = p.add_argument_group("source (a folder, a glob, a .txt list of image paths, a video file, or a ROS bag)")
    g.add_argument("--every", type=int, default=1, metavar="N", help="keep every N-th frame (default 1)")
    g.add_argument("--start", type=float, default=None, metavar="T",
                   help="first frame: seconds for a video or bag, 0-based position for image lists")
    g.add_argument("--stop", type=float, default=None, metavar="T",
                   help="end (exclusive): seconds for a video or bag, position for image lists")
    g.add_argument("--topic", metavar="TOPIC",
                   help="ROS bag: the image topic (sensor_msgs/Image or CompressedImage; hbvpr bag info lists them)")
    g.add_argument("--positions-topic", metavar="TOPIC",
                   help="ROS bag: odometry/pose/NavSatFix topic; positions (metres) become each frame's x, y")
    g.add_argument("--skip-bad-images", action="store_true",
                   help="skip image files and video frames that do not decode (a warning each) instead of failing")
    g.add_argument("--quiet", "-q", action="store_true", help="no progress bar")


def open_source_from_args(spec, args):
    """Open SOURCE with the selection options of ``args``."""
    from ..vpr.sources import SourceOptions, open_source

    return open_source(spec, SourceOptions(every=args.every, start=args.start, stop=args.stop,
                                           progress=not args.quiet, topic=args.topic,
                                           positions_topic=args.positions_topic,
                                           skip_bad_images=args.skip_bad_images))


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
