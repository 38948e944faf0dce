"""Table-lookup XOR-popcounts for AVX2 builds (LLVM IR): the XOR folded into the choice of ``vpshufb`` table.

popcount(x ^ w) of a nibble x and a nibble w is ``TABLES[x, w]``: one ``vpshufb`` of table row x by 32
filter nibbles (one channel per byte) is 32 popcounts, so a binary conv's MAC costs a lookup and a byte
add per 32 channels and input nibble (byte sums widened to 16 bits once per ``CHUNK`` steps; Mula,
Kurz and Lemire, "Faster Population Counts Using AVX2 Instructions"):

- ``table_popc``: 4 pixels x 64 channels per register block, each pixel's table row loaded per step;
- ``pair_popc``: two pixels per table row, one per 128-bit lane (``TABLES2``, rows indexed by both
  pixels' nibbles; ``pair_image``), 16 channels per lane: half the table loads, 12-15% faster per lookup
  on Zen 3 (same register block of 4 pixels x 64 channels);
- ``table_ge_words``: the HB-DS first stage's 1x1 conv of one 32-bit word, popcounts compared in bytes.

The input is a ``nibble_image`` (each value 32 x a nibble: the byte offset of its ``TABLES`` row); a
patch's kernel row is one contiguous run of it. Integer sums: any order is exact. x86 only
(``llvm.x86.avx2.pshuf.b``): the variants that use these are registered for x86 AVX2 builds
(``variants.py``). The caller keeps every index in range (no bounds checks run here).
"""

from __future__ import annotations

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.core import cgutils
from numba.core import config as numba_config
from numba.extending import intrinsic

from .jit import JIT
from .simd import _counted_loop

CHUNK = 62  # steps per byte-accumulator run: a byte gains <= 4 per step, 62 * 4 < 256
_I8, _I32, _I64 = ir.IntType(8), ir.IntType(32), ir.IntType(64)
_VB = ir.VectorType(_I8, 32)
_VB16 = ir.VectorType(_I8, 16)


def _literal_int(t):
    return t.literal_value if isinstance(t, types.IntegerLiteral) else None


TABLES = np.array([[bin(x ^ (i & 15)).count("1") for i in range(32)] for x in range(16)], np.uint8)


def nibble_bytes(filt: np.ndarray, kh: int) -> np.ndarray:
    """Return uint8 [8T, O], the filter nibbles of a tap-major filter int32 [T, O] (T = kh runs of R/4 words).

    Per kernel row r (its R = 4T/kh bytes, little-endian words in tap order): rows 2Rr + i hold the low
    nibble of byte i, rows 2Rr + R + i its high nibble (the order ``bconv_table`` gathers the input in).
    """
    u8 = np.ascontiguousarray(filt).view(np.uint32)
    n_taps, o_ch = u8.shape
    b = ((u8[:, :, None] >> (8 * np.arange(4, dtype=np.uint32))) & 255).astype(np.uint8)  # [T, O, 4]
    b = b.transpose(0, 2, 1).reshape(kh, 4 * n_taps // kh, o_ch)  # [kh, R, O]: byte i of the row's run
    return np.ascontiguousarray(np.concatenate([b & 15, b >> 4], axis=1).reshape(8 * n_taps, o_ch))


def block_filter(filt_b: np.ndarray, width: int) -> np.ndarray:
    """Return uint8 [ceil(O/width), J, width]: filt_b uint8 [J, O] in blocks of ``width`` channels, zero-padded.

    A register block's pass over the J steps then reads one contiguous run instead of J rows of stride O.
    """
    n_steps, o_ch = filt_b.shape
    n_blk = -(-o_ch // width)
    padded = np.zeros((n_steps, n_blk * width), np.uint8)
    padded[:, :o_ch] = filt_b
    return np.ascontiguousarray(padded.reshape(n_steps, n_blk, width).transpose(1, 0, 2))


def _is_2d(t, dtype) -> bool:
    return isinstance(t, types.Array) and t.dtype == dtype and t.ndim == 2 and t.layout == "C"


def _lookup_args_ok(nibs, bases, rows, tables, filt_b, acc, blocked_only: bool) -> bool:
    """The argument types ``table_popc`` and ``pair_popc`` take (their docstrings)."""
    blocked = isinstance(filt_b, types.Array) and filt_b.ndim == 3 and filt_b.dtype == types.uint8 \
        and filt_b.layout == "C"
    flat = isinstance(nibs, types.Array) and nibs.ndim == 1 and nibs.dtype == types.uint16 and nibs.layout == "C"
    geom = isinstance(rows, types.BaseTuple) and len(rows) == 3 and all(isinstance(t, types.Integer) for t in rows)
    return (flat and geom and _is_2d(tables, types.uint8) and _is_2d(acc, types.uint16)
            and (blocked or (not blocked_only and _is_2d(filt_b, types.uint8)))
            and isinstance(bases, types.Array) and bases.dtype == types.int64)


def _lookup_codegen(n_grp, n_vec, paired: bool, name: str):
    """Return the codegen of ``table_popc`` (paired False) or ``pair_popc`` (True) for literal sizes.

    Walks a patch's kernel rows, each in runs of at most ``CHUNK`` steps (equal runs); per step, the
    filter vectors (32 channels, or 16 broadcast to both lanes when paired) are looked up in each
    group's table row (a pixel's ``TABLES`` row, or a pair's ``TABLES2`` row), byte sums in registers,
    widened into acc uint16 after each run (paired: lanes 0-15 to row 2g, 16-31 to row 2g + 1).
    """
    width = 16 if paired else 32  # channels per filter vector
    v16 = ir.VectorType(ir.IntType(16), width)

    def codegen(context, builder, signature, args):
        o_a, b_a, t_a, f_a, a_a = (context.make_array(signature.args[k])(context, builder, args[k])
                                   for k in (0, 1, 3, 4, 6))
        row_stride, n_rows, row_steps = (builder.sext(v, _I64) if v.type != _I64 else v
                                         for v in cgutils.unpack_tuple(builder, args[2], 3))
        ch0 = args[5]
        const = lambda v: ir.Constant(_I64, v)  # noqa: E731
        if signature.args[4].ndim == 3:  # blocked [n_blk, J, W]: channel c0 is column c0 % W of block c0 // W
            n_steps, f_stride = cgutils.unpack_tuple(builder, f_a.shape, 3)[1:]
            f_base = builder.add(builder.mul(builder.sdiv(ch0, f_stride), builder.mul(n_steps, f_stride)),
                                 builder.srem(ch0, f_stride))
        else:
            f_stride = cgutils.unpack_tuple(builder, f_a.shape, 2)[1]
            f_base = ch0
        a_stride = cgutils.unpack_tuple(builder, a_a.shape, 2)[1]
        pshufb = cgutils.get_or_insert_function(builder.module, ir.FunctionType(_VB, [_VB, _VB]),
                                                "llvm.x86.avx2.pshuf.b")
        bases = [builder.load(builder.gep(b_a.data, [const(g)])) for g in range(n_grp)]
        rows_of = (lambda g: (2 * g, 2 * g + 1)) if paired else (lambda g: (g,))  # noqa: E731
        acc_ptrs = [[builder.bitcast(builder.gep(a_a.data, [builder.add(builder.mul(const(r), a_stride),
                                                                        builder.add(ch0, const(width * v)))]),
                                     v16.as_pointer()) for r in rows_of(g)] for g in range(n_grp) for v in range(n_vec)]
        for ptrs in acc_ptrs:
            for ptr in ptrs:
                builder.store(ir.Constant(v16, [0] * width), ptr, align=2)
        n_runs = builder.sdiv(builder.add(row_steps, const(CHUNK - 1)), const(CHUNK))
        run_len = builder.sdiv(builder.add(row_steps, builder.sub(n_runs, const(1))), n_runs)
        zero_b = ir.Constant(_VB, [0] * 32)
        dup = ir.Constant(ir.VectorType(_I32, 32), list(range(16)) * 2)
        halves = [ir.Constant(ir.VectorType(_I32, 16), list(range(16 * h, 16 * h + 16))) for h in range(2)]

        def filter_vec(f_row, v):
            at = builder.gep(f_a.data, [builder.add(f_row, const(width * v))])
            if not paired:
                return builder.load(builder.bitcast(at, _VB.as_pointer()), align=1)
            f16 = builder.load(builder.bitcast(at, _VB16.as_pointer()), align=1)
            return builder.shuffle_vector(f16, f16, dup)  # both lanes: vbroadcasti128

        def flush(ptrs, s):
            parts = [builder.shuffle_vector(s, s, h) for h in halves] if paired else [s]
            for ptr, part in zip(ptrs, parts):
                builder.store(builder.add(builder.load(ptr, align=2), builder.zext(part, v16)), ptr, align=2)

        def row(r, _):
            x_row = [builder.add(base, builder.mul(r, row_stride)) for base in bases]
            j_row = builder.mul(r, row_steps)

            def run(ci, _):
                i0 = builder.mul(ci, run_len)
                left = builder.sub(row_steps, i0)
                n = builder.select(builder.icmp_signed("<", left, run_len), left, run_len)

                def step(ii, accs):
                    i = builder.add(i0, ii)
                    f_row = builder.add(builder.mul(builder.add(j_row, i), f_stride), f_base)
                    fv = [filter_vec(f_row, v) for v in range(n_vec)]
                    out = []
                    for g in range(n_grp):
                        off = builder.zext(builder.load(builder.gep(o_a.data, [builder.add(x_row[g], i)])), _I64)
                        tab = builder.load(builder.bitcast(builder.gep(t_a.data, [off]), _VB.as_pointer()), align=1)
                        out += [builder.add(accs[g * n_vec + v], builder.call(pshufb, [tab, fv[v]]))
                                for v in range(n_vec)]
                    return out

                sums = _counted_loop(builder, n, [zero_b] * (n_grp * n_vec), step, name + "_steps")
                for ptrs, s in zip(acc_ptrs, sums):
                    flush(ptrs, s)
                return []

            _counted_loop(builder, n_runs, [], run, name + "_runs")
            return []

        _counted_loop(builder, n_rows, [], row, name + "_rows")
        return context.get_dummy_value()

    return codegen


@intrinsic
def table_popc(typingctx, nibs, bases, rows, tables, filt_b, c0, acc, pix, vecs):
    """Set acc[p, c0 + 32v + l] to the sum over patch steps j of popcount(x_pj ^ filt_b[j, c0 + 32v + l]).

    A patch is ``rows`` = (row_stride, n_rows, row_steps): step j = r*row_steps + i of pixel p reads
    32 x_pj = nibs[bases[p] + r*row_stride + i] (nibs uint16 [*], a ``nibble_image``: each value the byte
    offset of its row of ``TABLES``), so one ``vpshufb`` of table row x_pj by 32 filter nibbles (filt_b
    uint8 [J, O], one channel per byte, J = n_rows*row_steps) is 32 popcounts (the XOR is in the choice
    of table). filt_b may also be blocked, uint8 [n_blk, J, W] (``block_filter``: channel c at column
    c % W of block c // W, each block's J rows contiguous; a vecs x 32 run must not cross a block).
    tables uint8 [16, 32] (tables[x, i] = popcount(x ^ (i & 15)), ``TABLES``), acc uint16 [>= pix, O]
    (every sum < 65536), bases int64 [>= pix], all C arrays; p < ``pix``, v < ``vecs`` (literal ints).
    The pix x vecs byte sums stay in registers and are added to acc (zero-extended to 16 bits) once per
    run of at most ``CHUNK`` steps (each kernel row split into equal runs).
    """
    n_pix, n_vec = _literal_int(pix), _literal_int(vecs)
    if None in (n_pix, n_vec) or not _lookup_args_ok(nibs, bases, rows, tables, filt_b, acc, False):
        return None
    sig = types.none(nibs, bases, rows, tables, filt_b, types.int64, acc, pix, vecs)
    return sig, _lookup_codegen(n_pix, n_vec, False, "table")


@njit(**JIT)
def nibble_image(xpad, n, out):
    """Write image n's nibble image: out uint16 [Hp*Wp*8*words], pixel q's 8*words values at 8*words*q.

    xpad int32 [N, Hp, Wp, words]; for byte i < 4*words of pixel q (little-endian words):
    out[8wq + i] = 32 * (byte & 15), out[8wq + 4w + i] = 32 * (byte >> 4) (``TABLES`` row offsets), the
    order of ``nibble_bytes(filt, kh*kw)``: a kernel row of kw pixels is one run of kw*8*words steps.
    Each word's 4 bytes are spread to 16-bit lanes of a uint64 (two shift-or-mask steps), then masked.
    """
    words = xpad.shape[3]
    n_pix = xpad.shape[1] * xpad.shape[2]
    src = xpad[n].reshape(n_pix * words)
    dst = out.view(np.uint64)  # 4 values per uint64: pixel q's lows at 2wq .. 2wq+w-1, highs after them
    m16, m8, nib = np.uint64(0x0000FFFF0000FFFF), np.uint64(0x00FF00FF00FF00FF), np.uint64(0x000F000F000F000F)
    s4, s5, s8, s16 = np.uint64(4), np.uint64(5), np.uint64(8), np.uint64(16)
    w = np.uint64(words)
    for q in range(np.uint64(n_pix)):
        for j in range(w):
            v = np.uint64(np.uint32(src[q * w + j]))
            v = (v | (v << s16)) & m16
            v = (v | (v << s8)) & m8  # byte b of the word in bits 16b .. 16b+7
            dst[2 * w * q + j] = (v & nib) << s5
            dst[2 * w * q + w + j] = ((v >> s4) & nib) << s5


TABLES2 = np.array([[bin((r >> 4) ^ (i & 15)).count("1") for i in range(16)]
                    + [bin((r & 15) ^ (i & 15)).count("1") for i in range(16)] for r in range(256)], np.uint8)
"""TABLES2[16a + b] = TABLES row a in lanes 0-15 and TABLES row b in lanes 16-31 (``pair_popc``)."""


@njit(**JIT)
def pair_image(nibs, step, out):
    """out[i] = 16*nibs[i] + nibs[i + step]: the ``TABLES2`` row offset of the nibbles of two pixels.

    nibs uint16 [L] a ``nibble_image`` (values 32 x nibble), step = stride_w x the image's values per
    pixel (the next output pixel's patch in the same row); the last ``step`` values pair with zero.
    """
    n = nibs.shape[0]
    m = max(0, n - step)
    four = np.uint16(4)
    ahead = nibs[step:]  # a view: one unit-stride read stream (vectorizes; an i + step index did not)
    for i in range(m):
        out[i] = (nibs[i] << four) | ahead[i]  # 32a << 4 | 32b = 32 (16a + b): nibble values are multiples of 32
    for i in range(m, n):
        out[i] = nibs[i] << four


@intrinsic
def pair_popc(typingctx, pnibs, bases, rows, tables2, filt_b, c0, acc, pairs, vecs):
    """Set acc[2q + h, c0 + 16v + l] to the XOR-popcount sums of pixel h of pair q (``table_popc``'s sums).

    Pair q's step j reads r = pnibs[bases[q] + ...] (``rows`` as in ``table_popc``; a ``pair_image``),
    loads ``TABLES2`` row r / 32 (tables2 uint8 [256, 32]: pixel 0's table in lanes 0-15, pixel 1's in
    lanes 16-31) and looks it up by 16 filter nibbles (filt_b uint8 [n_blk, J, W] as ``block_filter``,
    broadcast to both lanes): 16 channels of two pixels per ``vpshufb``. q < ``pairs``, v < ``vecs``
    (literal ints; a vecs x 16 run must not cross a block); acc uint16 [>= 2*pairs, O].
    """
    n_pair, n_vec = _literal_int(pairs), _literal_int(vecs)
    if None in (n_pair, n_vec) or not _lookup_args_ok(pnibs, bases, rows, tables2, filt_b, acc, True):
        return None
    sig = types.none(pnibs, bases, rows, tables2, filt_b, types.int64, acc, pairs, vecs)
    return sig, _lookup_codegen(n_pair, n_vec, True, "pair")


@intrinsic
def table_ge_words(typingctx, tables, fnib, thr8, ro, b, out, do, words):
    """out.flat[do + w] = the 32 bits [popcount32(b ^ f_(32w+i)) > thr8.flat[ro + 32w + i]], w < words (literal).

    The popcount of a 32-bit word is the sum of its 8 nibbles' table lookups: nibble k of b picks row
    (b >> 4k) & 15 of tables uint8 [16, 32] (``TABLES``), one ``vpshufb`` by fnib uint8 [8, 32*words]
    (fnib[k, o] = nibble k of channel o's filter word) gives 32 channels' nibble popcounts, summed in
    bytes (<= 32); the compare with thr8 int8 (a threshold minus one, ``first_stage.byte_thresholds``)
    is one signed byte compare and mask move per 32 channels. All arrays C-contiguous; ro/do integer flat
    offsets; b an integer (its low 32 bits).
    """
    n_words = _literal_int(words)
    if not (n_words and _is_2d(tables, types.uint8) and _is_2d(fnib, types.uint8)
            and isinstance(thr8, types.Array) and thr8.dtype == types.int8 and thr8.layout == "C"
            and isinstance(out, types.Array) and out.dtype == types.int32 and out.layout == "C"
            and all(isinstance(v, types.Integer) for v in (ro, b, do))):
        return None
    sig = types.void(tables, fnib, thr8, ro, b, out, do, words)

    def codegen(context, builder, signature, args):
        t_a, f_a, r_a, o_a = (context.make_array(signature.args[k])(context, builder, args[k]) for k in (0, 1, 2, 5))
        ro_, bb, do_ = (builder.sext(v, _I64) if v.type.width < 64 else v for v in (args[3], args[4], args[6]))
        b32 = builder.trunc(bb, _I32) if bb.type.width > 32 else bb
        const = lambda v: ir.Constant(_I64, v)  # noqa: E731
        f_stride = cgutils.unpack_tuple(builder, f_a.shape, 2)[1]
        pshufb = cgutils.get_or_insert_function(builder.module, ir.FunctionType(_VB, [_VB, _VB]),
                                                "llvm.x86.avx2.pshuf.b")
        vec = lambda base, at: builder.load(builder.bitcast(builder.gep(base, [at]), _VB.as_pointer()), align=1)  # noqa: E731
        sums = [ir.Constant(_VB, [0] * 32)] * n_words
        for k in range(8):
            nib = builder.and_(builder.lshr(b32, ir.Constant(_I32, 4 * k)), ir.Constant(_I32, 15))
            tab = vec(t_a.data, builder.mul(builder.zext(nib, _I64), const(32)))
            row = builder.mul(const(k), f_stride)
            sums = [builder.add(sums[w], builder.call(pshufb, [tab, vec(f_a.data, builder.add(row, const(32 * w)))]))
                    for w in range(n_words)]
        for w in range(n_words):
            thr = vec(r_a.data, builder.add(ro_, const(32 * w)))
            mask = builder.bitcast(builder.icmp_signed(">", sums[w], thr), _I32)
            builder.store(mask, builder.gep(o_a.data, [builder.add(do_, const(w))]))
        return context.get_dummy_value()

    return sig, codegen


def filter_nibbles(filt_word: np.ndarray) -> np.ndarray:
    """Return uint8 [8, O]: nibble k of each channel's filter word (int32 [O]), for ``table_ge_words``."""
    u = np.ascontiguousarray(filt_word).view(np.uint32)
    return np.ascontiguousarray(((u[None, :] >> (4 * np.arange(8, dtype=np.uint32))[:, None]) & 15).astype(np.uint8))


if numba_config.DISABLE_JIT:  # pure-Python twins (coverage runs with NUMBA_DISABLE_JIT=1)

    def table_ge_words(tables, fnib, thr8, ro, b, out, do, words):  # noqa: F811
        """Python twin of the ``table_ge_words`` intrinsic."""
        x = np.uint32(np.int64(b) & 0xFFFFFFFF)
        nibs = [(int(x) >> (4 * k)) & 15 for k in range(8)]
        o_ch = 32 * words
        pc = sum(tables[nibs[k], fnib[k, :o_ch].astype(np.int64)].astype(np.int64) for k in range(8))
        hit = pc > thr8.ravel()[ro:ro + o_ch].astype(np.int64)
        for w in range(words):
            out.reshape(-1)[do + w] = np.uint32(sum(1 << i for i in range(32) if hit[32 * w + i])).view(np.int32)

    def table_popc(nibs, bases, rows, tables, filt_b, c0, acc, pix, vecs):  # noqa: F811
        """Python twin of the ``table_popc`` intrinsic."""
        ch = slice(c0, c0 + 32 * vecs)
        f = filt_b if filt_b.ndim == 2 else np.concatenate(list(filt_b), axis=1)  # blocked: [J, n_blk * W]
        row_stride, n_rows, row_steps = rows
        for p in range(pix):
            idx = [bases[p] + r * row_stride + i for r in range(n_rows) for i in range(row_steps)]
            x = (nibs[idx].astype(np.int64) // 32)[:, None]  # [J, 1] the input nibbles
            acc[p, ch] = tables[x, f[:, ch].astype(np.int64)].sum(axis=0)

    def pair_popc(pnibs, bases, rows, tables2, filt_b, c0, acc, pairs, vecs):  # noqa: F811
        """Python twin of the ``pair_popc`` intrinsic."""
        ch = slice(c0, c0 + 16 * vecs)
        f = np.concatenate(list(filt_b), axis=1)  # [J, n_blk * W]
        row_stride, n_rows, row_steps = rows
        for q in range(pairs):
            idx = [bases[q] + r * row_stride + i for r in range(n_rows) for i in range(row_steps)]
            pr = pnibs[idx].astype(np.int64) // 32  # [J] the TABLES2 rows
            for h in range(2):
                acc[2 * q + h, ch] = tables2[pr[:, None], 16 * h + f[:, ch].astype(np.int64)].sum(axis=0)


__all__ = ["CHUNK", "TABLES", "TABLES2", "block_filter", "filter_nibbles", "nibble_bytes", "nibble_image", "pair_image",
           "pair_popc", "table_ge_words", "table_popc"]
