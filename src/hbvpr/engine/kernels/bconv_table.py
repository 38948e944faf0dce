"""Binary conv kernels for AVX2 builds with the XOR in the table: ``popcount_table.table_popc``.

Same inputs, outputs and results as ``bconv.bconv`` / ``bconv.bconv_pool`` except the filter: filt_b
uint8 [O/64, 8T, 64], one filter nibble per channel and byte (``popcount_table.nibble_bytes``) in blocks of
the register block's 64 channels (``block_filter``: each block's pass reads one contiguous run, 2-10%
faster than rows of stride O on Zen 3), in the order of ``nibble_bytes(filt, KH*KW)``. Each image's
packed input is split once per call into its ``nibble_image`` (uint16 32 x nibble: the byte offset of
its row of ``TABLES``), where a patch's kernel row is one contiguous run (no per-pixel gather: it was
7% of HB12-FN's conv2), so every 32 channels of one nibble cost one ``vpshufb`` and one byte add (the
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
from .epilogue import finish_row, pooled_sign_thresholds, threshold_pixel
from .jit import JIT, bind, pkernel
from .params import EpMode, NibbleBufs, QMap, out_transform
from .popcount_table import TABLES, TABLES2, block_filter, nibble_bytes, nibble_image, pair_image, pair_popc, table_popc

PIX = 4  # pixels per register block
WIDE_CH = 64  # channels of the main register block


@njit(inline="always", **JIT)
def _popc_quad(bufs, n, bases, step, pair_bases, rows, filt_b, acc):
    """acc uint16 [4, O] = popcounts of image n's 4 patches at nibble offsets bases[:4] against every channel.

    When pixels 1 and 3 are the right neighbours of pixels 0 and 2 (offset + step: a 2x2 pool window, or
    4 pixels of a row) the quad runs as two ``pair_popc`` pairs on the pair image, else on ``table_popc``.
    pair_bases int64 [2] scratch (the caller's own: parallel rows each have theirs).
    """
    o_ch = acc.shape[1]
    c0 = 0
    if bases[1] == bases[0] + step and bases[3] == bases[2] + step:
        img = bufs.pairs[n]
        pair_bases[0] = bases[0]
        pair_bases[1] = bases[2]
        while c0 + WIDE_CH <= o_ch:
            pair_popc(img, pair_bases, rows, bufs.tables2, filt_b, c0, acc, 2, 4)  # 2 pairs x 4 x 16 channels
            c0 += WIDE_CH
        while c0 < o_ch:
            pair_popc(img, pair_bases, rows, bufs.tables2, filt_b, c0, acc, 2, 2)
            c0 += 32
        return
    img = bufs.nibs[n]
    while c0 + WIDE_CH <= o_ch:
        table_popc(img, bases, rows, bufs.tables, filt_b, c0, acc, PIX, 2)  # 2 vectors: WIDE_CH
        c0 += WIDE_CH
    while c0 < o_ch:
        table_popc(img, bases, rows, bufs.tables, filt_b, c0, acc, PIX, 1)
        c0 += 32


@njit(**JIT)
def _images(xpad, geom, bufs):
    """Write every image's ``nibble_image`` and ``pair_image`` (pairs one output pixel apart) into bufs."""
    step = geom.stride_w * 8 * xpad.shape[3]
    for n in range(xpad.shape[0]):
        nibble_image(xpad, n, bufs.nibs[n])
        pair_image(bufs.nibs[n], step, bufs.pairs[n])


@njit(inline="always", **JIT)
def _patch_rows(xpad, geom):
    """Return the ``table_popc`` rows (row_stride, n_rows, row_steps) of a patch in a ``nibble_image`` of xpad."""
    per_px = 8 * xpad.shape[3]
    return (xpad.shape[2] * per_px, geom.kh, geom.kw * per_px)


@pkernel
def bconv_tab(xpad, geom, bufs, filt_b, tr, out):
    """Binary conv, float output: xpad int32 [N,Hp,Wp,words], ``BConvGeom`` geom -> out f32 [N,OH,OW,O].

    bufs: the ``params.NibbleBufs`` scratch (each image's nibble and pair images, written here first).
    """
    n_img, oh, ow, o_ch = out.shape
    wp, per_px = xpad.shape[2], 8 * xpad.shape[3]
    rows = _patch_rows(xpad, geom)
    mult, bias, _, (x_lo, x_hi, q_scale, q_offset) = tr
    _images(xpad, geom, bufs)
    for t in prange(n_img * oh):
        n = t // oh
        oy = t % oh
        qm = QMap(x_lo, x_hi, q_scale, q_offset)  # (numba's parfors: no nested tuple args)
        acc = np.empty((PIX, o_ch), np.uint16)
        bases = np.empty(PIX, np.int64)
        pair_bases = np.empty(2, np.int64)
        for ox0 in range(0, ow, PIX):
            for k in range(PIX):  # the row's last block repeats its last pixel
                bases[k] = (oy * geom.stride_h * wp + min(ox0 + k, ow - 1) * geom.stride_w) * per_px
            _popc_quad(bufs, n, bases, geom.stride_w * per_px, pair_bases, rows, filt_b, acc)
            for k in range(min(PIX, ow - ox0)):
                _transform_popc(acc[k], mult, bias, qm, out[n, oy, ox0 + k])


@pkernel
def bconv_pool_tab(xpad, geom, bufs, filt_b, tr, pool, ep, sthr):
    """Fused binary conv -> max-pool -> ``Epilogue`` (``bconv.bconv_pool``'s contract) on table lookups.

    bufs: the ``params.NibbleBufs`` scratch (each image's nibble and pair images, written here first).
    sthr int32 [2, O] (``epilogue.pooled_sign_thresholds``): a quantizing epilogue as integer thresholds
    on the pooled popcounts (``threshold_pixel``); [2, 0]: the float epilogue (``finish_row``).
    """
    n_img = xpad.shape[0]
    wp, per_px = xpad.shape[2], 8 * xpad.shape[3]
    rows = _patch_rows(xpad, geom)
    fh, fw = pool.fh, pool.fw
    mult, bias, take_min, (x_lo, x_hi, q_scale, q_offset) = tr
    o_ch = mult.shape[0]
    scale, shift, out, dst, (do_mul, do_add, do_quant, dst_top, dst_left) = ep
    _images(xpad, geom, bufs)
    for t in prange(n_img * pool.oh):
        n = t // pool.oh
        py = t % pool.oh
        qm = QMap(x_lo, x_hi, q_scale, q_offset)
        mode = EpMode(do_mul, do_add, do_quant, dst_top, dst_left)
        acc = np.empty((PIX, o_ch), np.uint16)
        lohi = np.empty((2, o_ch), np.int32)
        res_row = np.empty((pool.ow, o_ch), np.float32)
        cells = np.empty(fh * fw + PIX, np.int64)  # the window's patches' nibble offsets
        pair_bases = np.empty(2, np.int64)
        v = np.empty(o_ch, np.int32)
        for px in range(pool.ow):
            n_cells = 0  # the window's conv pixels inside the conv output
            for fy in range(fh):
                cy = py * pool.sh + fy - pool.pad_top
                for fx in range(fw):
                    cx = px * pool.sw + fx - pool.pad_left
                    if 0 <= cy < pool.in_h and 0 <= cx < pool.in_w:
                        cells[n_cells] = (cy * geom.stride_h * wp + cx * geom.stride_w) * per_px
                        n_cells += 1
            for g in range(0, n_cells, PIX):
                for k in range(n_cells, g + PIX):  # pad the last group with copies of its first pixel
                    cells[k] = cells[g]
                _popc_quad(bufs, n, cells[g:g + PIX], geom.stride_w * per_px, pair_bases, rows, filt_b, acc)
                minmax_quad(acc, g == 0, lohi[0], lohi[1])
            if sthr.shape[1]:
                threshold_pixel(lohi[0], lohi[1], take_min, sthr, v, dst, n, py + dst_top, px + dst_left)
            else:
                pool_quad_result(lohi[0], lohi[1], mult, bias, take_min, qm, res_row[px])
        if not sthr.shape[1]:
            finish_row(res_row, pool.ow, scale, shift, out, dst, mode, n, py)


def build(k, job):
    """Return the run() of a ``variants.BConvJob`` on the table-lookup kernels (kernel set k)."""
    tr = out_transform(*job.transform)
    filt_b = block_filter(nibble_bytes(job.filt, job.geom.kh * job.geom.kw), WIDE_CH)
    n_img, size = job.x.shape[0], 8 * job.x[0].size  # the plan's scratch (one call at a time)
    bufs = NibbleBufs(np.empty((n_img, size), np.uint16), np.empty((n_img, size), np.uint16), TABLES, TABLES2)
    if job.pool is None:
        return bind(k.bconv_tab, job.x, job.geom, bufs, filt_b, tr, job.out)
    sthr = pooled_sign_thresholds(tr, job.ep, 32 * job.filt.shape[0] + 1) if job.ep.mode.do_quant else None
    return bind(k.bconv_pool_tab, job.x, job.geom, bufs, filt_b, tr, job.pool, job.ep,
                np.zeros((2, 0), np.int32) if sthr is None else sthr)
