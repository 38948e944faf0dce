"""Video-file source read with OpenCV (``cv2.VideoCapture``): frames in order, BGR converted to RGB.

Frame ``i`` has ``timestamp_s = i / fps`` (fps from the container; 0 or unknown fps gives None and
``--start/--stop`` are then refused). ``--start/--stop`` are seconds of video time; ``--every N`` keeps
every N-th frame from the first one at or after ``--start``. Skipped frames are only grabbed, not decoded.
Any size is accepted: the model's own preprocessing resizes (e.g. 640x480 to 227x227).
OpenCV's and FFmpeg's own log lines ("moov atom not found", ...) are silenced (``OPENCV_FFMPEG_LOGLEVEL``
set to quiet unless the user set it): a broken video is reported by one ``hbvpr: error:`` line. With
``skip_bad_images`` a frame that does not decode is skipped with a warning instead of ending the stream.
"""

from __future__ import annotations

import math
import os
import warnings
from pathlib import Path
from typing import Iterator

from ...errors import ConfigError, HbvprError
from .base import Frame, SourceOptions

VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".wmv")


def accepts(spec: str) -> bool:
    """Return True for a file name with a video extension."""
    return Path(spec).suffix.lower() in VIDEO_SUFFIXES


class VideoSource:
    """Frames of one video file (see the module docstring)."""

    def __init__(self, path: Path, options: SourceOptions):
        cv2 = _quiet_cv2()

        self.path, self.options, self.label = path, options, str(path)
        if not path.is_file():
            raise HbvprError(f"video not found: {path}")
        cap = cv2.VideoCapture(str(path))
        ok = cap.isOpened()
        self.fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0) if ok else 0.0
        self.n_frames = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0) if ok else 0
        cap.release()
        if not ok:
            raise HbvprError(f"cannot open video {path} (not a video, or a codec OpenCV cannot read)")
        if (options.start is not None or options.stop is not None) and not (self.fps > 0):
            raise ConfigError(f"video {path} has no frame rate: start/stop (seconds) cannot be applied", "start",
                              "stop")
        self.first = 0 if options.start is None else _frame_at(options.start, self.fps, "start", path)
        self.end = None if options.stop is None else _frame_at(options.stop, self.fps, "stop", path)

    def __len__(self) -> int:
        """Return the number of frames expected from the container's frame count (may be approximate)."""
        end = self.n_frames if self.end is None else min(self.end, self.n_frames)
        return max(0, -(-(end - self.first) // self.options.every))

    def __iter__(self) -> Iterator[Frame]:
        cv2 = _quiet_cv2()

        cap = cv2.VideoCapture(str(self.path))
        if not cap.isOpened():
            raise HbvprError(f"cannot open video {self.path}")
        try:
            i, index = 0, 0
            while self.end is None or i < self.end:
                keep = i >= self.first and (i - self.first) % self.options.every == 0
                if not cap.grab():
                    break
                if keep:
                    ok, bgr = cap.retrieve()
                    if ok and bgr is not None:
                        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
                        ts = i / self.fps if self.fps > 0 else None
                        yield Frame(rgb, index, video=str(self.path), frame_index=i, timestamp_s=ts)
                    elif not self.options.skip_bad_images:
                        raise ConfigError(f"cannot decode frame {i} of video {self.path} (use skip_bad_images "
                                          "to skip such frames)", "skip_bad_images")
                    else:
                        warnings.warn(f"hbvpr: skipping frame {i} of video {self.path}: it does not decode",
                                      stacklevel=2)
                    index += 1
                i += 1
        finally:
            cap.release()

    def close(self) -> None:
        """Nothing held between iterations."""


def _quiet_cv2():
    """Return cv2 with OpenCV's and FFmpeg's log lines silenced (errors are reported as HbvprError)."""
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")  # AV_LOG_QUIET, read when a capture opens
    from ...imagefile import _quiet_cv2 as quiet

    return quiet()


_MAX_FRAME = 1 << 53  # frame indices are exact in float64 up to here (at 25 fps: 11 million years)


def _frame_at(seconds: float, fps: float, name: str, path) -> int:
    """Return the first frame index at or after ``seconds`` (``ceil(seconds * fps)``); ConfigError naming field
    ``name`` past ``_MAX_FRAME``."""
    frames = seconds * fps - 1e-9
    if not frames < _MAX_FRAME:  # 1e308 * fps is inf, which no integer holds
        raise ConfigError(f"{name} {seconds:g} s is out of range for video {path} (at most {_MAX_FRAME / fps:.3g} "
                          f"s at {fps:g} fps)", name)
    return int(math.ceil(frames))


def open(spec: str, options: SourceOptions) -> VideoSource:  # noqa: A001 - the source-module protocol
    """Open a video file."""
    return VideoSource(Path(spec), options)
