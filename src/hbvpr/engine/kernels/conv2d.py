"""Float conv kernel (FloppyNet's first layer, and any float CONV_2D) in TFLite's float32 order.

acc = 0; for (ky, kx, ic): acc = f32(acc + f32(x*w)); y = acc + bias: every multiply and add rounds
on its own (no FMA contraction); vectorized across output channels, never inside one sum.
``conv2d_exact_products`` is the same code compiled with FMA contraction (fastmath "contract" only, no
reassociation): for weights whose products with any float32 are exact (all weights in {-1, 0, +1}, as
FloppyNet's binary 11x11 kernel) f32(acc + x*w) with one rounding equals f32(acc + f32(x*w)), so the
results are bit-identical with one instruction per MAC instead of two (``products_exact`` checks it).

Register blocking: per output row, kernel row ky is the outer loop, so its weights [KW*I, O] (12.7 KB
for FloppyNet) stay in L1 while every pixel of the row uses them; ``PIX`` output pixels are computed
together (each weight vector load serves PIX pixels, each input broadcast all O/16 vectors), four taps
per statement (one accumulator load and store per four taps, the sum in order; 8 or 11 taps per
statement measured no faster). A kernel row's taps of pixel ox are the KW*I contiguous floats
of input row oy*sh + ky at ox*sw*I, whatever the stride. The per-pixel accumulators of the row
(``acc`` [OW + PIX, O], the extra rows absorb a last partial block) carry the sum from one ky to the next.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from .jit import JIT, pkernel

PIX = 4  # output pixels per block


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


def products_exact(weights: np.ndarray) -> bool:
    """True if x*w is exact in float32 for every float32 x: all weights in {-1, 0, +1} (then FMA is exact)."""
    w = np.asarray(weights, np.float32)
    return bool(np.all((w == 0) | (np.abs(w) == 1)))


def _conv2d(xpad, weights_t, bias, stride_h, stride_w, out):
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


conv2d = pkernel(_conv2d, name="conv2d")
conv2d_exact_products = pkernel(_conv2d, name="conv2d_exact_products", fastmath={"contract"})
