"""Roofline of the engine: MACs per plan step (from the graph) and this CPU's measured ceilings.

``step_macs(model)``: per step of the batch-1 plan (the names ``layer_times()`` reports), the float and
binary multiply-accumulates per image:

- ``conv2d``: OH*OW*O*KH*KW*I float MACs; ``depthwise_conv2d``: OH*OW*C*M*KH*KW float MACs;
- ``bconv2d``: OH*OW*O*KH*KW*Cin binary MACs (one XNOR-popcount bit, or one +-1 int8 product on AMX);
- pooling, batch norm and sign-packing: 0 (they are memory-bound epilogues).

``calibrate()`` times tiny register-only loops once (~50 ms, ``kernels/peaks.py``) and returns the arithmetic
ceilings in G MAC/s on one thread, each loop sized for the build's register file (``isa.register_file``: as
many native-width chains as fit without spilling, enough to keep every port busy):
``float_mul_add`` (a multiply then an add per MAC: the order-keeping float kernels, depthwise and conv),
``float_fma`` (one FMA per MAC: the exact-products float conv, ``kernels/conv2d.py``), ``binary_popcount``
(XOR + popcount + add, the best of three methods, each also reported: ``binary_popcount_lanes`` a popcount
per int32 lane, VPOPCNTD on AVX-512 VPOPCNTDQ; ``binary_popcount_bytes`` per-byte counts summed once per 31
steps, Mula's vpshufb nibble table + vpsadbw on AVX2, ``cnt`` on NEON; ``binary_popcount_hs`` Harley-Seal
carry-save adders over L1-resident vectors; ``binary_popcount_table`` on x86 builds with AVX2: the
``avx2-table`` kernels' own lookup mix, ``popcount_avx2.peak_table_popc``, None elsewhere) and ``binary_amx`` (TDPBSSD, 16x16x64 int8 MACs per
instruction; None without AMX). They are peaks: no memory traffic (Harley-Seal: L1 loads only), so a step's
fraction of them is how far its arithmetic is from this CPU's limit. ``ceiling_warnings`` names the
implausible ones (a step above 100% + ``NOISE``; an FMA slower than a multiply plus an add where the
hardware issues both at the same rate): the benchmark and the study print them as warnings.
"""

from __future__ import annotations

import functools
import time

import numpy as np
from numba import njit

from .kernels import amx
from .kernels.amx.intrinsics import tile_config, tile_dpbssd, tile_load, tile_release, tile_store, tile_zero
from .kernels.conv2d import products_exact
from .kernels.jit import JIT
from .kernels.isa import register_file
from .kernels.layout import aligned_zeros
from .kernels.peaks import (BYTE_STEPS, HS_VECTORS, byte_chains, float_chains, int32_chains, peak_chains,
                            peak_popcount, peak_popcount_bytes, peak_popcount_hs)

POPCOUNT_METHODS = ("binary_popcount_lanes", "binary_popcount_bytes", "binary_popcount_hs", "binary_popcount_table")

NOISE = 0.05  # a step may exceed its ceiling by this much (clock and timer noise) before it is a warning
FMA_ISAS = ("avx512-amx", "avx512", "avx2")  # FMA issues at the rate of a multiply plus an add (2 per cycle)

__all__ = ["FMA_ISAS", "NOISE", "POPCOUNT_METHODS", "calibrate", "ceiling_warnings", "ceilings", "roofline_rows",
           "step_macs"]


@njit(**JIT)
def _fma_chains(reps):
    return peak_chains(reps, 1)


@njit(**JIT)
def _mul_add_chains(reps):
    return peak_chains(reps, 0)


@njit(**JIT)
def _popcount_chains(reps):
    return peak_popcount(reps)


@njit(**JIT)
def _popcount_bytes(blocks):
    return peak_popcount_bytes(blocks)


@njit(**JIT)
def _popcount_hs(words, blocks):
    return peak_popcount_hs(words, blocks)


@njit(**JIT)
def _amx_dots(a, b, c, cfg, reps):
    """reps x 4 TDPBSSD on tiles 0..3 (A tiles 4, 5 and B tiles 6, 7 loaded once), C stored into c."""
    tile_config(cfg)
    tile_zero(0)
    tile_zero(1)
    tile_zero(2)
    tile_zero(3)
    tile_load(4, a, np.int64(0), np.int64(64))
    tile_load(5, a, np.int64(1024), np.int64(64))
    tile_load(6, b, np.int64(0), np.int64(64))
    tile_load(7, b, np.int64(1024), np.int64(64))
    for _ in range(reps):
        tile_dpbssd(0, 4, 6)
        tile_dpbssd(1, 4, 7)
        tile_dpbssd(2, 5, 6)
        tile_dpbssd(3, 5, 7)
    tile_store(0, c, np.int64(0), np.int64(64))
    tile_release()


def _best_gmacs(run, macs: float, tries: int = 5) -> float:
    """Best of ``tries`` timed calls of run() doing ``macs`` MACs, in G MAC/s (thread CPU time)."""
    best = None
    for _ in range(tries):
        t0 = time.thread_time_ns()
        run()
        dt = time.thread_time_ns() - t0
        best = dt if best is None or dt < best else best
    return macs / max(best, 1) if best else float("nan")


def _table_ceiling(seconds_each: float) -> float | None:
    """G MAC/s of the avx2-table lookup mix (``popcount_avx2.peak_table_popc``); None off x86 AVX2 builds."""
    from .kernels.isa import build_isa

    if build_isa() not in ("avx2", "avx512", "avx512-amx"):
        return None
    from .kernels.popcount_avx2 import PEAK_MACS_PER_REP, run_peak_table_popc

    run_peak_table_popc(1)
    n = max(1, int(seconds_each * 1e12 / PEAK_MACS_PER_REP))
    return _best_gmacs(lambda: run_peak_table_popc(n), float(PEAK_MACS_PER_REP) * n)


def calibrate(seconds_each: float = 0.002) -> dict:
    """Return this CPU's single-thread ceilings in G MAC/s (see module docstring), measured now."""
    rf = register_file()
    words = aligned_zeros((HS_VECTORS * rf.bits // 8,), np.uint8)
    words[:] = np.random.default_rng(0).integers(0, 256, words.size, dtype=np.uint8)
    _fma_chains(1), _mul_add_chains(1), _popcount_chains(1), _popcount_bytes(1), _popcount_hs(words, 1)  # compile
    per_float = float(float_chains() * rf.f32_lanes)  # MACs per loop step of the float chains
    per_lanes = float(int32_chains() * rf.bits)  # binary MACs per step of the int32-lane popcount
    per_block = float(byte_chains() * rf.bits * BYTE_STEPS)  # binary MACs per block of the byte method
    n_float = max(1, int(seconds_each * 1e11 / per_float))  # ~seconds_each at 100 G MAC/s
    n_mul = max(1, n_float // 2)
    n_lanes = max(1, int(seconds_each * 1e12 / per_lanes))  # ... at 1 T binary MAC/s
    n_block = max(1, int(seconds_each * 1e12 / per_block))
    n_hs = max(1, int(seconds_each * 1e12 / (16 * rf.bits)))
    out = {
        "float_mul_add": _best_gmacs(lambda: _mul_add_chains(n_mul), per_float * n_mul),
        "float_fma": _best_gmacs(lambda: _fma_chains(n_float), per_float * n_float),
        "binary_popcount_lanes": _best_gmacs(lambda: _popcount_chains(n_lanes), per_lanes * n_lanes),
        "binary_popcount_bytes": _best_gmacs(lambda: _popcount_bytes(n_block), per_block * n_block),
        "binary_popcount_hs": _best_gmacs(lambda: _popcount_hs(words, n_hs), 16.0 * rf.bits * n_hs),
        "binary_popcount_table": _table_ceiling(seconds_each),
        "binary_amx": None,
    }
    out["binary_popcount"] = max(out[k] for k in POPCOUNT_METHODS if out[k] is not None)
    if amx.amx_available():
        a = amx.aligned_zeros((2048,), np.int8)
        b = amx.aligned_zeros((2048,), np.int8)
        c = amx.aligned_zeros((256,), np.int32)
        a[...] = 1
        b[...] = -1
        _amx_dots(a, b, c, amx.TILE_CONFIG, 1)
        n = max(1, int(seconds_each * 4e12 / (4 * 16384)))
        out["binary_amx"] = _best_gmacs(lambda: _amx_dots(a, b, c, amx.TILE_CONFIG, n), 4.0 * 16384 * n)
    return out


@functools.lru_cache(maxsize=1)
def _ceilings_cached() -> tuple:
    return tuple(calibrate().items())


def ceilings() -> dict:
    """``calibrate()``, measured once per process (the benchmark's start-up calibration; ``best_of`` merges its end one)."""
    return dict(_ceilings_cached())


def best_of(*runs: dict) -> dict:
    """Return per ceiling the highest of several ``calibrate()`` results (None where all are None).

    A ceiling is a peak: another process or a busy host during one calibration only lowers it, so the
    benchmark calibrates before and after its timing and keeps the higher value of each.
    """
    out = {}
    for key in runs[0]:
        vals = [r[key] for r in runs if r.get(key) is not None]
        out[key] = max(vals) if vals else None
    return out


def refit(rows: list[dict], ceilings_gmacs: dict) -> None:
    """Set each ``roofline_rows`` row's ceiling_gmacs and fraction from ceilings_gmacs (in place)."""
    for row in rows:
        ceil = ceilings_gmacs.get(row["ceiling"]) if row["ceiling"] else None
        row["ceiling_gmacs"] = ceil
        row["fraction"] = row["gmacs"] / ceil if row["gmacs"] and ceil else None


def _op_macs(op, shape_in, shape_out) -> tuple[int, int]:
    """(float MACs, binary MACs) of one op per image, from its input/output shapes [H, W, C]."""
    oh, ow = int(shape_out[0]), int(shape_out[1])
    if op.kind == "conv2d":
        o, kh, kw, ci = op.arrays["weights"].shape
        return oh * ow * o * kh * kw * ci, 0
    if op.kind == "depthwise_conv2d":
        kh, kw, cm = op.arrays["weights"].shape
        return oh * ow * cm * kh * kw, 0
    if op.kind == "bconv2d":
        o, kh, kw, _ = op.arrays["filter_bits"].shape
        return 0, oh * ow * o * kh * kw * int(op.params["channels_in"])
    return 0, 0


def step_macs(model) -> list[dict]:
    """Per step of ``model``'s batch-1 plan: {name, float_macs, binary_macs, ceiling} per image.

    ``ceiling`` names the ``calibrate()`` entry the step's arithmetic runs on (None: no MACs).
    """
    plan = model._plan(1, parallel=False, worker=0)
    graph = model.graph
    shapes = [tuple(graph.input_shape)] + [tuple(s) for s in graph.validate()]
    by_name = {op.name: i for i, op in enumerate(graph.ops)}
    rows = []
    for step in plan.steps:
        f = b = 0
        ceiling = None
        for name in step.name.split("+"):
            i = by_name[name]
            op = graph.ops[i]
            fm, bm = _op_macs(op, shapes[i], shapes[i + 1])
            f, b = f + fm, b + bm
            if op.kind == "conv2d":
                ceiling = "float_fma" if products_exact(op.arrays["weights"]) else "float_mul_add"
            elif op.kind == "depthwise_conv2d":
                ceiling = "float_mul_add"
            elif op.kind == "bconv2d" and ceiling is None:
                ceiling = "binary_amx" if step.amx else "binary_popcount"
        rows.append({"name": step.name, "float_macs": f, "binary_macs": b, "ceiling": ceiling})
    return rows


def roofline_rows(macs: list[dict], per_layer_ms: list[dict], ceilings: dict, batch: int = 1) -> list[dict]:
    """Join step MACs with measured per-step times (ms for the whole batch): achieved G MAC/s and fraction.

    Returns [{name, macs, kind ("float"/"binary"/None), other_macs, ms, gmacs, ceiling, ceiling_gmacs,
    fraction}]: ``macs`` of the step's ceiling kind (float where the step has a float conv), ``other_macs``
    of the other kind (HB-DS's first step also runs the 1x1 binary conv); G MAC/s counts ``macs`` only.
    """
    ms_by_name = {row["name"]: row["ms"] for row in per_layer_ms}
    out = []
    for step in macs:
        ms = ms_by_name.get(step["name"])
        kind = "float" if step["float_macs"] else "binary" if step["binary_macs"] else None
        total = (step["float_macs"] if kind == "float" else step["binary_macs"]) * batch
        other = step["binary_macs"] * batch if kind == "float" else 0
        gmacs = total / (ms * 1e6) if ms and total else None
        ceil = ceilings.get(step["ceiling"]) if step["ceiling"] else None
        out.append({"name": step["name"], "macs": total, "kind": kind, "other_macs": other, "ms": ms, "gmacs": gmacs,
                    "ceiling": step["ceiling"], "ceiling_gmacs": ceil,
                    "fraction": gmacs / ceil if gmacs and ceil else None})
    return out


def ceiling_warnings(ceilings: dict, rows: list[tuple[str, int, list[dict]]], isa: str) -> list[str]:
    """Return the implausible ceilings as warning lines (empty: all plausible).

    ceilings: ``calibrate()``; rows: (model, threads, roofline_rows(...)) per engine setting; isa:
    ``isa.build_isa()``. Implausible: on an FMA ISA float_fma < 0.9 x float_mul_add (an FMA issues at
    least as fast as a multiply plus an add there, so the FMA loop spilled or ran at a lower clock), and a
    1-thread step above (1 + NOISE) x its ceiling (the ceiling is under-measured, or the clock was higher
    during the step than during the calibration).
    """
    out = []
    fma, mul_add = ceilings.get("float_fma"), ceilings.get("float_mul_add")
    if isa in FMA_ISAS and fma and mul_add and fma < 0.9 * mul_add:
        out.append(f"WARNING: ceiling float_fma {fma:.1f} G MAC/s < 0.9 x float_mul_add {mul_add:.1f}: on {isa} an "
                   "FMA issues as fast as a multiply plus an add, so the FMA calibration is under-measured")
    for model, threads, steps in rows:
        for st in steps:
            if threads == 1 and st.get("fraction") and st["fraction"] > 1 + NOISE:
                out.append(f"WARNING: {model} step {st['name']} at {100 * st['fraction']:.1f}% of its ceiling "
                           f"{st['ceiling']} ({st['ceiling_gmacs']:.1f} G MAC/s): above 100% + {NOISE:.0%} noise, "
                           "so that ceiling is under-measured (or the clock was higher than during the calibration)")
    return out
