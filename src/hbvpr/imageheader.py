"""Image dimensions from the file header, read before decoding (so the pixel limit is checked first).

:func:`declared_size` parses the headers of the formats OpenCV decodes and ``hbvpr`` meets: PNG, JPEG
(SOFn), BMP/DIB, PNM (P1-P7), TIFF (first IFD), WebP (VP8/VP8L/VP8X), GIF and Radiance HDR. It returns
``(width, height)`` or ``None`` for content it does not recognise (OpenCV's own limit then guards the
decode). :func:`check_header` raises ``HbvprError`` when the declared size is above
``limits.max_image_pixels``, or when a PNG chunk declares more bytes than the file holds (libpng, via
OpenCV, allocates a chunk's declared length up front: a 733-byte PNG can ask for 2 GB).
"""

from __future__ import annotations

import re
import struct

from . import limits
from .errors import HbvprError

_PNM = re.compile(rb"P([1-6])(?:\s|#[^\n]*\n)+(\d+)(?:\s|#[^\n]*\n)+(\d+)")
_HDR = re.compile(rb"\n\s*([-+])([YX])\s+(\d+)\s+([-+])([YX])\s+(\d+)")


def declared_size(data) -> tuple[int, int] | None:
    """Return (width, height) declared by the image header in ``data`` (bytes-like), or None if unknown."""
    head = bytes(memoryview(data)[:1 << 16])
    try:
        for parse in (_png, _jpeg, _bmp, _pnm, _tiff, _webp, _gif, _hdr):
            size = parse(head)
            if size is not None:
                return size
    except (struct.error, IndexError, ValueError):
        return None
    return None


def check_header(data, source: str) -> None:
    """Raise HbvprError when ``data`` declares more than ``limits.max_image_pixels`` pixels or bad PNG chunks."""
    problem = header_problem(data)
    if problem:
        raise HbvprError(f"image {source} {problem}")


def header_problem(data) -> str | None:
    """Return why ``data`` must not be decoded (pixel limit, PNG chunk beyond the file), or None."""
    problem = _png_chunk_problem(data)
    if problem:
        return problem
    size = declared_size(data)
    if size is None:
        return None
    lim = limits.current().max_image_pixels
    w, h = size
    if w * h > lim:
        return (f"declares {w}x{h} = {w * h:,} pixels, above the limit of {lim:,} "
                "(max_image_pixels; --max-image-pixels or HBVPR_MAX_IMAGE_PIXELS)")
    return None


def _png_chunk_problem(data) -> str | None:
    view = memoryview(data).cast("B")
    if bytes(view[:8]) != b"\x89PNG\r\n\x1a\n":
        return None
    pos, total = 8, len(view)
    while pos + 8 <= total:
        length = struct.unpack(">I", view[pos:pos + 4])[0]
        kind = bytes(view[pos + 4:pos + 8])
        if length > total - pos - 12:
            return (f"is a corrupt or truncated PNG: chunk {kind!r} declares {length:,} bytes, "
                    f"{max(total - pos - 12, 0):,} are left in the file")
        pos += 12 + length
        if kind == b"IEND":
            return None
    return None


def _png(b: bytes):
    if b[:8] == b"\x89PNG\r\n\x1a\n" and b[12:16] == b"IHDR":
        return struct.unpack(">II", b[16:24])
    return None


def _jpeg(b: bytes):
    if b[:2] != b"\xff\xd8":
        return None
    i = 2
    while i + 9 < len(b):
        if b[i] != 0xFF:
            return None
        marker = b[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0x01, 0xD8) or 0xD0 <= marker <= 0xD7:
            i += 2
            continue
        length = struct.unpack(">H", b[i + 2:i + 4])[0]
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            h, w = struct.unpack(">HH", b[i + 5:i + 9])
            return w, h
        i += 2 + length
    return None


def _bmp(b: bytes):
    if b[:2] != b"BM" or len(b) < 26:
        return None
    header = struct.unpack("<I", b[14:18])[0]
    if header == 12:  # OS/2 BITMAPCOREHEADER
        w, h = struct.unpack("<HH", b[18:22])
    else:
        w, h = struct.unpack("<ii", b[18:26])
    return abs(w), abs(h)


def _pnm(b: bytes):
    m = _PNM.match(b)
    if m:
        return int(m.group(2)), int(m.group(3))
    if b[:3] == b"P7\n":  # PAM: WIDTH / HEIGHT lines before ENDHDR
        w = re.search(rb"\nWIDTH\s+(\d+)", b)
        h = re.search(rb"\nHEIGHT\s+(\d+)", b)
        if w and h:
            return int(w.group(1)), int(h.group(1))
    return None


def _tiff(b: bytes):
    if b[:4] not in (b"II*\0", b"MM\0*"):
        return None
    e = "<" if b[:2] == b"II" else ">"
    ifd = struct.unpack(e + "I", b[4:8])[0]
    n = struct.unpack(e + "H", b[ifd:ifd + 2])[0]
    dims = {}
    for k in range(n):
        tag, kind, _count = struct.unpack(e + "HHI", b[ifd + 2 + 12 * k:ifd + 10 + 12 * k])
        if tag in (256, 257):
            raw = b[ifd + 10 + 12 * k:ifd + 14 + 12 * k]
            dims[tag] = struct.unpack(e + "H", raw[:2])[0] if kind == 3 else struct.unpack(e + "I", raw)[0]
    if 256 in dims and 257 in dims:
        return dims[256], dims[257]
    return None


def _webp(b: bytes):
    if b[:4] != b"RIFF" or b[8:12] != b"WEBP":
        return None
    chunk = b[12:16]
    if chunk == b"VP8 ":
        w, h = struct.unpack("<HH", b[26:30])
        return w & 0x3FFF, h & 0x3FFF
    if chunk == b"VP8L":
        bits = struct.unpack("<I", b[21:25])[0]
        return (bits & 0x3FFF) + 1, ((bits >> 14) & 0x3FFF) + 1
    if chunk == b"VP8X":
        return int.from_bytes(b[24:27], "little") + 1, int.from_bytes(b[27:30], "little") + 1
    return None


def _gif(b: bytes):
    if b[:6] in (b"GIF87a", b"GIF89a"):
        return struct.unpack("<HH", b[6:10])
    return None


def _hdr(b: bytes):
    if not (b.startswith(b"#?RADIANCE") or b.startswith(b"#?RGBE")):
        return None
    m = _HDR.search(b)
    if not m:
        return None
    first, second = int(m.group(3)), int(m.group(6))
    return (second, first) if m.group(2) == b"Y" else (first, second)
