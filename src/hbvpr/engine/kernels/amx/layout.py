"""AMX data layouts: +-1 int8 VNNI filter tiles, the unpacked +-1 int8 input, and which convs qualify.

Input layout (stride 1 only): the packed input [N, Hp, Wp, words] (already padded with zero words = +1)
is unpacked into int8 ``x_i8`` [N, P, L] with x_i8[n, 0, (y*Wp + x)*C + c] = +-1 (P = 2 adds a copy
shifted by 32 bytes, see ``parity_split``). For a fixed kernel row ky the patch of output pixel
m = y*Wp + x, (kx, c) in order, is the contiguous run of KW*C bytes at (m + ky*Wp)*C, and consecutive m
are C bytes apart: one tile load with row stride C reads 16 pixels' 64-byte chunk j of that run (an
implicit GEMM, no im2col). Pixels with x >= OW read into the next row and are discarded. The last chunk
of a run may be short: its filter rows beyond the run are zero, so the extra input bytes (inside the
buffer's slack) add 0.

Filter layout ``amx_filter``: int8 [O/32, KH, J, 2, 16, 64] with
B[p, ky, j, h, r, 4*n + q] = w[32*p + 16*h + n, ky, k] for k = 64*j + 4*r + q < KW*C (else 0), the
VNNI order TDPBSSD expects.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from ..jit import JIT, pkernel
from ..layout import aligned_zeros  # noqa: F401  (re-exported: amx.aligned_zeros)
from .intrinsics import TILE_K, TILE_M, TILE_N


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


band_blocks_jit = njit(**JIT)(_band_blocks)


def _byte_table() -> np.ndarray:
    """Return int64 [256]: the 8 +-1 int8 values of a byte's bits (LSB first, bit 1 -> -1), packed little-endian."""
    bits = (np.arange(256)[:, None] >> np.arange(8)) & 1
    return np.ascontiguousarray((1 - 2 * bits).astype(np.int8)).view(np.int64).reshape(256)


BYTE_TABLE = _byte_table()


@pkernel
def unpack_pm1(x_bits, c, table, out):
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


