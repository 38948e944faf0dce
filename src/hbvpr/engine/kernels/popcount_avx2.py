"""AVX2 XOR-popcount register blocks (LLVM IR): nibble-table lookups (vpshufb) into byte accumulators.

AVX2 has no vector popcount: ``llvm.ctpop`` on 32-bit lanes lowers to a nibble split, two table lookups
and a byte-to-lane sum (about 12 instructions per 256 bits). Here the nibble split is done once,
outside the loops (``split_nibbles``: a word w becomes the two words w & 0x0F0F0F0F and
(w >> 4) & 0x0F0F0F0F, for the filter at build time and for the input patch when it is gathered), so
each 256 bits of one output cost two XORs, two ``vpshufb`` table lookups and two byte adds; the byte sums
of a 32-bit lane are folded into the lane (``_widen``) once per ``CHUNK`` nibble words (Mula, Kurz and
Lemire, "Faster Population Counts Using AVX2 Instructions": byte accumulators summed every few steps).

- ``nibble_popc(patch, prow0, filt, c0, acc, arow0, pix, vecs)``: for p < ``pix`` pixels and v < ``vecs``
  vectors of 8 channels (literal ints), acc[arow0 + p, c0 + 8v + l] = sum over nibble words j of
  popcount(patch[prow0 + p, j] ^ filt[j, c0 + 8v + l]), l < 8. patch int32 [rows, J], filt int32 [J, O],
  acc int32 [rows, O], all C-contiguous, every value a nibble word (each byte < 16: the table lookup
  needs it). The pix x vecs byte sums stay in registers; each nibble word loads ``vecs`` filter vectors
  (each serves ``pix`` pixels) and broadcasts ``pix`` input words (each serves ``vecs`` vectors).

Integer sums: any order is exact. x86 only (``llvm.x86.avx2.pshuf.b``): the variant that uses it is
registered for AVX2 and AVX-512 builds only (``variants.py``). The caller keeps every index in range
(no bounds checks run here).
"""

from __future__ import annotations

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.core import cgutils
from numba.core import config as numba_config
from numba.extending import intrinsic

from .jit import JIT
from .popcount_table import CHUNK, TABLES  # CHUNK: also the nibble words per byte-accumulator run
from .simd import _counted_loop

LO_MASK = 0x0F0F0F0F
_NIBBLE_POPC = [bin(i).count("1") for i in range(16)] * 2

_I8, _I32, _I64 = ir.IntType(8), ir.IntType(32), ir.IntType(64)
_VB = ir.VectorType(_I8, 32)
_VW = ir.VectorType(_I32, 8)


def split_nibbles(words: np.ndarray) -> np.ndarray:
    """Return int32 [..., 2K] nibble words of int32 words [..., K]: (w & 0x0F0F0F0F, (w >> 4) & 0x0F0F0F0F) pairs.

    popcount(a ^ b) = popcount(lo(a) ^ lo(b)) + popcount(hi(a) ^ hi(b)) for every pair of words.
    """
    u = np.ascontiguousarray(words).view(np.uint32)
    out = np.empty((*u.shape[:-1], 2 * u.shape[-1]), np.uint32)
    out[..., 0::2] = u & LO_MASK
    out[..., 1::2] = (u >> 4) & LO_MASK
    return out.view(np.int32)


def split_filter(filt: np.ndarray) -> np.ndarray:
    """Return the nibble-word filter int32 [2T, O] of a tap-major filter int32 [T, O] (rows 2t, 2t+1 of tap t)."""
    return np.ascontiguousarray(split_nibbles(np.ascontiguousarray(filt.T)).T)


def _is_i32_2d(t) -> bool:
    return isinstance(t, types.Array) and t.dtype == types.int32 and t.ndim == 2 and t.layout == "C"


def _literal_int(t):
    return t.literal_value if isinstance(t, types.IntegerLiteral) else None


def _widen(builder, bytes_vec):
    """Sum the four bytes of each 32-bit lane of a <32 x i8> into <8 x i32> (each byte < 256)."""
    w = builder.bitcast(bytes_vec, _VW)
    m8 = ir.Constant(_VW, [0x00FF00FF] * 8)
    s = builder.add(builder.and_(w, m8), builder.and_(builder.lshr(w, ir.Constant(_VW, [8] * 8)), m8))
    return builder.add(builder.and_(s, ir.Constant(_VW, [0xFFFF] * 8)), builder.lshr(s, ir.Constant(_VW, [16] * 8)))


@intrinsic
def nibble_popc(typingctx, patch, prow0, filt, c0, acc, arow0, pix, vecs):
    """Set acc[arow0 + p, c0 + 8v + l] to the XOR-popcount sum over nibble words (module docstring)."""
    n_pix, n_vec = _literal_int(pix), _literal_int(vecs)
    if None in (n_pix, n_vec) or not (_is_i32_2d(patch) and _is_i32_2d(filt) and _is_i32_2d(acc)):
        return None
    i64 = types.int64
    sig = types.none(patch, i64, filt, i64, acc, i64, pix, vecs)

    def codegen(context, builder, signature, args):
        p_a = context.make_array(signature.args[0])(context, builder, args[0])
        f_a = context.make_array(signature.args[2])(context, builder, args[2])
        a_a = context.make_array(signature.args[4])(context, builder, args[4])
        prow0, ch0, arow0 = args[1], args[3], args[5]
        const = lambda v: ir.Constant(_I64, v)  # noqa: E731
        n_words, f_stride = cgutils.unpack_tuple(builder, f_a.shape, 2)
        p_stride = cgutils.unpack_tuple(builder, p_a.shape, 2)[1]
        a_stride = cgutils.unpack_tuple(builder, a_a.shape, 2)[1]
        pshufb = cgutils.get_or_insert_function(builder.module, ir.FunctionType(_VB, [_VB, _VB]),
                                                "llvm.x86.avx2.pshuf.b")
        table = ir.Constant(_VB, _NIBBLE_POPC)
        rows = [builder.mul(builder.add(prow0, const(p)), p_stride) for p in range(n_pix)]
        acc_ptrs = [builder.bitcast(builder.gep(a_a.data, [builder.add(builder.mul(builder.add(arow0, const(p)), a_stride),
                                                                       builder.add(ch0, const(8 * v)))]),
                                    _VW.as_pointer()) for p in range(n_pix) for v in range(n_vec)]
        for ptr in acc_ptrs:
            builder.store(ir.Constant(_VW, [0] * 8), ptr, align=4)
        n_chunks = builder.sdiv(builder.add(n_words, const(CHUNK - 1)), const(CHUNK))
        zero_b = ir.Constant(_VB, [0] * 32)

        def chunk(ci, _):
            j0 = builder.mul(ci, const(CHUNK))
            left = builder.sub(n_words, j0)
            n = builder.select(builder.icmp_signed("<", left, const(CHUNK)), left, const(CHUNK))

            def word(jj, accs):
                j = builder.add(j0, jj)
                f_row = builder.add(builder.mul(j, f_stride), ch0)
                fv = [builder.bitcast(builder.load(builder.bitcast(builder.gep(f_a.data, [builder.add(f_row, const(8 * v))]),
                                                                   _VW.as_pointer()), align=4), _VB)
                      for v in range(n_vec)]
                out = []
                for p in range(n_pix):
                    x = builder.load(builder.gep(p_a.data, [builder.add(rows[p], j)]))
                    xv = builder.insert_element(ir.Constant(_VW, ir.Undefined), x, ir.Constant(_I32, 0))
                    xv = builder.bitcast(builder.shuffle_vector(xv, ir.Constant(_VW, ir.Undefined),
                                                                ir.Constant(_VW, [0] * 8)), _VB)
                    for v in range(n_vec):
                        looked = builder.call(pshufb, [table, builder.xor(xv, fv[v])])
                        out.append(builder.add(accs[p * n_vec + v], looked))
                return out

            sums = _counted_loop(builder, n, [zero_b] * (n_pix * n_vec), word, "nibble_words")
            for ptr, s in zip(acc_ptrs, sums):
                builder.store(builder.add(builder.load(ptr, align=4), _widen(builder, s)), ptr, align=4)
            return []

        _counted_loop(builder, n_chunks, [], chunk, "nibble_chunks")
        return context.get_dummy_value()

    return sig, codegen



PEAK_CHAINS = 8  # byte accumulators of ``peak_table_popc`` (and of the avx2-table register block)
PEAK_MACS_PER_REP = PEAK_CHAINS * 32 * 4  # 8 lookups of 32 nibbles (4 binary MACs each) per step


def _peak_init(k: int) -> list:
    return [(17 * k + 5 * i) & 0x7F for i in range(32)]


@intrinsic
def peak_table_popc(typingctx, reps):
    """Run ``PEAK_CHAINS`` byte accumulators a_k += vpshufb(T_(k%4), a_(k+1)%8) for reps steps in registers.

    The avx2-table kernels' instruction mix (one lookup and one byte add per 32 nibbles, nothing to
    hoist: each lookup indexes by another accumulator), for the binary ceiling of an AVX2 build:
    ``PEAK_MACS_PER_REP`` binary MACs per step. Returns the first lane of the accumulators' sum (int64).
    T_j = ``TABLES`` row 4j + 1.
    """
    if not isinstance(reps, types.Integer):
        return None
    sig = types.int64(types.int64)

    def codegen(context, builder, signature, args):
        pshufb = cgutils.get_or_insert_function(builder.module, ir.FunctionType(_VB, [_VB, _VB]),
                                                "llvm.x86.avx2.pshuf.b")
        tabs = [ir.Constant(_VB, [int(v) for v in TABLES[4 * j + 1]]) for j in range(4)]
        init = [ir.Constant(_VB, _peak_init(k)) for k in range(PEAK_CHAINS)]

        def step(i, cur):
            n = len(cur)
            return [builder.add(cur[k], builder.call(pshufb, [tabs[k % 4], cur[(k + 1) % n]])) for k in range(n)]

        finals = _counted_loop(builder, args[0], init, step, "peak_table_popc")
        total = finals[0]
        for f in finals[1:]:
            total = builder.add(total, f)
        return builder.zext(builder.extract_element(total, ir.Constant(_I32, 0)), _I64)

    return sig, codegen


@njit(**JIT)
def run_peak_table_popc(reps):
    """Call ``peak_table_popc(reps)`` (intrinsics run only inside compiled code)."""
    return peak_table_popc(reps)


def peak_table_popc_reference(reps: int) -> int:
    """``peak_table_popc`` in numpy (vpshufb: byte i -> 0 if idx bit 7, else T[16*(i >= 16) + idx & 15])."""
    acc = [np.array(_peak_init(k), np.uint8) for k in range(PEAK_CHAINS)]
    lane = np.arange(32) >= 16
    for _ in range(reps):
        looked = []
        for k in range(PEAK_CHAINS):
            idx = acc[(k + 1) % PEAK_CHAINS]
            t = TABLES[4 * (k % 4) + 1][16 * lane + (idx & 15)]
            looked.append(np.where(idx & 0x80, 0, t).astype(np.uint8))
        acc = [(a + b).astype(np.uint8) for a, b in zip(acc, looked)]
    return int(sum(a.astype(np.int64) for a in acc)[0] & 0xFF)

if numba_config.DISABLE_JIT:  # pure-Python twin (coverage runs with NUMBA_DISABLE_JIT=1)

    def nibble_popc(patch, prow0, filt, c0, acc, arow0, pix, vecs):  # noqa: F811
        """Python twin of the ``nibble_popc`` intrinsic."""
        ch = slice(c0, c0 + 8 * vecs)
        for p in range(pix):
            x = patch[prow0 + p].view(np.uint32)[:, None] ^ filt[:, ch].view(np.uint32)
            acc[arow0 + p, ch] = [sum(bin(int(v)).count("1") for v in col) for col in x.T]

    def peak_table_popc(reps):  # noqa: F811
        """Python twin of ``peak_table_popc`` (only for coverage, not a ceiling)."""
        return peak_table_popc_reference(reps)

__all__ = ["CHUNK", "LO_MASK", "PEAK_CHAINS", "PEAK_MACS_PER_REP", "nibble_popc", "peak_table_popc",
           "peak_table_popc_reference", "run_peak_table_popc", "split_filter", "split_nibbles"]
