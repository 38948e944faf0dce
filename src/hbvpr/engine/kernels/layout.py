"""Layout kernels: zero-padding copies and the stride-phase planes of the depthwise conv's input."""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from .jit import JIT, pkernel


@pkernel
def phase_planes(x, pad_top, pad_left, stride_h, stride_w, row_len, out):
    """Split x by stride phase into flat planes: x [N,H,W,C] -> out [N, C, sh, sw, P] (interior only).

    out[n, c, ry, rx, i*row_len + j] = xpad[n, i*sh + ry, j*sw + rx, c], xpad = x padded by
    (pad_top, pad_left) before. Only cells inside the image are written: ``out`` must be zero
    elsewhere (allocate it with np.zeros once and reuse it). A conv tap (ky, kx) of output pixel
    (oy, ox) then reads plane (ky % sh, kx % sw) at ``(oy*row_len + ox) + (ky//sh)*row_len + kx//sw``:
    one contiguous run over the flat output index.
    """
    n_img, h, w, c = x.shape
    for t in prange(n_img * h):
        n = t // h
        iy = t % h
        yp = iy + pad_top
        ry = yp % stride_h
        i = yp // stride_h
        for rx in range(stride_w):
            # columns j with 0 <= j*sw + rx - pad_left < w
            j_lo = max(0, (pad_left - rx + stride_w - 1) // stride_w)
            j_hi = (w - 1 + pad_left - rx) // stride_w
            base = i * row_len
            for ch in range(c):
                for j in range(j_lo, j_hi + 1):
                    out[n, ch, ry, rx, base + j] = x[n, iy, j * stride_w + rx - pad_left, ch]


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



@njit(**JIT)
def fill_band(x, n, l0, pad_top, pad_left, row_len, lp):
    """Phase planes of one depthwise tile: lp [1, C, sh, sw, S] from x [N,H,W,C] (zero outside x).

    lp[0, c, ry, rx, q] = xpad[n, i*sh + ry, j*sw + rx, c] for the flat position l0 + q = i*row_len + j:
    the slice [l0, l0 + S) of ``phase_planes``' planes, so a tile reads it exactly as it reads those.
    """
    _, c, sh, sw, span = lp.shape
    h, w = x.shape[1], x.shape[2]
    for i in range(l0 // row_len, (l0 + span - 1) // row_len + 1):  # rows i cover q = 0 .. span-1 once
        q0 = i * row_len - l0
        j_lo = max(0, -q0)
        j_hi = min(row_len, span - q0)
        for ry in range(sh):
            iy = i * sh + ry - pad_top
            inside = 0 <= iy < h
            src = x[n, min(max(iy, 0), h - 1)].reshape(w * c)  # one image row, (column, channel) order
            for rx in range(sw):
                ja = max(j_lo, (pad_left - rx + sw - 1) // sw)
                jb = min(j_hi, (w - 1 + pad_left - rx) // sw + 1)
                if not inside or jb <= ja:
                    ja = jb = j_hi
                step = np.uint64(sw * c)
                for ch in range(c):
                    dst = lp[0, ch, ry, rx]
                    for q in range(q0 + j_lo, q0 + ja):  # every cell is written once: zero outside x
                        dst[q] = 0.0
                    for q in range(q0 + jb, q0 + j_hi):
                        dst[q] = 0.0
                    d0 = np.uint64(q0 + ja)  # >= 0: unsigned indices, no wraparound checks
                    s0 = np.uint64((ja * sw + rx - pad_left) * c + ch)
                    for jj in range(np.uint64(jb - ja)):
                        dst[d0 + jj] = src[s0 + jj * step]


