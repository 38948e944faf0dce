"""Private numba kernels of the engine (``_name``); call them through ``engine/ops.py`` or the runner.

All kernels take preallocated, C-contiguous outputs and write into them (no allocation in the loops
over pixels, except one small scratch row/tile per parallel iteration). Batch*rows are split over threads
with ``prange``; every prange kernel also has a serial twin (``SERIAL``, ``kernel_set``) for the
1-thread path and for whole images run concurrently on Python threads (all kernels are nogil). Float kernels are compiled without fastmath, so every multiply and add rounds on its
own in float32 (no FMA contraction) and each output's sum keeps TFLite's order; the loops are
vectorized ACROSS output channels or output pixels, never inside one sum.

Bit contract: see ``engine/packing.py`` (bit 1 = -1, channel c -> word c//32 bit c%32, LSB first).
Packed tensors are int32 in memory; kernels reinterpret them as uint32 where they shift.

Performance notes: numba wraps negative indices, so an inner-loop index ``q + i`` with unknown sign
turns contiguous loads into gathers; such indices are cast to ``np.uint64`` (no wraparound). Inner
loops run over lane counts that are multiples of 16 (padded rows) so no scalar remainder is left, and
several taps are summed per statement (in order) to cut accumulator loads/stores.
"""

from __future__ import annotations

import os
import types as pytypes

import numpy as np
from llvmlite import ir
from numba import njit, prange, types
from numba.core import config as numba_config
from numba.extending import intrinsic

def _prefer_512bit_vectors() -> None:
    """Let LLVM use 512-bit vectors on AVX-512 CPUs (it prefers 256-bit by default on Intel).

    Only takes effect if no numba function was compiled yet in this process; set
    ``HBVPR_VECTOR_WIDTH=256`` (or ``NUMBA_CPU_FEATURES``) to keep LLVM's default.
    """
    if os.environ.get("HBVPR_VECTOR_WIDTH") == "256" or numba_config.CPU_FEATURES is not None:
        return
    try:
        import llvmlite.binding as llvm

        features = llvm.get_host_cpu_features()
    except (RuntimeError, ImportError):  # pragma: no cover - exotic LLVM builds
        return
    if features.get("avx512f") and numba_config.ENABLE_AVX:
        numba_config.CPU_FEATURES = features.flatten() + ",-prefer-256-bit"


_prefer_512bit_vectors()

FLT_MIN = np.float32(np.finfo(np.float32).tiny)
FLT_LOWEST = np.float32(np.finfo(np.float32).min)

_JIT = {"cache": True, "nogil": True}
_PJIT = {"cache": True, "nogil": True, "parallel": True}

SERIAL: dict = {}  # name -> single-threaded twin of each parallel kernel (prange runs as range)
PARALLEL: dict = {}  # name -> the parallel kernel (also those defined in engine/amx.py)


def _pkernel(func):
    """Compile ``func`` as a parallel kernel (returned) and as a serial twin in ``SERIAL[func.__name__]``.

    The twin (its own qualname, so its own numba cache entry) has no OpenMP region: it is what the
    1-thread path and the per-thread batch parts run, with no fork/join or spin-wait cost.
    """
    twin = pytypes.FunctionType(func.__code__, func.__globals__, func.__name__, func.__defaults__,
                                func.__closure__)
    twin.__qualname__ = func.__qualname__ + "__serial"
    twin.__doc__ = func.__doc__
    twin.__module__ = func.__module__
    SERIAL[func.__name__] = njit(**_JIT)(twin)
    PARALLEL[func.__name__] = njit(**_PJIT)(func)
    return PARALLEL[func.__name__]


def kernel_set(parallel: bool) -> pytypes.SimpleNamespace:
    """Return the parallel kernels (``parallel=True``) or their serial twins as attributes by name."""
    return pytypes.SimpleNamespace(**(PARALLEL if parallel else SERIAL))


@intrinsic
def _popcount(typingctx, x):
    """Return popcount of the low 32 bits of integer x as int32 (LLVM ctpop; vpopcntd with AVX512-VPOPCNTDQ).

    numba widens int32 ^ int32 to int64 (sign-extended), so the value is truncated to 32 bits first.
    """
    if not isinstance(x, types.Integer):
        return None
    sig = types.int32(x)

    def codegen(context, builder, signature, args):
        i32 = ir.IntType(32)
        v = args[0]
        if x.bitwidth > 32:
            v = builder.trunc(v, i32)
        elif x.bitwidth < 32:
            v = builder.zext(v, i32)
        return builder.ctpop(v)

    return sig, codegen


if numba_config.DISABLE_JIT:  # pure-Python fallback (coverage runs with NUMBA_DISABLE_JIT=1)

    def _popcount(x):  # noqa: F811
        """Return popcount of the low 32 bits of x as int32."""
        return np.int32(bin(int(x) & 0xFFFFFFFF).count("1"))


@njit(inline="always", **_JIT)
def _ftz(v):
    """Flush a float32 subnormal to a signed zero (LCE-x86 runs with FTZ/DAZ)."""
    if abs(v) < FLT_MIN:
        return v * np.float32(0.0)
    return v


# ---------------------------------------------------------------------------------------------
# layout helpers
# ---------------------------------------------------------------------------------------------
@_pkernel
def _phase_planes(x, pad_top, pad_left, stride_h, stride_w, row_len, out):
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


@_pkernel
def _pad_nhwc(x, pad_top, pad_left, out):
    """Copy x [N,H,W,C] into the zeroed interior of out [N,Hp,Wp,C] at (pad_top, pad_left)."""
    n_img, h, w, c = x.shape
    for t in prange(n_img * h):
        n = t // h
        y = t % h
        for xx in range(w):
            for ch in range(c):
                out[n, y + pad_top, xx + pad_left, ch] = x[n, y, xx, ch]


# ---------------------------------------------------------------------------------------------
# first-stage float convolutions
# ---------------------------------------------------------------------------------------------
DW_TILE = 512  # flat output positions per depthwise tile (a multiple of 64)


@njit(inline="always", **_JIT)
def _dw_taps(planes, n, c, ry, weights, ky, kx, k, oc, pair, base_y, stride_w, acc):
    """Add k (1..4) consecutive kx taps, in order, to acc[oc] (and acc[oc+1] when pair; same input c)."""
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


@njit(**_JIT)
def _dw_tile(planes, n, l0, weights, bias, stride_h, stride_w, mult, row_len, acc):
    """Depthwise conv of flat output positions l0 .. l0+T into acc [C*M, T].

    planes [N, C, sh, sw, P] from ``_phase_planes``; flat position L = oy*row_len + ox. For each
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
                _dw_taps(planes, n, c, ry, weights, ky, kx, k, oc, pair, base_y, stride_w, acc)
                kx += k
        oc += 2 if pair else 1


@njit(**_JIT)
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


@njit(**_JIT)
def _dw_any_tile(planes, n, l0, weights, bias, stride_h, stride_w, mult, row_len, acc):
    """Dispatch to the specialized 11x(stride 4) tile kernel or the generic one (same results)."""
    if weights.shape[1] == 11 and stride_w == 4:
        _dw_tile_k11s4(planes, n, l0, weights, bias, stride_h, mult, row_len, acc)
    else:
        _dw_tile(planes, n, l0, weights, bias, stride_h, stride_w, mult, row_len, acc)


@_pkernel
def _depthwise(planes, weights, bias, stride_h, stride_w, mult, row_len, out):
    """Depthwise conv: planes [N,C,sh,sw,P] -> out float32 [N,OH,OW,C*M] (TFLite float32 order)."""
    n_img, oh, ow, cm = out.shape
    n_tiles = (oh * row_len + DW_TILE - 1) // DW_TILE
    for t in prange(n_img * n_tiles):
        n = t // n_tiles
        l0 = (t % n_tiles) * DW_TILE
        acc = np.empty((cm, DW_TILE), np.float32)
        _dw_any_tile(planes, n, l0, weights, bias, stride_h, stride_w, mult, row_len, acc)
        for li in range(DW_TILE):
            oy = (l0 + li) // row_len
            ox = (l0 + li) % row_len
            if oy < oh and ox < ow:
                for oc in range(cm):
                    out[n, oy, ox, oc] = acc[oc, li]


@njit(**_JIT)
def _pack_tile(acc, bits):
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


@_pkernel
def _depthwise_quantize(planes, weights, bias, stride_h, stride_w, mult, row_len, oh, ow,
                        dst, dst_top, dst_left):
    """Depthwise conv [OH, OW] then sign-pack: writes dst int32 [N, *, *, ceil(C*M/32)] at the offset."""
    n_img = planes.shape[0]
    cm = weights.shape[2]
    words = dst.shape[3]
    n_tiles = (oh * row_len + DW_TILE - 1) // DW_TILE
    for t in prange(n_img * n_tiles):
        n = t // n_tiles
        l0 = (t % n_tiles) * DW_TILE
        acc = np.empty((cm, DW_TILE), np.float32)
        bits = np.empty((words, DW_TILE), np.int32)
        _dw_any_tile(planes, n, l0, weights, bias, stride_h, stride_w, mult, row_len, acc)
        _pack_tile(acc, bits)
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


@njit(inline="always", **_JIT)
def _conv2d_taps(x0, x1, wrow, a0, a1, k, j):
    """Add k (1..4) consecutive taps j.. of two pixels to a0/a1 [O], in order: a = (a + x*w) + ..."""
    o_ch = a0.shape[0]
    if k == 4:
        u0, u1, u2, u3 = x0[j], x0[j + 1], x0[j + 2], x0[j + 3]
        v0, v1, v2, v3 = x1[j], x1[j + 1], x1[j + 2], x1[j + 3]
        for o in range(o_ch):
            w0 = wrow[j, o]
            w1 = wrow[j + 1, o]
            w2 = wrow[j + 2, o]
            w3 = wrow[j + 3, o]
            a = a0[o]
            b = a1[o]
            a0[o] = (((a + u0 * w0) + u1 * w1) + u2 * w2) + u3 * w3
            a1[o] = (((b + v0 * w0) + v1 * w1) + v2 * w2) + v3 * w3
    else:
        for q in range(k):
            u0 = x0[j + q]
            v0 = x1[j + q]
            for o in range(o_ch):
                w0 = wrow[j + q, o]
                a = a0[o]
                b = a1[o]
                a0[o] = a + u0 * w0
                a1[o] = b + v0 * w0


@_pkernel
def _conv2d(xpad, weights_t, bias, stride_h, stride_w, out):
    """Float conv: xpad [N,Hp,Wp,I], weights_t [KH,KW*I,O] -> out [N,OH,OW,O].

    acc = 0; for (ky, kx, ic): acc = f32(acc + f32(x*w)); y = acc + bias. Vectorized across O, two
    output pixels per pass, four consecutive (kx, ic) taps of a kernel row per statement, in order.
    """
    n_img, oh, ow, o_ch = out.shape
    kh, kk = weights_t.shape[:2]
    ci = xpad.shape[3]
    for t in prange(n_img * oh):
        n = t // oh
        oy = t % oh
        a0 = np.empty(o_ch, np.float32)
        a1 = np.empty(o_ch, np.float32)
        x0 = np.empty(kk, np.float32)
        x1 = np.empty(kk, np.float32)
        for ox0 in range(0, ow, 2):
            two = ox0 + 1 < ow
            ox1 = ox0 + 1 if two else ox0
            for o in range(o_ch):
                a0[o] = 0.0
                a1[o] = 0.0
            for ky in range(kh):
                iy = oy * stride_h + ky
                q = 0
                for kx in range(kk // ci):  # the kernel row of both pixels, (kx, ic) order
                    for ic in range(ci):
                        x0[q] = xpad[n, iy, ox0 * stride_w + kx, ic]
                        x1[q] = xpad[n, iy, ox1 * stride_w + kx, ic]
                        q += 1
                wrow = weights_t[ky]
                j = 0
                while j < kk:
                    k = min(4, kk - j)
                    _conv2d_taps(x0, x1, wrow, a0, a1, k, j)
                    j += k
            for o in range(o_ch):
                out[n, oy, ox0, o] = a0[o] + bias[o]
            if two:
                for o in range(o_ch):
                    out[n, oy, ox1, o] = a1[o] + bias[o]


# ---------------------------------------------------------------------------------------------
# sign packing, pooling, batch norm
# ---------------------------------------------------------------------------------------------
@_pkernel
def _quantize(x, dst, dst_top, dst_left):
    """Sign-pack x float32 [N,H,W,C] into dst int32 [N,*,*,ceil(C/32)] at (dst_top, dst_left)."""
    n_img, h, w, c = x.shape
    words = dst.shape[3]
    for t in prange(n_img * h):
        n = t // h
        y = t % h
        for xx in range(w):
            for wd in range(words):
                v = np.uint32(0)
                for b in range(min(32, c - wd * 32)):
                    if x[n, y, xx, wd * 32 + b] <= -FLT_MIN:
                        v |= np.uint32(1) << np.uint32(b)
                dst[n, y + dst_top, xx + dst_left, wd] = np.int32(v)


@njit(inline="always", **_JIT)
def _scale_shift_pixel(res, c, scale, shift, do_mul, do_add):
    """In place on res f32 [>= c]: v = ftz(v); v = ftz(v*scale) if do_mul; v = ftz(v+shift) if do_add.

    MUL and ADD round separately (LCE runs them as two ops), never as one FMA.
    """
    for ch in range(c):
        v = _ftz(res[ch])
        if do_mul:
            v = _ftz(v * scale[ch])
        if do_add:
            v = _ftz(v + shift[ch])
        res[ch] = v


@njit(inline="always", **_JIT)
def _pack_pixel(res, c, dst, n, y, x):
    """Sign-pack res[:c] into dst int32 [n, y, x, :]: bit b of word w is 1 iff res[32w+b] <= -FLT_MIN."""
    for wd in range(dst.shape[3]):
        u = np.uint32(0)
        for b in range(min(32, c - wd * 32)):  # branch-free: LLVM turns it into a vector compare + reduce
            u |= np.uint32(res[wd * 32 + b] <= -FLT_MIN) << np.uint32(b)
        dst[n, y, x, wd] = np.int32(u)


@njit(inline="always", **_JIT)
def _window_min_max(cells, pitch, row0, y0, x0, fh, fw, h, w, lo, hi):
    """Per channel min and max (int32) over a pool window of integer rows into lo/hi [C].

    Window cells (y, x) for y in [y0, y0+FH), x in [x0, x0+FW) inside [0, h) x [0, w) (padded cells
    skipped); cell (y, x) is the row cells[(y - row0) * pitch + x] of the 2-D array cells [*, C].
    """
    c = lo.shape[0]
    for ch in range(c):
        lo[ch] = 2147483647
        hi[ch] = -2147483647
    for y in range(max(y0, 0), min(y0 + fh, h)):
        for x in range(max(x0, 0), min(x0 + fw, w)):
            row = cells[(y - row0) * pitch + x]
            for ch in range(c):
                v = np.int32(row[ch])
                lo[ch] = min(lo[ch], v)
                hi[ch] = max(hi[ch], v)


@njit(inline="always", **_JIT)
def _pool_pixel(x, n, oy, ox, fh, fw, sh, sw, pad_top, pad_left, res):
    """Max over one pool window into res [C] (std::max from the lowest float; padded cells skipped)."""
    h, w, c = x.shape[1], x.shape[2], x.shape[3]
    for ch in range(c):
        res[ch] = FLT_LOWEST
    for fy in range(fh):
        iy = oy * sh + fy - pad_top
        if iy < 0 or iy >= h:
            continue
        for fx in range(fw):
            ix = ox * sw + fx - pad_left
            if ix < 0 or ix >= w:
                continue
            for ch in range(c):
                v = x[n, iy, ix, ch]
                res[ch] = v if res[ch] < v else res[ch]


@_pkernel
def _max_pool(x, fh, fw, sh, sw, pad_top, pad_left, out):
    """Max-pool x [N,H,W,C] -> out [N,OH,OW,C]."""
    n_img, oh, ow, c = out.shape
    for t in prange(n_img * oh):
        n = t // oh
        oy = t % oh
        res = np.empty(c, np.float32)
        for ox in range(ow):
            _pool_pixel(x, n, oy, ox, fh, fw, sh, sw, pad_top, pad_left, res)
            for ch in range(c):
                out[n, oy, ox, ch] = res[ch]


@_pkernel
def _scale_shift(x, scale, shift, do_mul, do_add, out):
    """Per-channel batch norm as two float32 ops: y = ftz(ftz(x)*s) then y = ftz(y + b) (each optional)."""
    n_img, h, w, c = x.shape
    for t in prange(n_img * h):
        n = t // h
        y = t % h
        for xx in range(w):
            for ch in range(c):
                v = _ftz(x[n, y, xx, ch])
                if do_mul:
                    v = _ftz(v * scale[ch])
                if do_add:
                    v = _ftz(v + shift[ch])
                out[n, y, xx, ch] = v


@_pkernel
def _pool_bn_quantize(x, fh, fw, sh, sw, pad_top, pad_left, oh, ow, scale, shift, do_mul, do_add,
                      dst, dst_top, dst_left):
    """Fused max-pool -> [mul] -> [add] -> sign-pack: x float32 [N,H,W,C] -> dst int32 at offset."""
    n_img, c = x.shape[0], x.shape[3]
    for t in prange(n_img * oh):
        n = t // oh
        oy = t % oh
        res = np.empty(c, np.float32)
        for ox in range(ow):
            _pool_pixel(x, n, oy, ox, fh, fw, sh, sw, pad_top, pad_left, res)
            _scale_shift_pixel(res, c, scale, shift, do_mul, do_add)
            _pack_pixel(res, c, dst, n, oy + dst_top, ox + dst_left)


# ---------------------------------------------------------------------------------------------
# binary convolution
# ---------------------------------------------------------------------------------------------
@njit(**_JIT)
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
            acc0[o] += (_popcount(a0 ^ f0) + _popcount(a1 ^ f1)) + (_popcount(a2 ^ f2) + _popcount(a3 ^ f3))
            acc1[o] += (_popcount(b0 ^ f0) + _popcount(b1 ^ f1)) + (_popcount(b2 ^ f2) + _popcount(b3 ^ f3))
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
            acc0[o] += (_popcount(a0 ^ f0) + _popcount(a1 ^ f1)) + _popcount(a2 ^ f2)
            acc1[o] += (_popcount(b0 ^ f0) + _popcount(b1 ^ f1)) + _popcount(b2 ^ f2)
    elif rest == 2:
        a0 = patch[0, t]
        a1 = patch[0, t + 1]
        b0 = patch[1, t]
        b1 = patch[1, t + 1]
        for o in range(o_ch):
            f0 = filt[t, o]
            f1 = filt[t + 1, o]
            acc0[o] += _popcount(a0 ^ f0) + _popcount(a1 ^ f1)
            acc1[o] += _popcount(b0 ^ f0) + _popcount(b1 ^ f1)
    elif rest == 1:
        a0 = patch[0, t]
        b0 = patch[1, t]
        for o in range(o_ch):
            f0 = filt[t, o]
            acc0[o] += _popcount(a0 ^ f0)
            acc1[o] += _popcount(b0 ^ f0)


@njit(inline="always", **_JIT)
def _bconv_transform(acc, out_mult, out_bias, x_lo, x_hi, dst, n, y, x):
    """LCE float output transform: dst[n,y,x,:] = f32(f32(clamp(2*popc, x_lo, x_hi)) * mult' + bias')."""
    for o in range(acc.shape[0]):
        v = min(max(2 * acc[o], x_lo), x_hi)
        dst[n, y, x, o] = np.float32(v) * out_mult[o] + out_bias[o]


@_pkernel
def _bconv(xpad, kh, kw, filt, stride_h, stride_w, out_mult, out_bias, x_lo, x_hi, out):
    """Binary conv, float output: xpad int32 [N,Hp,Wp,words], filt [KH*KW*words, O] -> out f32 [N,OH,OW,O]."""
    n_img, oh, ow, o_ch = out.shape
    n_taps = filt.shape[0]
    for t in prange(n_img * oh):
        n = t // oh
        oy = t % oh
        acc0 = np.empty(o_ch, np.int32)
        acc1 = np.empty(o_ch, np.int32)
        patch = np.empty((2, n_taps), np.int32)
        for ox0 in range(0, ow, 2):
            ox1 = ox0 + 1 if ox0 + 1 < ow else ox0
            _bconv_pixel_pair(xpad, n, oy * stride_h, ox0 * stride_w, ox1 * stride_w, kh, kw, filt, patch,
                              acc0, acc1)
            _bconv_transform(acc0, out_mult, out_bias, x_lo, x_hi, out, n, oy, ox0)
            if ox1 != ox0:
                _bconv_transform(acc1, out_mult, out_bias, x_lo, x_hi, out, n, oy, ox1)


@njit(**_JIT)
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
            acc[0, o] += (_popcount(a0 ^ f0) + _popcount(a1 ^ f1)) + (_popcount(a2 ^ f2) + _popcount(a3 ^ f3))
            acc[1, o] += (_popcount(b0 ^ f0) + _popcount(b1 ^ f1)) + (_popcount(b2 ^ f2) + _popcount(b3 ^ f3))
            acc[2, o] += (_popcount(c0 ^ f0) + _popcount(c1 ^ f1)) + (_popcount(c2 ^ f2) + _popcount(c3 ^ f3))
            acc[3, o] += (_popcount(d0 ^ f0) + _popcount(d1 ^ f1)) + (_popcount(d2 ^ f2) + _popcount(d3 ^ f3))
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
            acc[0, o] += _popcount(a0 ^ f0) + _popcount(a1 ^ f1)
            acc[1, o] += _popcount(b0 ^ f0) + _popcount(b1 ^ f1)
            acc[2, o] += _popcount(c0 ^ f0) + _popcount(c1 ^ f1)
            acc[3, o] += _popcount(d0 ^ f0) + _popcount(d1 ^ f1)
        t += 2
    if t < n_taps:
        a0 = patch[0, t]
        b0 = patch[1, t]
        c0 = patch[2, t]
        d0 = patch[3, t]
        for o in range(o_ch):
            f0 = filt[t, o]
            acc[0, o] += _popcount(a0 ^ f0)
            acc[1, o] += _popcount(b0 ^ f0)
            acc[2, o] += _popcount(c0 ^ f0)
            acc[3, o] += _popcount(d0 ^ f0)


@_pkernel
def _bconv_pool(xpad, kh, kw, filt, stride_h, stride_w, out_mult, out_bias, x_lo, x_hi, conv_h, conv_w,
                fh, fw, ph, pw, pad_top, pad_left, oh, ow, scale, shift, do_mul, do_add, do_quant,
                out, dst, dst_top, dst_left):
    """Fused binary conv -> max-pool -> [mul] -> [add] -> [sign-pack], computing only pooled pixels.

    The window's conv pixels are computed four at a time; the pool max is taken over the transformed
    float outputs (identical to pooling the conv's float output). Writes out float32 [N,OH,OW,O] when
    not do_quant, else dst int32 [N,*,*,ceil(O/32)] at (dst_top, dst_left).
    """
    n_img = xpad.shape[0]
    n_taps, o_ch = filt.shape
    for t in prange(n_img * oh):
        n = t // oh
        py = t % oh
        patch = np.empty((4, n_taps), np.int32)
        acc = np.empty((4, o_ch), np.int32)
        val = np.empty((4, 1, 1, o_ch), np.float32)
        res = np.empty(o_ch, np.float32)
        ys = np.empty(fh * fw + 4, np.int64)
        xs = np.empty(fh * fw + 4, np.int64)
        for px in range(ow):
            for o in range(o_ch):
                res[o] = FLT_LOWEST
            n_cells = 0  # the window's conv pixels inside the conv output
            for fy in range(fh):
                cy = py * ph + fy - pad_top
                for fx in range(fw):
                    cx = px * pw + fx - pad_left
                    if 0 <= cy < conv_h and 0 <= cx < conv_w:
                        ys[n_cells] = cy * stride_h
                        xs[n_cells] = cx * stride_w
                        n_cells += 1
            for g in range(0, n_cells, 4):
                for k in range(n_cells, g + 4):  # pad the last group with copies of its first pixel
                    ys[k] = ys[g]
                    xs[k] = xs[g]
                _bconv_pixel_quad(xpad, n, ys[g:g + 4], xs[g:g + 4], kh, kw, filt, patch, acc)
                for k in range(4):
                    _bconv_transform(acc[k], out_mult, out_bias, x_lo, x_hi, val, k, 0, 0)
                    for o in range(o_ch):
                        v = val[k, 0, 0, o]
                        res[o] = v if res[o] < v else res[o]
            if do_mul or do_add:
                _scale_shift_pixel(res, o_ch, scale, shift, do_mul, do_add)
            if do_quant:
                _pack_pixel(res, o_ch, dst, n, py + dst_top, px + dst_left)
            else:
                for o in range(o_ch):
                    out[n, py, px, o] = res[o]


# ---------------------------------------------------------------------------------------------
# HB-DS first stage with the 1x1 binary conv fused into the depthwise tile
# ---------------------------------------------------------------------------------------------
# The first stage stores the 1x1 binary conv's clamped popcount term x = clamp(2*popc, x_lo, x_hi)
# (small integers) instead of its float output y = T(x) = f32(f32(x)*mult' + bias'). T is monotone per
# channel (non-decreasing for mult' >= 0, non-increasing for mult' < 0; float rounding keeps order), so
# max-pooling y equals T(max x) or T(min x) exactly: the next ("rest") step pools the integers, then
# applies T, batch norm and the sign. A quarter of the bytes of the float tensor cross the stage boundary.
@njit(**_JIT)
def _fill_band(x, n, l0, pad_top, pad_left, row_len, lp):
    """Phase planes of one depthwise tile: lp [1, C, sh, sw, S] from x [N,H,W,C] (zero outside x).

    lp[0, c, ry, rx, q] = xpad[n, i*sh + ry, j*sw + rx, c] for the flat position l0 + q = i*row_len + j:
    the slice [l0, l0 + S) of ``_phase_planes``' planes, so a tile reads it exactly as it reads those.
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


@_pkernel
def _depthwise_bconv1x1(x, pad_top, pad_left, weights, bias, stride_h, stride_w, mult, row_len, oh, ow,
                        filt, x_lo, x_hi, dst):
    """Depthwise conv -> sign-pack -> 1x1 binary conv: dst[n, oy, ox, o] = clamp(2*popc, x_lo, x_hi).

    x float32 [N,H,W,C] (padded by pad_top/pad_left virtually); each tile of DW_TILE flat positions
    builds its own slice of the phase planes (``_fill_band``, cache-resident: no image-sized planes
    buffer) and runs ``_dw_any_tile`` on it. filt int32 [words, O] (``bconv_filter_t`` of a 1x1 filter),
    dst integer [N, OH, OW, O] (uint8/int16: holds 0..x_hi); popc = sum_w popcount(bits_w XOR filt[w, o]).
    """
    n_img, c = x.shape[0], x.shape[3]
    kh, kw, cm = weights.shape
    words, o_ch = filt.shape
    span = DW_TILE + (kh - 1) // stride_h * row_len + (kw - 1) // stride_w
    n_tiles = (oh * row_len + DW_TILE - 1) // DW_TILE
    for t in prange(n_img * n_tiles):
        n = t // n_tiles
        l0 = (t % n_tiles) * DW_TILE
        tile = min(DW_TILE, (oh * row_len - l0 + 15) // 16 * 16)  # the last tile: only what is left
        lp = np.empty((1, c, stride_h, stride_w, span), np.float32)
        acc = np.empty((cm, tile), np.float32)
        bits = np.empty((words, tile), np.int32)
        popc = np.empty(o_ch, np.int32)
        _fill_band(x, n, l0, pad_top, pad_left, row_len, lp)
        _dw_any_tile(lp, 0, 0, weights, bias, stride_h, stride_w, mult, row_len, acc)
        _pack_tile(acc, bits)
        oy = l0 // row_len
        ox = l0 % row_len
        for li in range(tile):
            if oy < oh and ox < ow and words == 2:  # one pass: both words, clamp, store
                b0 = bits[0, li]
                b1 = bits[1, li]
                f0 = filt[0]
                f1 = filt[1]
                row = dst[n, oy, ox]
                for o in range(o_ch):
                    p = _popcount(b0 ^ f0[o]) + _popcount(b1 ^ f1[o])
                    row[o] = min(max(2 * p, x_lo), x_hi)
            elif oy < oh and ox < ow:
                for o in range(o_ch):
                    popc[o] = 0
                for wd in range(words):
                    b = bits[wd, li]
                    for o in range(o_ch):
                        popc[o] += _popcount(b ^ filt[wd, o])
                row = dst[n, oy, ox]
                for o in range(o_ch):
                    row[o] = min(max(2 * popc[o], x_lo), x_hi)
            ox += 1
            if ox == row_len:
                ox = 0
                oy += 1


@_pkernel
def _xpool_bn_quantize(xs, fh, fw, sh, sw, pad_top, pad_left, oh, ow, out_mult, out_bias, use_min,
                       scale, shift, do_mul, do_add, dst, dst_top, dst_left):
    """Max-pool of T(x) via the integers, then [mul] [add] and sign-pack into dst int32 at the offset.

    xs integer [N,H,W,O] from ``_depthwise_bconv1x1``; per channel o the pooled value is
    T(max x) (use_min[o] False) or T(min x) (True), T(x) = f32(f32(x)*out_mult[o] + out_bias[o]);
    then v = ftz(v), v = ftz(v*scale), v = ftz(v + shift), bit = v <= -FLT_MIN (as ``_pool_bn_quantize``).
    """
    n_img, h, w, c = xs.shape
    for t in prange(n_img * oh):
        n = t // oh
        oy = t % oh
        hi = np.empty(c, np.int32)
        lo = np.empty(c, np.int32)
        res = np.empty(c, np.float32)
        cells = xs[n].reshape(h * w, c)
        iy0 = oy * sh - pad_top
        for ox in range(ow):
            ix0 = ox * sw - pad_left
            if fh == 2 and fw == 2 and iy0 >= 0 and ix0 >= 0 and iy0 + 1 < h and ix0 + 1 < w:
                # the paper's 2x2 pool, window inside: one pass per channel, no hi/lo arrays
                r00 = xs[n, iy0, ix0]
                r01 = xs[n, iy0, ix0 + 1]
                r10 = xs[n, iy0 + 1, ix0]
                r11 = xs[n, iy0 + 1, ix0 + 1]
                for ch in range(c):
                    a, b, d, e = np.int32(r00[ch]), np.int32(r01[ch]), np.int32(r10[ch]), np.int32(r11[ch])
                    top = max(max(a, b), max(d, e))
                    bot = min(min(a, b), min(d, e))
                    q = bot if use_min[ch] else top
                    res[ch] = np.float32(q) * out_mult[ch] + out_bias[ch]
            else:
                _window_min_max(cells, w, 0, iy0, ix0, fh, fw, h, w, lo, hi)
                for ch in range(c):
                    q = lo[ch] if use_min[ch] else hi[ch]
                    res[ch] = np.float32(q) * out_mult[ch] + out_bias[ch]
            _scale_shift_pixel(res, c, scale, shift, do_mul, do_add)
            _pack_pixel(res, c, dst, n, oy + dst_top, ox + dst_left)
