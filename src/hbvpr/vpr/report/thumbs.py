"""Thumbnails of a report: each image written once as a small JPEG into ``DIR/thumbs/``.

Images are decoded by the project's one reader (``hbvpr.imagefile.read_image``: the same size checks and
colour handling as evaluation), shrunk with ``cv2.INTER_AREA`` so that no side exceeds ``max_side`` pixels
(never enlarged), encoded as JPEG (``quality``) and written by ``hbvpr.fileio.write_bytes`` (atomic).
Thumbnail files are numbered (``thumbs/000001.jpg``): no user-provided name reaches a file name.

Frames that have no file (video and ROS-bag frames) are *held* while they stream by (:meth:`ThumbWriter.hold`:
the JPEG bytes in memory, a few KB each) and written only if a report row uses them.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from ...errors import HbvprError
from ...fileio import write_bytes
from ...imagefile import BadImageError, read_image

MAX_SIDE_PX = 120
JPEG_QUALITY = 72


def shrink(rgb: np.ndarray, max_side: int = MAX_SIDE_PX) -> np.ndarray:
    """Return uint8 RGB [h, w, 3] with max(h, w) <= max_side (INTER_AREA; the input itself if small enough)."""
    import cv2

    h, w = rgb.shape[:2]
    scale = max_side / max(h, w, 1)
    if scale >= 1.0:
        return rgb
    size = (max(1, round(w * scale)), max(1, round(h * scale)))
    return cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)


def encode_jpeg(rgb: np.ndarray, quality: int = JPEG_QUALITY) -> bytes:
    """Return JPEG bytes of uint8 RGB [h, w, 3]."""
    import cv2

    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR),
                           [int(cv2.IMWRITE_JPEG_QUALITY), int(quality)])
    if not ok:
        raise HbvprError(f"cannot encode a thumbnail of shape {rgb.shape} as JPEG")
    return buf.tobytes()


class ThumbWriter:
    """Write each image of a report once into ``out_dir/thumbs/``; :meth:`href` returns its relative URL.

    Keys are image file paths (read on first use) or the names of held frames (``video#frame``).
    ``max_side`` bounds the thumbnail size in pixels, ``quality`` is the JPEG quality (0-100).
    """

    def __init__(self, out_dir, max_side: int = MAX_SIDE_PX, quality: int = JPEG_QUALITY):
        self.dir = Path(out_dir) / "thumbs"
        self.max_side, self.quality = int(max_side), int(quality)
        self._href: dict[str, str | None] = {}
        self._held: dict[str, bytes] = {}
        self.written = 0
        self.bytes_written = 0
        self.unreadable: list[str] = []

    def hold(self, key: str, rgb: np.ndarray) -> None:
        """Keep the JPEG thumbnail of a frame without a file (uint8 RGB [H, W, 3]) until a row asks for it."""
        if key not in self._held and key not in self._href:
            self._held[key] = encode_jpeg(shrink(rgb, self.max_side), self.quality)

    def href(self, key) -> str | None:
        """Return ``thumbs/NNNNNN.jpg`` for an image (written on first use), or None if it cannot be read.

        ``key``: an image path, a held frame's name, or None (no image: None).
        """
        if key is None:
            return None
        key = str(key)
        if key in self._href:
            return self._href[key]
        data = self._held.pop(key, None)
        if data is None:
            data = self._from_file(key)
        href = None
        if data is not None:
            self.written += 1
            href = f"thumbs/{self.written:06d}.jpg"
            write_bytes(self.dir / href.split("/", 1)[1], data, "report thumbnail", parents=self.written == 1)
            self.bytes_written += len(data)
        self._href[key] = href
        return href

    def _from_file(self, key: str) -> bytes | None:
        if not Path(key).is_file():
            return None
        try:
            rgb = read_image(key)
        except BadImageError:
            self.unreadable.append(key)
            return None
        return encode_jpeg(shrink(rgb, self.max_side), self.quality)


def capture(frames: Iterable, thumbs: ThumbWriter) -> Iterator:
    """Yield the frames unchanged, holding a thumbnail of each one that has no image file (video, bag).

    ``frames``: ``hbvpr.vpr.sources.Frame`` objects (anything else passes through untouched).
    """
    from ..sources.base import Frame

    for frame in frames:
        if isinstance(frame, Frame) and frame.path is None:
            thumbs.hold(frame.name, frame.image)
        yield frame
