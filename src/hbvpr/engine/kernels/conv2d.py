"""Float conv kernel (FloppyNet's first layer, and any float CONV_2D) in TFLite's float32 order.

acc = 0; for (ky, kx, ic): acc = f32(acc + f32(x*w)); y = acc + bias: every multiply and add rounds
on its own (no fastmath, no FMA contraction); vectorized across output channels, never inside one sum.

Register blocking: per output row, kernel row ky is the outer loop, so its weights [KW*I, O] (12.7 KB
for FloppyNet) stay in L1 while every pixel of the row uses them; ``PIX`` output pixels are computed
together (each weight vector load serves PIX pixels), four taps per statement (one accumulator load and
store per four taps, the sum in order). A kernel row's taps of pixel ox are the KW*I contiguous floats
of input row oy*sh + ky at ox*sw*I, whatever the stride. The per-pixel accumulators of the row
(``acc`` [OW + PIX, O], the extra rows absorb a last partial block) carry the sum from one ky to the next.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from .jit import JIT, pkernel

PIX = 4  # output pixels per block


@njit(inline="always", **JIT)
def _taps11(row, b0, b1, b2, b3, wrow, j, a0, a1, a2, a3):
    """Add taps j..j+10 of four pixels (inputs row[b_p + j ..]) to a0..a3 [O], in order (FloppyNet: KW*I = 33)."""
    o_ch = a0.shape[0]
    u0, u1, u2, u3 = row[b0 + j], row[b0 + j + 1], row[b0 + j + 2], row[b0 + j + 3]
    u4, u5, u6, u7 = row[b0 + j + 4], row[b0 + j + 5], row[b0 + j + 6], row[b0 + j + 7]
    u8, u9, u10 = row[b0 + j + 8], row[b0 + j + 9], row[b0 + j + 10]
    v0, v1, v2, v3 = row[b1 + j], row[b1 + j + 1], row[b1 + j + 2], row[b1 + j + 3]
    v4, v5, v6, v7 = row[b1 + j + 4], row[b1 + j + 5], row[b1 + j + 6], row[b1 + j + 7]
    v8, v9, v10 = row[b1 + j + 8], row[b1 + j + 9], row[b1 + j + 10]
    s0, s1, s2, s3 = row[b2 + j], row[b2 + j + 1], row[b2 + j + 2], row[b2 + j + 3]
    s4, s5, s6, s7 = row[b2 + j + 4], row[b2 + j + 5], row[b2 + j + 6], row[b2 + j + 7]
    s8, s9, s10 = row[b2 + j + 8], row[b2 + j + 9], row[b2 + j + 10]
    t0, t1, t2, t3 = row[b3 + j], row[b3 + j + 1], row[b3 + j + 2], row[b3 + j + 3]
    t4, t5, t6, t7 = row[b3 + j + 4], row[b3 + j + 5], row[b3 + j + 6], row[b3 + j + 7]
    t8, t9, t10 = row[b3 + j + 8], row[b3 + j + 9], row[b3 + j + 10]
    w0, w1, w2, w3 = wrow[j], wrow[j + 1], wrow[j + 2], wrow[j + 3]
    w4, w5, w6, w7 = wrow[j + 4], wrow[j + 5], wrow[j + 6], wrow[j + 7]
    w8, w9, w10 = wrow[j + 8], wrow[j + 9], wrow[j + 10]
    for o in range(o_ch):
        f0, f1, f2, f3 = w0[o], w1[o], w2[o], w3[o]
        f4, f5, f6, f7 = w4[o], w5[o], w6[o], w7[o]
        f8, f9, f10 = w8[o], w9[o], w10[o]
        a0[o] = ((((((((((a0[o] + u0 * f0) + u1 * f1) + u2 * f2) + u3 * f3) + u4 * f4) + u5 * f5) + u6 * f6) + u7 * f7) + u8 * f8) + u9 * f9) + u10 * f10
        a1[o] = ((((((((((a1[o] + v0 * f0) + v1 * f1) + v2 * f2) + v3 * f3) + v4 * f4) + v5 * f5) + v6 * f6) + v7 * f7) + v8 * f8) + v9 * f9) + v10 * f10
        a2[o] = ((((((((((a2[o] + s0 * f0) + s1 * f1) + s2 * f2) + s3 * f3) + s4 * f4) + s5 * f5) + s6 * f6) + s7 * f7) + s8 * f8) + s9 * f9) + s10 * f10
        a3[o] = ((((((((((a3[o] + t0 * f0) + t1 * f1) + t2 * f2) + t3 * f3) + t4 * f4) + t5 * f5) + t6 * f6) + t7 * f7) + t8 * f8) + t9 * f9) + t10 * f10


@njit(inline="always", **JIT)
def _taps8(row, b0, b1, b2, b3, wrow, j, a0, a1, a2, a3):
    """Add taps j..j+7 of four pixels (inputs row[b_p + j ..]) to a0..a3 [O], in order."""
    o_ch = a0.shape[0]
    u0, u1, u2, u3 = row[b0 + j], row[b0 + j + 1], row[b0 + j + 2], row[b0 + j + 3]
    u4, u5, u6, u7 = row[b0 + j + 4], row[b0 + j + 5], row[b0 + j + 6], row[b0 + j + 7]
    v0, v1, v2, v3 = row[b1 + j], row[b1 + j + 1], row[b1 + j + 2], row[b1 + j + 3]
    v4, v5, v6, v7 = row[b1 + j + 4], row[b1 + j + 5], row[b1 + j + 6], row[b1 + j + 7]
    s0, s1, s2, s3 = row[b2 + j], row[b2 + j + 1], row[b2 + j + 2], row[b2 + j + 3]
    s4, s5, s6, s7 = row[b2 + j + 4], row[b2 + j + 5], row[b2 + j + 6], row[b2 + j + 7]
    t0, t1, t2, t3 = row[b3 + j], row[b3 + j + 1], row[b3 + j + 2], row[b3 + j + 3]
    t4, t5, t6, t7 = row[b3 + j + 4], row[b3 + j + 5], row[b3 + j + 6], row[b3 + j + 7]
    w0, w1, w2, w3 = wrow[j], wrow[j + 1], wrow[j + 2], wrow[j + 3]
    w4, w5, w6, w7 = wrow[j + 4], wrow[j + 5], wrow[j + 6], wrow[j + 7]
    for o in range(o_ch):
        f0, f1, f2, f3, f4, f5, f6, f7 = w0[o], w1[o], w2[o], w3[o], w4[o], w5[o], w6[o], w7[o]
        a0[o] = (((((((a0[o] + u0 * f0) + u1 * f1) + u2 * f2) + u3 * f3) + u4 * f4) + u5 * f5) + u6 * f6) + u7 * f7
        a1[o] = (((((((a1[o] + v0 * f0) + v1 * f1) + v2 * f2) + v3 * f3) + v4 * f4) + v5 * f5) + v6 * f6) + v7 * f7
        a2[o] = (((((((a2[o] + s0 * f0) + s1 * f1) + s2 * f2) + s3 * f3) + s4 * f4) + s5 * f5) + s6 * f6) + s7 * f7
        a3[o] = (((((((a3[o] + t0 * f0) + t1 * f1) + t2 * f2) + t3 * f3) + t4 * f4) + t5 * f5) + t6 * f6) + t7 * f7


@njit(inline="always", **JIT)
def _taps4(row, b0, b1, b2, b3, wrow, j, a0, a1, a2, a3):
    """Add taps j..j+3 of four pixels (inputs row[b_p + j ..]) to a0..a3 [O], in order."""
    o_ch = a0.shape[0]
    u0, u1, u2, u3 = row[b0 + j], row[b0 + j + 1], row[b0 + j + 2], row[b0 + j + 3]
    v0, v1, v2, v3 = row[b1 + j], row[b1 + j + 1], row[b1 + j + 2], row[b1 + j + 3]
    s0, s1, s2, s3 = row[b2 + j], row[b2 + j + 1], row[b2 + j + 2], row[b2 + j + 3]
    t0, t1, t2, t3 = row[b3 + j], row[b3 + j + 1], row[b3 + j + 2], row[b3 + j + 3]
    w0 = wrow[j]
    w1 = wrow[j + 1]
    w2 = wrow[j + 2]
    w3 = wrow[j + 3]
    for o in range(o_ch):
        f0, f1, f2, f3 = w0[o], w1[o], w2[o], w3[o]
        a0[o] = (((a0[o] + u0 * f0) + u1 * f1) + u2 * f2) + u3 * f3
        a1[o] = (((a1[o] + v0 * f0) + v1 * f1) + v2 * f2) + v3 * f3
        a2[o] = (((a2[o] + s0 * f0) + s1 * f1) + s2 * f2) + s3 * f3
        a3[o] = (((a3[o] + t0 * f0) + t1 * f1) + t2 * f2) + t3 * f3


@njit(inline="always", **JIT)
def _tap1(row, b0, b1, b2, b3, wrow, j, a0, a1, a2, a3):
    """Add tap j of four pixels to a0..a3 [O]."""
    o_ch = a0.shape[0]
    u0, v0, s0, t0 = row[b0 + j], row[b1 + j], row[b2 + j], row[b3 + j]
    w0 = wrow[j]
    for o in range(o_ch):
        f0 = w0[o]
        a0[o] = a0[o] + u0 * f0
        a1[o] = a1[o] + v0 * f0
        a2[o] = a2[o] + s0 * f0
        a3[o] = a3[o] + t0 * f0


@pkernel
def conv2d(xpad, weights_t, bias, stride_h, stride_w, out):
    """Float conv: xpad [N,Hp,Wp,I], weights_t [KH,KW*I,O] (``ops.conv_weights_t``) -> out [N,OH,OW,O].

    acc = 0; for (ky, kx, ic): acc = f32(acc + f32(x*w)); y = acc + bias (in that order, per output).
    """
    n_img, oh, ow, o_ch = out.shape
    kh, kk = weights_t.shape[:2]
    hp, wp, ci = xpad.shape[1], xpad.shape[2], xpad.shape[3]
    for t in prange(n_img * oh):
        n = t // oh
        oy = t % oh
        acc = np.zeros((ow + PIX, o_ch), np.float32)
        for ky in range(kh):
            row = xpad[n, oy * stride_h + ky].reshape(wp * ci)
            wrow = weights_t[ky]
            for ox0 in range(0, ow, PIX):
                # pixel p of the block: input at ox*sw*I (clamped for a partial block, own accumulator row)
                b0 = min(ox0, ow - 1) * stride_w * ci
                b1 = min(ox0 + 1, ow - 1) * stride_w * ci
                b2 = min(ox0 + 2, ow - 1) * stride_w * ci
                b3 = min(ox0 + 3, ow - 1) * stride_w * ci
                a0 = acc[ox0]
                a1 = acc[ox0 + 1]
                a2 = acc[ox0 + 2]
                a3 = acc[ox0 + 3]
                j = 0
                while kk == 33 and j < kk:  # FloppyNet's 11x11x3 rows: three statements of 11 taps
                    _taps11(row, b0, b1, b2, b3, wrow, j, a0, a1, a2, a3)
                    j += 11
                while j + 8 <= kk:
                    _taps8(row, b0, b1, b2, b3, wrow, j, a0, a1, a2, a3)
                    j += 8
                while j + 4 <= kk:
                    _taps4(row, b0, b1, b2, b3, wrow, j, a0, a1, a2, a3)
                    j += 4
                while j < kk:
                    _tap1(row, b0, b1, b2, b3, wrow, j, a0, a1, a2, a3)
                    j += 1
        for ox in range(ow):
            dst = out[n, oy, ox]
            a = acc[ox]
            for o in range(o_ch):
                dst[o] = a[o] + bias[o]
