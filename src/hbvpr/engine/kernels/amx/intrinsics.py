"""AMX tile intrinsics for numba (LDTILECFG, TILELOADD, TDPBSSD, TILESTORED, TILEZERO, TILERELEASE).

Tiles 0..7 are configured as 16 rows x 64 bytes (``TILE_CONFIG``). Executing a tile instruction
without the OS's permission is SIGILL: callers check ``amx_available()`` first (it requests the
permission with ``arch_prctl(ARCH_REQ_XCOMP_PERM)``); ``HBVPR_AMX=0`` turns the path off.
"""

from __future__ import annotations

import ctypes
import functools
import os
import platform

import numpy as np
from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.core import config as numba_config
from numba.extending import intrinsic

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
def tile_config(typingctx, cfg):
    """Load the 64-byte tile configuration (``LDTILECFG``) from uint8 array cfg."""

    def codegen(context, builder, sig, args):
        arr = context.make_array(sig.args[0])(context, builder, args[0])
        _call(builder, "llvm.x86.ldtilecfg", [_I8.as_pointer()], [builder.bitcast(arr.data, _I8.as_pointer())])
        return context.get_dummy_value()

    return types.none(cfg), codegen


@intrinsic
def tile_release(typingctx):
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


tile_load = _tile_mem("llvm.x86.tileloadd64")  # (tile, array, byte offset, row stride in bytes)
tile_store = _tile_mem("llvm.x86.tilestored64")


@intrinsic
def tile_zero(typingctx, tile):
    t = _literal(tile)
    if t is None:
        return None

    def codegen(context, builder, sig, args):
        _call(builder, "llvm.x86.tilezero", [_I8], [ir.Constant(_I8, t)])
        return context.get_dummy_value()

    return types.none(tile), codegen


@intrinsic
def tile_dpbssd(typingctx, c, a, b):
    """tile c += tile a (int8 [16, 64]) x tile b (VNNI int8 [16, 64]) in int32 (``TDPBSSD``)."""
    ids = [_literal(c), _literal(a), _literal(b)]
    if None in ids:
        return None

    def codegen(context, builder, sig, args):
        _call(builder, "llvm.x86.tdpbssd", [_I8] * 3, [ir.Constant(_I8, v) for v in ids])
        return context.get_dummy_value()

    return types.none(c, a, b), codegen


@intrinsic
def address(typingctx, arr):
    """Return the data address of array arr as int64 (to align tile rows to cache lines)."""

    def codegen(context, builder, sig, args):
        a = context.make_array(sig.args[0])(context, builder, args[0])
        return builder.ptrtoint(a.data, _I64)

    return types.int64(arr), codegen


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
    if numba_config.CPU_NAME not in (None, "host"):  # code built for another CPU (NUMBA_CPU_NAME=haswell)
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


