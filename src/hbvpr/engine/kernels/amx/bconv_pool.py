"""Fused binary conv (stride 1) on AMX int8 tiles -> max-pool -> the shared epilogue.

A binary conv's popcount sum equals an int8 dot product of +-1 values: with x, w in {-1, +1}
(bit 0 -> +1, bit 1 -> -1, see ``engine/packing.py``), dot = sum x*w = K - 2*popc over the
K = KH*KW*Cin taps, so 2*popc = K - dot exactly. ``TDPBSSD`` multiplies a 16x64 int8 tile by a 64x16
one into 16x16 int32 in one instruction, twice the binary MACs per cycle of AVX-512 XOR + VPOPCNTD.
Layouts: ``layout.py``.
"""

from __future__ import annotations

import numpy as np
from numba import prange

from ..epilogue import finish_row, pool_ints_row
from ..jit import pkernel
from ..params import EpMode, QMap
from .intrinsics import address, tile_config, tile_dpbssd, tile_load, tile_release, tile_store, tile_zero
from .layout import band_blocks_jit


@pkernel
def amx_bconv_pool(x_i8, conv, tr, pool, ep):
    """Binary conv on tiles (``AmxConv`` conv) -> max-pool (``Pool``) -> ``Epilogue`` (same results as
    ``bconv.bconv_pool``).

    Per pooled row, the conv rows of its windows are computed as one band of 16-pixel tiles (2 x 2
    output tiles at a time: each loaded A or B tile serves two TDPBSSD; kernel row ky outside the pixel
    blocks, so the (channel pair, ky) slice of B tiles, 16 KB for HB12-FN's conv2, is read from L1 by
    every block, the C tiles reloaded from the row's int32 buffer per ky) and stored as int32 dots
    [band pixels, O]; the pool then takes T(min) or T(max) of the window's dots (``OutTransform`` tr
    with q_scale -1, q_offset K: x = K - dot).
    x_i8 int8 [N, P, L] from ``unpack_pm1``.
    """
    n_img = x_i8.shape[0]
    length = x_i8.shape[2]
    b_tiles, cfg, wp, c, kh = conv
    mult, bias, take_min, (x_lo, x_hi, q_scale, q_offset) = tr
    scale, shift, out, dst, (do_mul, do_add, do_quant, dst_top, dst_left) = ep
    n_chunks = b_tiles.shape[2]
    o_ch = b_tiles.shape[0] * 32
    b_flat = b_tiles.reshape(b_tiles.size)
    split = x_i8.shape[1] == 2
    a_step = 2 if split else 1  # pixels between a tile's rows
    a_second = 1 if split else 16  # first pixel of the second pixel tile
    a_stride = np.int64(a_step * c)
    out_b = np.int64(o_ch * 4)
    c_stride = a_step * out_b
    for t in prange(n_img * pool.oh):
        n = t // pool.oh
        py = t % pool.oh
        qm = QMap(x_lo, x_hi, q_scale, q_offset)  # (numba's parfors: no nested tuple args)
        mode = EpMode(do_mul, do_add, do_quant, dst_top, dst_left)
        r0 = max(0, py * pool.sh - pool.pad_top)
        r1 = min(pool.in_h - 1, py * pool.sh - pool.pad_top + pool.fh - 1)
        blocks = band_blocks_jit(r1 - r0 + 1, wp)
        raw = np.empty(blocks * 16 * o_ch + 16, np.int32)  # tile stores: 64-byte aligned rows
        a0 = ((-address(raw)) % 64) // 4
        acc = raw[a0:a0 + blocks * 16 * o_ch].reshape(blocks * 16, o_ch)
        res_row = np.empty((pool.ow, o_ch), np.float32)
        lohi = np.empty((2, o_ch), np.int32)
        img = x_i8[n]
        m0 = r0 * wp
        tile_config(cfg)
        for pair in range(o_ch // 32):
            for ky in range(kh):  # B tiles of (pair, ky) stay in L1 while every pixel block uses them
                b_off = np.int64((pair * kh + ky) * n_chunks * 2048)
                for mb in range(0, blocks, 2):
                    c_off = np.int64((mb * 16 * o_ch + pair * 32) * 4)
                    if ky == 0:
                        tile_zero(0)
                        tile_zero(1)
                        tile_zero(2)
                        tile_zero(3)
                    else:
                        tile_load(0, acc, c_off, c_stride)
                        tile_load(1, acc, c_off + 64, c_stride)
                        tile_load(2, acc, c_off + a_second * out_b, c_stride)
                        tile_load(3, acc, c_off + a_second * out_b + 64, c_stride)
                    q0 = m0 + mb * 16 + ky * wp  # data pixel of the first tile's first row
                    q1 = q0 + a_second
                    off0 = np.int64(q0 * c - 32 * (q0 & 1) + (q0 & 1) * length) if split else np.int64(q0 * c)
                    off1 = np.int64(q1 * c - 32 * (q1 & 1) + (q1 & 1) * length) if split else np.int64(q1 * c)
                    for j in range(n_chunks):
                        tile_load(4, img, off0 + j * 64, a_stride)
                        tile_load(6, b_flat, b_off + j * 2048, np.int64(64))
                        tile_dpbssd(0, 4, 6)
                        tile_load(7, b_flat, b_off + j * 2048 + 1024, np.int64(64))
                        tile_dpbssd(1, 4, 7)
                        tile_load(5, img, off1 + j * 64, a_stride)
                        tile_dpbssd(2, 5, 6)
                        tile_dpbssd(3, 5, 7)
                    tile_store(0, acc, c_off, c_stride)
                    tile_store(1, acc, c_off + 64, c_stride)
                    tile_store(2, acc, c_off + a_second * out_b, c_stride)
                    tile_store(3, acc, c_off + a_second * out_b + 64, c_stride)
        tile_release()
        pool_ints_row(acc, wp, r0, pool, py, mult, bias, take_min, qm, lohi, res_row)
        finish_row(res_row, pool.ow, scale, shift, out, dst, mode, n, py)
