"""Layout kernels: zero-padding copies and the stride-phase planes of the depthwise conv's input.

``split_rgb16`` (explicit LLVM IR, like ``simd.py``) splits an RGB row at column stride 4 with shuffles;
other layouts take scalar strided copies (this CPU's AVX-512 gathers are no faster than those).
"""

from __future__ import annotations

import numpy as np
from llvmlite import ir
from numba import njit, prange, types
from numba.core import cgutils
from numba.core import config as numba_config
from numba.extending import intrinsic

from .jit import JIT, pkernel
from .simd import WIDE

_F32 = ir.FloatType()
_VF16 = ir.VectorType(_F32, 16)
_MASK16 = ir.VectorType(ir.IntType(32), 16)


def aligned_zeros(shape, dtype, align: int = 64) -> np.ndarray:
    """Return a zeroed C-contiguous array whose data starts on an ``align``-byte boundary."""
    dtype = np.dtype(dtype)
    n = int(np.prod(shape))
    raw = np.zeros(n * dtype.itemsize + align, np.uint8)
    start = (-raw.ctypes.data) % align
    return raw[start:start + n * dtype.itemsize].view(dtype).reshape(shape)


def _shuffle(builder, a, b, idx):
    return builder.shuffle_vector(a, b, ir.Constant(_MASK16, [int(i) for i in idx]))


def _i64(builder, v):
    return builder.sext(v, ir.IntType(64)) if v.type.width < 64 else v


@intrinsic
def split_rgb16(typingctx, src, so, n_px, dst, do, ch_stride, rx_stride):
    """dst.flat[do + ch*ch_stride + rx*rx_stride + j] = src.flat[so + 12j + 3rx + ch], j < 16, rx < 4, ch < 3.

    16 columns of the stride-4 phase split of an RGB row (64 pixels, 192 floats) in registers: 12 loads,
    a stride-3 then a stride-4 de-interleave by two-source shuffles (LLVM IR shufflevector), 12 stores.
    Only pixels p < n_px (<= 64) are read and only the cells they fill (4j + rx < n_px) are written
    (masked loads and stores for the row's last block; whole blocks use plain ones). Each stream's next 16 cells are prefetched for
    writing (the 12 scattered store streams wait on their cache lines: the stores, not the shuffles,
    bound this split). float32 C arrays; the caller keeps every index in
    range (no bounds checks run inside).
    """
    ok = all(isinstance(a, types.Array) and a.layout == "C" and a.dtype == types.float32 for a in (src, dst))
    if not (ok and all(isinstance(v, types.Integer) for v in (so, n_px, do, ch_stride, rx_stride))):
        return None
    sig = types.void(src, so, n_px, dst, do, ch_stride, rx_stride)

    def codegen(context, builder, signature, args):
        sa, so_, npx, da, do_, chs, rxs = args
        i64 = ir.IntType(64)
        s_ptr = builder.gep(context.make_array(signature.args[0])(context, builder, sa).data, [_i64(builder, so_)])
        d_ptr = builder.gep(context.make_array(signature.args[3])(context, builder, da).data, [_i64(builder, do_)])
        mty = ir.VectorType(ir.IntType(1), 16)
        vptr = _VF16.as_pointer()
        m_load = cgutils.get_or_insert_function(builder.module, ir.FunctionType(_VF16, [vptr, ir.IntType(32), mty, _VF16]),
                                                "llvm.masked.load.v16f32.p0v16f32")
        m_store = cgutils.get_or_insert_function(builder.module, ir.FunctionType(ir.VoidType(), [_VF16, vptr, ir.IntType(32), mty]),
                                                 "llvm.masked.store.v16f32.p0v16f32")
        i8p = ir.IntType(8).as_pointer()
        i32 = ir.IntType(32)
        prefetch = cgutils.get_or_insert_function(builder.module, ir.FunctionType(ir.VoidType(), [i8p, i32, i32, i32]),
                                                  "llvm.prefetch.p0i8")
        one, three = ir.Constant(i32, 1), ir.Constant(i32, 3)
        n32 = builder.trunc(_i64(builder, npx), ir.IntType(32))
        splat = _shuffle(builder, builder.insert_element(ir.Constant(_MASK16, ir.Undefined), n32, ir.Constant(ir.IntType(32), 0)),
                         ir.Constant(_MASK16, ir.Undefined), [0] * 16)
        n_fl = builder.mul(splat, ir.Constant(_MASK16, [3] * 16))
        zero = ir.Constant(_VF16, [0.0] * 16)

        def emit(masked):
            v = []
            for k in range(12):
                ptr = builder.bitcast(builder.gep(s_ptr, [ir.Constant(i64, 16 * k)]), vptr)
                if masked:
                    mask = builder.icmp_signed("<", ir.Constant(_MASK16, [16 * k + l for l in range(16)]), n_fl)
                    v.append(builder.call(m_load, [ptr, ir.Constant(ir.IntType(32), 4), mask, zero]))
                else:
                    v.append(builder.load(ptr, align=4))
            chan = {}  # (g, ch): channel ch of pixels 16g .. 16g+15
            for g in range(4):
                a, b, c = v[3 * g], v[3 * g + 1], v[3 * g + 2]
                for ch in range(3):
                    idx = [3 * p + ch for p in range(16)]
                    t = _shuffle(builder, a, b, [i if i < 32 else 0 for i in idx])
                    chan[g, ch] = _shuffle(builder, t, c, [p if idx[p] < 32 else idx[p] - 16 for p in range(16)])
            for ch in range(3):
                for rx in range(4):
                    half = [4 * j + rx for j in range(8)] + [0] * 8
                    lo = _shuffle(builder, chan[0, ch], chan[1, ch], half)
                    hi = _shuffle(builder, chan[2, ch], chan[3, ch], half)
                    row = _shuffle(builder, lo, hi, list(range(8)) + [16 + i for i in range(8)])
                    off = builder.add(builder.mul(_i64(builder, chs), ir.Constant(i64, ch)),
                                      builder.mul(_i64(builder, rxs), ir.Constant(i64, rx)))
                    ahead = builder.bitcast(builder.gep(d_ptr, [builder.add(off, ir.Constant(i64, 16))]), i8p)
                    builder.call(prefetch, [ahead, one, three, one])  # for writing: the next block's cells
                    ptr = builder.bitcast(builder.gep(d_ptr, [off]), vptr)
                    if masked:
                        mask = builder.icmp_signed("<", ir.Constant(_MASK16, [4 * j + rx for j in range(16)]), splat)
                        builder.call(m_store, [row, ptr, ir.Constant(ir.IntType(32), 4), mask])
                    else:
                        builder.store(row, ptr, align=4)

        full = builder.icmp_signed("==", n32, ir.Constant(ir.IntType(32), 64))
        with builder.if_else(full) as (whole, part):  # whole blocks: plain loads and stores (AVX2 masked
            with whole:                               # stores are slow on AMD cores); the last: masked
                emit(False)
            with part:
                emit(True)
        return context.get_dummy_value()

    return sig, codegen


_VF8 = ir.VectorType(_F32, 8)
_MASK8 = ir.VectorType(ir.IntType(32), 8)


def _shuffle8(builder, a, b, idx):
    return builder.shuffle_vector(a, b, ir.Constant(_MASK8, [int(i) for i in idx]))


def _transpose8(builder, rows):
    """Return the 8 columns of the 8 x 8 matrix whose rows are rows (<8 x float>): unpack, shufps, lane swap."""
    t = []
    for r in range(0, 8, 2):  # unpcklps / unpckhps of row pairs
        t.append(_shuffle8(builder, rows[r], rows[r + 1], [0, 8, 1, 9, 4, 12, 5, 13]))
        t.append(_shuffle8(builder, rows[r], rows[r + 1], [2, 10, 3, 11, 6, 14, 7, 15]))
    u = []
    for g in (0, 4):  # shufps 0x44 / 0xEE: rows 0-3 (g 0) and 4-7 (g 4) of columns c, c+4 per lane
        for h in (0, 1):
            u.append(_shuffle8(builder, t[g + h], t[g + 2 + h], [0, 1, 8, 9, 4, 5, 12, 13]))
            u.append(_shuffle8(builder, t[g + h], t[g + 2 + h], [2, 3, 10, 11, 6, 7, 14, 15]))
    cols = [None] * 8
    for c in range(4):  # vperm2f128: column c from the low lanes, c + 4 from the high ones
        cols[c] = _shuffle8(builder, u[c], u[4 + c], [0, 1, 2, 3, 8, 9, 10, 11])
        cols[c + 4] = _shuffle8(builder, u[c], u[4 + c], [4, 5, 6, 7, 12, 13, 14, 15])
    return cols


def _transpose8x4(builder, pairs):
    """Return the 4 columns of the 8 x 4 matrix held as 4 <8 x float> (rows 2m | 2m+1 of pairs[m]) in row order."""
    p = []
    for m in (0, 2):
        p.append(_shuffle8(builder, pairs[m], pairs[m + 1], [0, 8, 1, 9, 4, 12, 5, 13]))
        p.append(_shuffle8(builder, pairs[m], pairs[m + 1], [2, 10, 3, 11, 6, 14, 7, 15]))
    cols = []
    for h in (0, 1):
        for sel in ([0, 1, 8, 9, 4, 5, 12, 13], [2, 3, 10, 11, 6, 7, 14, 15]):
            q = _shuffle8(builder, p[h], p[2 + h], sel)  # lane 0: rows 0 2 4 6, lane 1: rows 1 3 5 7
            cols.append(_shuffle8(builder, q, q, [0, 4, 1, 5, 2, 6, 3, 7]))
    return cols


@intrinsic
def split_rgb8(typingctx, src, so, dst, do, ch_stride, rx_stride):
    """dst.flat[do + ch*ch_stride + rx*rx_stride + j] = src.flat[so + 12j + 3rx + ch], j < 8, rx < 4, ch < 3.

    ``split_rgb16`` for AVX2 and NEON register files: 32 pixels (96 floats, 12 loads of 8) as an 8 x 12
    matrix (row j = pixels 4j .. 4j+3) transposed in registers (an 8 x 8 and an 8 x 4 part: 44 shuffles,
    no spills), 12 stores of 8. Whole blocks only; float32 C arrays, indices kept in range by the caller.
    """
    ok = all(isinstance(a, types.Array) and a.layout == "C" and a.dtype == types.float32 for a in (src, dst))
    if not (ok and all(isinstance(v, types.Integer) for v in (so, do, ch_stride, rx_stride))):
        return None
    sig = types.void(src, so, dst, do, ch_stride, rx_stride)

    def codegen(context, builder, signature, args):
        sa, so_, da, do_, chs, rxs = args
        i64 = ir.IntType(64)
        s_ptr = builder.gep(context.make_array(signature.args[0])(context, builder, sa).data, [_i64(builder, so_)])
        d_ptr = builder.gep(context.make_array(signature.args[2])(context, builder, da).data, [_i64(builder, do_)])
        vptr = _VF8.as_pointer()
        v = [builder.load(builder.bitcast(builder.gep(s_ptr, [ir.Constant(i64, 8 * k)]), vptr), align=4)
             for k in range(12)]
        rows, pairs = [], []
        for m in range(4):  # rows 2m, 2m+1 = floats 24m .. 24m+23 = v[3m], v[3m+1], v[3m+2]
            rows.append(v[3 * m])
            rows.append(_shuffle8(builder, v[3 * m + 1], v[3 * m + 2], [4, 5, 6, 7, 8, 9, 10, 11]))
            pairs.append(_shuffle8(builder, v[3 * m + 1], v[3 * m + 2], [0, 1, 2, 3, 12, 13, 14, 15]))
        cols = _transpose8(builder, rows) + _transpose8x4(builder, pairs)  # column k = 3rx + ch
        for k, col in enumerate(cols):
            rx, ch = divmod(k, 3)
            off = builder.add(builder.mul(_i64(builder, chs), ir.Constant(i64, ch)),
                              builder.mul(_i64(builder, rxs), ir.Constant(i64, rx)))
            builder.store(col, builder.bitcast(builder.gep(d_ptr, [off]), vptr), align=4)
        return context.get_dummy_value()

    return sig, codegen


if numba_config.DISABLE_JIT:  # pure-Python twin (coverage runs with NUMBA_DISABLE_JIT=1)

    def split_rgb16(src, so, n_px, dst, do, ch_stride, rx_stride):  # noqa: F811
        """dst.flat[do + ch*ch_stride + rx*rx_stride + j] = src.flat[so + 12j + 3rx + ch] where 4j + rx < n_px."""
        s, d = src.reshape(-1), dst.reshape(-1)
        for ch in range(3):
            for rx in range(4):
                n_j = max(0, min(16, (n_px - rx + 3) // 4))
                o = do + ch * ch_stride + rx * rx_stride
                d[o:o + n_j] = s[so + 3 * rx + ch:so + 3 * rx + ch + 12 * n_j:12]

    def split_rgb8(src, so, dst, do, ch_stride, rx_stride):  # noqa: F811
        """dst.flat[do + ch*ch_stride + rx*rx_stride + j] = src.flat[so + 12j + 3rx + ch], j < 8."""
        s, d = src.reshape(-1), dst.reshape(-1)
        for ch in range(3):
            for rx in range(4):
                o = do + ch * ch_stride + rx * rx_stride
                d[o:o + 8] = s[so + 3 * rx + ch:so + 3 * rx + ch + 96:12]


@njit(**JIT)
def split_row(xf, n, iy, pad_top, pad_left, row_len, outf, dims):
    """Write input row iy of image n into the phase planes (``phase_planes``' formula), on flat arrays.

    xf the input float32 [N, H, W, C] and outf the planes [N, C, sh, sw, P], both flattened once by the
    caller (two reshapes per row cost more than a row's copies on Zen 3); dims = (H, W, C, sh, sw, P).
    Row iy is padded row yp = iy + pad_top = i*sh + ry; its (column phase rx, channel) streams are
    stride-(sw*C) reads of the contiguous row, written to contiguous runs of plane row i.
    """
    h, w, c, stride_h, stride_w, plane = dims
    yp = iy + pad_top
    ry = yp % stride_h
    s_row = (n * h + iy) * w * c  # the row's flat offset, (column, channel) order
    ch_stride = stride_h * stride_w * plane
    first = ((n * c * stride_h + ry) * stride_w) * plane + (yp // stride_h) * row_len  # stream (0, 0), column 0
    if c == 3 and stride_w == 4 and pad_left == 0:  # the paper's RGB input at column stride 4: in registers
        if WIDE:  # AVX-512: 16 columns of the 12 streams per block, the row's last with masked loads and stores
            for px in range(0, w, 64):
                split_rgb16(xf, s_row + 3 * px, min(64, w - px), outf, first + px // 4, ch_stride, plane)
            return
        # AVX2 / NEON: 8 columns per block, whole blocks only (a masked block took 3x a whole one's time on
        # Zen 3: AMD's masked stores); the last block ends within 3 pixels of the row's end, overlapping the
        # one before (the same values written twice), and the last 0-3 pixels (a row under 32: all) are copied
        covered = 0
        for px in range(0, w - 31, 32):
            split_rgb8(xf, s_row + 3 * px, outf, first + px // 4, ch_stride, plane)
            covered = px + 32
        if 32 <= w != covered:
            px = (w - 32) // 4 * 4
            split_rgb8(xf, s_row + 3 * px, outf, first + px // 4, ch_stride, plane)
            covered = px + 32
        for k in range(covered, w):  # pixel k is column k // 4 of stream (ch, k % 4)
            for ch in range(3):
                outf[first + ch * ch_stride + (k % 4) * plane + k // 4] = xf[s_row + 3 * k + ch]
        return
    step = np.uint64(stride_w * c)
    for rx in range(stride_w):
        # columns j with 0 <= j*sw + rx - pad_left < w
        j_lo = max(0, (pad_left - rx + stride_w - 1) // stride_w)
        j_hi = (w - 1 + pad_left - rx) // stride_w
        if j_hi < j_lo:
            continue
        n_j = np.uint64(j_hi - j_lo + 1)
        for ch in range(c):
            d0 = np.uint64(first + ch * ch_stride + rx * plane + j_lo)  # >= 0: unsigned, no wraparound checks
            s0 = np.uint64(s_row + (j_lo * stride_w + rx - pad_left) * c + ch)
            for jj in range(n_j):
                outf[d0 + jj] = xf[s0 + jj * step]


@njit(**JIT)
def flat_planes(x, out):
    """Return (x flat, out flat, dims) for ``split_row``: x [N,H,W,C], out [N, C, sh, sw, P] C arrays."""
    dims = (x.shape[1], x.shape[2], x.shape[3], out.shape[2], out.shape[3], out.shape[4])
    return x.reshape(x.size), out.reshape(out.size), dims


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
    xf, outf, dims = flat_planes(x, out)
    for t in prange(n_img * h):
        split_row(xf, t // h, t % h, pad_top, pad_left, row_len, outf, dims)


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
