"""Layout kernels: zero-padding copies and the stride-phase planes of the depthwise conv's input."""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from .jit import JIT, pkernel


@njit(**JIT)
def split_row(x, n, iy, pad_top, pad_left, row_len, out):
    """Write input row iy of image n into the phase planes out [N, C, sh, sw, P] (``phase_planes``' formula).

    Row iy is padded row yp = iy + pad_top = i*sh + ry; its (column phase rx, channel) streams are
    stride-(sw*C) reads of the contiguous row, written to contiguous runs of plane row i.
    """
    w, c = x.shape[2], x.shape[3]
    stride_h, stride_w = out.shape[2], out.shape[3]
    yp = iy + pad_top
    ry = yp % stride_h
    base = (yp // stride_h) * row_len
    src = x[n, iy].reshape(w * c)  # (column, channel) order
    step = np.uint64(stride_w * c)
    for rx in range(stride_w):
        # columns j with 0 <= j*sw + rx - pad_left < w
        j_lo = max(0, (pad_left - rx + stride_w - 1) // stride_w)
        j_hi = (w - 1 + pad_left - rx) // stride_w
        if j_hi < j_lo:
            continue
        n_j = np.uint64(j_hi - j_lo + 1)
        for ch in range(c):
            dst = out[n, ch, ry, rx]
            d0 = np.uint64(base + j_lo)  # >= 0: unsigned indices, no wraparound checks
            s0 = np.uint64((j_lo * stride_w + rx - pad_left) * c + ch)
            if step == 12:  # the paper's RGB input at column stride 4: a constant stride unrolls (scalar
                for jj in range(n_j):  # copies: this CPU's gathers are no faster)
                    dst[d0 + jj] = src[s0 + jj * np.uint64(12)]
            else:
                for jj in range(n_j):
                    dst[d0 + jj] = src[s0 + jj * step]


@pkernel
def phase_planes(x, pad_top, pad_left, stride_h, stride_w, row_len, out):
    """Split x by stride phase into flat planes: x [N,H,W,C] -> out [N, C, sh, sw, P] (interior only).

    out[n, c, ry, rx, i*row_len + j] = xpad[n, i*sh + ry, j*sw + rx, c], xpad = x padded by
    (pad_top, pad_left) before. Only cells inside the image are written: ``out`` must be zero
    elsewhere (allocate it with np.zeros once and reuse it). A conv tap (ky, kx) of output pixel
    (oy, ox) then reads plane (ky % sh, kx % sw) at ``(oy*row_len + ox) + (ky//sh)*row_len + kx//sw``:
    one contiguous run over the flat output index. stride_h/stride_w must equal out's axes 2 and 3.
    """
    n_img, h = x.shape[0], x.shape[1]
    for t in prange(n_img * h):
        split_row(x, t // h, t % h, pad_top, pad_left, row_len, out)


@pkernel
def pad_nhwc(x, pad_top, pad_left, out):
    """Copy x [N,H,W,C] into the zeroed interior of out [N,Hp,Wp,C] at (pad_top, pad_left)."""
    n_img, h, w, c = x.shape
    for t in prange(n_img * h):
        n = t // h
        y = t % h
        for xx in range(w):
            for ch in range(c):
                out[n, y + pad_top, xx + pad_left, ch] = x[n, y, xx, ch]
