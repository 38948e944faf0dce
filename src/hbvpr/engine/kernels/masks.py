"""Compare masks in explicit vector IR (numba intrinsics): 16 or 32 lanes compared into one int32 mask.

A comparison of 16 lanes returned as a 16-bit mask (one AVX-512 ``vpcmpd`` into a mask register and a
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

from .simd import _F32, _I32, _I64, _VI, _literal_int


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


if numba_config.DISABLE_JIT:  # pure-Python twins (coverage runs with NUMBA_DISABLE_JIT=1)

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


__all__ = ["ge_mask16", "popc_ge_mask16", "popc_ge_words", "sign_mask32"]
