"""Explicit 16-lane vector code for numba (LLVM IR) for what the loop vectorizer does not find by itself:
the float conv's and the depthwise's register blocks and int32 compare masks (the calibration loops of
the ceilings are in ``peaks.py``).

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

Compare masks: A comparison of 16 lanes returned as a 16-bit mask (one AVX-512 ``vpcmpd`` into a mask register and a
``kmovw``) packs 16 sign bits at once; written as a scalar loop of shifts and ORs LLVM unrolls it into
scalar code. Arrays are int32 C arrays of any rank, read at a flat element offset (no view, so no reference-count
traffic in a pixel loop); the callers guarantee ``offset + 16 <= size`` (no bounds checks run inside).
"""

from __future__ import annotations

import numpy as np
from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.core import config as numba_config
from numba.extending import intrinsic

from .isa import register_file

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


def _splat(builder, x):
    """Broadcast float x to all lanes."""
    undef = ir.Constant(_VF, ir.Undefined)
    v = builder.insert_element(undef, x, ir.Constant(ir.IntType(32), 0))
    return builder.shuffle_vector(v, undef, ir.Constant(ir.VectorType(ir.IntType(32), LANES), [0] * LANES))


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
def dw_taps(typingctx, planes, pos, tap_off, w, col0, acc, row0, li0, outs, vecs):
    """Depthwise taps in registers: acc[row0 + m, li0 + 16k + l] = f32 sum, in tap order, of
    planes[pos + tap_off[t] + 16k + l] * w[t, col0 + m], starting from acc's current value.

    For m < ``outs`` output channels (of one input channel) x k < ``vecs`` vectors of 16 consecutive
    flat positions (literal ints); every step acc = f32(acc + f32(x*w)) (a multiply, then an add).
    planes float32 [*] (one input channel's phase planes, flat), tap_off int64 [T], w float32 [T, CM],
    acc float32 [CM, tile]. Each tap loads ``vecs`` input vectors (each serves ``outs`` outputs) and
    broadcasts ``outs`` weights (each serves ``vecs`` vectors); the outs x vecs sums stay in registers.
    """
    n_out, n_vec = _literal_int(outs), _literal_int(vecs)
    if None in (n_out, n_vec) or not (_is_f32_array(planes, 1) and _is_f32_array(w, 2) and _is_f32_array(acc, 2)):
        return None
    if not (isinstance(tap_off, types.Array) and tap_off.dtype == types.int64 and tap_off.ndim == 1):
        return None
    i64 = types.int64
    sig = types.none(planes, i64, tap_off, w, i64, acc, i64, i64, outs, vecs)

    def codegen(context, builder, signature, args):
        p_a = context.make_array(signature.args[0])(context, builder, args[0])
        t_a = context.make_array(signature.args[2])(context, builder, args[2])
        w_a = context.make_array(signature.args[3])(context, builder, args[3])
        acc_a = context.make_array(signature.args[5])(context, builder, args[5])
        pos, col0, row0, li0 = args[1], args[4], args[6], args[7]
        n_taps = cgutils.unpack_tuple(builder, t_a.shape, 1)[0]
        w_stride = cgutils.unpack_tuple(builder, w_a.shape, 2)[1]
        acc_stride = cgutils.unpack_tuple(builder, acc_a.shape, 2)[1]
        const = lambda v: ir.Constant(_I64, v)  # noqa: E731
        acc_ptrs = [_vec_ptr(builder, acc_a.data, builder.add(builder.mul(builder.add(row0, const(m)), acc_stride),
                                                             builder.add(li0, const(LANES * k))))
                    for m in range(n_out) for k in range(n_vec)]
        init = [builder.load(ptr, align=4) for ptr in acc_ptrs]

        def tap(t, accs):
            at = builder.add(pos, builder.load(builder.gep(t_a.data, [t])))
            xs = [builder.load(_vec_ptr(builder, p_a.data, builder.add(at, const(LANES * k))), align=4)
                  for k in range(n_vec)]
            w_row = builder.add(builder.mul(t, w_stride), col0)
            out = []
            for m in range(n_out):
                wv = _splat(builder, builder.load(builder.gep(w_a.data, [builder.add(w_row, const(m))]), align=4))
                out += [_mac(builder, accs[m * n_vec + k], xs[k], wv, False) for k in range(n_vec)]
            return out

        finals = _counted_loop(builder, n_taps, init, tap, "dw_taps")
        for ptr, final in zip(acc_ptrs, finals):
            builder.store(final, ptr, align=4)
        return context.get_dummy_value()

    return sig, codegen


def _is_i32_vector_source(a) -> bool:
    return isinstance(a, types.Array) and a.layout == "C" and a.dtype == types.int32


def _load16(context, builder, aty, a, o):
    """Load the flat elements o .. o+15 of a (int32 C array) as a <16 x i32> vector."""
    arr = context.make_array(aty)(context, builder, a)
    ptr = builder.gep(arr.data, [o])
    return builder.load(builder.bitcast(ptr, _VI.as_pointer()), align=4)


def _to_i32(builder, v, ty):
    if ty.bitwidth > 32:
        return builder.trunc(v, _I32)
    if ty.bitwidth < 32:
        return builder.sext(v, _I32) if ty.signed else builder.zext(v, _I32)
    return v


def _offset(builder, v):
    return builder.sext(v, ir.IntType(64)) if v.type.width < 64 else v


@intrinsic
def popc_ge_mask16(typingctx, f, fo, r, ro, b):
    """Return the 16-bit mask (int32) of lanes i < 16 with popcount32(b ^ f.flat[fo+i]) >= r.flat[ro+i] (signed).

    f, r int32 C arrays, fo/ro integer flat offsets, b an integer (its low 32 bits are used).
    """
    if not (_is_i32_vector_source(f) and _is_i32_vector_source(r) and isinstance(fo, types.Integer)
            and isinstance(ro, types.Integer) and isinstance(b, types.Integer)):
        return None
    sig = types.int32(f, fo, r, ro, b)

    def codegen(context, builder, signature, args):
        fa, fo_, ra, ro_, bb = args
        fv = _load16(context, builder, signature.args[0], fa, _offset(builder, fo_))
        rv = _load16(context, builder, signature.args[2], ra, _offset(builder, ro_))
        b32 = _to_i32(builder, bb, signature.args[4])
        bv = builder.insert_element(ir.Constant(_VI, ir.Undefined), b32, ir.Constant(_I32, 0))
        bv = builder.shuffle_vector(bv, ir.Constant(_VI, ir.Undefined), ir.Constant(_VI, [0] * 16))
        ctpop = cgutils.get_or_insert_function(builder.module, ir.FunctionType(_VI, [_VI]), "llvm.ctpop.v16i32")
        pc = builder.call(ctpop, [builder.xor(fv, bv)])
        mask = builder.bitcast(builder.icmp_signed(">=", pc, rv), ir.IntType(16))
        return builder.zext(mask, _I32)

    return sig, codegen


@intrinsic
def ge_mask16(typingctx, a, ao, r, ro):
    """Return the 16-bit mask (int32) of lanes i < 16 with a.flat[ao+i] >= r.flat[ro+i] (int32 C arrays, signed)."""
    if not (_is_i32_vector_source(a) and _is_i32_vector_source(r) and isinstance(ao, types.Integer)
            and isinstance(ro, types.Integer)):
        return None
    sig = types.int32(a, ao, r, ro)

    def codegen(context, builder, signature, args):
        aa, ao_, ra, ro_ = args
        av = _load16(context, builder, signature.args[0], aa, _offset(builder, ao_))
        rv = _load16(context, builder, signature.args[2], ra, _offset(builder, ro_))
        mask = builder.bitcast(builder.icmp_signed(">=", av, rv), ir.IntType(16))
        return builder.zext(mask, _I32)

    return sig, codegen


@intrinsic
def sign_mask32(typingctx, a, ao):
    """Return the 32 sign bits (int32) of a.flat[ao+i], i < 32: bit i = [a.flat[ao+i] <= -FLT_MIN] (NaN: 0).

    a float32 C array of any rank, ao an integer flat offset (the caller keeps ao + 32 <= a.size). One
    vector compare and mask move per 8 lanes (a scalar loop of shifts and ORs is ~50 cycles per word).
    """
    if not (isinstance(a, types.Array) and a.layout == "C" and a.dtype == types.float32 and isinstance(ao, types.Integer)):
        return None
    sig = types.int32(a, ao)
    v32 = ir.VectorType(_F32, 32)

    def codegen(context, builder, signature, args):
        arr = context.make_array(signature.args[0])(context, builder, args[0])
        ptr = builder.gep(arr.data, [_offset(builder, args[1])])
        v = builder.load(builder.bitcast(ptr, v32.as_pointer()), align=4)
        lim = ir.Constant(v32, [float(-np.finfo(np.float32).tiny)] * 32)
        return builder.bitcast(builder.fcmp_ordered("<=", v, lim), _I32)

    return sig, codegen


@intrinsic
def popc_ge_words(typingctx, f, r, ro, b, out, do, words):
    """out.flat[do + w] = the 32 bits [popcount32(b ^ f.flat[32w + i]) >= r.flat[ro + 32w + i]], w < words (literal).

    ``popc_ge_mask16`` for a whole pixel of 32*words channels in one straight block (no loop, no index
    checks): f, r, out int32 C arrays, ro/do integer flat offsets, b an integer (its low 32 bits).
    """
    n_words = _literal_int(words)
    if not (n_words and all(_is_i32_vector_source(a) for a in (f, r, out))
            and all(isinstance(v, types.Integer) for v in (ro, b, do))):
        return None
    sig = types.void(f, r, ro, b, out, do, words)

    def codegen(context, builder, signature, args):
        fa, ra, ro_, bb, oa, do_ = args[:6]
        b32 = _to_i32(builder, bb, signature.args[3])
        bv = builder.insert_element(ir.Constant(_VI, ir.Undefined), b32, ir.Constant(_I32, 0))
        bv = builder.shuffle_vector(bv, ir.Constant(_VI, ir.Undefined), ir.Constant(_VI, [0] * 16))
        ctpop = cgutils.get_or_insert_function(builder.module, ir.FunctionType(_VI, [_VI]), "llvm.ctpop.v16i32")
        r0, d0 = _offset(builder, ro_), _offset(builder, do_)
        oarr = context.make_array(signature.args[4])(context, builder, oa)
        for w in range(n_words):
            halves = []
            for h in (0, 16):
                o = ir.Constant(_I64, 32 * w + h)
                fv = _load16(context, builder, signature.args[0], fa, o)
                rv = _load16(context, builder, signature.args[1], ra, builder.add(r0, o))
                halves.append(builder.icmp_signed(">=", builder.call(ctpop, [builder.xor(fv, bv)]), rv))
            both = builder.shuffle_vector(halves[0], halves[1], ir.Constant(ir.VectorType(_I32, 32), list(range(32))))
            ptr = builder.gep(oarr.data, [builder.add(d0, ir.Constant(_I64, w))])
            builder.store(builder.bitcast(both, _I32), ptr)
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

    def dw_taps(planes, pos, tap_off, w, col0, acc, row0, li0, outs, vecs):  # noqa: F811
        """Python twin of the ``dw_taps`` intrinsic."""
        n = vecs * LANES
        for m in range(outs):
            a = acc[row0 + m, li0:li0 + n].copy()
            for t in range(tap_off.shape[0]):
                at = pos + tap_off[t]
                a = a + planes[at:at + n] * w[t, col0 + m]
            acc[row0 + m, li0:li0 + n] = a

    def popc_ge_mask16(f, fo, r, ro, b):  # noqa: F811
        """Return the 16-bit mask of popcount32(b ^ f.flat[fo+i]) >= r.flat[ro+i]."""
        x = (f.ravel()[fo:fo + 16].astype(np.int64) ^ int(b)) & 0xFFFFFFFF
        pc = np.array([bin(int(v)).count("1") for v in x])
        return np.int32(sum(1 << i for i in range(16) if pc[i] >= r.ravel()[ro + i]))

    def popc_ge_words(f, r, ro, b, out, do, words):  # noqa: F811
        """out.flat[do + w] = packed [popcount32(b ^ f.flat[32w+i]) >= r.flat[ro+32w+i]]."""
        for w in range(words):
            m = int(popc_ge_mask16(f, 32 * w, r, ro + 32 * w, b)) | (int(popc_ge_mask16(f, 32 * w + 16, r, ro + 32 * w + 16, b)) << 16)
            out.reshape(-1)[do + w] = np.uint32(m).view(np.int32)

    def sign_mask32(a, ao):  # noqa: F811
        """Return the int32 mask of a.flat[ao+i] <= -FLT_MIN, i < 32."""
        v = a.ravel()[ao:ao + 32]
        return np.uint32(sum(1 << i for i in range(32) if v[i] <= -np.finfo(np.float32).tiny)).view(np.int32)

    def ge_mask16(a, ao, r, ro):  # noqa: F811
        """Return the 16-bit mask of a.flat[ao+i] >= r.flat[ro+i]."""
        return np.int32(sum(1 << i for i in range(16) if a.ravel()[ao + i] >= r.ravel()[ro + i]))


__all__ = ["LANES", "WIDE", "conv_taps", "dw_taps", "ge_mask16", "popc_ge_mask16", "popc_ge_words", "sign_mask32"]
