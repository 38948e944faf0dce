"""Binary conv kernels for AVX2 builds with the XOR in the table: ``popcount_avx2.table_popc``.

Same inputs, outputs and results as ``bconv.bconv`` / ``bconv.bconv_pool`` except the filter: filt_b
uint8 [O/64, 8T, 64], one filter nibble per channel and byte (``popcount_avx2.nibble_bytes``) in blocks of
the register block's 64 channels (``block_filter``: each block's pass reads one contiguous run, 2-10%
faster than rows of stride O on Zen 3). Each output
pixel's patch is gathered once as its 8T nibbles (uint16 32 x nibble: the byte offset of its row of
``TABLES``), so every 32 channels of one nibble cost one ``vpshufb`` and one byte add (the
``avx2-nibble`` kernels also XOR). Register block: 4 pixels x 64 channels (8 byte accumulators,
2 filter vectors, 4 tables: 64 filter bytes per 8 lookups, as avx2-nibble; 2 pixels x 128 channels
read twice as many, from L2, and ran slower), then 32 channels at a time for the rest. The pooled
kernel pools the popcounts (``bconv.minmax_quad``) and transforms once per window.
popc[o] = sum over taps of popcount(x XOR w); integer sums, exact in any order. O must be a multiple of
32 and 32T < 65536 (16-bit sums; ``variants.py`` checks both).
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from .bconv import _transform_popc, minmax_quad, pool_quad_result
from .epilogue import finish_row
from .jit import JIT, bind, pkernel
from .params import EpMode, QMap, out_transform
from .popcount_avx2 import TABLES, block_filter, nibble_bytes, table_popc

PIX = 4  # pixels per register block
WIDE_CH = 64  # channels of the main register block


@njit(**JIT)
def _gather_nibbles(xpad, n, ys, xs, kh, kw, nibs):
    """nibs[k] = 32 x the input nibbles of the patch at input corner (ys[k], xs[k]), k < 4 (``nibble_bytes`` order).

    Per kernel row r, its run of R bytes (contiguous in xpad): nibs[k, 2Rr + i] = 32 * (byte i & 15),
    nibs[k, 2Rr + R + i] = 32 * (byte i >> 4): the byte offsets of their ``TABLES`` rows.
    """
    wp, words = xpad.shape[2], xpad.shape[3]
    run = 4 * kw * words
    img = xpad[n].reshape(xpad.shape[1] * wp * words).view(np.uint8)
    for k in range(PIX):
        row = nibs[k]
        for ky in range(kh):
            src = np.uint64(4 * ((ys[k] + ky) * wp + xs[k]) * words)  # >= 0: no wraparound checks
            dst = np.uint64(2 * ky * run)
            for i in range(np.uint64(run)):
                row[dst + i] = np.uint16(img[src + i] & np.uint8(15)) << np.uint16(5)
            for i in range(np.uint64(run)):
                row[dst + np.uint64(run) + i] = np.uint16(img[src + i] >> np.uint8(4)) << np.uint16(5)


@njit(**JIT)
def _popc_quad(nibs, tables, filt_b, acc):
    """acc uint16 [4, O] = popcounts of the 4 gathered patches against every channel (filt_b blocked)."""
    o_ch = acc.shape[1]
    c0 = 0
    while c0 + WIDE_CH <= o_ch:
        table_popc(nibs, 0, tables, filt_b, c0, acc, 0, PIX, 2)  # 2 vectors: WIDE_CH
        c0 += WIDE_CH
    while c0 < o_ch:
        table_popc(nibs, 0, tables, filt_b, c0, acc, 0, PIX, 1)
        c0 += 32


@pkernel
def bconv_tab(xpad, geom, tables, filt_b, tr, out):
    """Binary conv, float output: xpad int32 [N,Hp,Wp,words], ``BConvGeom`` geom -> out f32 [N,OH,OW,O]."""
    n_img, oh, ow, o_ch = out.shape
    n_steps = filt_b.shape[1]
    mult, bias, _, (x_lo, x_hi, q_scale, q_offset) = tr
    for t in prange(n_img * oh):
        n = t // oh
        oy = t % oh
        qm = QMap(x_lo, x_hi, q_scale, q_offset)  # (numba's parfors: no nested tuple args)
        nibs = np.empty((PIX, n_steps), np.uint16)
        acc = np.empty((PIX, o_ch), np.uint16)
        ys = np.empty(PIX, np.int64)
        xs = np.empty(PIX, np.int64)
        for ox0 in range(0, ow, PIX):
            for k in range(PIX):
                ys[k] = oy * geom.stride_h
                xs[k] = min(ox0 + k, ow - 1) * geom.stride_w  # the row's last block repeats its last pixel
            _gather_nibbles(xpad, n, ys, xs, geom.kh, geom.kw, nibs)
            _popc_quad(nibs, tables, filt_b, acc)
            for k in range(min(PIX, ow - ox0)):
                _transform_popc(acc[k], mult, bias, qm, out[n, oy, ox0 + k])


@pkernel
def bconv_pool_tab(xpad, geom, tables, filt_b, tr, pool, ep):
    """Fused binary conv -> max-pool -> ``Epilogue`` (``bconv.bconv_pool``'s contract) on table lookups."""
    n_img = xpad.shape[0]
    n_steps = filt_b.shape[1]
    fh, fw = pool.fh, pool.fw
    mult, bias, take_min, (x_lo, x_hi, q_scale, q_offset) = tr
    o_ch = mult.shape[0]
    scale, shift, out, dst, (do_mul, do_add, do_quant, dst_top, dst_left) = ep
    for t in prange(n_img * pool.oh):
        n = t // pool.oh
        py = t % pool.oh
        qm = QMap(x_lo, x_hi, q_scale, q_offset)
        mode = EpMode(do_mul, do_add, do_quant, dst_top, dst_left)
        nibs = np.empty((PIX, n_steps), np.uint16)
        acc = np.empty((PIX, o_ch), np.uint16)
        lohi = np.empty((2, o_ch), np.int32)
        res_row = np.empty((pool.ow, o_ch), np.float32)
        ys = np.empty(fh * fw + PIX, np.int64)
        xs = np.empty(fh * fw + PIX, np.int64)
        for px in range(pool.ow):
            n_cells = 0  # the window's conv pixels inside the conv output
            for fy in range(fh):
                cy = py * pool.sh + fy - pool.pad_top
                for fx in range(fw):
                    cx = px * pool.sw + fx - pool.pad_left
                    if 0 <= cy < pool.in_h and 0 <= cx < pool.in_w:
                        ys[n_cells] = cy * geom.stride_h
                        xs[n_cells] = cx * geom.stride_w
                        n_cells += 1
            for g in range(0, n_cells, PIX):
                for k in range(n_cells, g + PIX):  # pad the last group with copies of its first pixel
                    ys[k] = ys[g]
                    xs[k] = xs[g]
                _gather_nibbles(xpad, n, ys[g:g + PIX], xs[g:g + PIX], geom.kh, geom.kw, nibs)
                _popc_quad(nibs, tables, filt_b, acc)
                minmax_quad(acc, g == 0, lohi[0], lohi[1])
            pool_quad_result(lohi[0], lohi[1], mult, bias, take_min, qm, res_row[px])
        finish_row(res_row, pool.ow, scale, shift, out, dst, mode, n, py)


def build(k, job):
    """Return the run() of a ``variants.BConvJob`` on the table-lookup kernels (kernel set k)."""
    tr = out_transform(*job.transform)
    filt_b = block_filter(nibble_bytes(job.filt, job.geom.kh), WIDE_CH)
    if job.pool is None:
        return bind(k.bconv_tab, job.x, job.geom, TABLES, filt_b, tr, job.out)
    return bind(k.bconv_pool_tab, job.x, job.geom, TABLES, filt_b, tr, job.pool, job.ep)
