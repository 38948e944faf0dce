"""Float conv kernel (FloppyNet's first layer, and any float CONV_2D) in TFLite's float32 order.

acc = 0; for (ky, kx, ic): acc = f32(acc + f32(x*w)); y = acc + bias: every multiply and add rounds
on its own (no FMA contraction); vectorized across output channels, never inside one sum.
``conv2d_exact_products`` is the same code compiled with FMA contraction (fastmath "contract" only, no
reassociation): for weights whose products with any float32 are exact (all weights in {-1, 0, +1}, as
FloppyNet's binary 11x11 kernel) f32(acc + x*w) with one rounding equals f32(acc + f32(x*w)), so the
results are bit-identical with one instruction per MAC instead of two (``products_exact`` checks it).

Register blocking: per output row, kernel row ky is the outer loop, so its weights [KW*I, O] (12.7 KB
for FloppyNet) stay in L1 while every pixel of the row uses them; ``PIX`` output pixels are computed
together (each weight vector load serves PIX pixels, each input broadcast all O/16 vectors), ``TAPS``
= 3 taps per statement (one accumulator load and store per three taps, the sum in order). Three, not
four: the 4 x 3 broadcast inputs, 3 weight vectors and the accumulator fit the 32 zmm registers (four
taps spilled five broadcasts to the stack: one more load per FMA), and FloppyNet's 33 taps per kernel
row leave no one-tap tail (one accumulator load and store per FMA); 8 or 11 taps were slower. A kernel
row's taps of pixel ox are the KW*I contiguous floats of input row oy*sh + ky at ox*sw*I, whatever
the stride. The per-pixel accumulators of the row (``acc`` [OW + PIX, O], the extra rows absorb a last
partial block) carry the sum from one ky to the next.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from .jit import JIT, pkernel

PIX = 4  # output pixels per block
TAPS = 3  # taps per statement (``_taps3``)


@njit(inline="always", **JIT)
def _taps3(row, b0, b1, b2, b3, wrow, j, a0, a1, a2, a3):
    """Add taps j..j+2 of four pixels (inputs row[b_p + j ..]) to a0..a3 [O], in order."""
    o_ch = a0.shape[0]
    u0, u1, u2 = row[b0 + j], row[b0 + j + 1], row[b0 + j + 2]
    v0, v1, v2 = row[b1 + j], row[b1 + j + 1], row[b1 + j + 2]
    s0, s1, s2 = row[b2 + j], row[b2 + j + 1], row[b2 + j + 2]
    t0, t1, t2 = row[b3 + j], row[b3 + j + 1], row[b3 + j + 2]
    w0 = wrow[j]
    w1 = wrow[j + 1]
    w2 = wrow[j + 2]
    for o in range(o_ch):
        f0, f1, f2 = w0[o], w1[o], w2[o]
        a0[o] = ((a0[o] + u0 * f0) + u1 * f1) + u2 * f2
        a1[o] = ((a1[o] + v0 * f0) + v1 * f1) + v2 * f2
        a2[o] = ((a2[o] + s0 * f0) + s1 * f1) + s2 * f2
        a3[o] = ((a3[o] + t0 * f0) + t1 * f1) + t2 * f2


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
                while j + TAPS <= kk:
                    _taps3(row, b0, b1, b2, b3, wrow, j, a0, a1, a2, a3)
                    j += TAPS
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
