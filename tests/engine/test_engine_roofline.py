"""Roofline (engine/roofline.py): MACs per step counted from the graph, calibration ceilings, the join."""

import numpy as np

from hbvpr.engine import EngineModel
from hbvpr.engine.roofline import calibrate, roofline_rows, step_macs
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


def test_calibration_reports_positive_ceilings():
    c = calibrate(seconds_each=0.002)
    assert c["float_mul_add"] > 0 and c["float_fma"] > 0 and c["binary_popcount"] > c["float_mul_add"]
    assert c["binary_amx"] is None or c["binary_amx"] > c["binary_popcount"]


def test_float_ceilings_are_peaks_that_a_register_blocked_kernel_does_not_beat():
    # the ceilings are register-only chains (kernels/simd.py); the conv's register block on L1-resident
    # data is the fastest real float code in the engine, so it must stay below them (an old calibration,
    # a latency-bound loop with loads, measured less than this kernel reaches: a fraction above 1 was possible)
    from numba import njit

    from hbvpr.engine.roofline import _best_gmacs

    from hbvpr.engine.kernels.simd import conv_taps

    @njit(nogil=True)
    def block(x, bases, w, acc, reps):
        for _ in range(reps):
            conv_taps(x, bases, 0, 1, w, 33, 0, acc, 0, 1, 8, 3)

    x = np.linspace(0.5, 1.0, 4096, dtype=np.float32)
    bases = np.arange(8, dtype=np.int64) * 12
    w = np.ones((33, 48), np.float32)
    acc = np.zeros((8, 48), np.float32)
    block(x, bases, w, acc, 1)
    reps = 4000
    kernel_gmacs = _best_gmacs(lambda: block(x, bases, w, acc, reps), reps * 33 * 8 * 48)  # best of 5, thread time
    c = calibrate(seconds_each=0.002)
    assert kernel_gmacs < 1.3 * c["float_fma"], (kernel_gmacs, c)
