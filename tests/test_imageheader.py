"""Image header sizes (read before decoding) for every format OpenCV writes, and the pixel limit."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from hbvpr import limits
from hbvpr.errors import HbvprError
from hbvpr.imageheader import check_header, declared_size

cv2 = pytest.importorskip("cv2")


@pytest.mark.parametrize("ext", [".png", ".jpg", ".bmp", ".ppm", ".pgm", ".pbm", ".tif", ".webp", ".pam", ".hdr"])
def test_declared_size_matches_opencv(ext):
    img = (np.random.default_rng(0).random((37, 53, 3)) * 255).astype(np.uint8)
    src = img.astype(np.float32) / 255 if ext == ".hdr" else img[:, :, 0] if ext in (".pgm", ".pbm") else img
    ok, buf = cv2.imencode(ext, src)
    assert ok
    assert declared_size(buf.tobytes()) == (53, 37)
    decoded = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    assert decoded.shape[:2] == (37, 53)


def test_forged_headers_are_refused_before_decoding():
    ppm = b"P6\n100000 100000\n255\n"
    png = b"\x89PNG\r\n\x1a\n" + struct.pack(">I", 13) + b"IHDR" + struct.pack(">IIBBBBB", 20000, 20000, 8, 2, 0, 0, 0) + b"\0" * 4
    bmp = b"BM" + b"\0" * 12 + struct.pack("<Iii", 40, 100000, -100000) + b"\0" * 28
    jpeg = b"\xff\xd8\xff\xe0\x00\x10JFIF\0\x01\x01\0\0\x01\0\x01\0\0" + b"\xff\xc0\x00\x11\x08" + struct.pack(
        ">HH", 30000, 40000) + b"\x03" + b"\0" * 9
    for data, size in ((ppm, (100000, 100000)), (png, (20000, 20000)), (bmp, (100000, 100000)),
                       (jpeg, (40000, 30000))):
        assert declared_size(data) == size
        with pytest.raises(HbvprError, match=r"declares .* pixels, above the limit of 100,000,000"):
            check_header(data, "x.jpg")


def test_pixel_limit_setting():
    data = b"P6\n200 100\n255\n"
    check_header(data, "a.ppm")
    try:
        limits.set_limits(max_image_pixels=19_999)
        with pytest.raises(HbvprError, match="200x100 = 20,000 pixels, above the limit of 19,999"):
            check_header(data, "a.ppm")
    finally:
        limits.reset_limits()
    assert declared_size(b"not an image") is None
    assert declared_size(b"\xff\xd8\xff") is None


def test_png_chunk_longer_than_the_file_is_refused():
    ok, buf = cv2.imencode(".png", np.zeros((12, 17, 3), np.uint8))
    data = bytearray(buf.tobytes())
    idat = data.index(b"IDAT") - 4
    data[idat:idat + 4] = struct.pack(">I", 2 ** 31 + 635)  # libpng would allocate 2 GB for this chunk
    with pytest.raises(HbvprError, match=r"x.png is a corrupt or truncated PNG: chunk b'IDAT' declares 2,147,484,283"):
        check_header(bytes(data), "x.png")
    check_header(buf.tobytes(), "x.png")  # the valid file passes
