"""The AMX int8-tile binary conv (engine/kernels/amx) gives exactly the popcount kernels' and the naive results."""

import os
import subprocess
import sys

import numpy as np
import pytest

import naive
from hbvpr.engine import EngineModel
from hbvpr.engine.kernels import amx
from hbvpr.ir import EngineGraph, Op

RNG = np.random.default_rng(11)


def _f(*shape, scale=1.0):
    return (RNG.standard_normal(shape) * scale).astype(np.float32)


def _bconv(name, o, k, cin, padding="SAME", act="NONE"):
    return Op("bconv2d", name, "rest", {"channels_in": cin, "stride": [1, 1], "padding": padding,
                                        "pad_values": 1, "activation": act},
              {"filter_bits": naive.quantize(_f(o, k, k, cin)), "post_multiplier": _f(o), "post_bias": _f(o)})


def _tail_graph(cin, o, k, padding, pool, act, size=(17, 19)):
    """quantize -> k x k bconv (cin -> o) -> pool -> bn -> quantize -> 3x3 bconv (o -> 32) -> 2x2 pool."""
    f, s, pad = pool
    ops = [Op("quantize", "q1", "rest"), _bconv("conv_a", o, k, cin, padding, act),
           Op("max_pool2d", "pool_a", "rest", {"filter": [f, f], "stride": [s, s], "padding": pad}),
           Op("mul", "bn_mul", "rest", arrays={"constant": np.abs(_f(o)) * 0.1 + 0.01}),
           Op("add", "bn_add", "rest", arrays={"constant": _f(o)}), Op("quantize", "q2", "rest"),
           _bconv("conv_b", 32, 3, o),
           Op("max_pool2d", "pool_b", "rest", {"filter": [2, 2], "stride": [2, 2], "padding": "VALID"})]
    return EngineGraph("amx-tail", (*size, cin), ops)


needs_amx = pytest.mark.skipif(not amx.amx_available(), reason="no AMX tiles on this CPU/OS")


@needs_amx
@pytest.mark.parametrize("cin,o,k,padding,pool,act", [
    (96, 64, 5, "SAME", (2, 2, "VALID"), "NONE"),   # HB conv2-like: Cin % 64 == 32 (parity-split tiles)
    (64, 32, 3, "SAME", (3, 2, "SAME"), "RELU"),    # aligned rows, overlapping SAME pool, clamped output
    (40, 96, 3, "VALID", (3, 2, "VALID"), "NONE"),  # Cin % 8 == 0 only (unaligned rows, padded words)
    (8, 32, 1, "VALID", (2, 1, "SAME"), "RELU6"),   # one short chunk per kernel row
])
@pytest.mark.parametrize("threads", [1, 2])
def test_amx_plan_equals_popcount_plan_and_naive(cin, o, k, padding, pool, act, threads):
    graph = _tail_graph(cin, o, k, padding, pool, act)
    x = RNG.standard_normal((3, *graph.input_shape)).astype(np.float32)
    ref = naive.run_graph(graph, x)[-1]
    on = EngineModel(graph, threads=threads, use_amx=True)
    off = EngineModel(graph, threads=threads, use_amx=False)
    got = on.forward(x)
    assert np.array_equal(got, ref)
    assert np.array_equal(off.forward(x), ref)
    assert np.array_equal(on.forward(x[1:2]), ref[1:2])  # batch 1: pooled rows split over threads
    assert on._plans and all([s.amx for s in plan.steps] == [False, True, True] for plan in on._plans.values())
    assert not any(s.amx for plan in off._plans.values() for s in plan.steps)


def test_amx_supports_only_stride_1_cin_mult_8_o_mult_32_and_clean_padding_bits():
    fb = naive.quantize(_f(64, 3, 3, 40))
    assert amx.amx_supports(fb, 40, [1, 1])
    assert not amx.amx_supports(fb, 40, [2, 2])
    assert not amx.amx_supports(naive.quantize(_f(48, 3, 3, 40)), 40, [1, 1])  # O % 32
    assert not amx.amx_supports(naive.quantize(_f(64, 3, 3, 36)), 36, [1, 1])  # Cin % 8
    dirty = fb.copy()
    dirty[5, 1, 2, 1] |= np.int32(1 << 30)  # a bit of channel 62 >= Cin = 40
    assert not amx.amx_supports(dirty, 40, [1, 1])


def test_amx_filter_layout_is_the_vnni_order_of_the_signs():
    o, kh, kw, cin = 64, 2, 3, 24
    fb = naive.quantize(_f(o, kh, kw, cin))
    w = naive.unpack(fb, cin).astype(np.int8)  # [O, KH, KW, Cin] of +-1
    tiles = amx.amx_filter(fb, cin)
    run = kw * cin
    n_chunks = -(-run // 64)
    assert tiles.shape == (o // 32, kh, n_chunks, 2, 16, 64) and tiles.dtype == np.int8
    rows = w.reshape(o, kh, run)
    for p in range(o // 32):
        for ky in range(kh):
            for j in range(n_chunks):
                for h in range(2):
                    for r in range(16):
                        for n in range(16):
                            for q in range(4):
                                k = 64 * j + 4 * r + q
                                want = rows[32 * p + 16 * h + n, ky, k] if k < run else 0
                                assert tiles[p, ky, j, h, r, 4 * n + q] == want


@pytest.mark.parametrize("c,planes", [(96, 2), (64, 1), (8, 1)])
def test_unpack_writes_signs_and_the_shifted_plane(c, planes):
    from hbvpr.engine.kernels import SERIAL

    x_bits = naive.quantize(_f(2, 4, 5, c))
    length = 4 * 5 * c + 128
    out = np.zeros((2, planes, length), np.int8)
    SERIAL["unpack_pm1"](x_bits, c, amx.BYTE_TABLE, out)
    signs = naive.unpack(x_bits, c).astype(np.int8).reshape(2, -1)
    assert np.array_equal(out[:, 0, :signs.shape[1]], signs)
    assert not out[:, 0, signs.shape[1]:].any()
    if planes == 2:
        assert np.array_equal(out[:, 1, :-32], out[:, 0, 32:])


def test_hbvpr_amx_0_turns_the_path_off():
    code = "from hbvpr.engine.kernels import amx; print(amx.amx_available())"
    env = {**os.environ, "HBVPR_AMX": "0"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
