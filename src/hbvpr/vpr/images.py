"""Image folders and decoding (OpenCV; cv2 releases the GIL, so decoding runs in a thread pool).

Folder listing: files whose extension is an image extension (``IMAGE_EXTENSIONS``, case-insensitive),
hidden files excluded, in *natural* order (digit runs compare as numbers: ``2.jpg`` < ``10.jpg``), which
equals the numerically sorted order VPR-Bench uses. Other files (``README.txt``, ``.DS_Store``) are ignored.
The content decides the format, not the name (Nordland sample PNGs are named ``.jpg``).
Entries whose type cannot be read (a symlink loop, a dangling symlink, no permission) are listed too, so
that decoding names them: an error, or a skipped image under ``--skip-bad-images``.

Files are decoded by ``hbvpr.imagefile.read_rgb`` (the one decoder: header and size checks first, then
OpenCV; every failure one ``BadImageError``).
"""

from __future__ import annotations

import contextlib
import os
import re
from pathlib import Path

from ..errors import HbvprError
from ..imagefile import BadImageError, read_rgb  # the one decoder (re-exported: vpr's readers use it)

__all__ = ["IMAGE_EXTENSIONS", "BadImageError", "list_images", "natural_key", "opencv_single_threaded", "read_rgb"]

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
