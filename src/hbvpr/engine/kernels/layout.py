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


if numba_config.DISABLE_JIT:  # pure-Python twin (coverage runs with NUMBA_DISABLE_JIT=1)

    def split_rgb16(src, so, n_px, dst, do, ch_stride, rx_stride):  # noqa: F811
        """dst.flat[do + ch*ch_stride + rx*rx_stride + j] = src.flat[so + 12j + 3rx + ch] where 4j + rx < n_px."""
        s, d = src.reshape(-1), dst.reshape(-1)
        for ch in range(3):
            for rx in range(4):
                n_j = max(0, min(16, (n_px - rx + 3) // 4))
                o = do + ch * ch_stride + rx * rx_stride
                d[o:o + n_j] = s[so + 3 * rx + ch:so + 3 * rx + ch + 12 * n_j:12]


@njit(**JIT)
def split_row(x, n, iy, pad_top, pad_left, row_len, out):
    """Write input row iy of image n into the phase planes out [N, C, sh, sw, P] (``phase_planes``' formula).

    Row iy is padded row yp = iy + pad_top = i*sh + ry; its (column phase rx, channel) streams are
    stride-(sw*C) reads of the contiguous row, written to contiguous runs of plane row i.
    """
    w, c = x.shape[2], x.shape[3]
    stride_h, stride_w, plane = out.shape[2], out.shape[3], out.shape[4]
    yp = iy + pad_top
    ry = yp % stride_h
    base = (yp // stride_h) * row_len
    src = x[n, iy].reshape(w * c)  # (column, channel) order
    if c == 3 and stride_w == 4 and pad_left == 0:  # the paper's RGB input at column stride 4: 16 columns
        flat = out.reshape(out.size)  # of all 12 streams per register block (split_rgb16)
        first = ((n * c * stride_h + ry) * stride_w) * plane + base  # flat index of stream (0, 0), column 0
        for px in range(0, w, 64):
            split_rgb16(src, 3 * px, min(64, w - px), flat, first + px // 4, stride_h * stride_w * plane, plane)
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
            dst = out[n, ch, ry, rx]
            d0 = np.uint64(base + j_lo)  # >= 0: unsigned indices, no wraparound checks
            s0 = np.uint64((j_lo * stride_w + rx - pad_left) * c + ch)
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
