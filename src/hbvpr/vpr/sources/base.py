"""Frames and sources: the one protocol every image source implements (folder, glob, list, video, ...).

A *source* is an iterable of :class:`Frame` in traversal order with ``len()`` (the number of frames it will
yield when known in advance, else None via :func:`expected_length`), a ``label`` for messages and a
``close()``. Adding a source type = one module in this package with ``accepts(spec) -> bool`` and
``open(spec, options) -> Source``, named in ``SOURCE_MODULES`` of ``__init__.py`` (checked in order).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterator, Protocol

import numpy as np

from ...errors import ConfigError
from ...settings import option


@dataclass
class Frame:
    """One image of a source.

    ``image`` RGB uint8 [H, W, 3]; ``index`` position in the source's selected frames (0, 1, ...);
    ``path`` the image file (None for video/bag frames); ``video`` the container file and ``frame_index``
    the frame number inside it (None for image files); ``timestamp_s`` seconds in the source's time
    (video position, bag time) or None; ``meta`` further per-frame values (str/int/float), e.g. a topic.
    """

    image: np.ndarray
    index: int
    path: str | None = None
    video: str | None = None
    frame_index: int | None = None
    timestamp_s: float | None = None
    meta: dict = field(default_factory=dict)

    @property
    def name(self) -> str:
        """Return the frame's display name: its path, or ``video#frame_index``."""
        if self.path is not None:
            return self.path
        return f"{self.video}#{self.frame_index}"


SOURCE_GROUP = "source (a folder, a glob, a .txt list of image paths, a video file, or a ROS bag)"


@dataclass(frozen=True)
class SourceOptions:
    """Frame selection shared by every source type (the CLI's source options are these fields).

    ``every``: keep every N-th frame (N >= 1) of the range; ``start``/``stop``: the range, in seconds of the
    source's time for timed sources (video, bag) and as 0-based positions (stop exclusive) for image lists;
    None = from the beginning / to the end. ``progress``: show a progress bar on long work (library only: the
    CLI shows one unless ``--quiet``). ROS bags only:
    ``topic`` the image topic (required for a bag), ``positions_topic`` an odometry/pose/NavSatFix topic whose
    positions (metres) are interpolated to each frame and stored as its ``x``, ``y`` metadata.
    ``skip_bad_images``: an image file or video frame that does not decode is skipped with a warning
    instead of ending the stream with an error. :meth:`check` raises ``ConfigError`` naming the field.
    """

    every: int = option(1, "keep every N-th frame", metavar="N", group=SOURCE_GROUP)
    start: float | None = option(None, "first frame: seconds for a video or bag, 0-based position for image lists",
                                 type=float, metavar="T", group=SOURCE_GROUP)
    stop: float | None = option(None, "end (exclusive): seconds for a video or bag, position for image lists",
                                type=float, metavar="T", group=SOURCE_GROUP)
    progress: bool = option(False, "show a progress bar", cli=False)
    topic: str | None = option(None, "ROS bag: the image topic (sensor_msgs/Image or CompressedImage; hbvpr bag "
                               "info lists them)", metavar="TOPIC", group=SOURCE_GROUP)
    positions_topic: str | None = option(None, "ROS bag: odometry/pose/NavSatFix topic; positions (metres) become "
                                         "each frame's x, y", metavar="TOPIC", group=SOURCE_GROUP)
    skip_bad_images: bool = option(False, "skip image files and video frames that do not decode (a warning each) "
                                   "instead of failing", group=SOURCE_GROUP)

    def check(self) -> "SourceOptions":
        """Return self; ConfigError naming the field for a bad every/start/stop/topic/positions_topic."""
        if isinstance(self.every, bool) or not isinstance(self.every, (int, np.integer)) or self.every < 1:
            raise ConfigError(f"every must be an integer >= 1, got {self.every!r}", "every")
        for name in ("start", "stop"):
            value = getattr(self, name)
            if value is not None and not (np.isfinite(value) and value >= 0):
                raise ConfigError(f"{name} must be a number >= 0, got {value!r}", name)
        if self.start is not None and self.stop is not None and self.stop <= self.start:
            raise ConfigError(f"stop ({self.stop}) must be greater than start ({self.start})", "stop", "start")
        for name in ("topic", "positions_topic"):
            value = getattr(self, name)
            if value is not None and (not isinstance(value, str) or not value.strip()):
                raise ConfigError(f"{name} must be a non-empty name, got {value!r}", name)
        return self


class Source(Protocol):
    """An ordered stream of frames (see the module docstring)."""

    label: str

    def __iter__(self) -> Iterator[Frame]: ...

    def close(self) -> None: ...


def expected_length(source) -> int | None:
    """Return ``len(source)`` when the source knows it, else None."""
    try:
        return int(len(source))
    except TypeError:
        return None


def select_positions(n: int, options: SourceOptions) -> range:
    """Return the positions 0..n-1 kept by an image list's start/stop (positions) and every."""
    start = 0 if options.start is None else int(options.start)
    stop = n if options.stop is None else min(n, int(options.stop))
    return range(start, stop, int(options.every))
