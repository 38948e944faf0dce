"""Read a Caffe ``.caffemodel`` (binary protobuf ``NetParameter``) into {layer name: [float32 blobs]}.

A minimal protobuf decoder (no caffe, no protobuf package): only the fields that carry layer names and
weight blobs are read. Field numbers from caffe.proto: ``NetParameter.layer`` = 100 (``LayerParameter``:
name 1, blobs 7) and the legacy ``NetParameter.layers`` = 2 (``V1LayerParameter``: name 4, blobs 6);
``BlobProto``: shape 7 (``BlobShape.dim`` 1), data 5 (packed float), legacy num/channels/height/width 1-4.
Used for CALC's weights (:mod:`hbvpr.models.references`).
"""

from __future__ import annotations

import math

from pathlib import Path

import numpy as np

from ..errors import HbvprError

__all__ = ["read_caffemodel_blobs"]

_NET_LAYER, _NET_V1_LAYERS = 100, 2
_LAYER_FIELDS = {_NET_LAYER: (1, 7), _NET_V1_LAYERS: (4, 6)}  # container field -> (name field, blobs field)


def _varint(buf: memoryview, pos: int) -> tuple[int, int]:
    """Decode a protobuf varint at ``pos``: return (value, next position)."""
    value = shift = 0
    while True:
        if pos >= len(buf) or shift > 63:
            raise ValueError("truncated varint")
        byte = buf[pos]
        pos += 1
        value |= (byte & 0x7F) << shift
        if byte < 0x80:
            return value, pos
        shift += 7


def _fields(buf: memoryview):
    """Yield (field number, wire type, value) of one protobuf message; value is an int or a memoryview."""
    pos = 0
    while pos < len(buf):
        key, pos = _varint(buf, pos)
        field, wire = key >> 3, key & 7
        if wire == 0:
            value, pos = _varint(buf, pos)
        elif wire == 1:
            value, pos = buf[pos:pos + 8], pos + 8
        elif wire == 2:
            size, pos = _varint(buf, pos)
            value, pos = buf[pos:pos + size], pos + size
        elif wire == 5:
            value, pos = buf[pos:pos + 4], pos + 4
        else:
            raise ValueError(f"unsupported protobuf wire type {wire}")
        if pos > len(buf):
            raise ValueError("truncated message")
        yield field, wire, value


def _blob(buf: memoryview) -> np.ndarray:
    """Decode a BlobProto into a float32 array shaped by ``shape`` (or the legacy num/channels/height/width)."""
    data: list[bytes] = []
    dims: list[int] = []
    legacy = {}
    for field, wire, value in _fields(buf):
        if field == 5 and wire in (2, 5):  # packed run, or one unpacked float
            data.append(bytes(value))
        elif field == 7 and wire == 2:
            for sub, sub_wire, sub_value in _fields(value):
                if sub == 1 and sub_wire == 2:
                    pos = 0
                    while pos < len(sub_value):
                        dim, pos = _varint(sub_value, pos)
                        dims.append(dim)
                elif sub == 1 and sub_wire == 0:
                    dims.append(int(sub_value))
        elif field in (1, 2, 3, 4) and wire == 0:
            legacy[field] = int(value)
    raw = b"".join(data)
    if len(raw) % 4:
        raise ValueError("blob data is not a whole number of float32 values")
    values = np.frombuffer(raw, dtype="<f4").astype(np.float32)
    if not dims and legacy:
        dims = [legacy.get(f, 1) or 1 for f in (1, 2, 3, 4)]
    if dims and math.prod(dims) != values.size:  # exact (np.prod overflows on hostile dims)
        raise ValueError(f"blob shape {dims} does not hold its {values.size} values")
    return values.reshape(dims) if dims else values


def read_caffemodel_blobs(path: Path) -> dict[str, list[np.ndarray]]:
    """Read a ``.caffemodel``: {layer name: [float32 blobs]} for every layer that carries blobs."""
    try:
        buf = memoryview(path.read_bytes())
    except OSError as exc:
        raise HbvprError(f"cannot read Caffe model {path}: {exc}") from exc
    layers: dict[str, list[np.ndarray]] = {}
    try:
        for field, wire, value in _fields(buf):
            if field not in _LAYER_FIELDS or wire != 2:
                continue
            name_field, blobs_field = _LAYER_FIELDS[field]
            name, blobs = "", []
            for sub, sub_wire, sub_value in _fields(value):
                if sub == name_field and sub_wire == 2:
                    name = bytes(sub_value).decode("utf-8", "replace")
                elif sub == blobs_field and sub_wire == 2:
                    blobs.append(_blob(sub_value))
            if blobs:
                layers[name] = blobs
    except ValueError as exc:
        raise HbvprError(f"{path} is not a readable Caffe model (binary NetParameter): {exc}") from exc
    return layers
