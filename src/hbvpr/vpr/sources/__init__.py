"""Image sources: ``open_source(spec, options)`` -> a stream of :class:`Frame` (see ``base.py``).

Types, tried in ``SOURCE_MODULES`` order (the first whose ``accepts(spec)`` is true opens it):
``rosbag`` (a ROS 1 ``.bag``, a ROS 2 ``.db3``/``.mcap`` recording; needs ``topic``), ``video`` (a video file,
OpenCV), ``files`` (a folder, a glob pattern, a ``.txt`` list of paths).
A new type (e.g. ROS bags) is one module here with ``accepts`` and ``open``, added to ``SOURCE_MODULES``.
"""

from __future__ import annotations

import sys
import warnings
from importlib import import_module
from pathlib import Path

from ...errors import ConfigError, HbvprError
from .base import Frame, Source, SourceOptions, expected_length

SOURCE_MODULES = ["hbvpr.vpr.sources.rosbag", "hbvpr.vpr.sources.video", "hbvpr.vpr.sources.files"]

__all__ = ["Frame", "Source", "SourceOptions", "expected_length", "open_source", "iter_frames"]


def open_source(spec, options: SourceOptions | None = None) -> Source:
    """Open ``spec`` (a path or pattern) as a source; HbvprError if no source type takes it or it is empty."""
    options = (options or SourceOptions()).check()
    spec = str(spec)
    for name in SOURCE_MODULES:
        module = import_module(name)
        if module.accepts(spec):
            if name != "hbvpr.vpr.sources.rosbag" and (options.topic or options.positions_topic):
                raise ConfigError(f"topic/positions_topic apply to ROS bags only, and {spec} is not one",
                                  "topic", "positions_topic")
            return module.open(spec, options)
    if not Path(spec).exists():
        raise HbvprError(f"source not found: {spec}")
    raise HbvprError(f"cannot read {spec} as a source (a folder, a glob, a .txt list of paths, a video or a ROS bag)")


def iter_frames(source: Source, progress: bool = False, what: str = "frames"):
    """Yield the source's frames, with a tqdm progress bar when ``progress``; HbvprError if it yields none.

    While the bar is shown, warnings are written above it (``tqdm.write``), and the bar is cleared before an
    error leaves the loop, so a warning or ``hbvpr: error:`` line never runs into the bar's line.
    """
    if not progress:
        yield from _counted(source, iter(source))
        return
    from tqdm import tqdm

    bar = tqdm(iter(source), total=expected_length(source), desc=what, unit="frame", leave=False)
    shown = warnings.showwarning

    def above_bar(message, category, filename, lineno, file=None, line=None):
        bar.write(warnings.formatwarning(message, category, filename, lineno, line).rstrip("\n"), file=sys.stderr)

    warnings.showwarning = above_bar
    try:
        yield from _counted(source, bar)
    finally:
        warnings.showwarning = shown
        bar.close()  # leave=False: the bar's line is cleared


def _counted(source: Source, iterator):
    n = 0
    for frame in iterator:
        n += 1
        yield frame
    if n == 0:
        raise HbvprError(f"source {source.label} yields no frames")
