"""Register-only calibration loops for the roofline's ceilings (``engine/roofline.py``), sized for the build's
register file (``isa.register_file``: AVX2 16 x 256 bit, AVX-512 32 x 512, NEON 32 x 128).

Each loop runs independent chains of native-width vectors (one register each), as many as fit beside its
constants, so that no value spills to the stack and enough chains hide each instruction's latency on every
port (Zen 3: FMA latency 4 on 2 pipes needs 8 chains, a multiply then an add 12; AVX2 gets 14):

- ``peak_chains(reps, fused)``: ``float_chains()`` chains of v = v*a + b, reps steps; ``fused`` 1: one FMA per
  step, 0: a multiply then an add. MACs: reps * float_chains() * f32 lanes.
- ``peak_popcount(reps)``: ``int32_chains()`` chains of s += popcount32(s ^ k) per int32 lane (VPOPCNTD with
  AVX-512 VPOPCNTDQ; LLVM's nibble-table sequence plus a per-lane horizontal add elsewhere). Binary MACs:
  reps * int32_chains() * register bits.
- ``peak_popcount_bytes(blocks)``: ``byte_chains()`` chains of the byte method (Mula, Kurz and Lemire): per
  step s = s + popcount8(s ^ k) on every byte (AVX2: vpshufb nibble table; NEON: ``cnt``; AVX-512 BITALG:
  vpopcntb), the horizontal sum (psadbw / uaddlv) once per ``BYTE_STEPS`` steps (8 * 31 < 256: no byte
  overflows in a kernel that sums its counts this way). Binary MACs: blocks * BYTE_STEPS * byte_chains() *
  register bits.

- ``peak_popcount_hs(words, blocks)``: Harley-Seal (the same paper): per block, 16 native vectors of ``words``
  (uint8, ``HS_VECTORS`` vectors, L1-resident; the block's 16 rotate through them so no load is hoisted)
  XORed with a register key, summed by a carry-save adder tree into ones/twos/fours/eights, and the byte
  popcount only of the sixteens. Binary MACs: blocks * 16 * register bits.

The best of the popcount methods is the binary ceiling: a ceiling measured with a slow method would make
a slow kernel look close to its limit.
"""

from __future__ import annotations

import numpy as np
from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.core import config as numba_config
from numba.extending import intrinsic

from .isa import register_file
from .simd import _counted_loop

HS_VECTORS = 64  # native vectors in the Harley-Seal input (AVX2: 2 KB)
BYTE_STEPS = 31  # byte-count steps between two horizontal sums (8 x 31 = 248 < 256)

_F32 = ir.FloatType()
_I8 = ir.IntType(8)
_I32 = ir.IntType(32)
_I64 = ir.IntType(64)


def float_chains() -> int:
    """Float chains of ``peak_chains``: every register but the two constants a and b."""
    return register_file().count - 2


def int32_chains() -> int:
    """Chains of ``peak_popcount``: half the registers (the popcount sequence needs a table, masks, temporaries)."""
    return register_file().count // 2


def byte_chains() -> int:
    """Chains of ``peak_popcount_bytes``: half the registers (key, nibble mask, table and temporaries beside)."""
    return register_file().count // 2


def _native(elem, bits_per_elem):
    return ir.VectorType(elem, register_file().bits // bits_per_elem)


def _splat_const(vtype, value):
    return ir.Constant(vtype, [value] * vtype.count)


def _sum_vectors(builder, finals, add):
    total = finals[0]
    for final in finals[1:]:
        total = add(total, final)
    return total


@intrinsic
def peak_chains(typingctx, reps, fused):
    """Run ``float_chains()`` native-width chains v = v*a + b for reps steps in registers; return a lane (float32)."""
    if not isinstance(fused, (types.IntegerLiteral, types.BooleanLiteral)) or not isinstance(reps, types.Integer):
        return None
    flag = bool(fused.literal_value)
    sig = types.float32(types.int64, fused)

    def codegen(context, builder, signature, args):
        vf = _native(_F32, 32)
        a, b = _splat_const(vf, 0.999), _splat_const(vf, 0.001)
        fma = cgutils.get_or_insert_function(builder.module, ir.FunctionType(vf, [vf] * 3), f"llvm.fma.v{vf.count}f32")

        def step(i, cur):
            if flag:
                return [builder.call(fma, [c, a, b]) for c in cur]
            return [builder.fadd(builder.fmul(c, a), b) for c in cur]  # no fast-math flags: never contracted

        init = [_splat_const(vf, 1.0 + k / 64) for k in range(float_chains())]
        total = _sum_vectors(builder, _counted_loop(builder, args[0], init, step, "peak_chains"), builder.fadd)
        return builder.extract_element(total, ir.Constant(_I32, 0))

    return sig, codegen


@intrinsic
def peak_popcount(typingctx, reps):
    """Run ``int32_chains()`` chains s += popcount32(s ^ k) on native int32 vectors for reps steps; return an int64."""
    if not isinstance(reps, types.Integer):
        return None
    sig = types.int64(types.int64)

    def codegen(context, builder, signature, args):
        vi = _native(_I32, 32)
        ctpop = cgutils.get_or_insert_function(builder.module, ir.FunctionType(vi, [vi]), f"llvm.ctpop.v{vi.count}i32")
        key = ir.Constant(vi, [0x5A5A5A5A ^ (k * 2654435761 & 0xFFFFFFF) for k in range(vi.count)])
        init = [ir.Constant(vi, [(k * 40503 + q * 97) & 0x7FFFFFFF for q in range(vi.count)])
                for k in range(int32_chains())]

        def step(i, cur):  # the XOR, popcount and add of a bconv, nothing to hoist
            return [builder.add(c, builder.call(ctpop, [builder.xor(c, key)])) for c in cur]

        total = _sum_vectors(builder, _counted_loop(builder, args[0], init, step, "peak_popcount"), builder.add)
        return builder.sext(builder.extract_element(total, ir.Constant(_I32, 0)), _I64)

    return sig, codegen


@intrinsic
def peak_popcount_bytes(typingctx, blocks):
    """Run ``byte_chains()`` chains of BYTE_STEPS byte-count steps plus one horizontal sum, ``blocks`` times;
    return the int64 sum of the horizontal sums."""
    if not isinstance(blocks, types.Integer):
        return None
    sig = types.int64(types.int64)

    def codegen(context, builder, signature, args):
        vb = _native(_I8, 8)
        n = vb.count
        vw = ir.VectorType(_I32, n)
        ctpop = cgutils.get_or_insert_function(builder.module, ir.FunctionType(vb, [vb]), f"llvm.ctpop.v{n}i8")
        reduce = cgutils.get_or_insert_function(builder.module, ir.FunctionType(_I32, [vw]),
                                                f"llvm.vector.reduce.add.v{n}i32")
        key = ir.Constant(vb, [(0x5A ^ (k * 37)) & 0xFF for k in range(n)])
        steps = ir.Constant(_I64, BYTE_STEPS)

        def block(i, cur):
            *chains, total = cur

            def step(j, cs):  # s += popcount8(s ^ k): a bconv's XOR, byte popcount and byte add
                return [builder.add(c, builder.call(ctpop, [builder.xor(c, key)])) for c in cs]

            chains = _counted_loop(builder, steps, chains, step, "peak_bytes")
            for c in chains:  # the horizontal sum of a chain's byte counts (psadbw on x86)
                total = builder.add(total, builder.zext(builder.call(reduce, [builder.zext(c, vw)]), _I64))
            return [*chains, total]

        init = [ir.Constant(vb, [(k * 29 + q * 7) & 0xFF for q in range(n)]) for k in range(byte_chains())]
        return _counted_loop(builder, args[0], [*init, ir.Constant(_I64, 0)], block, "peak_blocks")[-1]

    return sig, codegen


def _csa(builder, a, b, c):
    """Carry-save add of three bit vectors: (high, low) with a + b + c = 2 high + low per bit."""
    u = builder.xor(a, b)
    return builder.or_(builder.and_(a, b), builder.and_(u, c)), builder.xor(u, c)


def _hs_block(builder, d, state):
    """Mula et al.'s 16-input Harley-Seal step: fold d[0..15] into (ones, twos, fours, eights); return the
    new state and the sixteens."""
    ones, twos, fours, eights = state
    halves = []
    for q in range(2):
        fours_pair = []
        for h in range(2):
            at = 8 * q + 4 * h
            twos_a, ones = _csa(builder, ones, d[at], d[at + 1])
            twos_b, ones = _csa(builder, ones, d[at + 2], d[at + 3])
            fours_x, twos = _csa(builder, twos, twos_a, twos_b)
            fours_pair.append(fours_x)
        eights_x, fours = _csa(builder, fours, *fours_pair)
        halves.append(eights_x)
    sixteens, eights = _csa(builder, eights, *halves)
    return [ones, twos, fours, eights], sixteens


@intrinsic
def peak_popcount_hs(typingctx, words, blocks):
    """Run ``blocks`` Harley-Seal steps over 16 vectors of ``words`` (uint8 [HS_VECTORS * register bytes]) XOR
    a key; return the int64 popcount sum of the sixteens."""
    if not (isinstance(words, types.Array) and words.dtype == types.uint8 and words.ndim == 1
            and words.layout == "C" and isinstance(blocks, types.Integer)):
        return None
    sig = types.int64(words, types.int64)

    def codegen(context, builder, signature, args):
        vb = _native(_I8, 8)
        n = vb.count
        vw = ir.VectorType(_I32, n)
        ctpop = cgutils.get_or_insert_function(builder.module, ir.FunctionType(vb, [vb]), f"llvm.ctpop.v{n}i8")
        reduce = cgutils.get_or_insert_function(builder.module, ir.FunctionType(_I32, [vw]),
                                                f"llvm.vector.reduce.add.v{n}i32")
        data = context.make_array(signature.args[0])(context, builder, args[0]).data
        key = ir.Constant(vb, [(0x5A ^ (k * 37)) & 0xFF for k in range(n)])
        rounds = ir.Constant(_I64, HS_VECTORS // 16 - 1)

        def block(i, cur):
            *state, total = cur
            first = builder.mul(builder.and_(i, rounds), ir.Constant(_I64, 16 * n))  # which 16 of the vectors
            d = [builder.xor(key, builder.load(builder.bitcast(
                builder.gep(data, [builder.add(first, ir.Constant(_I64, k * n))]), vb.as_pointer()), align=n))
                for k in range(16)]
            state, sixteens = _hs_block(builder, d, state)
            pc = builder.call(reduce, [builder.zext(builder.call(ctpop, [sixteens]), vw)])
            return [*state, builder.add(total, builder.zext(pc, _I64))]

        zero = ir.Constant(vb, [0] * n)
        return _counted_loop(builder, args[1], [zero] * 4 + [ir.Constant(_I64, 0)], block, "peak_hs")[-1]

    return sig, codegen


if numba_config.DISABLE_JIT:  # pure-Python twins (coverage runs with NUMBA_DISABLE_JIT=1): not ceilings

    def peak_chains(reps, fused):  # noqa: F811
        """Python twin of ``peak_chains`` (one chain: only for coverage, not a ceiling)."""
        v = np.float32(1.0)
        for _ in range(reps):
            v = v * np.float32(0.999) + np.float32(0.001)
        return np.float32(v)

    def peak_popcount(reps):  # noqa: F811
        """Python twin of ``peak_popcount`` (only for coverage, not a ceiling)."""
        return sum(bin((i ^ 0x5A5A5A5A) & 0xFFFFFFFF).count("1") for i in range(reps))

    def peak_popcount_bytes(blocks):  # noqa: F811
        """Python twin of ``peak_popcount_bytes`` (only for coverage, not a ceiling)."""
        return sum(bin((i ^ 0x5A) & 0xFF).count("1") for i in range(blocks * BYTE_STEPS))

    def peak_popcount_hs(words, blocks):  # noqa: F811
        """Python twin of ``peak_popcount_hs`` (only for coverage, not a ceiling)."""
        return int(np.unpackbits(words[: 16 * blocks]).sum())


__all__ = ["BYTE_STEPS", "HS_VECTORS", "byte_chains", "float_chains", "int32_chains", "peak_chains", "peak_popcount",
           "peak_popcount_bytes", "peak_popcount_hs"]
