"""Frames to map entries: the model's describer, its identity, batched description and sign packing.

A map stores, per place, the sign bits of the model's descriptor (``vpr.matching.pack_signs``: bit 1 =
negative, LSB first), padded with zero bits to a multiple of 64 (9216 bits = 1152 bytes for the HB nets),
and optionally the float32 descriptor. The model identity stored with a map is the describer's
``cache_key()`` (name, weights sha256, preprocessing, descriptor).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import HbvprError
from ..vpr.describers.base import input_shape, prepare_into
from ..vpr.images import read_rgb
from ..vpr.matching import pack_signs
from ..vpr.sources import Frame

BATCH = 16
IDENTITY_KEYS = ("model", "weights_sha256", "preprocess", "descriptor")


def load_describer(model: str, threads: int):
    """Return the engine describer of ``model`` (a BNN name or a .tflite/.hbvpr path)."""
    from ..vpr.describers.registry import get_describer, method_kind

    if method_kind(model) != "BNN":
        raise HbvprError(f"maps hold binary descriptors: {model} is not a binary network (HB*-FN, FloppyNet)")
    return get_describer(model, threads=threads)


def identity_of(describer) -> dict:
    """Return the model identity ``{"model", "weights_sha256", "preprocess", "descriptor", "name"}``."""
    key = describer.cache_key()
    out = {k: key.get(k) for k in IDENTITY_KEYS}
    out["name"] = describer.name
    return out


def check_identity(stored: dict, describer, where) -> None:
    """Raise HbvprError unless ``describer`` is the network a map was built with."""
    check_same_identity(stored, identity_of(describer), where)


def check_same_identity(stored: dict, have: dict, where) -> None:
    """Raise HbvprError unless model identities ``stored`` (a map's) and ``have`` name the same network."""
    for k in IDENTITY_KEYS:
        if stored.get(k) != have.get(k):
            raise HbvprError(
                f"map {where} was built with model {stored.get('name')} ({k} {stored.get(k)!r}); it cannot be "
                f"used with {have.get('name')} ({k} {have.get(k)!r}): build a new map with that model")


def pack_codes(desc: np.ndarray) -> np.ndarray:
    """Return uint8 [N, 8 * ceil(D / 64)] sign bits of float [N, D], zero-padded to whole 64-bit words."""
    bits = pack_signs(desc)
    width = -(-desc.shape[1] // 64) * 8
    if bits.shape[1] == width:
        return bits
    out = np.zeros((len(bits), width), np.uint8)
    out[:, : bits.shape[1]] = bits
    return out


def frame_meta(item, index: int) -> dict:
    """Return the metadata row of one image item: ``path`` or ``video`` + ``frame``, ``timestamp_s``, extras."""
    if isinstance(item, Frame):
        row = {"path": item.path} if item.path is not None else {"video": item.video, "frame": item.frame_index}
        if item.timestamp_s is not None:
            row["timestamp_s"] = float(item.timestamp_s)
        row.update(item.meta)
        return row
    if isinstance(item, (str, Path)):
        return {"path": str(item)}
    return {}


def as_rgb(item) -> np.ndarray:
    """Return RGB uint8 [H, W, 3] of a Frame, an image path or an array."""
    if isinstance(item, Frame):
        return item.image
    if isinstance(item, (str, Path)):
        return read_rgb(item)
    arr = np.asarray(item)
    if arr.dtype != np.uint8 or arr.ndim != 3 or arr.shape[2] != 3:
        raise HbvprError(f"an image must be RGB uint8 [H, W, 3], got {arr.dtype} {arr.shape}")
    return arr


def describe_batch(describer, images: list, batch: np.ndarray | None = None) -> np.ndarray:
    """Return float32 [N, D] descriptors of RGB uint8 images (the describer's own preprocessing).

    ``batch``: a float32 [N, *input_shape] buffer to prepare into (reused by per-frame callers).
    """
    shape = input_shape(describer)
    if batch is None or batch.shape != (len(images), *shape):
        batch = np.empty((len(images), *shape), np.float32)
    for i, img in enumerate(images):
        prepare_into(describer, img, batch[i])
    return np.asarray(describer.describe(batch), np.float32)


def iter_described(describer, items, batch: int = BATCH):
    """Yield (codes uint8 [b, W], floats float32 [b, D], meta rows) for an iterable of images, in batches."""
    images, metas = [], []
    for i, item in enumerate(items):
        images.append(as_rgb(item))
        metas.append(frame_meta(item, i))
        if len(images) == batch:
            desc = describe_batch(describer, images)
            yield pack_codes(desc), desc, metas
            images, metas = [], []
    if images:
        desc = describe_batch(describer, images)
        yield pack_codes(desc), desc, metas
