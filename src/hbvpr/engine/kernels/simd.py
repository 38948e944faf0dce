"""Explicit 16-lane int32 vector helpers (LLVM IR) for what the loop vectorizer does not find by itself.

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

_I32 = ir.IntType(32)
_V16 = ir.VectorType(_I32, 16)


def _is_i32_vector_source(a) -> bool:
    return isinstance(a, types.Array) and a.layout == "C" and a.dtype == types.int32


def _load16(context, builder, aty, a, o):
    """Load the flat elements o .. o+15 of a (int32 C array) as a <16 x i32> vector."""
    arr = context.make_array(aty)(context, builder, a)
    ptr = builder.gep(arr.data, [o])
    return builder.load(builder.bitcast(ptr, _V16.as_pointer()), align=4)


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
        bv = builder.insert_element(ir.Constant(_V16, ir.Undefined), b32, ir.Constant(_I32, 0))
        bv = builder.shuffle_vector(bv, ir.Constant(_V16, ir.Undefined), ir.Constant(_V16, [0] * 16))
        ctpop = cgutils.get_or_insert_function(builder.module, ir.FunctionType(_V16, [_V16]), "llvm.ctpop.v16i32")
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


if numba_config.DISABLE_JIT:  # pure-Python fallbacks (coverage runs with NUMBA_DISABLE_JIT=1)

    def popc_ge_mask16(f, fo, r, ro, b):  # noqa: F811
        """Return the 16-bit mask of popcount32(b ^ f.flat[fo+i]) >= r.flat[ro+i]."""
        x = (f.ravel()[fo:fo + 16].astype(np.int64) ^ int(b)) & 0xFFFFFFFF
        pc = np.array([bin(int(v)).count("1") for v in x])
        return np.int32(sum(1 << i for i in range(16) if pc[i] >= r.ravel()[ro + i]))

    def ge_mask16(a, ao, r, ro):  # noqa: F811
        """Return the 16-bit mask of a.flat[ao+i] >= r.flat[ro+i]."""
        return np.int32(sum(1 << i for i in range(16) if a.ravel()[ao + i] >= r.ravel()[ro + i]))
