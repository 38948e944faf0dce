"""Bit-packing of ±1 signs into int32 words: the one bit contract of the engine (LCE's convention).

Contract (identical to Larq Compute Engine's ``LceQuantize`` / ``LceBconv2d`` filters):

- bit 1 means -1, bit 0 means +1, for activations and weights alike;
- channel ``c`` goes to int32 word ``c // 32``, bit ``c % 32`` (LSB first);
- the unused high bits of the last word are 0;
- packing a float: ``bit = (x <= -FLT_MIN)``, i.e. ``x < 0`` after flushing subnormals to zero, so
  +0.0, -0.0, NaN and negative subnormals give +1 (LCE-x86 with DAZ; matches Larq ``ste_sign(0) = +1``).

Example: channels (-0.5, 0.3, -2.0, 0.0) -> word 0b0101 = 5.

A ±1 dot product over K channels is ``K - 2 * popcount(x_bits XOR w_bits)``.
"""

from __future__ import annotations

import numpy as np

from ..errors import HbvprError

FLT_MIN = np.float32(np.finfo(np.float32).tiny)  # 1.1754944e-38, smallest normal float32


def packed_words(channels: int) -> int:
    """Return the number of int32 words holding ``channels`` bits: ceil(channels / 32)."""
    return (int(channels) + 31) // 32


def pack_signs(x: np.ndarray) -> np.ndarray:
    """Pack the signs of ``x`` along the last axis.

    float [..., C] -> int32 [..., ceil(C/32)]; bit c%32 of word c//32 = (x[..., c] <= -FLT_MIN).
    """
    x = np.asarray(x)
    if x.ndim == 0:
        raise HbvprError("pack_signs: input must have a channel axis")
    neg = np.asarray(x, dtype=np.float32) <= -FLT_MIN
    return pack_bool(neg)


def pack_bool(bits: np.ndarray) -> np.ndarray:
    """Pack booleans along the last axis: bool [..., C] -> int32 [..., ceil(C/32)], LSB first."""
    bits = np.asarray(bits, dtype=bool)
    c = bits.shape[-1]
    words = packed_words(c)
    padded = np.zeros(bits.shape[:-1] + (words * 32,), dtype=np.uint64)
    padded[..., :c] = bits
    weights = np.uint64(1) << np.arange(32, dtype=np.uint64)
    packed = (padded.reshape(bits.shape[:-1] + (words, 32)) * weights).sum(axis=-1)
    return packed.astype(np.uint32).view(np.int32)


def unpack_bits(bits: np.ndarray, channels: int) -> np.ndarray:
    """Unpack int32 [..., ceil(C/32)] to float32 ±1 [..., C] (bit 1 -> -1.0, bit 0 -> +1.0)."""
    bits = np.asarray(bits)
    if bits.dtype != np.int32:
        raise HbvprError(f"unpack_bits: expected int32 words, got {bits.dtype}")
    if bits.shape[-1] != packed_words(channels):
        raise HbvprError(f"unpack_bits: {bits.shape[-1]} words cannot hold exactly {channels} channels")
    u = bits.view(np.uint32)[..., :, None] >> np.arange(32, dtype=np.uint32)
    flat = (u & np.uint32(1)).reshape(bits.shape[:-1] + (-1,))[..., :channels]
    return (1.0 - 2.0 * flat).astype(np.float32)


def padding_bits_clear(bits: np.ndarray, channels: int) -> bool:
    """Return whether every unused high bit of the last word is 0 (int32 [..., words])."""
    rem = int(channels) % 32
    if rem == 0:
        return True
    mask = np.uint32((0xFFFFFFFF << rem) & 0xFFFFFFFF)
    return not np.any(bits[..., -1].view(np.uint32) & mask)
