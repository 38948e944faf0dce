"""Depthwise conv kernels (HB-DS first layer) in TFLite's float32 order, on stride-phase planes.

Tiles of ``DW_TILE`` flat output positions L = oy*row_len + ox are computed at once, vectorized across
L: for each output channel oc (reading input channel c = oc // M) acc = bias; for ky: for kx:
acc = f32(acc + f32(x*w)) (separate multiply and add, no FMA), several kx per statement, in order.
Planes come from ``layout.phase_planes`` (whole image) or ``layout.fill_band`` (one tile).
Numba wraps negative indices, so inner-loop indices of unknown sign are cast to ``np.uint64``.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from .jit import FLT_MIN, JIT, pkernel

DW_TILE = 512  # flat output positions per depthwise tile (a multiple of 64)


@njit(inline="always", **JIT)
def _dw_taps(planes, n, c, ry, weights, ky, kx, k, oc, pair, base_y, acc):
    """Add k (1..4) consecutive kx taps, in order, to acc[oc] (and acc[oc+1] when pair; same input c)."""
    stride_w = planes.shape[3]
    tile = acc.shape[1]
    r0 = kx % stride_w
    b0 = base_y + kx // stride_w
    w0 = weights[ky, kx, oc]
    v0 = weights[ky, kx, oc + 1] if pair else w0
    if k == 1:
        if pair:
            for li in range(tile):
                x0 = planes[n, c, ry, r0, np.uint64(b0 + li)]
                a = acc[oc, li]
                b = acc[oc + 1, li]
                acc[oc, li] = a + x0 * w0
                acc[oc + 1, li] = b + x0 * v0
        else:
            for li in range(tile):
                acc[oc, li] = acc[oc, li] + planes[n, c, ry, r0, np.uint64(b0 + li)] * w0
        return
    r1 = (kx + 1) % stride_w
    b1 = base_y + (kx + 1) // stride_w
    w1 = weights[ky, kx + 1, oc]
    v1 = weights[ky, kx + 1, oc + 1] if pair else w1
    if k == 2:
        if pair:
            for li in range(tile):
                x0 = planes[n, c, ry, r0, np.uint64(b0 + li)]
                x1 = planes[n, c, ry, r1, np.uint64(b1 + li)]
                a = acc[oc, li]
                b = acc[oc + 1, li]
                acc[oc, li] = (a + x0 * w0) + x1 * w1
                acc[oc + 1, li] = (b + x0 * v0) + x1 * v1
        else:
            for li in range(tile):
                x0 = planes[n, c, ry, r0, np.uint64(b0 + li)]
                x1 = planes[n, c, ry, r1, np.uint64(b1 + li)]
                acc[oc, li] = (acc[oc, li] + x0 * w0) + x1 * w1
        return
    r2 = (kx + 2) % stride_w
    b2 = base_y + (kx + 2) // stride_w
    w2 = weights[ky, kx + 2, oc]
    v2 = weights[ky, kx + 2, oc + 1] if pair else w2
    if k == 3:
        if pair:
            for li in range(tile):
                x0 = planes[n, c, ry, r0, np.uint64(b0 + li)]
                x1 = planes[n, c, ry, r1, np.uint64(b1 + li)]
                x2 = planes[n, c, ry, r2, np.uint64(b2 + li)]
                a = acc[oc, li]
                b = acc[oc + 1, li]
                acc[oc, li] = ((a + x0 * w0) + x1 * w1) + x2 * w2
                acc[oc + 1, li] = ((b + x0 * v0) + x1 * v1) + x2 * v2
        else:
            for li in range(tile):
                x0 = planes[n, c, ry, r0, np.uint64(b0 + li)]
                x1 = planes[n, c, ry, r1, np.uint64(b1 + li)]
                x2 = planes[n, c, ry, r2, np.uint64(b2 + li)]
                acc[oc, li] = ((acc[oc, li] + x0 * w0) + x1 * w1) + x2 * w2
        return
    r3 = (kx + 3) % stride_w
    b3 = base_y + (kx + 3) // stride_w
    w3 = weights[ky, kx + 3, oc]
    v3 = weights[ky, kx + 3, oc + 1] if pair else w3
    if pair:
        for li in range(tile):
            x0 = planes[n, c, ry, r0, np.uint64(b0 + li)]
            x1 = planes[n, c, ry, r1, np.uint64(b1 + li)]
            x2 = planes[n, c, ry, r2, np.uint64(b2 + li)]
            x3 = planes[n, c, ry, r3, np.uint64(b3 + li)]
            a = acc[oc, li]
            b = acc[oc + 1, li]
            acc[oc, li] = (((a + x0 * w0) + x1 * w1) + x2 * w2) + x3 * w3
            acc[oc + 1, li] = (((b + x0 * v0) + x1 * v1) + x2 * v2) + x3 * v3
    else:
        for li in range(tile):
            x0 = planes[n, c, ry, r0, np.uint64(b0 + li)]
            x1 = planes[n, c, ry, r1, np.uint64(b1 + li)]
            x2 = planes[n, c, ry, r2, np.uint64(b2 + li)]
            x3 = planes[n, c, ry, r3, np.uint64(b3 + li)]
            acc[oc, li] = (((acc[oc, li] + x0 * w0) + x1 * w1) + x2 * w2) + x3 * w3


@njit(**JIT)
def _dw_tile(planes, n, l0, weights, bias, stride_h, stride_w, mult, row_len, acc):
    """Depthwise conv of flat output positions l0 .. l0+T into acc [C*M, T].

    planes [N, C, sh, sw, P] from ``phase_planes``; flat position L = oy*row_len + ox. For each
    output channel oc (reading c = oc // M): acc = bias; for ky: for kx: acc = f32(acc + f32(x*w)),
    up to four consecutive kx per statement, in order; two output channels of the same input channel
    share the loads. Vectorized across L; positions with ox >= OW are computed and ignored by the caller.
    """
    kh, kw, cm = weights.shape
    tile = acc.shape[1]
    oc = 0
    while oc < cm:
        c = oc // mult
        pair = oc + 1 < cm and (oc + 1) // mult == c
        for q in range(2 if pair else 1):
            b = bias[oc + q]
            for li in range(tile):
                acc[oc + q, li] = b
        for ky in range(kh):
            ry = ky % stride_h
            base_y = (ky // stride_h) * row_len + l0
            kx = 0
            while kx < kw:
                k = min(4, kw - kx)
                _dw_taps(planes, n, c, ry, weights, ky, kx, k, oc, pair, base_y, acc)
                kx += k
        oc += 2 if pair else 1


@njit(**JIT)
def _dw_tile_k11s4(planes, n, l0, weights, bias, stride_h, mult, row_len, acc):
    """``_dw_tile`` specialized for 11-wide kernels with column stride 4 (the paper's first layer).

    All 11 kx taps of a kernel row go into one statement (in order), two output channels of the
    same input channel share the loads: planes rows r = kx % 4 at offsets kx // 4 = 0, 1, 2.
    """
    kh = weights.shape[0]
    cm = weights.shape[2]
    tile = acc.shape[1]
    one = np.uint64(1)
    two = np.uint64(2)
    oc = 0
    while oc < cm:
        c = oc // mult
        pair = oc + 1 < cm and (oc + 1) // mult == c
        o2 = oc + 1 if pair else oc
        for li in range(tile):
            acc[oc, li] = bias[oc]
            acc[o2, li] = bias[o2]
        for ky in range(kh):
            ry = ky % stride_h
            by = (ky // stride_h) * row_len + l0
            p0 = planes[n, c, ry, 0]
            p1 = planes[n, c, ry, 1]
            p2 = planes[n, c, ry, 2]
            p3 = planes[n, c, ry, 3]
            w = weights[ky]
            if pair:
                for li in range(tile):
                    j = np.uint64(by + li)
                    x0 = p0[j]
                    x1 = p1[j]
                    x2 = p2[j]
                    x3 = p3[j]
                    x4 = p0[j + one]
                    x5 = p1[j + one]
                    x6 = p2[j + one]
                    x7 = p3[j + one]
                    x8 = p0[j + two]
                    x9 = p1[j + two]
                    x10 = p2[j + two]
                    a = acc[oc, li]
                    b = acc[o2, li]
                    a = a + x0 * w[0, oc]
                    b = b + x0 * w[0, o2]
                    a = a + x1 * w[1, oc]
                    b = b + x1 * w[1, o2]
                    a = a + x2 * w[2, oc]
                    b = b + x2 * w[2, o2]
                    a = a + x3 * w[3, oc]
                    b = b + x3 * w[3, o2]
                    a = a + x4 * w[4, oc]
                    b = b + x4 * w[4, o2]
                    a = a + x5 * w[5, oc]
                    b = b + x5 * w[5, o2]
                    a = a + x6 * w[6, oc]
                    b = b + x6 * w[6, o2]
                    a = a + x7 * w[7, oc]
                    b = b + x7 * w[7, o2]
                    a = a + x8 * w[8, oc]
                    b = b + x8 * w[8, o2]
                    a = a + x9 * w[9, oc]
                    b = b + x9 * w[9, o2]
                    acc[oc, li] = a + x10 * w[10, oc]
                    acc[o2, li] = b + x10 * w[10, o2]
            else:
                for li in range(tile):
                    j = np.uint64(by + li)
                    a = acc[oc, li]
                    a = a + p0[j] * w[0, oc]
                    a = a + p1[j] * w[1, oc]
                    a = a + p2[j] * w[2, oc]
                    a = a + p3[j] * w[3, oc]
                    a = a + p0[j + one] * w[4, oc]
                    a = a + p1[j + one] * w[5, oc]
                    a = a + p2[j + one] * w[6, oc]
                    a = a + p3[j + one] * w[7, oc]
                    a = a + p0[j + two] * w[8, oc]
                    a = a + p1[j + two] * w[9, oc]
                    acc[oc, li] = a + p2[j + two] * w[10, oc]
        oc += 2 if pair else 1


@njit(**JIT)
def dw_any_tile(planes, n, l0, dw, acc):
    """Depthwise conv of the tile at flat position l0 into acc [C*M, T] (``Depthwise`` dw; planes as above).

    Dispatches to the specialized 11x(stride 4) tile kernel or the generic one (same results).
    """
    if dw.weights.shape[1] == 11 and dw.stride_w == 4:
        _dw_tile_k11s4(planes, n, l0, dw.weights, dw.bias, dw.stride_h, dw.mult, dw.row_len, acc)
    else:
        _dw_tile(planes, n, l0, dw.weights, dw.bias, dw.stride_h, dw.stride_w, dw.mult, dw.row_len, acc)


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


@njit(**JIT)
def pack_tile(acc, bits):
    """Pack the signs of acc float32 [C, T] into bits int32 [ceil(C/32), T] (vectorized across T)."""
    c, tile = acc.shape
    for wd in range(bits.shape[0]):
        for li in range(tile):
            bits[wd, li] = 0
        for b in range(min(32, c - wd * 32)):
            bit = np.int32(1) << np.int32(b)
            for li in range(tile):
                if acc[wd * 32 + b, li] <= -FLT_MIN:
                    bits[wd, li] |= bit


@pkernel
def depthwise_quantize(planes, dw, oh, ow, dst, dst_top, dst_left):
    """Depthwise conv [OH, OW] (``Depthwise`` dw) then sign-pack into dst int32 [N, *, *, ceil(C*M/32)] at the offset."""
    n_img = planes.shape[0]
    cm = dw.weights.shape[2]
    row_len = dw.row_len
    words = dst.shape[3]
    n_tiles = (oh * row_len + DW_TILE - 1) // DW_TILE
    for t in prange(n_img * n_tiles):
        n = t // n_tiles
        l0 = (t % n_tiles) * DW_TILE
        acc = np.empty((cm, DW_TILE), np.float32)
        bits = np.empty((words, DW_TILE), np.int32)
        dw_any_tile(planes, n, l0, dw, acc)
        pack_tile(acc, bits)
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


