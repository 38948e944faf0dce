"""The HB-DS first stage in one kernel: depthwise conv -> sign-pack -> 1x1 binary conv, per tile.

The stage stores the 1x1 binary conv's clamped popcount term x = clamp(2*popc, x_lo, x_hi) (small
integers) instead of its float output y = T(x) = f32(f32(x)*mult' + bias'). T is monotone per channel
(non-decreasing for mult' >= 0, non-increasing for mult' < 0; float rounding keeps order), so
max-pooling y equals T(max x) or T(min x) exactly: the next step (``epilogue.pool_ints``) pools the
integers, then applies T, batch norm and the sign. A quarter of the bytes of the float tensor cross
the stage boundary.
"""

from __future__ import annotations

import numpy as np
from numba import prange

from .depthwise import DW_TILE, dw_any_tile, pack_tile
from .jit import pkernel, popcount
from .layout import fill_band


@pkernel
def depthwise_bconv1x1(x, pad_top, pad_left, dw, oh, ow, filt, tr, dst):
    """Depthwise conv -> sign-pack -> 1x1 binary conv: dst[n, oy, ox, o] = clamp(2*popc, tr.q.x_lo, tr.q.x_hi).

    x float32 [N,H,W,C] (padded by pad_top/pad_left virtually), ``Depthwise`` dw; each tile of DW_TILE
    flat positions builds its own slice of the phase planes (``fill_band``, cache-resident: no
    image-sized planes buffer) and runs ``dw_any_tile`` on it. filt int32 [words, O] (``bconv_filter_t``
    of a 1x1 filter), dst integer [N, OH, OW, O] (uint8/int16: holds 0..x_hi);
    popc = sum_w popcount(bits_w XOR filt[w, o]).
    """
    n_img, c = x.shape[0], x.shape[3]
    kh, kw, cm = dw.weights.shape
    words, o_ch = filt.shape
    row_len = dw.row_len
    span = DW_TILE + (kh - 1) // dw.stride_h * row_len + (kw - 1) // dw.stride_w
    n_tiles = (oh * row_len + DW_TILE - 1) // DW_TILE
    q_lo, q_hi, _, _ = tr.q
    x_lo, x_hi = np.int64(q_lo), np.int64(q_hi)  # exact: QMap holds small integers
    f0 = filt[0]
    f1 = filt[words - 1]  # filt[1] when words == 2 (not indexed otherwise: bounds-checked runs stay in range)
    for t in prange(n_img * n_tiles):
        n = t // n_tiles
        l0 = (t % n_tiles) * DW_TILE
        tile = min(DW_TILE, (oh * row_len - l0 + 15) // 16 * 16)  # the last tile: only what is left
        lp = np.empty((1, c, dw.stride_h, dw.stride_w, span), np.float32)
        acc = np.empty((cm, tile), np.float32)
        bits = np.empty((words, tile), np.int32)
        popc = np.empty(o_ch, np.int32)
        fill_band(x, n, l0, pad_top, pad_left, row_len, lp)
        dw_any_tile(lp, 0, 0, dw, acc)
        pack_tile(acc, bits)
        oy = l0 // row_len
        ox = l0 % row_len
        for li in range(tile):
            if oy < oh and ox < ow and words == 2:  # one pass: both words, clamp, store
                b0 = bits[0, li]
                b1 = bits[1, li]
                row = dst[n, oy, ox]
                for o in range(o_ch):
                    p = popcount(b0 ^ f0[o]) + popcount(b1 ^ f1[o])
                    row[o] = min(max(2 * p, x_lo), x_hi)
            elif oy < oh and ox < ow:
                for o in range(o_ch):
                    popc[o] = 0
                for wd in range(words):
                    b = bits[wd, li]
                    for o in range(o_ch):
                        popc[o] += popcount(b ^ filt[wd, o])
                row = dst[n, oy, ox]
                for o in range(o_ch):
                    row[o] = min(max(2 * popc[o], x_lo), x_hi)
            ox += 1
            if ox == row_len:
                ox = 0
                oy += 1
