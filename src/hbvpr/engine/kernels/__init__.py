"""Numba kernels of the engine, one module per op family; the runner calls them through ``kernel_set``.

- ``jit``: JIT flags, the parallel/serial kernel registry (``pkernel``, ``kernel_set``), popcount, ftz;
- ``simd``: explicit 16-lane int32 compares returned as bit masks (LLVM IR intrinsics);
- ``params``: the grouped kernel parameters (named tuples), each documented once;
- ``layout``: padding copies and the depthwise conv's stride-phase planes;
- ``depthwise``, ``conv2d``: the float convolutions in TFLite's float32 summation order;
- ``bconv``: XOR + popcount binary convs (plain, and fused with the following pool) on 32-bit lanes;
- ``popcount_avx2``, ``bconv_table``, ``bconv_avx2``: the AVX2 binary convs (vpshufb nibble tables
  into byte accumulators, LLVM IR register blocks);
- ``variants``: the kernel-variant registry the plan picks each step's kernel from; ``isa``: the build's ISA;
- ``first_stage``: HB-DS's depthwise -> sign -> 1x1 binary conv in one kernel, storing the signs that
  pool1 -> bn2 -> sign needs (popcount thresholds);
- ``epilogue``: the one pool -> [mul] -> [add] -> sign-pack/store tail of every fused kernel, and the
  unfused pool / batch-norm / sign-pack ops;
- ``amx``: the binary conv + pool on AMX int8 tiles.

All kernels take preallocated, C-contiguous outputs and write into them (no allocation in the loops
over pixels, except small scratch rows/tiles per parallel iteration). Batch*rows (or tiles) are split
over threads with ``prange``; every prange kernel also has a serial twin (``kernel_set(False)``). Float
kernels are compiled without fastmath, so every multiply and add rounds on its own in float32 (no FMA
contraction) and each output's sum keeps TFLite's order; loops are vectorized ACROSS output channels or
output pixels, never inside one sum. Bit contract: ``engine/packing.py``.
"""

from . import amx, bconv, bconv_avx2, bconv_table, conv2d, depthwise, epilogue, first_stage, layout, simd
from .depthwise import DW_TILE
from .jit import FLT_LOWEST, FLT_MIN, PARALLEL, SERIAL, kernel_set
from .params import AmxConv, BConvGeom, Depthwise, Epilogue, OutTransform, Pool, epilogue as make_epilogue, out_transform

__all__ = ["AmxConv", "DW_TILE", "FLT_LOWEST", "FLT_MIN", "PARALLEL", "SERIAL", "BConvGeom", "Depthwise", "Epilogue",
           "OutTransform", "Pool", "amx", "bconv", "conv2d", "depthwise", "epilogue", "first_stage", "kernel_set",
           "layout", "make_epilogue", "out_transform", "simd"]
