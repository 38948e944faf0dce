"""The AMX variant's step: unpack the packed input to +-1 int8, then the fused conv + pool on tiles."""

from __future__ import annotations

import numpy as np

from ..jit import bind
from ..params import AmxConv, out_transform
from .intrinsics import TILE_CONFIG
from .layout import BYTE_TABLE, aligned_zeros, amx_filter, parity_split, unpacked_length


def build(k, job):
    """Return the run() of a pooled ``variants.BConvJob`` on AMX tiles (kernel set k; q = K - 2*popc)."""
    c_in, (kh, kw) = job.c_in, (job.geom.kh, job.geom.kw)
    tiles = amx_filter(job.filter_bits, c_in)
    b_tiles = aligned_zeros(tiles.shape, np.int8)  # tile loads want 64-byte-aligned rows
    b_tiles[...] = tiles
    batch, hp, wp, _ = job.x.shape
    pp = job.pool
    length = -(-unpacked_length(hp, wp, c_in, kh, kw, pp.in_h, pp.fh, pp.sh, pp.pad_top, pp.oh) // 64) * 64
    x_i8 = aligned_zeros((batch, 2 if parity_split(c_in) else 1, length), np.int8)
    conv = AmxConv(b_tiles, TILE_CONFIG, wp, c_in, kh)
    tr = out_transform(*job.transform, q_scale=-1, q_offset=kh * kw * c_in)
    unpack = bind(k.unpack_pm1, job.x, c_in, BYTE_TABLE, x_i8)
    fused = bind(k.amx_bconv_pool, x_i8, conv, tr, pp, job.ep)

    def run():
        unpack()
        fused()
    return run
