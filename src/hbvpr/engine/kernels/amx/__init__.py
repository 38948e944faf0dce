"""Binary convolution on Intel AMX int8 tiles (Sapphire Rapids and later), exact, with a +-1 int8 layout.

``intrinsics``: the tile instructions and ``amx_available()``; ``layout``: filter tiles, the unpacked
input and ``amx_supports``; ``bconv_pool``: the fused binary conv + pool kernel (its epilogue is
``kernels/epilogue.py``, shared with the popcount kernels).
"""

from .bconv_pool import amx_bconv_pool
from .intrinsics import TILE_CONFIG, TILE_K, TILE_M, TILE_N, amx_available
from .layout import BYTE_TABLE, aligned_zeros, amx_filter, amx_supports, parity_split, unpack_pm1, unpacked_length

__all__ = ["BYTE_TABLE", "TILE_CONFIG", "TILE_K", "TILE_M", "TILE_N", "aligned_zeros", "amx_available",
           "amx_bconv_pool", "amx_filter", "amx_supports", "parity_split", "unpack_pm1", "unpacked_length"]
