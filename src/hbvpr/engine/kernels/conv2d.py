"""Float conv kernel (FloppyNet's first layer, and any float CONV_2D) in TFLite's float32 order.

acc = 0; for (ky, kx, ic): acc = f32(acc + f32(x*w)); y = acc + bias: every multiply and add rounds
on its own (no FMA contraction); vectorized across output channels, never inside one sum. With
``fused`` (weights whose products with any float32 are exact: all in {-1, 0, +1}, as FloppyNet's
binary 11x11 kernel, ``products_exact``) each tap is one FMA: f32(acc + x*w) with one rounding equals
f32(acc + f32(x*w)), so the results are bit-identical with one instruction per MAC instead of two.

Register blocking (``simd.conv_taps``): ``PIX`` = 8 output pixels x ``VECS`` = 3 vectors (48 output
channels) are summed in 24 registers over all KH x KW*I taps of the pixels' patches; each tap loads 3
weight vectors (each serves 8 pixels) and broadcasts 8 inputs (each serves 3 vectors). A kernel row's
taps of pixel ox are the KW*I contiguous floats of input row oy*sh + ky at ox*sw*I, whatever the
stride. Measured on FloppyNet (1 thread): 8 x 3 beat 4 x 6, 6 x 4, 10 x 2 and 12 x 2, and summing all
kernel rows in one block beat one block per kernel row (weights in L1, sums stored between rows).
On AVX2 (16 ymm registers, a 16-lane value in two) the block is 6 pixels x 1 vector. A row's last
ow % PIX pixels run as one block of that many pixels (``_taps_rest``), not as a full block of clamped
copies: FloppyNet's 55 pixels were 10 blocks of 6 (60 sums per channel), now 9 x 6 + 1 (conv1 2.81 ->
2.54 ms on Zen 3, 1 thread, A/B in one sitting on a shared machine).
Output channels are padded to whole blocks (``padded_channels``; zero weights, never stored).
"""

from __future__ import annotations

import numpy as np
from numba import literal_unroll, njit, prange

from .jit import JIT, pkernel
from .simd import LANES, WIDE, conv_taps

# Register block (``simd.conv_taps``), sized by the register file (``isa.register_file``): pix x vecs sums +
# vecs weight vectors + 1 broadcast. AVX-512 (a 16-lane value in one of 32 zmm): 24 + 3 + 1 = 28 zmm; AVX2 (two
# of 16 ymm each): 12 + 2 + 1 = 15 ymm; NEON (four of 32 q each): 24 + 4 + 1 = 29 q.
PIX = 8 if WIDE else 6  # output pixels per register block
VECS = 3 if WIDE else 1  # 16-lane vectors of output channels per block
BLOCK_CH = VECS * LANES  # output channels per block (48; 16 on AVX2)
_REST = tuple(range(1, PIX))  # the sizes of a row's last, smaller block


def products_exact(weights: np.ndarray) -> bool:
    """True if x*w is exact in float32 for every float32 x: all weights in {-1, 0, +1} (then FMA is exact)."""
    w = np.asarray(weights, np.float32)
    return bool(np.all((w == 0) | (np.abs(w) == 1)))


def padded_channels(o: int) -> int:
    """Output channels rounded up to whole register blocks (``BLOCK_CH``: 48, or 16 on AVX2)."""
    return -(-o // BLOCK_CH) * BLOCK_CH


@njit(**JIT)
def _taps_rest(img, bases, row_stride, kh, w_flat, kk, c0, acc, ox0, fused, n_pix):
    """``simd.conv_taps`` for a block of n_pix < ``PIX`` pixels (literal sizes; FloppyNet's 55 = 9 x 6 + 1 on AVX2)."""
    for p in literal_unroll(_REST):
        if p == n_pix:
            if fused:
                conv_taps(img, bases, row_stride, kh, w_flat, kk, c0, acc, ox0, 1, p, VECS)
            else:
                conv_taps(img, bases, row_stride, kh, w_flat, kk, c0, acc, ox0, 0, p, VECS)


@pkernel
def conv2d(xpad, weights_t, bias, stride_h, stride_w, fused, out):
    """Float conv: xpad [N,Hp,Wp,I], weights_t [KH,KW*I,O'] (``ops.conv_weights_t``, O' = ``padded_channels(O)``,
    zero beyond O) -> out [N,OH,OW,O].

    acc = 0; for (ky, kx, ic): acc = f32(acc + f32(x*w)); y = acc + bias (in that order, per output);
    ``fused``: one FMA per tap instead (only for ``products_exact`` weights: the same bits).
    """
    n_img, oh, ow, o_ch = out.shape
    kh, kk, o_pad = weights_t.shape
    hp, wp, ci = xpad.shape[1], xpad.shape[2], xpad.shape[3]
    if o_pad % BLOCK_CH or o_pad < o_ch or (ow - 1) * stride_w * ci + kk > wp * ci or (oh - 1) * stride_h + kh > hp:
        raise ValueError("conv2d: weights not padded to whole blocks, or the output does not fit the input")
    w_flat = weights_t.reshape(kh * kk, o_pad)
    pix_stride = stride_w * ci
    img = xpad.reshape(xpad.size)  # flat once (a reshape per row is a C call)
    for t in prange(n_img * oh):
        n = t // oh
        oy = t % oh
        row0 = (n * hp + oy * stride_h) * wp * ci
        acc = np.zeros((ow + PIX, o_pad), np.float32)
        bases = np.empty(PIX, np.int64)
        for ox0 in range(0, ow, PIX):
            # pixel p of the block: its patch starts at ox*sw*I of row oy*sh (clamped in a partial block,
            # whose extra pixels have their own accumulator rows); kernel row ky adds ky*Wp*I
            for p in range(PIX):
                bases[p] = row0 + min(ox0 + p, ow - 1) * pix_stride
            n_pix = min(PIX, ow - ox0)
            for c0 in range(0, o_pad, BLOCK_CH):
                if n_pix < PIX:  # the row's last pixels: a smaller block, no sums for pixels past the row
                    _taps_rest(img, bases, wp * ci, kh, w_flat, kk, c0, acc, ox0, fused, n_pix)
                elif fused:
                    conv_taps(img, bases, wp * ci, kh, w_flat, kk, c0, acc, ox0, 1, PIX, VECS)
                else:
                    conv_taps(img, bases, wp * ci, kh, w_flat, kk, c0, acc, ox0, 0, PIX, VECS)
        for ox in range(ow):  # plain indices: a view per pixel costs more than its 96 adds
            for o in range(o_ch):
                out[n, oy, ox, o] = acc[ox, o] + bias[o]


def build(k, job):
    """Return the run() of a ``variants.Conv2dJob``: one FMA per tap for ``products_exact`` weights."""
    fused = products_exact(job.weights)
    conv, pad = k.conv2d, k.pad_nhwc
    (sh, sw), wt, bias, out, xpad, src = job.stride, job.weights_t, job.bias, job.out, job.xpad, job.src

    def run():
        if xpad is not None:
            pad(src(), job.pad_top, job.pad_left, xpad)
            conv(xpad, wt, bias, sh, sw, fused, out)
        else:
            conv(src(), wt, bias, sh, sw, fused, out)
    return run
