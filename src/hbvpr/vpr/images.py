"""Image folders and decoding (OpenCV; cv2 releases the GIL, so decoding runs in a thread pool).

Folder listing: files whose extension is an image extension (``IMAGE_EXTENSIONS``, case-insensitive),
hidden files excluded, in *natural* order (digit runs compare as numbers: ``2.jpg`` < ``10.jpg``), which
equals the numerically sorted order VPR-Bench uses. Other files (``README.txt``, ``.DS_Store``) are ignored.
The content decides the format, not the name (Nordland sample PNGs are named ``.jpg``).
Entries whose type cannot be read (a symlink loop, a dangling symlink, no permission) are listed too, so
that decoding names them: an error, or a skipped image under ``--skip-bad-images``.

Decoding checks the header first (``hbvpr.imageheader``: the pixel limit, PNG chunk lengths) and the file
size (at most 8 bytes per allowed pixel), so a small file cannot make OpenCV allocate gigabytes; OpenCV's
own errors and log lines become one ``BadImageError``.
"""

from __future__ import annotations

import contextlib
import os
import re
from pathlib import Path

import numpy as np

from .. import imageheader, limits
from ..errors import HbvprError

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".ppm", ".pgm", ".webp")

_DIGITS = re.compile(r"(\d+)")


def natural_key(name: str) -> tuple:
    """Return a sort key comparing digit runs numerically (``img2`` < ``img10``)."""
    return tuple(int(t) if t.isdigit() else t.lower() for t in _DIGITS.split(name))


def list_images(folder, what: str = "image folder") -> list[Path]:
    """Return the image files of ``folder`` in natural order; HbvprError if missing or empty."""
    folder = Path(folder)
    if not folder.is_dir():
        raise HbvprError(f"{what} not found: {folder}")
    try:
        with os.scandir(folder) as entries:  # the entries' types come with the listing: no stat per file
            files = [folder / e.name for e in entries
                     if not e.name.startswith(".") and os.path.splitext(e.name)[1].lower() in IMAGE_EXTENSIONS
                     and _file_or_unreadable(e)]
    except OSError as exc:
        raise HbvprError(f"cannot list {what} {folder}: {exc.strerror or exc}") from None
    if not files:
        raise HbvprError(f"{what} {folder} holds no images ({', '.join(IMAGE_EXTENSIONS)})")
    return sorted(files, key=lambda p: natural_key(p.name))


def _file_or_unreadable(entry: os.DirEntry) -> bool:
    """Return True for a file, or for an entry whose type cannot be read (decoding then names it)."""
    try:
        return entry.is_file() or (entry.is_symlink() and not entry.is_dir())
    except OSError:  # e.g. ELOOP: a symlink loop
        return True


class BadImageError(HbvprError):
    """An image file that cannot be read or decoded (carries ``path``)."""

    def __init__(self, path, reason: str):
        super().__init__(f"cannot read image {path}: {reason} (use --skip-bad-images to skip such files)")
        self.path = Path(path)


def read_rgb(path) -> np.ndarray:
    """Decode an image file to RGB uint8 [H, W, 3] (grayscale is replicated); BadImageError on failure."""
    cv2 = _quiet_cv2()
    max_bytes = 8 * limits.current().max_image_pixels
    try:
        size = os.stat(path).st_size
        if size > max_bytes:
            raise BadImageError(path, f"{size:,} bytes, larger than any image within the pixel limit "
                                      "(max_image_pixels; --max-image-pixels)")
        data = np.fromfile(str(path), dtype=np.uint8)
    except OSError as exc:
        raise BadImageError(path, exc.strerror or str(exc)) from None
    if data.size == 0:
        raise BadImageError(path, "empty file")
    problem = imageheader.header_problem(data)
    if problem:
        raise BadImageError(path, problem)
    try:
        bgr = cv2.imdecode(data, cv2.IMREAD_COLOR)
    except cv2.error as exc:
        raise BadImageError(path, f"OpenCV cannot decode it ({' '.join(str(exc).split())[-200:]})") from None
    if bgr is None or bgr.size == 0:
        raise BadImageError(path, "not a decodable image (corrupt, truncated or not an image)")
    if _truncated_png(data):
        raise BadImageError(path, "truncated PNG (no IEND chunk)")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


_CV2_QUIET = []


def _quiet_cv2():
    """Return cv2 with its log silenced (decode failures are reported as BadImageError instead)."""
    import cv2

    if not _CV2_QUIET:
        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
        _CV2_QUIET.append(True)
    return cv2


@contextlib.contextmanager
def opencv_single_threaded():
    """Run OpenCV calls inside on the calling thread only (cv2.setNumThreads(1)), restoring it after.

    Extraction parallelises over images itself; OpenCV's own pool would otherwise split every small
    resize over all cores and spin, taking CPU from the other workers (measured: 3.9 ms of CPU per
    64x32 Nordland image on one worker instead of 2.3).
    """
    import cv2

    previous = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        yield
    finally:
        cv2.setNumThreads(previous)


def _truncated_png(data: np.ndarray) -> bool:
    """Return True for PNG data without its closing IEND chunk (OpenCV may decode such files partly)."""
    if data[:8].tobytes() != b"\x89PNG\r\n\x1a\n":
        return False
    return data[-12:].tobytes()[4:8] != b"IEND"
