"""AVX2 register blocks for batched Hamming top-k: a tile of queries against one code, nibble-table popcount.

AVX2 has no vector popcount; ``llvm.ctpop`` on 64-bit lanes lowers to a nibble split, two ``vpshufb``
lookups, a byte add and a ``vpsadbw`` per 256 bits of *each* (query, code) pair. Here the split is
shared: the queries are split once per call (:func:`split_queries`: per 256 bits, the 4 words
``w & 0x0F..`` then the 4 words ``(w >> 4) & 0x0F..``), a code's 256 bits are split once per tile, and
since ``lo(q) ^ lo(c) = lo(q ^ c)`` each (query, 256 bits) then costs two XORs (with the split query
loaded from L1), two lookups and two byte adds into a byte accumulator held in a register. The byte sums
are folded into 64-bit sums (``vpsadbw``) once per run of at most ``MAX_RUN`` vectors (a byte gains at
most 8 per vector: 31 x 8 < 256) -- the points where ``hamming.topk`` checks for early abandoning.
(Mula, Kurz and Lemire, "Faster Population Counts Using AVX2 Instructions"; the engine's convolution
kernels use the same lookups, ``engine.kernels.popcount_table``.)

- ``tile_hamming(qsplit, t, codes, i, v0, v1, sums, tile)``: for j < ``tile`` (a literal int),
  ``sums[j] += sum_{v0 <= v < v1} popcount(q_(t+j)[4v : 4v+4] ^ codes[i, 4v : 4v+4])`` (words), with
  qsplit uint64 [Q, >= 8 v1] (:func:`split_queries`), codes uint64 [n, >= 4 v1], sums int64 [>= tile],
  all C-contiguous, ``v1 - v0 <= MAX_RUN``. Integer sums: exact in any order. The caller keeps every
  index in range (no bounds checks run here). x86 with AVX2 only (``llvm.x86.avx2.pshuf.b``).
"""

from __future__ import annotations

import numpy as np
from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.core import config as numba_config
from numba.extending import intrinsic

from ..engine.kernels.popcount_table import TABLES
from ..engine.kernels.simd import _counted_loop

MAX_RUN = 31  # vectors of 256 bits per byte-accumulator run: a byte gains <= 8 per vector, 31 * 8 < 256
LO_MASK = 0x0F0F0F0F0F0F0F0F
_NIBBLE_POPC = [int(v) for v in TABLES[0]]  # popcount(i & 15) for the 32 bytes of a vpshufb table

_I8, _I16, _I64 = ir.IntType(8), ir.IntType(16), ir.IntType(64)
_VB = ir.VectorType(_I8, 32)
_VH = ir.VectorType(_I16, 16)
_VQ = ir.VectorType(_I64, 4)


def split_queries(query_words: np.ndarray) -> np.ndarray:
    """Return uint64 [Q, 2 * 4 * (W // 4)]: per 4 words of uint64 queries [Q, W], their low then high nibbles.

    Row q, vector v: columns 8v .. 8v+3 hold ``w & 0x0F..``, 8v+4 .. 8v+7 ``(w >> 4) & 0x0F..`` of words
    4v .. 4v+3 (the last W % 4 words are left out: scalar code adds them).
    """
    q = np.ascontiguousarray(query_words, np.uint64)
    n_vec = q.shape[1] // 4
    v = q[:, : 4 * n_vec].reshape(len(q), n_vec, 1, 4)
    mask = np.uint64(LO_MASK)
    out = np.concatenate([v & mask, (v >> np.uint64(4)) & mask], axis=2)
    return np.ascontiguousarray(out.reshape(len(q), 8 * n_vec))


def _is_2d(t, dtype) -> bool:
    return isinstance(t, types.Array) and t.dtype == dtype and t.ndim == 2 and t.layout == "C"


@intrinsic
def tile_hamming(typingctx, qsplit, t, codes, i, v0, v1, sums, tile):
    """Add the Hamming distances over vectors [v0, v1) of ``tile`` queries to one code (module docstring)."""
    n_t = tile.literal_value if isinstance(tile, types.IntegerLiteral) else None
    if n_t is None or not (_is_2d(qsplit, types.uint64) and _is_2d(codes, types.uint64)) \
            or not (isinstance(sums, types.Array) and sums.dtype == types.int64 and sums.ndim == 1):
        return None
    i64 = types.int64
    sig = types.none(qsplit, i64, codes, i64, i64, i64, sums, tile)

    def codegen(context, builder, signature, args):
        q_a = context.make_array(signature.args[0])(context, builder, args[0])
        c_a = context.make_array(signature.args[2])(context, builder, args[2])
        s_a = context.make_array(signature.args[6])(context, builder, args[6])
        t0, row, first, last = args[1], args[3], args[4], args[5]
        const = lambda v: ir.Constant(_I64, v)  # noqa: E731
        q_stride = cgutils.unpack_tuple(builder, q_a.shape, 2)[1]
        c_stride = cgutils.unpack_tuple(builder, c_a.shape, 2)[1]
        pshufb = cgutils.get_or_insert_function(builder.module, ir.FunctionType(_VB, [_VB, _VB]),
                                                "llvm.x86.avx2.pshuf.b")
        psadbw = cgutils.get_or_insert_function(builder.module, ir.FunctionType(_VQ, [_VB, _VB]),
                                                "llvm.x86.avx2.psad.bw")
        table = ir.Constant(_VB, _NIBBLE_POPC)
        lo = ir.Constant(_VB, [0x0F] * 32)
        zero_b = ir.Constant(_VB, [0] * 32)
        q_rows = [builder.mul(builder.add(t0, const(j)), q_stride) for j in range(n_t)]
        c_row = builder.mul(row, c_stride)

        def vec(data, index):
            return builder.load(builder.bitcast(builder.gep(data, [index]), _VB.as_pointer()), align=8)

        def step(vv, accs):
            v = builder.add(first, vv)
            c = vec(c_a.data, builder.add(c_row, builder.mul(v, const(4))))
            c_lo = builder.and_(c, lo)
            c_hi = builder.and_(builder.bitcast(builder.lshr(builder.bitcast(c, _VH), ir.Constant(_VH, [4] * 16)),
                                                _VB), lo)
            out = []
            for j in range(n_t):
                base = builder.add(q_rows[j], builder.mul(v, const(8)))
                looked_lo = builder.call(pshufb, [table, builder.xor(vec(q_a.data, base), c_lo)])
                looked_hi = builder.call(pshufb, [table, builder.xor(vec(q_a.data, builder.add(base, const(4))), c_hi)])
                out.append(builder.add(accs[j], builder.add(looked_lo, looked_hi)))
            return out

        accs = _counted_loop(builder, builder.sub(last, first), [zero_b] * n_t, step, "tile_hamming")
        for j in range(n_t):
            lanes = builder.call(psadbw, [accs[j], zero_b])
            total = builder.extract_element(lanes, ir.Constant(ir.IntType(32), 0))
            for lane in range(1, 4):
                total = builder.add(total, builder.extract_element(lanes, ir.Constant(ir.IntType(32), lane)))
            ptr = builder.gep(s_a.data, [const(j)])
            builder.store(builder.add(builder.load(ptr), total), ptr)
        return context.get_dummy_value()

    return sig, codegen


if numba_config.DISABLE_JIT:  # pure-Python twin (coverage runs with NUMBA_DISABLE_JIT=1)

    def tile_hamming(qsplit, t, codes, i, v0, v1, sums, tile):  # noqa: F811
        """Python twin of the ``tile_hamming`` intrinsic."""
        c = codes[i, 4 * v0 : 4 * v1]
        for j in range(tile):
            s = qsplit[t + j].reshape(-1, 2, 4)[v0:v1]
            q = s[:, 0, :] | (s[:, 1, :] << np.uint64(4))
            sums[j] += sum(bin(int(x)).count("1") for x in (q.reshape(-1) ^ c))
