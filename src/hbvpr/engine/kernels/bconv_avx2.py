"""Binary conv kernels for AVX2 builds: the ``bconv`` sums on nibble words (``popcount_avx2.nibble_popc``).

Same inputs, outputs and results as ``bconv.bconv`` / ``bconv.bconv_pool`` except the filter: filt_nib
int32 [2T, O], the nibble words of the tap-major filter (``popcount_avx2.split_filter``). Each output
pixel's patch is gathered once as 2T nibble words; the register block is 4 pixels x 16 channels (8 byte
accumulators of 32 bytes, 2 filter vectors, a table and a broadcast: the 16 ymm registers).
popc[o] = sum over taps of popcount(x XOR w), integer sums (exact in any order).
O must be a multiple of 16 (``variants.py`` checks it).
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from .bconv import _transform_popc, minmax_quad, pool_quad_result
from .epilogue import finish_row
from .jit import JIT, bind, pkernel
from .params import EpMode, QMap, out_transform
from .popcount_avx2 import LO_MASK, nibble_popc, split_filter

PIX = 4  # pixels per register block
VECS = 2  # 8-channel vectors per register block
BLOCK_CH = 8 * VECS


@njit(**JIT)
def _gather_nibbles(xpad, n, ys, xs, kh, kw, patch):
    """patch[k, 2t], patch[k, 2t+1] = nibble words of tap t of the patch at input corner (ys[k], xs[k]), k < 4."""
    wp, words = xpad.shape[2], xpad.shape[3]
    run = kw * words  # one kernel row of the patch: contiguous in xpad
    img = xpad[n].reshape(xpad.shape[1] * wp * words)
    for k in range(PIX):
        prow = patch[k]
        for ky in range(kh):
            src = np.uint64(((ys[k] + ky) * wp + xs[k]) * words)  # >= 0: no wraparound checks
            dst = np.uint64(2 * ky * run)
            for j in range(np.uint64(run)):
                w = img[src + j]
                prow[dst + 2 * j] = w & LO_MASK
                prow[dst + 2 * j + 1] = (w >> 4) & LO_MASK


@njit(**JIT)
def _popc_quad(patch, filt_nib, acc):
    """acc int32 [4, O] = popcounts of the 4 gathered patches against every channel (16 at a time)."""
    for c0 in range(0, filt_nib.shape[1], BLOCK_CH):
        nibble_popc(patch, 0, filt_nib, c0, acc, 0, PIX, VECS)


@pkernel
def bconv_nib(xpad, geom, filt_nib, tr, out):
    """Binary conv, float output: xpad int32 [N,Hp,Wp,words], ``BConvGeom`` geom -> out f32 [N,OH,OW,O]."""
    n_img, oh, ow, o_ch = out.shape
    n_words = filt_nib.shape[0]
    mult, bias, _, (x_lo, x_hi, q_scale, q_offset) = tr
    for t in prange(n_img * oh):
        n = t // oh
        oy = t % oh
        qm = QMap(x_lo, x_hi, q_scale, q_offset)  # (numba's parfors: no nested tuple args)
        patch = np.empty((PIX, n_words), np.int32)
        acc = np.empty((PIX, o_ch), np.int32)
        ys = np.empty(PIX, np.int64)
        xs = np.empty(PIX, np.int64)
        for ox0 in range(0, ow, PIX):
            for k in range(PIX):
                ys[k] = oy * geom.stride_h
                xs[k] = min(ox0 + k, ow - 1) * geom.stride_w  # the row's last block repeats its last pixel
            _gather_nibbles(xpad, n, ys, xs, geom.kh, geom.kw, patch)
            _popc_quad(patch, filt_nib, acc)
            for k in range(min(PIX, ow - ox0)):
                _transform_popc(acc[k], mult, bias, qm, out[n, oy, ox0 + k])


@pkernel
def bconv_pool_nib(xpad, geom, filt_nib, tr, pool, ep):
    """Fused binary conv -> max-pool -> ``Epilogue`` (``bconv.bconv_pool``'s contract) on nibble words."""
    n_img = xpad.shape[0]
    n_words, o_ch = filt_nib.shape
    fh, fw = pool.fh, pool.fw
    mult, bias, take_min, (x_lo, x_hi, q_scale, q_offset) = tr
    scale, shift, out, dst, (do_mul, do_add, do_quant, dst_top, dst_left) = ep
    for t in prange(n_img * pool.oh):
        n = t // pool.oh
        py = t % pool.oh
        qm = QMap(x_lo, x_hi, q_scale, q_offset)
        mode = EpMode(do_mul, do_add, do_quant, dst_top, dst_left)
        patch = np.empty((PIX, n_words), np.int32)
        acc = np.empty((PIX, o_ch), np.int32)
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
                _gather_nibbles(xpad, n, ys[g:g + PIX], xs[g:g + PIX], geom.kh, geom.kw, patch)
                _popc_quad(patch, filt_nib, acc)
                minmax_quad(acc, g == 0, lohi[0], lohi[1])
            pool_quad_result(lohi[0], lohi[1], mult, bias, take_min, qm, res_row[px])
        finish_row(res_row, pool.ow, scale, shift, out, dst, mode, n, py)


def build(k, job):
    """Return the run() of a ``variants.BConvJob`` on the nibble-word kernels (kernel set k)."""
    tr = out_transform(*job.transform)
    filt_nib = split_filter(job.filt)
    if job.pool is None:
        return bind(k.bconv_nib, job.x, job.geom, filt_nib, tr, job.out)
    return bind(k.bconv_pool_nib, job.x, job.geom, filt_nib, tr, job.pool, job.ep)
