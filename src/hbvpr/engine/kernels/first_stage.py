"""The HB-DS first stage in one kernel: depthwise conv -> sign-pack -> 1x1 binary conv -> pre-pool signs.

When the 1x1 binary conv feeds max-pool -> [mul] -> [add] -> quantize, the whole chain from its popcount
p to the quantized bit is monotone per channel o: the conv's transform y = T(clamp(2p, x_lo, x_hi)) is
monotone in p, and the sign s = [bn(y) <= -FLT_MIN] (bn = ftz, mul, ftz, add, ftz, float rounding
keeps order) is monotone in y, non-decreasing (``inv[o] = 0``) or non-increasing (``inv[o] = 1``). So
the bit of the pooled value is s(max_w y_w) = OR_w s(y_w) (inv 0) or AND_w s(y_w) (inv 1), and
c(p) = s ^ inv is a threshold of p: c = [p >= t] or c = [W - p >= t'] (W = 32*words bits), the latter
the same threshold on popcount(bits XOR ~filt). ``sign_thresholds`` tabulates the exact float chain
(the pool step's own ``transform_q``/``scale_shift_pixel``) once per plan; the first stage stores the
packed c per conv pixel and the pool step ORs c over each window and XORs inv
(``epilogue.pool_signs``): one 32-bit word crosses the stage boundary per 32 channels and pixel.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from .depthwise import DW_TILE, dw_any_tile
from .epilogue import monotone_threshold, signs_of_q
from .jit import JIT, pkernel, popcount
from .layout import flat_planes, split_row
from .params import QMap, SignTables
from .popcount_table import TABLES, filter_nibbles, table_ge_words
from .masks import ge_mask16, popc_ge_mask16, popc_ge_words

TABLE_BITS = 4  # a last word of at most this many channels is folded into the thresholds (2^4 rows)


def sign_thresholds(filt: np.ndarray, channels: int, mult, bias, x_lo: int, x_hi: int, scale, shift):
    """Return (filt', thr int32 [R, O], inv int32 [words_out]) for ``depthwise_bconv1x1``/``pool_signs``.

    filt int32 [words, O] (``bconv_filter_t`` of the 1x1 filter), ``channels`` the binary input channels,
    mult/bias the conv's transform, x_lo/x_hi its clamp, scale/shift the following batch norm (None to
    skip). The stored bit of output channel o is c = [sum_w popcount(b_w ^ filt'[w, o]) >= thr[0, o]];
    when the last word holds nb <= TABLE_BITS channels, R = 2^nb and that word is looked up instead:
    c = [sum_{w < words-1} popcount(b_w ^ filt'[w, o]) >= thr[b_last, o]]. Bit o of inv is inv[o].
    """
    words, o_ch = filt.shape
    n_bits = 32 * words
    f32 = np.float32
    ys = np.empty((2, o_ch, n_bits + 1), f32)
    one = np.ones(1, f32)
    signs_of_q(np.ascontiguousarray(mult, f32), np.ascontiguousarray(bias, f32),
               QMap(f32(x_lo), f32(x_hi), f32(1), f32(0)), one if scale is None else scale,
               one if shift is None else shift, scale is not None, shift is not None, 2 * np.arange(n_bits + 1), ys)
    filt2 = filt.astype(np.int64) & 0xFFFFFFFF
    t = np.empty(o_ch, np.int64)
    inv_bits = np.zeros(o_ch, bool)
    for o in range(o_ch):
        y, s = ys[0, o], ys[1, o] > 0
        on, off = np.flatnonzero(s), np.flatnonzero(~s)
        inv = len(on) > 0 and len(off) > 0 and y[on[0]] < y[off[0]]  # s non-increasing in y: pool = AND
        c = s ^ inv
        p = np.arange(n_bits + 1)
        st = monotone_threshold(c)
        if st is None:  # pragma: no cover - impossible (monotone chain); a guard for the plan
            raise AssertionError(f"first stage: sign of channel {o} is not monotone in the popcount")
        if st[0] == 1:  # c = [p >= t]
            t[o] = st[1]
        else:  # c = [p <= t0] = [W - p >= W - t0]: complement the filter column
            t[o] = n_bits + st[1]
            filt2[:, o] ^= 0xFFFFFFFF
            p = n_bits - p
        if not np.array_equal(c, p >= t[o]):  # pragma: no cover - the same guard
            raise AssertionError(f"first stage: threshold of channel {o} does not reproduce its signs")
        inv_bits[o] = inv
    nb = channels - 32 * (words - 1)
    if nb <= TABLE_BITS:
        last = filt2[words - 1]
        v = np.arange(1 << nb)[:, None]
        thr = t[None, :] - _popcount64((v ^ last[None, :]) & 0xFFFFFFFF)
    else:
        thr = t[None, :]
    wo = (o_ch + 31) // 32
    inv = np.zeros(wo, np.int64)
    for o in np.flatnonzero(inv_bits):
        inv[o // 32] |= 1 << (o % 32)
    to_i32 = lambda a: np.ascontiguousarray(a.astype(np.uint32).view(np.int32))  # noqa: E731
    return to_i32(filt2), np.ascontiguousarray(thr, np.int32), to_i32(inv)


def sign_tables(filt: np.ndarray, thr: np.ndarray) -> SignTables:
    """Return the ``SignTables`` of ``sign_thresholds``' filt' int32 [words, O] and thr int32 [R, O] (one summed word).

    thr8 = clip(thr, 0, 33) - 1 (int8): for a popcount p of one 32-bit word, p >= thr iff p > thr8.
    """
    thr8 = np.ascontiguousarray(np.clip(thr, 0, 33) - 1, np.int8)
    return SignTables(TABLES, filter_nibbles(filt[0]), thr8)


def table_signs_ok(filt: np.ndarray, thr: np.ndarray) -> bool:
    """True if ``sign_tables`` can run this first stage: one summed word, O a multiple of 32, at most 4 words out."""
    words, o_ch = filt.shape
    n_sum = words - 1 if thr.shape[0] > 1 else words
    return n_sum == 1 and o_ch % 32 == 0 and o_ch // 32 <= 4


def _popcount64(a: np.ndarray) -> np.ndarray:
    a = a.astype(np.uint64)
    return np.array([bin(int(v)).count("1") for v in a.ravel()], np.int64).reshape(a.shape)


@njit(inline="always", **JIT)
def _pixel_signs_one(b0, filt, thr, ri, out, d):
    """out[d + w] = packed c of a pixel with one summed word b0: bit o = [popcount(b0 ^ filt[0, o]) >= thr[ri, o]]."""
    o_ch = filt.shape[1]
    n16 = o_ch // 16
    r0 = ri * o_ch  # the thresholds row's flat offset
    for g in range(n16 // 2):
        o = g * 32
        m = popc_ge_mask16(filt, o, thr, r0 + o, b0)
        m |= popc_ge_mask16(filt, o + 16, thr, r0 + o + 16, b0) << 16
        out[d + g] = np.int32(m)
    if n16 % 2:
        out[d + n16 // 2] = popc_ge_mask16(filt, 16 * n16 - 16, thr, r0 + 16 * n16 - 16, b0)
    elif o_ch % 16:
        out[d + n16 // 2] = 0  # the remainder word is only ORed into below
    for o in range(16 * n16, o_ch):
        if popcount(b0 ^ filt[0, o]) >= thr[ri, o]:
            out[d + o // 32] |= np.int32(1) << np.int32(o % 32)


@njit(inline="always", **JIT)
def _pixel_signs_sum(bits, li, n_sum, filt, thr, ri, popc, out, d):
    """Like ``_pixel_signs_one`` with popc[o] = sum_{w < n_sum} popcount(bits[w, li] ^ filt[w, o]) (scratch)."""
    o_ch = filt.shape[1]
    n16 = o_ch // 16
    r0 = ri * o_ch
    for o in range(o_ch):
        popc[o] = 0
    for w in range(n_sum):
        b = bits[w, li]
        for o in range(o_ch):
            popc[o] += popcount(b ^ filt[w, o])
    for g in range(n16 // 2):
        o = g * 32
        out[d + g] = np.int32(ge_mask16(popc, o, thr, r0 + o) | (ge_mask16(popc, o + 16, thr, r0 + o + 16) << 16))
    if n16 % 2:
        out[d + n16 // 2] = ge_mask16(popc, 16 * n16 - 16, thr, r0 + 16 * n16 - 16)
    elif o_ch % 16:
        out[d + n16 // 2] = 0
    for o in range(16 * n16, o_ch):
        if popc[o] >= thr[ri, o]:
            out[d + o // 32] |= np.int32(1) << np.int32(o % 32)


@njit(inline="always", **JIT)
def _table_pixel(tabs, b0, ro, out, d, wo):
    """``popcount_table.table_ge_words`` for wo (1-4, literal) words of one pixel."""
    if wo == 3:
        table_ge_words(tabs.tables, tabs.fnib, tabs.thr8, ro, b0, out, d, 3)
    elif wo == 1:
        table_ge_words(tabs.tables, tabs.fnib, tabs.thr8, ro, b0, out, d, 1)
    elif wo == 2:
        table_ge_words(tabs.tables, tabs.fnib, tabs.thr8, ro, b0, out, d, 2)
    else:
        table_ge_words(tabs.tables, tabs.fnib, tabs.thr8, ro, b0, out, d, 4)


@njit(**JIT)
def tile_signs(bits, l0, row_len, filt, thr, popc, dst, n, tabs):
    """dst[n, oy, ox, :] = packed c of each conv pixel of a tile (flat positions l0 + li, li < bits.shape[1]).

    bit o = [sum_w popcount(bits[w, li] ^ filt[w, o]) >= thr] (``sign_thresholds``; the last word looked up
    in thr's rows when it has more than one), 16 channels per ``simd`` mask; pixels outside dst skipped.
    popc int32 [O] scratch (several summed words only). The pixels run row by row over their stored
    columns (no per-pixel bounds tests); one pixel loop per case (LLVM merges the cases' code otherwise,
    several times slower).
    """
    words = filt.shape[0]
    uh, uw, wo = dst.shape[1], dst.shape[2], dst.shape[3]
    table = thr.shape[0] > 1
    n_sum = words - 1 if table else words
    out = dst[n].reshape(uh * uw * wo)
    end = l0 + bits.shape[1]
    for oy in range(l0 // row_len, min(uh, (end - 1) // row_len + 1)):
        a = max(l0, oy * row_len)
        b = min(end, oy * row_len + uw)
        d = (oy * uw + a - oy * row_len) * wo
        if tabs is not None:
            o_ch = filt.shape[1]
            for li in range(a - l0, b - l0):
                _table_pixel(tabs, bits[0, li], (bits[words - 1, li] if table else 0) * o_ch, out, d, wo)
                d += wo
        elif n_sum == 1 and table and wo == 3 and filt.shape[1] == 96:  # HB12: 96 outputs of 36 channels
            for li in range(a - l0, b - l0):  # (word 0 popcounts, word 1 through the table), one block
                popc_ge_words(filt, thr, bits[words - 1, li] * 96, bits[0, li], out, d, 3)
                d += wo
        elif n_sum == 1 and table:
            for li in range(a - l0, b - l0):
                _pixel_signs_one(bits[0, li], filt, thr, bits[words - 1, li], out, d)
                d += wo
        elif n_sum == 1:
            for li in range(a - l0, b - l0):
                _pixel_signs_one(bits[0, li], filt, thr, 0, out, d)
                d += wo
        else:
            for li in range(a - l0, b - l0):
                _pixel_signs_sum(bits, li, n_sum, filt, thr, bits[words - 1, li] if table else 0, popc, out, d)
                d += wo


@njit(**JIT)
def tile_split(n_pos):
    """Return (n_tiles, tile_len) covering n_pos flat positions with tiles of a multiple of 16 positions.

    About DW_TILE each (up to 9/8 of it), equal but the last, and an even count where one fewer tile
    does it: two threads then get the same work (3078 positions: 6 x 528, not 6 x 512 + 16).
    """
    n_tiles = max(1, (n_pos + DW_TILE - 1) // DW_TILE)
    if n_tiles % 2 and n_tiles > 1 and (n_tiles - 1) * (DW_TILE + DW_TILE // 8) >= n_pos:
        n_tiles -= 1
    return n_tiles, ((n_pos + n_tiles - 1) // n_tiles + 15) // 16 * 16


@pkernel
def depthwise_bconv1x1(x, pad_top, pad_left, dw, oh, filt, thr, planes, dst, tabs):
    """Depthwise conv -> sign-pack -> 1x1 binary conv -> pre-pool signs c into dst int32 [N, UH, UW, ceil(O/32)].

    x float32 [N,H,W,C] (padded by pad_top/pad_left virtually), ``Depthwise`` dw (oh output rows), planes
    float32 [N, C, sh, sw, P] zero-initialised scratch (``layout.phase_planes``: each input row is split
    once, only interior cells written; P >= the ``tile_split`` tiles + the taps' reach); the tiles run
    ``dw_any_tile`` on it. Only
    the UH x UW conv pixels the pool reads are stored (dst's shape). filt', thr from ``sign_thresholds``
    (table form when thr has more than one row): bit o of dst[n, oy, ox] is
    c = [sum_w popcount(bits_w XOR filt'[w, o]) >= thr] (see the module docstring); tabs: None or the
    avx2-table variant's ``SignTables`` (``tile_signs``).
    """
    n_img, h = x.shape[0], x.shape[1]
    words = filt.shape[0]
    uh = dst.shape[1]
    row_len = dw.row_len
    n_pos = min(oh, uh) * row_len
    n_tiles, tile_len = tile_split(n_pos)
    xf, pf, dims = flat_planes(x, planes)
    for t in prange(n_img * h):
        split_row(xf, t // h, t % h, pad_top, pad_left, row_len, pf, dims)
    for t in prange(n_img * n_tiles):
        n = t // n_tiles
        l0 = (t % n_tiles) * tile_len
        tile = min(tile_len, (n_pos - l0 + 15) // 16 * 16)  # the last tile: only what is left
        bits = np.zeros((words, tile), np.int32)
        popc = np.empty(filt.shape[1], np.int32)
        dw_any_tile(planes, n, l0, dw, bits)  # the depthwise's sign bits, packed in registers
        tile_signs(bits, l0, row_len, filt, thr, popc, dst, n, tabs)
