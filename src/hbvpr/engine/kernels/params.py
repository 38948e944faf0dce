"""Grouped kernel parameters (named tuples of arrays and ints; numba passes them as structs).

Every kernel of this package takes its parameters as these groups, documented here once:

- ``BConvGeom(kh, kw, stride_h, stride_w)``: a binary conv's kernel size and strides; its input is
  already padded (zero words = +1), so output pixel (oy, ox) reads input rows oy*stride_h + ky.
- ``OutTransform(mult, bias, take_min, q)``: LCE's float output transform of a binary conv, applied to
  an integer q the kernel holds (popc, a clamp(2*popc), or an AMX dot product):
  x = clamp(q.scale*q + q.offset, q.x_lo, q.x_hi); y = f32(f32(x) * mult[o] + bias[o]) with
  mult' = f32(-m), bias' = f32(b + K*m) (``ops.bconv_output_transform``); ``q`` is a ``QMap(x_lo, x_hi,
  scale, offset)``. y is monotone in q per channel, so max-pooling y equals T(min q) where
  ``take_min[o]`` and T(max q) elsewhere (take_min = (mult' < 0) != (q.scale < 0); rounding keeps order),
  held as an int32 mask (-1 or 0) so the choice is ``pick(lo, hi, take_min[o])``, a vectorizable AND/OR.
- ``Pool(fh, fw, sh, sw, pad_top, pad_left, in_h, in_w, oh, ow)``: a max-pool window over an in_h x in_w
  input giving oh x ow pixels; window (py, px) covers rows py*sh - pad_top + [0, fh) and columns
  px*sw - pad_left + [0, fw), cells outside the input excluded.
- ``Epilogue(scale, shift, out, dst, mode)``: what happens to a pooled pixel, ``mode`` an
  ``EpMode(do_mul, do_add, do_quant, dst_top, dst_left)``: v = ftz(v); v = ftz(v*scale) if do_mul;
  v = ftz(v+shift) if do_add (two roundings, never an FMA); then sign-packed into dst int32
  [N, *, *, words] at (y + dst_top, x + dst_left) if do_quant (bit = v <= -FLT_MIN), else stored into
  out float32 [N, OH, OW, C].
- ``NibbleBufs(nibs, pairs, tables, tables2)``: the avx2-table binary convs' scratch and tables
  (``bconv_table.py``): uint16 [N, Hp*Wp*8*words] nibble and pair images, ``popcount_table.TABLES`` and
  ``TABLES2``.
- ``SignTables(tables, fnib, thr8)``: the HB-DS first stage's 1x1 binary conv on nibble lookups
  (``first_stage.sign_tables``): ``popcount_table.TABLES``, the filter word's nibbles uint8 [8, O] and
  the thresholds minus one as int8 [R, O] (bit o = [popcount > thr8]).
- ``Depthwise(weights, bias, stride_h, stride_w, mult, row_len)``: a depthwise conv, weights float32
  [KH, KW, C*M], bias [C*M], depth multiplier ``mult``, ``row_len`` the phase planes' row length
  (``layout.phase_planes``).
- ``AmxConv(b_tiles, cfg, wp, c, kh)``: a stride-1 binary conv on AMX tiles: filter tiles ``b_tiles``
  (``amx.amx_filter``, 64-byte aligned), the tile configuration ``cfg`` (``amx.TILE_CONFIG``), the padded
  input width ``wp``, input channels ``c`` and kernel height ``kh`` (layouts: ``amx/layout.py``).

``QMap`` holds its small integers as float32 and the kernels compute x in float32: every value is an
integer below 2^24, so each step is exact and f32(x) is the same, and 16 float lanes run where int64
arithmetic (numba widens int32) would run 8. Kernels unpack the array members of these tuples once, before their loops, and hand plain arrays plus
the int-only tuples (``Pool``, ``QMap``, ``EpMode``, ``BConvGeom``) to their per-pixel helpers: numba
reference-counts the arrays of a tuple each time the tuple is copied, which inside a pixel loop costs
more than the work.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

_F1 = np.zeros(1, np.float32)
_BITS4 = np.zeros((1, 1, 1, 1), np.int32)
_F4 = np.zeros((1, 1, 1, 1), np.float32)


class BConvGeom(NamedTuple):
    kh: int
    kw: int
    stride_h: int
    stride_w: int


class QMap(NamedTuple):
    x_lo: np.float32
    x_hi: np.float32
    scale: np.float32
    offset: np.float32


class OutTransform(NamedTuple):
    mult: np.ndarray
    bias: np.ndarray
    take_min: np.ndarray
    q: QMap


class Pool(NamedTuple):
    fh: int
    fw: int
    sh: int
    sw: int
    pad_top: int
    pad_left: int
    in_h: int
    in_w: int
    oh: int
    ow: int


class EpMode(NamedTuple):
    do_mul: bool
    do_add: bool
    do_quant: bool
    dst_top: int
    dst_left: int


class Epilogue(NamedTuple):
    scale: np.ndarray
    shift: np.ndarray
    out: np.ndarray
    dst: np.ndarray
    mode: EpMode


class Depthwise(NamedTuple):
    weights: np.ndarray
    bias: np.ndarray
    stride_h: int
    stride_w: int
    mult: int
    row_len: int


class NibbleBufs(NamedTuple):
    nibs: np.ndarray
    pairs: np.ndarray
    tables: np.ndarray
    tables2: np.ndarray


class SignTables(NamedTuple):
    tables: np.ndarray
    fnib: np.ndarray
    thr8: np.ndarray


class AmxConv(NamedTuple):
    b_tiles: np.ndarray
    cfg: np.ndarray
    wp: int
    c: int
    kh: int


def out_transform(mult: np.ndarray, bias: np.ndarray, x_lo: int, x_hi: int, q_scale: int = 2,
                  q_offset: int = 0) -> OutTransform:
    """Return the ``OutTransform`` for integers q with x = clamp(q_scale*q + q_offset, x_lo, x_hi).

    q_scale 2, offset 0: q is popc; 1, 0: q is a stored clamp(2*popc); -1, K: q is an AMX dot = K - 2*popc.
    """
    mult = np.ascontiguousarray(mult, np.float32)
    take_min = np.ascontiguousarray(-((mult < 0) != (q_scale < 0)).astype(np.int32))  # -1: min, 0: max
    return OutTransform(mult, np.ascontiguousarray(bias, np.float32), take_min,
                        QMap(np.float32(x_lo), np.float32(x_hi), np.float32(q_scale), np.float32(q_offset)))


def epilogue(scale=None, shift=None, out=None, dst=None, dst_top: int = 0, dst_left: int = 0) -> Epilogue:
    """Return the ``Epilogue``: [mul by scale] [add shift], then pack into ``dst`` or store into ``out``.

    scale/shift float32 [C] (already flushed to zero) or None to skip; exactly one of out/dst.
    """
    if (out is None) == (dst is None):
        raise ValueError("epilogue: give exactly one of out (float) and dst (packed)")
    mode = EpMode(scale is not None, shift is not None, dst is not None, int(dst_top), int(dst_left))
    return Epilogue(_F1 if scale is None else scale, _F1 if shift is None else shift, _F4 if out is None else out,
                    _BITS4 if dst is None else dst, mode)
