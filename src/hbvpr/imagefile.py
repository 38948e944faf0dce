"""The one image-file decoder: bytes -> uint8 RGB (or BGR) [H, W, 3], or a ``BadImageError`` saying why.

Every reader (the engine's ``describe`` of paths, ``vpr`` extraction, the benchmark, training data) decodes
through :func:`read_image`, so one rule decides what is a readable image: a file that exists, is not
empty, whose size (at most 8 bytes per allowed pixel) and header (``hbvpr.imageheader``: the pixel limit,
PNG chunk lengths) pass, so a small file cannot make OpenCV allocate gigabytes; that OpenCV decodes (the
content decides the format, not the name); and, for PNG, that ends with its IEND chunk (OpenCV decodes a
truncated PNG partly, without an error). OpenCV's own errors and log lines become one ``BadImageError``.
Grayscale is replicated to three channels. OpenCV is imported on first use.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from . import imageheader, limits
from .errors import HbvprError

__all__ = ["BadImageError", "decode_image", "read_image", "read_rgb"]

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


class BadImageError(HbvprError):
    """An image that cannot be read or decoded (carries ``path`` and ``reason``)."""

    def __init__(self, path, reason: str):
        super().__init__(f"cannot read image {path}: {reason} (use --skip-bad-images to skip such files)")
        self.path = Path(path)
        self.reason = reason


def read_image(path: str | os.PathLike, *, bgr: bool = False) -> np.ndarray:
    """Decode an image file to uint8 [H, W, 3], RGB (``bgr=True``: OpenCV's BGR); BadImageError on failure."""
    max_bytes = 8 * limits.current().max_image_pixels
    try:
        size = os.stat(path).st_size
        if size > max_bytes:
            raise BadImageError(path, f"{size:,} bytes, larger than any image within the pixel limit "
                                      "(max_image_pixels; --max-image-pixels)")
        data = np.fromfile(str(path), dtype=np.uint8)
    except OSError as exc:
        raise BadImageError(path, exc.strerror or str(exc)) from None
    return decode_image(data, path, bgr=bgr)


def decode_image(data, source, *, bgr: bool = False) -> np.ndarray:
    """Decode encoded image bytes (uint8 [n]; a file's or a message's) to uint8 [H, W, 3] RGB (or BGR).

    ``source`` names the image in the ``BadImageError`` (a path, or e.g. ``"bag.mcap:/cam message 7"``).
    """
    cv2 = _quiet_cv2()
    data = np.frombuffer(data, dtype=np.uint8) if isinstance(data, (bytes, bytearray, memoryview)) else \
        np.ascontiguousarray(data, dtype=np.uint8).reshape(-1)
    if data.size == 0:
        raise BadImageError(source, "empty file")
    problem = imageheader.header_problem(data)
    if problem:
        raise BadImageError(source, problem)
    try:
        image = cv2.imdecode(data, cv2.IMREAD_COLOR)
    except cv2.error as exc:
        raise BadImageError(source, f"OpenCV cannot decode it ({' '.join(str(exc).split())[-200:]})") from None
    if image is None or image.size == 0:
        raise BadImageError(source, "not a decodable image (corrupt, truncated or not an image)")
    if _truncated_png(data):
        raise BadImageError(source, "truncated PNG (no IEND chunk)")
    return image if bgr else cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def read_rgb(path: str | os.PathLike) -> np.ndarray:
    """Decode an image file to uint8 RGB [H, W, 3] (``read_image(path)``)."""
    return read_image(path)


_CV2_QUIET = []


def _quiet_cv2():
    """Return cv2 with its log silenced (decode failures are reported as BadImageError instead)."""
    import cv2

    if not _CV2_QUIET:
        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
        _CV2_QUIET.append(True)
    return cv2


def _truncated_png(data: np.ndarray) -> bool:
    """Return True for PNG data without its closing IEND chunk (OpenCV may decode such files partly)."""
    if data[:8].tobytes() != _PNG_SIGNATURE:
        return False
    return data[-12:].tobytes()[4:8] != b"IEND"
