"""Binary conv kernels on XOR + popcount (AVX-512 VPOPCNTD): plain (float output) and fused with the pool.

Input xpad int32 [N, Hp, Wp, words], already padded with zero words (+1); filt int32 [T, O] with
T = KH*KW*words taps in (ky, kx, word) order (``ops.bconv_filter_t``);
popc[o] = sum over taps of popcount(x XOR w) (integer sums: any order is exact). Several output pixels
share every filter load; four taps (the last 1-3 together) are summed per statement.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from .epilogue import finish_row, pick, transform_q
from .jit import FLT_LOWEST, JIT, bind, pkernel, popcount
from .params import EpMode, QMap, out_transform


@njit(**JIT)
def _bconv_pixel_pair(xpad, n, iy0, ix0, ix1, kh, kw, filt, patch, acc0, acc1):
    """Popcounts of two output pixels: acc [O] = sum over taps and words of popcount(x XOR w).

    xpad int32 [N,Hp,Wp,words] (already padded with zero words); filt int32 [T, O] with
    T = KH*KW*words taps in (ky, kx, word) order; patch int32 [2, T] scratch. The two input patches
    are gathered first, then four taps (the last 1-3 together) are summed per statement (integer sums:
    any order is exact).
    """
    n_taps, o_ch = filt.shape
    words = xpad.shape[3]
    t = 0
    for ky in range(kh):
        for kx in range(kw):
            for wd in range(words):
                patch[0, t] = xpad[n, iy0 + ky, ix0 + kx, wd]
                patch[1, t] = xpad[n, iy0 + ky, ix1 + kx, wd]
                t += 1
    for o in range(o_ch):
        acc0[o] = 0
        acc1[o] = 0
    t = 0
    while t + 4 <= n_taps:
        a0 = patch[0, t]
        a1 = patch[0, t + 1]
        a2 = patch[0, t + 2]
        a3 = patch[0, t + 3]
        b0 = patch[1, t]
        b1 = patch[1, t + 1]
        b2 = patch[1, t + 2]
        b3 = patch[1, t + 3]
        for o in range(o_ch):
            f0 = filt[t, o]
            f1 = filt[t + 1, o]
            f2 = filt[t + 2, o]
            f3 = filt[t + 3, o]
            acc0[o] += (popcount(a0 ^ f0) + popcount(a1 ^ f1)) + (popcount(a2 ^ f2) + popcount(a3 ^ f3))
            acc1[o] += (popcount(b0 ^ f0) + popcount(b1 ^ f1)) + (popcount(b2 ^ f2) + popcount(b3 ^ f3))
        t += 4
    rest = n_taps - t
    if rest == 3:
        a0 = patch[0, t]
        a1 = patch[0, t + 1]
        a2 = patch[0, t + 2]
        b0 = patch[1, t]
        b1 = patch[1, t + 1]
        b2 = patch[1, t + 2]
        for o in range(o_ch):
            f0 = filt[t, o]
            f1 = filt[t + 1, o]
            f2 = filt[t + 2, o]
            acc0[o] += (popcount(a0 ^ f0) + popcount(a1 ^ f1)) + popcount(a2 ^ f2)
            acc1[o] += (popcount(b0 ^ f0) + popcount(b1 ^ f1)) + popcount(b2 ^ f2)
    elif rest == 2:
        a0 = patch[0, t]
        a1 = patch[0, t + 1]
        b0 = patch[1, t]
        b1 = patch[1, t + 1]
        for o in range(o_ch):
            f0 = filt[t, o]
            f1 = filt[t + 1, o]
            acc0[o] += popcount(a0 ^ f0) + popcount(a1 ^ f1)
            acc1[o] += popcount(b0 ^ f0) + popcount(b1 ^ f1)
    elif rest == 1:
        a0 = patch[0, t]
        b0 = patch[1, t]
        for o in range(o_ch):
            f0 = filt[t, o]
            acc0[o] += popcount(a0 ^ f0)
            acc1[o] += popcount(b0 ^ f0)


@njit(inline="always", **JIT)
def _transform_popc(acc, mult, bias, qm, res):
    """res[o] = LCE transform of popc acc[o] (an ``OutTransform``'s arrays, qm.scale 2): f32(f32(clamp(2*popc))*m' + b')."""
    for o in range(acc.shape[0]):
        v = np.float32(acc[o]) * qm.scale + qm.offset  # exact: small integers in float32 (see params.py)
        v = qm.x_lo if v < qm.x_lo else v
        v = qm.x_hi if v > qm.x_hi else v
        res[o] = v * mult[o] + bias[o]


@njit(inline="always", **JIT)
def minmax_quad(acc, first, lo, hi):
    """lo/hi int32 [O] = per-channel min/max over the 4 rows of acc [4, O] (and their old values unless first).

    The pooled bconv kernels of the AVX2 variants pool popcounts, not floats: the max over a window of
    T(q) is T(min q) or T(max q) per channel (``params.OutTransform``'s take_min; ``pool_quad_result``).
    The rows are taken as 1-D views and the ``first`` branch sits outside the channel loops, so both
    loops vectorize (written as one loop over acc[k, o] with the branch inside it took 0.1 ms of
    HB12-FN's 1 ms conv2 on Zen 3; this form 0.01 ms).
    """
    a0, a1, a2, a3 = acc[0], acc[1], acc[2], acc[3]
    if first:
        for o in range(acc.shape[1]):
            hi[o] = np.int32(max(max(a0[o], a1[o]), max(a2[o], a3[o])))
            lo[o] = np.int32(min(min(a0[o], a1[o]), min(a2[o], a3[o])))
    else:
        for o in range(acc.shape[1]):
            hi[o] = max(hi[o], np.int32(max(max(a0[o], a1[o]), max(a2[o], a3[o]))))
            lo[o] = min(lo[o], np.int32(min(min(a0[o], a1[o]), min(a2[o], a3[o]))))


@njit(inline="always", **JIT)
def pool_quad_result(lo, hi, mult, bias, take_min, qm, res):
    """res[o] = T(lo[o]) where take_min[o] (-1) else T(hi[o]): the window's max of the transformed outputs."""
    for o in range(res.shape[0]):
        res[o] = transform_q(mult, bias, qm, o, pick(lo[o], hi[o], take_min[o]))


@pkernel
def bconv(xpad, geom, filt, tr, out):
    """Binary conv, float output: xpad int32 [N,Hp,Wp,words], ``BConvGeom`` geom -> out f32 [N,OH,OW,O]."""
    n_img, oh, ow, o_ch = out.shape
    n_taps = filt.shape[0]
    mult, bias, _, (x_lo, x_hi, q_scale, q_offset) = tr
    for t in prange(n_img * oh):
        n = t // oh
        oy = t % oh
        qm = QMap(x_lo, x_hi, q_scale, q_offset)  # (numba's parfors: no nested tuple args)
        acc0 = np.empty(o_ch, np.int32)
        acc1 = np.empty(o_ch, np.int32)
        patch = np.empty((2, n_taps), np.int32)
        for ox0 in range(0, ow, 2):
            ox1 = ox0 + 1 if ox0 + 1 < ow else ox0
            _bconv_pixel_pair(xpad, n, oy * geom.stride_h, ox0 * geom.stride_w, ox1 * geom.stride_w, geom.kh,
                              geom.kw, filt, patch, acc0, acc1)
            _transform_popc(acc0, mult, bias, qm, out[n, oy, ox0])
            if ox1 != ox0:
                _transform_popc(acc1, mult, bias, qm, out[n, oy, ox1])


@njit(**JIT)
def _bconv_pixel_quad(xpad, n, ys, xs, kh, kw, filt, patch, acc):
    """Popcounts of four output pixels (input corners ys[k], xs[k]) into acc int32 [4, O].

    Same sum as ``_bconv_pixel_pair``; four pixels share every filter load.
    """
    n_taps, o_ch = filt.shape
    wp, words = xpad.shape[2], xpad.shape[3]
    run = kw * words  # one kernel row of the patch: contiguous in xpad
    img = xpad[n].reshape(xpad.shape[1] * wp * words)
    for k in range(4):
        prow = patch[k]
        for ky in range(kh):
            src = np.uint64(((ys[k] + ky) * wp + xs[k]) * words)  # >= 0: no wraparound checks
            dst = np.uint64(ky * run)
            for j in range(np.uint64(run)):
                prow[dst + j] = img[src + j]
    for k in range(4):
        for o in range(o_ch):
            acc[k, o] = 0
    t = 0
    while t + 4 <= n_taps:
        a0, a1, a2, a3 = patch[0, t], patch[0, t + 1], patch[0, t + 2], patch[0, t + 3]
        b0, b1, b2, b3 = patch[1, t], patch[1, t + 1], patch[1, t + 2], patch[1, t + 3]
        c0, c1, c2, c3 = patch[2, t], patch[2, t + 1], patch[2, t + 2], patch[2, t + 3]
        d0, d1, d2, d3 = patch[3, t], patch[3, t + 1], patch[3, t + 2], patch[3, t + 3]
        for o in range(o_ch):
            f0 = filt[t, o]
            f1 = filt[t + 1, o]
            f2 = filt[t + 2, o]
            f3 = filt[t + 3, o]
            acc[0, o] += (popcount(a0 ^ f0) + popcount(a1 ^ f1)) + (popcount(a2 ^ f2) + popcount(a3 ^ f3))
            acc[1, o] += (popcount(b0 ^ f0) + popcount(b1 ^ f1)) + (popcount(b2 ^ f2) + popcount(b3 ^ f3))
            acc[2, o] += (popcount(c0 ^ f0) + popcount(c1 ^ f1)) + (popcount(c2 ^ f2) + popcount(c3 ^ f3))
            acc[3, o] += (popcount(d0 ^ f0) + popcount(d1 ^ f1)) + (popcount(d2 ^ f2) + popcount(d3 ^ f3))
        t += 4
    while t + 2 <= n_taps:
        a0 = patch[0, t]
        a1 = patch[0, t + 1]
        b0 = patch[1, t]
        b1 = patch[1, t + 1]
        c0 = patch[2, t]
        c1 = patch[2, t + 1]
        d0 = patch[3, t]
        d1 = patch[3, t + 1]
        for o in range(o_ch):
            f0 = filt[t, o]
            f1 = filt[t + 1, o]
            acc[0, o] += popcount(a0 ^ f0) + popcount(a1 ^ f1)
            acc[1, o] += popcount(b0 ^ f0) + popcount(b1 ^ f1)
            acc[2, o] += popcount(c0 ^ f0) + popcount(c1 ^ f1)
            acc[3, o] += popcount(d0 ^ f0) + popcount(d1 ^ f1)
        t += 2
    if t < n_taps:
        a0 = patch[0, t]
        b0 = patch[1, t]
        c0 = patch[2, t]
        d0 = patch[3, t]
        for o in range(o_ch):
            f0 = filt[t, o]
            acc[0, o] += popcount(a0 ^ f0)
            acc[1, o] += popcount(b0 ^ f0)
            acc[2, o] += popcount(c0 ^ f0)
            acc[3, o] += popcount(d0 ^ f0)


@pkernel
def bconv_pool(xpad, geom, filt, tr, pool, ep):
    """Fused binary conv -> max-pool -> ``Epilogue``, computing only the pooled pixels' conv cells.

    xpad, filt as above, ``BConvGeom`` geom, ``OutTransform`` tr (q = popc), ``Pool`` pool over the conv
    output (in_h x in_w). The window's conv pixels are computed four at a time; the pool max is taken
    over the transformed float outputs (identical to pooling the conv's float output).
    """
    n_img = xpad.shape[0]
    n_taps, o_ch = filt.shape
    fh, fw = pool.fh, pool.fw
    mult, bias, _, (x_lo, x_hi, q_scale, q_offset) = tr
    scale, shift, out, dst, (do_mul, do_add, do_quant, dst_top, dst_left) = ep
    for t in prange(n_img * pool.oh):
        n = t // pool.oh
        py = t % pool.oh
        qm = QMap(x_lo, x_hi, q_scale, q_offset)  # (numba's parfors: no nested tuple args)
        mode = EpMode(do_mul, do_add, do_quant, dst_top, dst_left)
        patch = np.empty((4, n_taps), np.int32)
        acc = np.empty((4, o_ch), np.int32)
        val = np.empty(o_ch, np.float32)
        res_row = np.empty((pool.ow, o_ch), np.float32)
        ys = np.empty(fh * fw + 4, np.int64)
        xs = np.empty(fh * fw + 4, np.int64)
        for px in range(pool.ow):
            res = res_row[px]
            for o in range(o_ch):
                res[o] = FLT_LOWEST
            n_cells = 0  # the window's conv pixels inside the conv output
            for fy in range(fh):
                cy = py * pool.sh + fy - pool.pad_top
                for fx in range(fw):
                    cx = px * pool.sw + fx - pool.pad_left
                    if 0 <= cy < pool.in_h and 0 <= cx < pool.in_w:
                        ys[n_cells] = cy * geom.stride_h
                        xs[n_cells] = cx * geom.stride_w
                        n_cells += 1
            for g in range(0, n_cells, 4):
                for k in range(n_cells, g + 4):  # pad the last group with copies of its first pixel
                    ys[k] = ys[g]
                    xs[k] = xs[g]
                _bconv_pixel_quad(xpad, n, ys[g:g + 4], xs[g:g + 4], geom.kh, geom.kw, filt, patch, acc)
                for k in range(4):
                    _transform_popc(acc[k], mult, bias, qm, val)
                    for o in range(o_ch):
                        v = val[o]
                        res[o] = v if res[o] < v else res[o]
        finish_row(res_row, pool.ow, scale, shift, out, dst, mode, n, py)


def build(k, job):
    """Return the run() of a ``variants.BConvJob`` on these kernels (kernel set k): plain or fused with its pool."""
    tr = out_transform(*job.transform)
    if job.pool is None:
        return bind(k.bconv, job.x, job.geom, job.filt, tr, job.out)
    return bind(k.bconv_pool, job.x, job.geom, job.filt, tr, job.pool, job.ep)
