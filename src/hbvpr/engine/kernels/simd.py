"""Explicit 16-lane vector code for numba (LLVM IR) for what the loop vectorizer does not find by itself:
the float conv's and the depthwise's register blocks (the calibration loops of the ceilings are in
``peaks.py``).

LLVM's auto-vectorizer keeps a loop's accumulators in memory when the loop over output channels is
the vectorized one, so a conv written in numba loads and stores them every few taps. These intrinsics
build the loops in IR with the accumulators as SSA vector values (registers):

- ``conv_taps(x, bases, row_stride, n_rows, w, kk, c0, acc, ox0, fused, pix, vecs)``: for ``pix``
  pixels x ``vecs`` vectors (16*vecs output channels from ``c0``), acc[ox0 + p, c0:...] += the sum, in
  tap order (kernel row r < n_rows, then j < kk), of x[bases[p] + r*row_stride + j] * w[r*kk + j, c0:...];
  each step acc = f32(acc + f32(x*w)) (``fused`` = 0: a multiply and an add) or acc = fma(x, w, acc)
  (``fused`` = 1: one rounding; equal bits only when every x*w is exact, ``conv2d.products_exact``).
  The pix*vecs sums stay in registers over all taps; each tap loads ``vecs`` weight vectors (each
  serves ``pix`` pixels) and broadcasts ``pix`` inputs (each serves ``vecs`` vectors).
- ``dw_taps(...)``: the depthwise conv's block: up to 12 outputs of one input channel x 32 flat
  positions summed in registers over all taps (its docstring).

Arrays must be C-contiguous float32; the caller keeps every index in range (no bounds checks run here:
``conv2d`` and ``depthwise.dw_any_tile`` check their buffers' sizes once before their blocks).

The int32 compare masks are in ``masks.py``.
"""

from __future__ import annotations

import numpy as np
from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.core import config as numba_config
from numba.extending import intrinsic

from .isa import register_file
from .jit import FLT_MIN

LANES = 16  # float32 lanes per vector (AVX-512; LLVM splits them in two on AVX2)


# Register blocks are sized by the build's register file (``isa.register_file``): WIDE when one register holds
# a 16-lane value (AVX-512: 32 zmm); otherwise a value takes 16 / lanes registers (AVX2: 2 of 16 ymm; NEON: 4 of
# 32 q, the same 128 floats in all), and conv2d.py / depthwise.py use their smaller blocks.
WIDE = register_file().f32_lanes >= LANES

_F32 = ir.FloatType()
_I64 = ir.IntType(64)
_VF = ir.VectorType(_F32, LANES)
_I32 = ir.IntType(32)
_VI = ir.VectorType(_I32, LANES)


def _literal_flag(t):
    if isinstance(t, (types.IntegerLiteral, types.BooleanLiteral)):
        return bool(t.literal_value)
    return None


def _literal_int(t):
    return t.literal_value if isinstance(t, types.IntegerLiteral) else None


def _splat(builder, x, vtype=_VF):
    """Broadcast scalar x (float, or int32 for an int32 vtype) to all lanes of vtype."""
    undef = ir.Constant(vtype, ir.Undefined)
    v = builder.insert_element(undef, x, ir.Constant(ir.IntType(32), 0))
    return builder.shuffle_vector(v, undef, ir.Constant(ir.VectorType(ir.IntType(32), vtype.count), [0] * vtype.count))


def _vec_ptr(builder, base, index):
    return builder.bitcast(builder.gep(base, [index]), _VF.as_pointer())


def _mac(builder, acc, x, w, fused: bool):
    """acc + x*w with one rounding (fused) or two (a multiply, then an add; never contracted)."""
    if fused:
        fn = cgutils.get_or_insert_function(builder.module, ir.FunctionType(_VF, [_VF] * 3), "llvm.fma.v16f32")
        return builder.call(fn, [x, w, acc])
    return builder.fadd(acc, builder.fmul(x, w))


def _is_f32_array(t, ndim):
    return isinstance(t, types.Array) and t.dtype == types.float32 and t.ndim == ndim and t.layout == "C"


def _counted_loop(builder, n, carried, body, name):
    """Emit ``for i in range(n): carried = body(i, carried)`` with the carried values as phis; return them."""
    zero = ir.Constant(_I64, 0)
    pre = builder.block
    loop = builder.append_basic_block(name)
    done = builder.append_basic_block(name + "_done")
    builder.cbranch(builder.icmp_signed(">", n, zero), loop, done)
    builder.position_at_end(loop)
    i = builder.phi(_I64)
    i.add_incoming(zero, pre)
    cur = [builder.phi(v.type) for v in carried]
    for c, v in zip(cur, carried):
        c.add_incoming(v, pre)
    new = body(i, cur)
    i_next = builder.add(i, ir.Constant(_I64, 1))
    body_end = builder.block
    i.add_incoming(i_next, body_end)
    for c, v in zip(cur, new):
        c.add_incoming(v, body_end)
    builder.cbranch(builder.icmp_signed("<", i_next, n), loop, done)
    builder.position_at_end(done)
    finals = [builder.phi(v.type) for v in carried]  # every phi first (LLVM wants them at the block's top)
    for f, v0, v1 in zip(finals, carried, new):
        f.add_incoming(v0, pre)
        f.add_incoming(v1, body_end)
    return finals


@intrinsic
def conv_taps(typingctx, x, bases, row_stride, n_rows, w, kk, c0, acc, ox0, fused, pix, vecs):
    """Add n_rows x kk taps of ``pix`` pixels x ``vecs`` vectors to acc in registers (module docstring).

    fused, pix, vecs: literal ints; bases int64 [pix] the pixels' patch starts in x.
    """
    flag, n_pix, n_vec = _literal_flag(fused), _literal_int(pix), _literal_int(vecs)
    if None in (flag, n_pix, n_vec) or not (_is_f32_array(x, 1) and _is_f32_array(w, 2) and _is_f32_array(acc, 2)):
        return None
    if not (isinstance(bases, types.Array) and bases.dtype == types.int64 and bases.ndim == 1):
        return None
    i64 = types.int64
    sig = types.none(x, bases, i64, i64, w, i64, i64, acc, i64, fused, pix, vecs)

    def codegen(context, builder, signature, args):
        x_a = context.make_array(signature.args[0])(context, builder, args[0])
        b_a = context.make_array(signature.args[1])(context, builder, args[1])
        w_a = context.make_array(signature.args[4])(context, builder, args[4])
        acc_a = context.make_array(signature.args[7])(context, builder, args[7])
        row_stride, n_rows, n_taps, ch0, px0 = args[2], args[3], args[5], args[6], args[8]
        w_stride = cgutils.unpack_tuple(builder, w_a.shape, 2)[1]
        acc_stride = cgutils.unpack_tuple(builder, acc_a.shape, 2)[1]
        const = lambda v: ir.Constant(_I64, v)  # noqa: E731
        base = [builder.load(builder.gep(b_a.data, [const(p)])) for p in range(n_pix)]
        acc_ptrs = [_vec_ptr(builder, acc_a.data, builder.add(builder.mul(builder.add(px0, const(p)), acc_stride),
                                                             builder.add(ch0, const(LANES * v))))
                    for p in range(n_pix) for v in range(n_vec)]
        init = [builder.load(ptr, align=4) for ptr in acc_ptrs]

        def row_body(r, accs):
            x_row = builder.mul(r, row_stride)
            w_row0 = builder.mul(r, n_taps)

            def tap(j, accs):
                w_off = builder.add(builder.mul(builder.add(w_row0, j), w_stride), ch0)
                w_vecs = [builder.load(_vec_ptr(builder, w_a.data, builder.add(w_off, const(LANES * v))), align=4)
                          for v in range(n_vec)]
                out = []
                for p in range(n_pix):
                    at = builder.add(builder.add(base[p], x_row), j)
                    xv = _splat(builder, builder.load(builder.gep(x_a.data, [at]), align=4))
                    out += [_mac(builder, accs[p * n_vec + v], xv, w_vecs[v], flag) for v in range(n_vec)]
                return out

            return _counted_loop(builder, n_taps, accs, tap, "conv_taps")

        finals = _counted_loop(builder, n_rows, init, row_body, "conv_rows")
        for ptr, final in zip(acc_ptrs, finals):
            builder.store(final, ptr, align=4)
        return context.get_dummy_value()

    return sig, codegen


@intrinsic
def dw_taps(typingctx, planes, pos, tap_off, w, bias, col0, out, li0, outs, vecs):
    """Depthwise taps in registers: for output channel c = col0 + m, s = f32 sum, in tap order, from bias[c]
    of planes[pos + tap_off[t] + 16k + l] * w[t, c]; stored into out.

    For m < ``outs`` output channels (of one input channel) x k < ``vecs`` vectors of 16 consecutive
    flat positions (literal ints); every step s = f32(s + f32(x*w)) (a multiply, then an add).
    planes float32 [*] (one input channel's phase planes, flat), tap_off int64 [T], w float32 [T, CM],
    bias float32 [CM]. out float32 [CM, tile]: out[c, li0 + 16k + l] = s; out int32 [words, tile]: the
    sign bit is ORed in, out[c // 32, li0 + 16k + l] |= [s <= -FLT_MIN] << (c % 32) (NaN: 0; the first
    stage packs its signs here, no float tile). Each tap loads ``vecs`` input vectors (each serves
    ``outs`` outputs) and broadcasts ``outs`` weights (each serves ``vecs`` vectors); the outs x vecs sums
    stay in registers.
    """
    n_out, n_vec = _literal_int(outs), _literal_int(vecs)
    if None in (n_out, n_vec) or not (_is_f32_array(planes, 1) and _is_f32_array(w, 2) and _is_f32_array(bias, 1)):
        return None
    signs = isinstance(out, types.Array) and out.dtype == types.int32 and out.ndim == 2 and out.layout == "C"
    if not (signs or _is_f32_array(out, 2)):
        return None
    if not (isinstance(tap_off, types.Array) and tap_off.dtype == types.int64 and tap_off.ndim == 1):
        return None
    i64 = types.int64
    sig = types.none(planes, i64, tap_off, w, bias, i64, out, i64, outs, vecs)

    def codegen(context, builder, signature, args):
        p_a, t_a, w_a, b_a, o_a = (context.make_array(signature.args[k])(context, builder, args[k])
                                   for k in (0, 2, 3, 4, 6))
        pos, col0, li0 = args[1], args[5], args[7]
        n_taps = cgutils.unpack_tuple(builder, t_a.shape, 1)[0]
        w_stride = cgutils.unpack_tuple(builder, w_a.shape, 2)[1]
        o_stride = cgutils.unpack_tuple(builder, o_a.shape, 2)[1]
        const = lambda v: ir.Constant(_I64, v)  # noqa: E731
        init = [_splat(builder, builder.load(builder.gep(b_a.data, [builder.add(col0, const(m))]), align=4))
                for m in range(n_out) for _ in range(n_vec)]

        def tap(t, accs):
            at = builder.add(pos, builder.load(builder.gep(t_a.data, [t])))
            xs = [builder.load(_vec_ptr(builder, p_a.data, builder.add(at, const(LANES * k))), align=4)
                  for k in range(n_vec)]
            w_row = builder.add(builder.mul(t, w_stride), col0)
            new = []
            for m in range(n_out):
                wv = _splat(builder, builder.load(builder.gep(w_a.data, [builder.add(w_row, const(m))]), align=4))
                new += [_mac(builder, accs[m * n_vec + k], xs[k], wv, False) for k in range(n_vec)]
            return new

        finals = _counted_loop(builder, n_taps, init, tap, "dw_taps")
        for m in range(n_out):
            c = builder.add(col0, const(m))
            row = builder.sdiv(c, const(32)) if signs else c
            for k in range(n_vec):
                at = builder.add(builder.mul(row, o_stride), builder.add(li0, const(LANES * k)))
                final = finals[m * n_vec + k]
                if not signs:
                    builder.store(final, _vec_ptr(builder, o_a.data, at), align=4)
                    continue
                ptr = builder.bitcast(builder.gep(o_a.data, [at]), _VI.as_pointer())
                neg = builder.fcmp_ordered("<=", final, ir.Constant(_VF, [float(-FLT_MIN)] * LANES))
                bit = builder.shl(builder.zext(neg, _VI), _splat(builder, builder.trunc(builder.srem(c, const(32)), _I32), _VI))
                builder.store(builder.or_(builder.load(ptr, align=4), bit), ptr, align=4)
        return context.get_dummy_value()

    return sig, codegen


if numba_config.DISABLE_JIT:  # pure-Python twins (coverage runs with NUMBA_DISABLE_JIT=1), same order

    def conv_taps(x, bases, row_stride, n_rows, w, kk, c0, acc, ox0, fused, pix, vecs):  # noqa: F811
        """Python twin of the ``conv_taps`` intrinsic (fused: the product in float64, exact for float32
        operands, then one rounding of the sum: an FMA's result)."""
        ch = slice(c0, c0 + vecs * LANES)
        for p in range(pix):
            a = acc[ox0 + p, ch].copy()
            for r in range(n_rows):
                for j in range(kk):
                    xv = x[bases[p] + r * row_stride + j]
                    wv = w[r * kk + j, ch]
                    if fused:
                        a = (a.astype(np.float64) + np.float64(xv) * wv.astype(np.float64)).astype(np.float32)
                    else:
                        a = a + np.float32(xv) * wv
            acc[ox0 + p, ch] = a

    def dw_taps(planes, pos, tap_off, w, bias, col0, out, li0, outs, vecs):  # noqa: F811
        """Python twin of the ``dw_taps`` intrinsic."""
        n = vecs * LANES
        for m in range(outs):
            c = col0 + m
            a = np.full(n, bias[c], np.float32)
            for t in range(tap_off.shape[0]):
                at = pos + tap_off[t]
                a = a + planes[at:at + n] * w[t, c]
            if out.dtype == np.int32:
                out[c // 32, li0:li0 + n] |= (a <= -FLT_MIN).astype(np.int32) << np.int32(c % 32)
            else:
                out[c, li0:li0 + n] = a


__all__ = ["LANES", "WIDE", "conv_taps", "dw_taps"]
