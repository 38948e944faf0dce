"""formats.caffemodel: Caffe NetParameter blobs read with numpy only (hand-encoded protobuf files)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from hbvpr.errors import HbvprError
from hbvpr.formats.caffemodel import read_caffemodel_blobs


def _varint(value: int) -> bytes:
    out = bytearray()
    while True:
        byte, value = value & 0x7F, value >> 7
        out.append(byte | (0x80 if value else 0))
        if not value:
            return bytes(out)


def _field(number: int, payload: bytes) -> bytes:
    return _varint(number << 3 | 2) + _varint(len(payload)) + payload


def _layer(name: str, blobs: list[np.ndarray], v1: bool) -> bytes:
    if v1:  # V1LayerParameter: name 4, blobs 6 (legacy num/channels/height/width dims, unpacked floats)
        body = _field(4, name.encode())
        for b in blobs:
            dims = [1] * (4 - b.ndim) + list(b.shape)
            head = b"".join(_varint(f << 3) + _varint(d) for f, d in zip((1, 2, 3, 4), dims))
            body += _field(6, head + b"".join(_varint(5 << 3 | 5) + v.tobytes() for v in b.astype("<f4").ravel()))
        return _field(2, body)
    body = _field(1, name.encode()) + _field(2, b"Convolution")
    for b in blobs:
        shape = _field(1, b"".join(_varint(d) for d in b.shape))
        body += _field(7, _field(7, shape) + _field(5, b.astype("<f4").tobytes()))
    return _field(100, body)


@pytest.mark.parametrize("v1", [False, True])
def test_blobs_keep_their_values_and_shapes(tmp_path, v1):
    w = np.arange(2 * 3 * 2 * 2, dtype=np.float32).reshape(2, 3, 2, 2) / 7
    bias = np.array([0.5, -1.25], np.float32)
    path = tmp_path / "net.caffemodel"
    path.write_bytes(_field(1, b"net") + _layer("data", [], v1) + _layer("conv1", [w, bias], v1))
    layers = read_caffemodel_blobs(path)
    assert list(layers) == ["conv1"]  # layers without blobs are left out
    got_w, got_b = layers["conv1"]
    assert got_w.dtype == np.float32 and np.array_equal(got_w, w)
    assert np.array_equal(got_b.reshape(-1), bias)


def test_truncated_and_missing_files_are_hbvpr_errors(tmp_path):
    good = _layer("conv1", [np.ones((4, 4), np.float32)], v1=False)
    cut = tmp_path / "cut.caffemodel"
    cut.write_bytes(good[:-5])
    with pytest.raises(HbvprError, match="cut.caffemodel is not a readable Caffe model"):
        read_caffemodel_blobs(cut)
    with pytest.raises(HbvprError, match="cannot read Caffe model"):
        read_caffemodel_blobs(tmp_path / "absent.caffemodel")


def test_reader_needs_no_torch():
    code = "import sys, hbvpr.formats.caffemodel; assert 'torch' not in sys.modules; print('OK')"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True).stdout.strip() == "OK"
