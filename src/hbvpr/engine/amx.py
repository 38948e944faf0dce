"""Binary convolution on Intel AMX int8 tiles (Sapphire Rapids and later), exact, with a +-1 int8 layout.

A binary conv's popcount sum equals an int8 dot product of +-1 values: with x, w in {-1, +1}
(bit 0 -> +1, bit 1 -> -1, see ``packing.py``), dot = sum x*w = K - 2*popc over the K = KH*KW*Cin taps,
so 2*popc = K - dot exactly. AMX's ``TDPBSSD`` multiplies a 16x64 int8 tile by a 64x16 one into
16x16 int32 in one instruction, twice the binary MACs per cycle of AVX-512 XOR + VPOPCNTD here.

Layout (stride 1 only): the packed input [N, Hp, Wp, words] (already padded with zero words = +1) is
unpacked into int8 ``x_i8`` [N, P, L] with x_i8[n, 0, (y*Wp + x)*C + c] = +-1 (P = 2 adds a copy shifted
by 32 bytes, see ``parity_split``). For a fixed kernel row ky the
patch of output pixel m = y*Wp + x, (kx, c) in order, is the contiguous run of KW*C bytes at
(m + ky*Wp)*C, and consecutive m are C bytes apart: one tile load with row stride C reads 16 pixels'
64-byte chunk j of that run (an implicit GEMM, no im2col). Pixels with x >= OW read into the next row
and are discarded. The last chunk of a run may be short: its filter rows beyond the run are zero, so
the extra input bytes (inside the buffer's slack) add 0.

Filter layout ``amx_filter``: int8 [O/32, KH, J, 2, 16, 64] with
B[p, ky, j, h, r, 4*n + q] = w[32*p + 16*h + n, ky, k] for k = 64*j + 4*r + q < KW*C (else 0), the
VNNI order TDPBSSD expects.

The kernels need the OS to grant AMX tile data (``arch_prctl(ARCH_REQ_XCOMP_PERM)``), which
``amx_available()`` requests; executing a tile instruction without it is SIGILL, so every caller
checks ``amx_available()`` first. ``HBVPR_AMX=0`` turns the path off.
"""

from __future__ import annotations

import ctypes
import functools
import os
import platform

import numpy as np
from llvmlite import ir
from numba import njit, prange, types
from numba.core import cgutils
from numba.core import config as numba_config
from numba.extending import intrinsic

from . import kernels as K

TILE_M = 16  # output pixels per tile
TILE_N = 16  # output channels per tile
TILE_K = 64  # int8 taps per tile row


def _literal(t):
    return t.literal_value if isinstance(t, types.IntegerLiteral) else None


def _call(builder, name, arg_types, args):
    fnty = ir.FunctionType(ir.VoidType(), arg_types)
    fn = cgutils.get_or_insert_function(builder.module, fnty, name)
    builder.call(fn, args)


_I8 = ir.IntType(8)
_I64 = ir.IntType(64)


@intrinsic
def _tile_config(typingctx, cfg):
    """Load the 64-byte tile configuration (``LDTILECFG``) from uint8 array cfg."""

    def codegen(context, builder, sig, args):
        arr = context.make_array(sig.args[0])(context, builder, args[0])
        _call(builder, "llvm.x86.ldtilecfg", [_I8.as_pointer()], [builder.bitcast(arr.data, _I8.as_pointer())])
        return context.get_dummy_value()

    return types.none(cfg), codegen


@intrinsic
def _tile_release(typingctx):
    """Release the tile state (``TILERELEASE``)."""

    def codegen(context, builder, sig, args):
        _call(builder, "llvm.x86.tilerelease", [], [])
        return context.get_dummy_value()

    return types.none(), codegen


def _tile_mem(llvm_name):
    @intrinsic
    def tile_mem(typingctx, tile, arr, offset_bytes, stride_bytes):
        t = _literal(tile)
        if t is None:
            return None

        def codegen(context, builder, sig, args):
            a = context.make_array(sig.args[1])(context, builder, args[1])
            ptr = builder.gep(builder.bitcast(a.data, _I8.as_pointer()), [args[2]])
            _call(builder, llvm_name, [_I8, _I8.as_pointer(), _I64], [ir.Constant(_I8, t), ptr, args[3]])
            return context.get_dummy_value()

        return types.none(tile, arr, types.int64, types.int64), codegen

    return tile_mem


_tile_load = _tile_mem("llvm.x86.tileloadd64")  # (tile, array, byte offset, row stride in bytes)
_tile_store = _tile_mem("llvm.x86.tilestored64")


@intrinsic
def _tile_zero(typingctx, tile):
    t = _literal(tile)
    if t is None:
        return None

    def codegen(context, builder, sig, args):
        _call(builder, "llvm.x86.tilezero", [_I8], [ir.Constant(_I8, t)])
        return context.get_dummy_value()

    return types.none(tile), codegen


@intrinsic
def _tile_dpbssd(typingctx, c, a, b):
    """tile c += tile a (int8 [16, 64]) x tile b (VNNI int8 [16, 64]) in int32 (``TDPBSSD``)."""
    ids = [_literal(c), _literal(a), _literal(b)]
    if None in ids:
        return None

    def codegen(context, builder, sig, args):
        _call(builder, "llvm.x86.tdpbssd", [_I8] * 3, [ir.Constant(_I8, v) for v in ids])
        return context.get_dummy_value()

    return types.none(c, a, b), codegen


@intrinsic
def _address(typingctx, arr):
    """Return the data address of array arr as int64 (to align tile rows to cache lines)."""

    def codegen(context, builder, sig, args):
        a = context.make_array(sig.args[0])(context, builder, args[0])
        return builder.ptrtoint(a.data, _I64)

    return types.int64(arr), codegen


def aligned_zeros(shape, dtype, align: int = 64) -> np.ndarray:
    """Return a zeroed C-contiguous array whose data starts on an ``align``-byte boundary."""
    dtype = np.dtype(dtype)
    n = int(np.prod(shape))
    raw = np.zeros(n * dtype.itemsize + align, np.uint8)
    start = (-raw.ctypes.data) % align
    return raw[start:start + n * dtype.itemsize].view(dtype).reshape(shape)


def _tile_config_bytes() -> np.ndarray:
    """Return the LDTILECFG block: palette 1, tiles 0..7 each 16 rows x 64 bytes."""
    cfg = np.zeros(64, np.uint8)
    cfg[0] = 1
    for t in range(8):
        cfg[16 + 2 * t] = TILE_K  # colsb, little-endian uint16
        cfg[48 + t] = TILE_M  # rows
    return cfg


TILE_CONFIG = _tile_config_bytes()

_ARCH_REQ_XCOMP_PERM = 0x1023
_XFEATURE_XTILEDATA = 18
_SYS_ARCH_PRCTL = 158  # x86-64


@functools.lru_cache(maxsize=1)
def amx_available() -> bool:
    """True when AMX int8 tiles can run here: CPU flags, the kernel's permission, JIT on, HBVPR_AMX != 0."""
    if os.environ.get("HBVPR_AMX", "1") == "0" or numba_config.DISABLE_JIT:
        return False
    if platform.system() != "Linux" or platform.machine() not in ("x86_64", "AMD64"):
        return False
    try:
        import llvmlite.binding as llvm

        features = llvm.get_host_cpu_features()
    except (RuntimeError, ImportError):  # pragma: no cover
        return False
    if not (features.get("amx-int8") and features.get("amx-tile")):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.syscall(_SYS_ARCH_PRCTL, _ARCH_REQ_XCOMP_PERM, _XFEATURE_XTILEDATA) == 0
    except (OSError, AttributeError):  # pragma: no cover
        return False


def amx_supports(filter_bits: np.ndarray, channels_in: int, stride) -> bool:
    """True if this bconv can run on tiles: stride 1, Cin % 8 == 0, O % 32 == 0, zero padding bits."""
    o, _, _, words = filter_bits.shape
    if list(stride) != [1, 1] or channels_in % 8 or o % (2 * TILE_N) or words * 32 < channels_in:
        return False
    extra = words * 32 - channels_in
    if extra:
        last = filter_bits[..., -1].view(np.uint32)
        if np.any(last >> np.uint32(32 - extra)):  # bits beyond Cin count in the popcount path
            return False
    return True


def amx_filter(filter_bits: np.ndarray, channels_in: int) -> np.ndarray:
    """Return the +-1 int8 VNNI tiles [O/32, KH, J, 2, 16, 64] of packed filters int32 [O,KH,KW,words].

    B[p, ky, j, h, r, 4*n + q] = w[32*p + 16*h + n, ky, k] for k = 64*j + 4*r + q < KW*Cin, else 0:
    one pass over K of an output-channel pair (2 tiles of 16) reads one contiguous run.
    """
    o, kh, kw, words = filter_bits.shape
    bits = (filter_bits.view(np.uint32)[..., None] >> np.arange(32, dtype=np.uint32)) & 1
    w = (1 - 2 * bits.reshape(o, kh, kw, words * 32)[..., :channels_in].astype(np.int8)).astype(np.int8)
    run = kw * channels_in
    n_chunks = -(-run // TILE_K)
    rows = np.zeros((o, kh, n_chunks * TILE_K), np.int8)
    rows[:, :, :run] = w.reshape(o, kh, run)
    # [p, h, n, ky, j, r, q] -> [p, ky, j, h, r, n, q]
    t = rows.reshape(o // 32, 2, TILE_N, kh, n_chunks, TILE_K // 4, 4).transpose(0, 3, 4, 1, 5, 2, 6)
    return np.ascontiguousarray(t.reshape(o // 32, kh, n_chunks, 2, TILE_K // 4, TILE_N * 4))


def parity_split(c: int) -> bool:
    """True if pixel rows (c bytes apart) alternate cache-line alignment (c % 64 == 32): then every
    tile takes every other pixel (row stride 2c) and odd starts read a copy shifted by 32 bytes."""
    return c % 64 == 32


def unpacked_length(hp: int, wp: int, c: int, kh: int, kw: int, conv_h: int, fh: int, ph: int, pad_top: int,
                    oh: int) -> int:
    """Bytes per image of the int8 input: the padded image plus the slack the last tile loads read."""
    n_chunks = -(-(kw * c) // TILE_K)
    last = 0
    for py in range(oh):
        r0 = max(0, py * ph - pad_top)
        r1 = min(conv_h - 1, py * ph - pad_top + fh - 1)
        blocks = _band_blocks(r1 - r0 + 1, wp)
        m_end = r0 * wp + blocks * TILE_M + (kh - 1) * wp
        last = max(last, m_end * c + n_chunks * TILE_K)
    return max(hp * wp * c, last)


def _band_blocks(rows, wp):
    """Pixel blocks (an even number of 16-pixel tiles) covering ``rows`` flat rows of width wp."""
    blocks = -(-(rows * wp) // TILE_M)
    return blocks + (blocks & 1)


_band_blocks_jit = njit(**K._JIT)(_band_blocks)


def _byte_table() -> np.ndarray:
    """Return int64 [256]: the 8 +-1 int8 values of a byte's bits (LSB first, bit 1 -> -1), packed little-endian."""
    bits = (np.arange(256)[:, None] >> np.arange(8)) & 1
    return np.ascontiguousarray((1 - 2 * bits).astype(np.int8)).view(np.int64).reshape(256)


BYTE_TABLE = _byte_table()


@K._pkernel
def _unpack_pm1(x_bits, c, table, out):
    """Unpack bits int32 [N,Hp,Wp,words] into +-1 int8 out [N, P, L]: out[n, 0, (y*Wp+x)*c + ch] (bit 1 -> -1).

    c % 8 == 0; each byte of a word becomes one int64 store of ``table[byte]`` (``BYTE_TABLE``).
    With P == 2 (``parity_split``), plane 1 is plane 0 shifted down by 32 bytes: out[n,1,k] = out[n,0,k+32].
    """
    n_img, hp, wp, words = x_bits.shape
    per_px = c // 8
    for t in prange(n_img * hp):
        n = t // hp
        y = t % hp
        dst = out[n, 0].view(np.int64)
        for xx in range(wp):
            base = (y * wp + xx) * per_px
            for q in range(per_px):
                word = np.uint32(x_bits[n, y, xx, q // 4])
                dst[base + q] = table[(word >> np.uint32(8 * (q % 4))) & np.uint32(255)]
        if out.shape[1] == 2:  # 32 bytes = 4 int64 words
            shifted = out[n, 1].view(np.int64)
            for k in range(max(4, y * wp * per_px), (y + 1) * wp * per_px):
                shifted[k - 4] = dst[k]


@K._pkernel
def _amx_bconv_pool(x_i8, wp, c, kh, kw, b_tiles, out_mult, out_bias, x_lo, x_hi, conv_h, conv_w,
                    fh, fw, ph, pw, pad_top, pad_left, oh, ow, scale, shift, do_mul, do_add, do_quant, cfg,
                    out, dst, dst_top, dst_left):
    """Fused binary conv (stride 1, on AMX tiles) -> max-pool -> [mul] -> [add] -> [sign-pack].

    Same results as ``kernels._bconv_pool``: per pooled row, the conv rows of its windows are computed
    as one band of 16-pixel tiles (2 x 2 output tiles per pass over K). The pool takes the max of
    y = T(clamp(K - dot)) over a window's cells; y is monotone in dot per channel (non-increasing for
    mult' >= 0, non-decreasing for mult' < 0, float rounding keeps the order), so it is computed once per
    pooled pixel from the window's min (or max) dot, as the first stage's pooled ints (kernels.py).
    x_i8 int8 [N, P, L] from ``_unpack_pm1``, b_tiles from ``amx_filter``; outputs as ``_bconv_pool``.
    """
    n_img = x_i8.shape[0]
    length = x_i8.shape[2]
    n_chunks = b_tiles.shape[2]
    o_ch = b_tiles.shape[0] * 32
    k_total = kh * kw * c
    b_flat = b_tiles.reshape(b_tiles.size)
    split = x_i8.shape[1] == 2
    a_step = 2 if split else 1  # pixels between a tile's rows
    a_second = 1 if split else 16  # first pixel of the second pixel tile
    a_stride = np.int64(a_step * c)
    out_b = np.int64(o_ch * 4)
    c_stride = a_step * out_b
    for t in prange(n_img * oh):
        n = t // oh
        py = t % oh
        r0 = max(0, py * ph - pad_top)
        r1 = min(conv_h - 1, py * ph - pad_top + fh - 1)
        blocks = _band_blocks_jit(r1 - r0 + 1, wp)
        raw = np.empty(blocks * 16 * o_ch + 16, np.int32)  # tile stores: 64-byte aligned rows
        a0 = ((-_address(raw)) % 64) // 4
        acc = raw[a0:a0 + blocks * 16 * o_ch].reshape(blocks * 16, o_ch)
        res = np.empty(o_ch, np.float32)
        lo = np.empty(o_ch, np.int32)
        hi = np.empty(o_ch, np.int32)
        img = x_i8[n]
        m0 = r0 * wp
        _tile_config(cfg)
        for pair in range(o_ch // 32):
            for mb in range(0, blocks, 2):
                _tile_zero(0)
                _tile_zero(1)
                _tile_zero(2)
                _tile_zero(3)
                for ky in range(kh):
                    q0 = m0 + mb * 16 + ky * wp  # data pixel of the first tile's first row
                    q1 = q0 + a_second
                    off0 = np.int64(q0 * c - 32 * (q0 & 1) + (q0 & 1) * length) if split else np.int64(q0 * c)
                    off1 = np.int64(q1 * c - 32 * (q1 & 1) + (q1 & 1) * length) if split else np.int64(q1 * c)
                    b_off = np.int64((pair * kh + ky) * n_chunks * 2048)
                    for j in range(n_chunks):
                        _tile_load(4, img, off0 + j * 64, a_stride)
                        _tile_load(6, b_flat, b_off + j * 2048, np.int64(64))
                        _tile_dpbssd(0, 4, 6)
                        _tile_load(7, b_flat, b_off + j * 2048 + 1024, np.int64(64))
                        _tile_dpbssd(1, 4, 7)
                        _tile_load(5, img, off1 + j * 64, a_stride)
                        _tile_dpbssd(2, 5, 6)
                        _tile_dpbssd(3, 5, 7)
                c_off = np.int64((mb * 16 * o_ch + pair * 32) * 4)
                _tile_store(0, acc, c_off, c_stride)
                _tile_store(1, acc, c_off + 64, c_stride)
                _tile_store(2, acc, c_off + a_second * out_b, c_stride)
                _tile_store(3, acc, c_off + a_second * out_b + 64, c_stride)
        _tile_release()
        y0 = py * ph - pad_top
        kt, xl, xh = np.int32(k_total), np.int32(x_lo), np.int32(x_hi)
        for px in range(ow):
            x0 = px * pw - pad_left
            if fh == 2 and fw == 2 and y0 >= 0 and x0 >= 0 and y0 + 1 < conv_h and x0 + 1 < conv_w:
                # the paper's 2x2 pool, window inside: one pass over the channels
                c00 = acc[(y0 - r0) * wp + x0]
                c01 = acc[(y0 - r0) * wp + x0 + 1]
                c10 = acc[(y0 + 1 - r0) * wp + x0]
                c11 = acc[(y0 + 1 - r0) * wp + x0 + 1]
                for o in range(o_ch):
                    v00, v01, v10, v11 = c00[o], c01[o], c10[o], c11[o]
                    d = max(max(v00, v01), max(v10, v11)) if out_mult[o] < 0 else min(min(v00, v01), min(v10, v11))
                    v = min(max(kt - d, xl), xh)
                    res[o] = np.float32(v) * out_mult[o] + out_bias[o]
            else:
                K._window_min_max(acc, wp, r0, y0, x0, fh, fw, conv_h, conv_w, lo, hi)
                for o in range(o_ch):  # y = T(clamp(K - dot)) is monotone in dot: pool the dots (docstring)
                    d = hi[o] if out_mult[o] < 0 else lo[o]
                    v = min(max(kt - d, xl), xh)
                    res[o] = np.float32(v) * out_mult[o] + out_bias[o]
            if do_mul or do_add:
                K._scale_shift_pixel(res, o_ch, scale, shift, do_mul, do_add)
            if do_quant:
                K._pack_pixel(res, o_ch, dst, n, py + dst_top, px + dst_left)
            else:
                for o in range(o_ch):
                    out[n, py, px, o] = res[o]
