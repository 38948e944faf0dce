"""Roofline (engine/roofline.py): MACs per step counted from the graph, calibration ceilings, the join."""

import platform

import numpy as np
import pytest

from hbvpr.engine import EngineModel
from hbvpr.engine.kernels.isa import build_isa, register_file
from hbvpr.engine.kernels.peaks import byte_chains, float_chains, int32_chains
from hbvpr.engine.roofline import POPCOUNT_METHODS, calibrate, ceiling_warnings, roofline_rows, step_macs
from hbvpr.formats import load_model
from test_engine_runner import floppy_like


def test_step_macs_of_the_papers_networks_by_hand(lce_model_path):
    hb = step_macs(load_model(lce_model_path("HB12-FN")))
    # depthwise 55x55x36 outputs x 11x11 taps; 1x1 bconv 55x55x96 x 36; conv2 27x27x256 x 5x5x96; conv3 13x13x256 x 3x3x256
    assert [(s["float_macs"], s["binary_macs"]) for s in hb] == [
        (55 * 55 * 36 * 121, 55 * 55 * 96 * 36), (0, 0), (0, 27 * 27 * 256 * 25 * 96), (0, 13 * 13 * 256 * 9 * 256)]
    assert [s["ceiling"] for s in hb][0] == "float_mul_add"
    fn = step_macs(load_model(lce_model_path("FloppyNet"), use_amx=False))
    assert fn[0]["float_macs"] == 55 * 55 * 96 * 11 * 11 * 3 == 105_415_200
    assert fn[0]["ceiling"] == "float_fma"  # +-1 weights: the exact-products FMA kernel
    assert [s["ceiling"] for s in fn[2:]] == ["binary_popcount"] * 2


def test_roofline_rows_join_times_and_ceilings():
    model = EngineModel(floppy_like())
    model.forward(np.zeros((2, *model.input_shape), np.float32))
    macs = step_macs(model)
    per_layer = [{"name": s["name"], "ms": 2.0} for s in macs]
    rows = roofline_rows(macs, per_layer, {"float_fma": 10.0, "binary_popcount": 100.0, "float_mul_add": 5.0}, 2)
    conv = rows[0]
    assert conv["kind"] == "float" and conv["macs"] == 2 * macs[0]["float_macs"]
    assert conv["gmacs"] == conv["macs"] / 2e6 and conv["fraction"] == conv["gmacs"] / 10.0
    assert rows[1]["macs"] == 0 and rows[1]["fraction"] is None


def test_calibration_reports_every_ceiling_and_the_best_popcount_method():
    c = calibrate(seconds_each=0.002)
    assert c["float_mul_add"] > 0 and c["float_fma"] > 0
    measured = [k for k in POPCOUNT_METHODS if c[k] is not None]
    assert all(c[k] > 0 for k in measured)
    # the table mix is measured on x86 builds with AVX2 only; the other three everywhere
    assert set(POPCOUNT_METHODS) - set(measured) == (set() if build_isa() in ("avx2", "avx512", "avx512-amx")
                                                     else {"binary_popcount_table"})
    assert c["binary_popcount"] == max(c[k] for k in measured)  # the best method, not the kernel's own
    assert c["binary_amx"] is None or c["binary_amx"] > 0


def test_calibration_chains_fit_the_register_file():
    rf = register_file()
    assert (rf.count, rf.bits) == {"avx512": (32, 512), "avx512-amx": (32, 512), "avx2": (16, 256),
                                   "neon": (32, 128)}.get(build_isa(), (rf.count, rf.bits))
    assert float_chains() + 2 <= rf.count  # the chains plus the constants a and b
    assert byte_chains() <= rf.count // 2 and int32_chains() <= rf.count // 2
    assert float_chains() >= 8  # FMA latency 4 on 2 pipes (Zen 3, Intel): 8 chains in flight


@pytest.mark.skipif(platform.machine().lower() not in ("x86_64", "amd64"), reason="x86 assembly")
def test_float_calibration_loops_keep_every_chain_in_registers():
    # 16 chains of 16-lane values need 32 ymm on AVX2 (16 exist): the old loop spilled and measured float_fma
    # below float_mul_add; the loops now use native vectors, so nothing between the first and last vector
    # instruction of the loop moves a vector to or from the stack
    from numba import njit

    from hbvpr.engine.kernels.peaks import peak_chains

    for fused, op in ((1, "vfmadd"), (0, "vmulps")):
        f = njit(lambda reps: peak_chains(reps, fused))  # not cached: its assembly can be inspected
        f(1)
        lines = f.inspect_asm(f.signatures[0]).splitlines()
        at = [i for i, line in enumerate(lines) if op in line]
        assert len(at) >= float_chains(), (fused, len(at))
        assert not any("(%rsp)" in line and "mm" in line for line in lines[at[0]:at[-1]]), fused  # no vector spill


def test_implausible_ceilings_are_warnings():
    c = {"float_fma": 22.7, "float_mul_add": 44.1, "binary_popcount": 300.0}
    rows = [("FloppyNet", 1, [{"name": "conv1", "fraction": 1.829, "ceiling": "float_fma", "ceiling_gmacs": 22.7},
                              {"name": "conv3", "fraction": 1.03, "ceiling": "binary_popcount",
                               "ceiling_gmacs": 300.0}]),
            ("FloppyNet", 2, [{"name": "conv1", "fraction": 1.6, "ceiling": "float_fma", "ceiling_gmacs": 22.7}])]
    w = ceiling_warnings(c, rows, "avx2")
    # conv3 is within the noise allowance; 2-thread rows are not judged (the ceilings are per thread)
    assert len(w) == 2 and "float_fma 22.7" in w[0] and "conv1 at 182.9%" in w[1]
    assert ceiling_warnings(c, [], "neon") == []  # no claim about FMA vs mul+add off x86
    assert ceiling_warnings({"float_fma": 48.0, "float_mul_add": 44.0}, rows[1:], "avx2") == []


def test_float_ceilings_are_peaks_that_a_register_blocked_kernel_does_not_beat():
    # the ceilings are register-only chains (kernels/peaks.py); the conv's register block (this ISA's PIX x VECS)
    # on L1-resident data is the fastest real float code in the engine (FMA, loads, broadcasts), so it must not
    # beat the FMA ceiling by more than timer noise
    from numba import njit

    from hbvpr.engine.kernels.conv2d import PIX, VECS
    from hbvpr.engine.kernels.simd import LANES, conv_taps
    from hbvpr.engine.roofline import _best_gmacs

    @njit(nogil=True)
    def block(x, bases, w, acc, reps):
        for _ in range(reps):
            conv_taps(x, bases, 0, 1, w, 33, 0, acc, 0, 1, PIX, VECS)

    x = np.linspace(0.5, 1.0, 4096, dtype=np.float32)
    bases = np.arange(PIX, dtype=np.int64) * 12
    w = np.ones((33, VECS * LANES), np.float32)
    acc = np.zeros((PIX, VECS * LANES), np.float32)
    block(x, bases, w, acc, 1)
    reps = 4000
    kernel_gmacs = _best_gmacs(lambda: block(x, bases, w, acc, reps), reps * 33 * PIX * VECS * LANES)
    c = calibrate(seconds_each=0.002)
    assert kernel_gmacs < 1.15 * c["float_fma"], (kernel_gmacs, c)  # best of 5 each, thread time; shared machine


def test_best_of_keeps_each_ceilings_peak_and_refit_recomputes_fractions():
    from hbvpr.engine.roofline import best_of, refit

    start = {"float_fma": 40.0, "binary_popcount": 500.0, "binary_amx": None}
    end = {"float_fma": 52.0, "binary_popcount": 480.0, "binary_amx": None}
    best = best_of(start, end)
    assert best == {"float_fma": 52.0, "binary_popcount": 500.0, "binary_amx": None}
    rows = [{"ceiling": "float_fma", "gmacs": 41.6, "ceiling_gmacs": 40.0, "fraction": 1.04},
            {"ceiling": "binary_popcount", "gmacs": 400.0, "ceiling_gmacs": 500.0, "fraction": 0.8},
            {"ceiling": None, "gmacs": None, "ceiling_gmacs": None, "fraction": None}]
    refit(rows, best)
    assert [r["ceiling_gmacs"] for r in rows] == [52.0, 500.0, None]
    assert rows[0]["fraction"] == pytest.approx(0.8) and rows[1]["fraction"] == pytest.approx(0.8)
    assert rows[2]["fraction"] is None
