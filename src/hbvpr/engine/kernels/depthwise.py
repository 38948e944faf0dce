"""Depthwise conv kernels (HB-DS first layer) in TFLite's float32 order, on stride-phase planes.

Tiles of ``DW_TILE`` flat output positions L = oy*row_len + ox are computed at once, vectorized across
L: for each output channel oc (reading input channel c = oc // M) acc = bias; for ky: for kx:
acc = f32(acc + f32(x*w)) (separate multiply and add, no FMA), in order. ``dw_any_tile`` runs them as
register blocks (``simd.dw_taps``: up to ``DW_OUTS`` = 12 outputs of one input channel x 32
positions with AVX-512, 6 x 16 on AVX2; the sums in registers over all taps). Planes come from ``layout.phase_planes`` / ``layout.split_row`` (whole image,
each input row split once).
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from .jit import JIT, pkernel
from .simd import LANES, WIDE, dw_taps

DW_TILE = 512  # flat output positions per depthwise tile (a multiple of 64)
# outputs per register block (outs x vecs sums + vecs inputs + 1 broadcast weight): AVX-512 12 x 2 = 27 of 32 zmm;
# AVX2 6 x 1 = 15 of 16 ymm (a 16-lane value is two); NEON 6 x 1 = 29 of 32 q (a 16-lane value is four)
DW_OUTS = 12 if WIDE else 6
DW_VECS = 2 if WIDE else 1  # 16-position vectors per register block


@njit(inline="always", **JIT)
def _dw_block(flat, pos, tap_off, w, bias, col0, out, li0, n_out, two):
    """``simd.dw_taps`` for n_out (12, 8, 6, 4, 2 or 1) outputs x 2 (``two``) or 1 vectors (literal sizes)."""
    if two:
        if n_out == 12:
            dw_taps(flat, pos, tap_off, w, bias, col0, out, li0, 12, 2)
        elif n_out == 8:
            dw_taps(flat, pos, tap_off, w, bias, col0, out, li0, 8, 2)
        elif n_out == 6:
            dw_taps(flat, pos, tap_off, w, bias, col0, out, li0, 6, 2)
        elif n_out == 4:
            dw_taps(flat, pos, tap_off, w, bias, col0, out, li0, 4, 2)
        elif n_out == 2:
            dw_taps(flat, pos, tap_off, w, bias, col0, out, li0, 2, 2)
        else:
            dw_taps(flat, pos, tap_off, w, bias, col0, out, li0, 1, 2)
    elif n_out == 12:
        dw_taps(flat, pos, tap_off, w, bias, col0, out, li0, 12, 1)
    elif n_out == 8:
        dw_taps(flat, pos, tap_off, w, bias, col0, out, li0, 8, 1)
    elif n_out == 6:
        dw_taps(flat, pos, tap_off, w, bias, col0, out, li0, 6, 1)
    elif n_out == 4:
        dw_taps(flat, pos, tap_off, w, bias, col0, out, li0, 4, 1)
    elif n_out == 2:
        dw_taps(flat, pos, tap_off, w, bias, col0, out, li0, 2, 1)
    else:
        dw_taps(flat, pos, tap_off, w, bias, col0, out, li0, 1, 1)


@njit(**JIT)
def dw_any_tile(planes, n, l0, dw, out):
    """Depthwise conv of flat output positions l0 .. l0+T into out (``Depthwise`` dw).

    planes [N, C, sh, sw, P] (``layout.phase_planes`` or ``layout.split_row``, the whole image);
    flat position L = oy*row_len + ox, T a multiple of 16. For each output channel oc (reading
    c = oc // M): s = bias; for ky: for kx: s = f32(s + f32(x*w)). out float32 [C*M, T]: the sums;
    out int32 [ceil(C*M/32), T], zeroed by the caller: their sign bits, bit oc % 32 of word oc // 32 =
    [s <= -FLT_MIN] (``simd.dw_taps``). Register blocks of up to 12 outputs of one input channel x 32
    positions: each input vector load serves 12 outputs, the sums stay in registers over all KH*KW
    taps. Positions with ox >= OW are computed and ignored by the caller.
    """
    kh, kw, cm = dw.weights.shape
    c_in, sh, sw, plane = planes.shape[1], planes.shape[2], planes.shape[3], planes.shape[4]
    w = dw.weights.reshape(kh * kw, cm)
    tile = out.shape[1]
    if tile % 16 or l0 + tile + (kh - 1) // sh * dw.row_len + (kw - 1) // sw > plane:
        raise ValueError("dw_any_tile: tile not a multiple of 16 or beyond the planes")  # simd reads unchecked
    tap_off = np.empty(kh * kw, np.int64)  # tap (ky, kx) reads plane (ky % sh, kx % sw) shifted by rows/columns
    for ky in range(kh):
        for kx in range(kw):
            tap_off[ky * kw + kx] = ((ky % sh) * sw + kx % sw) * plane + (ky // sh) * dw.row_len + kx // sw
    for c in range(c_in):
        flat = planes[n, c].reshape(sh * sw * plane)
        li0 = 0
        while li0 < tile:  # positions outer, outputs inner: a block's input vectors are still in L1 for the next
            two = li0 + DW_VECS * LANES <= tile and DW_VECS == 2
            m0 = 0
            while m0 < dw.mult:
                left = dw.mult - m0
                n_out = (12 if left >= 12 and DW_OUTS >= 12 else 8 if left >= 8 and DW_OUTS >= 8 else 6 if left >= 6
                         else 4 if left >= 4 else 2 if left >= 2 else 1)
                _dw_block(flat, l0 + li0, tap_off, w, dw.bias, c * dw.mult + m0, out, li0, n_out, two)
                m0 += n_out
            li0 += 2 * LANES if two else LANES


@pkernel
def depthwise(planes, dw, out):
    """Depthwise conv: planes [N,C,sh,sw,P] (``Depthwise`` dw) -> out float32 [N,OH,OW,C*M]."""
    n_img, oh, ow, cm = out.shape
    row_len = dw.row_len
    n_tiles = (oh * row_len + DW_TILE - 1) // DW_TILE
    for t in prange(n_img * n_tiles):
        n = t // n_tiles
        l0 = (t % n_tiles) * DW_TILE
        acc = np.empty((cm, DW_TILE), np.float32)
        dw_any_tile(planes, n, l0, dw, acc)
        for li in range(DW_TILE):
            oy = (l0 + li) // row_len
            ox = (l0 + li) % row_len
            if oy < oh and ox < ow:
                for oc in range(cm):
                    out[n, oy, ox, oc] = acc[oc, li]


@pkernel
def depthwise_quantize(planes, dw, oh, ow, dst, dst_top, dst_left):
    """Depthwise conv [OH, OW] (``Depthwise`` dw) then sign-pack into dst int32 [N, *, *, ceil(C*M/32)] at the offset."""
    n_img = planes.shape[0]
    row_len = dw.row_len
    words = dst.shape[3]
    n_tiles = (oh * row_len + DW_TILE - 1) // DW_TILE
    for t in prange(n_img * n_tiles):
        n = t // n_tiles
        l0 = (t % n_tiles) * DW_TILE
        bits = np.zeros((words, DW_TILE), np.int32)
        dw_any_tile(planes, n, l0, dw, bits)
        oy = l0 // row_len
        ox = l0 % row_len
        for li in range(DW_TILE):
            if oy < oh and ox < ow:
                for wd in range(words):
                    dst[n, oy + dst_top, ox + dst_left, wd] = bits[wd, li]
            ox += 1
            if ox == row_len:
                ox = 0
                oy += 1


