"""The fused execution plan (engine/runner.py) on synthetic graphs equals the naive op-by-op run."""

import numpy as np
import pytest

import naive
from hbvpr.engine import EngineModel
from hbvpr.ir import EngineGraph, Op
from hbvpr.engine.runner import Plan
from hbvpr.errors import HbvprError

RNG = np.random.default_rng(7)


def _f(*shape, scale=1.0):
    return (RNG.standard_normal(shape) * scale).astype(np.float32)


def _bconv(name, o, k, cin, padding="SAME", stride=1, stage="rest", act="NONE", random_mb=False):
    fb = naive.quantize(_f(o, k, k, cin))
    mult = _f(o) if random_mb else np.ones(o, np.float32)
    bias = _f(o) if random_mb else np.zeros(o, np.float32)
    return Op("bconv2d", name, stage, {"channels_in": cin, "stride": [stride, stride], "padding": padding,
                                       "pad_values": 1, "activation": act},
              {"filter_bits": fb, "post_multiplier": mult, "post_bias": bias})


def _pool(name, f=2, s=2, padding="VALID"):
    return Op("max_pool2d", name, "rest", {"filter": [f, f], "stride": [s, s], "padding": padding})


def _bn(name, c, scale=0.1):
    return [Op("mul", f"{name}_mul", "rest", arrays={"constant": np.abs(_f(c)) * scale + 0.01}),
            Op("add", f"{name}_add", "rest", arrays={"constant": _f(c)})]


def _q(name, stage="rest"):
    return Op("quantize", name, stage)


def hb_like(d=3, size=47, c2=40, c3=70):
    """A small HB-DS network: every fused pattern of the real ones, odd sizes, Cin not multiple of 32."""
    ops = [Op("depthwise_conv2d", "conv1_dw", "first", {"stride": [4, 4], "padding": "VALID", "depth_multiplier": d},
              {"weights": _f(11, 11, 3 * d), "bias": _f(3 * d)}),
           _q("conv1_sign", "first"), _bconv("conv1", c2, 1, 3 * d, "VALID", stage="first"),
           _pool("pool1"), *_bn("bn2", c2), _q("conv2_sign"), _bconv("conv2", c3, 5, c2),
           _pool("pool2", 3, 2, "SAME"), *_bn("bn3", c3, 0.02), _q("conv3_sign"),
           _bconv("conv3", 33, 3, c3, random_mb=True, act="RELU"), _pool("pool3")]
    return EngineGraph("hb-like", (size, size, 3), ops)


def floppy_like(size=39):
    ops = [Op("conv2d", "conv1", "first", {"stride": [4, 4], "padding": "VALID"},
              {"weights": np.sign(_f(24, 11, 11, 3)).astype(np.float32), "bias": _f(24)}),
           _pool("pool1"), *_bn("bn2", 24, 0.05), _q("conv2_sign"), _bconv("conv2", 64, 5, 24),
           _pool("pool2"), *_bn("bn3", 64, 0.01), _q("conv3_sign"), _bconv("conv3", 40, 3, 64, stride=2)]
    return EngineGraph("floppy-like", (size, size, 3), ops)


def odd_chain():
    """Unfused paths: bare depthwise (SAME), mul without add, add alone, pool then quantize, bconv alone."""
    ops = [Op("depthwise_conv2d", "dw", "first", {"stride": [2, 2], "padding": "SAME", "depth_multiplier": 2},
              {"weights": _f(3, 3, 8), "bias": _f(8)}),
           Op("mul", "m", "rest", arrays={"constant": _f(8)}),
           Op("add", "a", "rest", arrays={"constant": _f(8)}),
           _pool("p", 3, 1, "SAME"), _q("q"), _bconv("bc", 20, 3, 8, "VALID", random_mb=True, act="RELU6"),
           Op("add", "a2", "rest", arrays={"constant": _f(20)}),
           Op("depthwise_conv2d", "dw2", "rest", {"stride": [1, 1], "padding": "VALID", "depth_multiplier": 1},
              {"weights": _f(2, 2, 20), "bias": _f(20)}),
           _q("q2"), _bconv("bc2", 9, 1, 20, "VALID")]
    return EngineGraph("odd", (21, 18, 4), ops)


def dw_quant_then_conv():
    """depthwise + quantize fused, then a 3x3 bconv (not 1x1: no first-stage bconv fusion)."""
    ops = [Op("depthwise_conv2d", "dw", "first", {"stride": [1, 1], "padding": "SAME", "depth_multiplier": 11},
              {"weights": _f(3, 3, 33), "bias": _f(33)}),
           _q("q", "first"), _bconv("bc", 16, 3, 33, "SAME", stage="first")]
    return EngineGraph("dwq", (9, 10, 3), ops)


def _signed_1x1(name, o, cin, act):
    """A first-stage 1x1 bconv whose multipliers have both signs, +0 and -0 (pooled-ints min/max paths)."""
    op = _bconv(name, o, 1, cin, "VALID", stage="first", act=act, random_mb=True)
    op.arrays["post_multiplier"][:3] = np.array([0.0, -0.0, -1.5], np.float32)
    op.arrays["post_bias"][:2] = np.array([-0.0, 0.0], np.float32)
    return op


def hb_ints_signed():
    """dw 3x3 stride 2 SAME (generic tile) -> 1x1 bconv with signed multipliers, RELU -> SAME pool -> bn."""
    ops = [Op("depthwise_conv2d", "dw", "first", {"stride": [2, 2], "padding": "SAME", "depth_multiplier": 5},
              {"weights": _f(3, 3, 20), "bias": _f(20)}),
           _q("dw_sign", "first"), _signed_1x1("pw", 37, 20, "RELU"),
           _pool("pool1", 3, 2, "SAME"), *_bn("bn2", 37), _q("conv2_sign"), _bconv("conv2", 19, 3, 37)]
    return EngineGraph("ints-signed", (29, 26, 4), ops)


def hb_ints_wide():
    """HB-like first layer (11x11 stride 4) with 3*48 channels: 5 sign words summed per 1x1-bconv channel."""
    ops = [Op("depthwise_conv2d", "dw", "first", {"stride": [4, 4], "padding": "VALID", "depth_multiplier": 48},
              {"weights": _f(11, 11, 144), "bias": _f(144)}),
           _q("dw_sign", "first"), _signed_1x1("pw", 50, 144, "NONE"),
           _pool("pool1"), Op("add", "bn2_add", "rest", arrays={"constant": _f(50)}), _q("conv2_sign"),
           _bconv("conv2", 16, 3, 50)]
    return EngineGraph("ints-wide", (39, 43, 3), ops)


def hb_table():
    """HB12-like: 36 depthwise channels (the last sign word's 4 bits go through the threshold table)."""
    return hb_like(d=12, c2=48)


def hb12_like():
    """HB12's channel counts (36 -> 96): the first stage's one-block pixel path (masks.popc_ge_words)."""
    return hb_like(d=12, c2=96)


def hb_pure_table():
    """HB1-like: 3 depthwise channels (the one sign word is looked up whole)."""
    return hb_like(d=1, c2=32)


@pytest.mark.parametrize("make", [hb_like, floppy_like, odd_chain, dw_quant_then_conv, hb_ints_signed,
                                  hb_ints_wide, hb_table, hb12_like, hb_pure_table])
@pytest.mark.parametrize("threads,fuse_stages", [(1, False), (2, False), (1, True)])
def test_fused_plan_equals_naive_graph(make, threads, fuse_stages):
    graph = make()
    h, w, c = graph.input_shape
    x = RNG.random((3, h, w, c), dtype=np.float32)
    ref = naive.run_graph(graph, x)[-1]
    model = EngineModel(graph, threads=threads, fuse_stages=fuse_stages)
    out = model.forward(x)
    assert out.shape == ref.shape
    assert np.array_equal(out, ref)
    # batch of 1 uses its own plan and buffers
    assert np.array_equal(model.forward(x[1:2]), ref[1:2])
    # the unfused kernels agree op by op
    for got, want in zip(model.forward_intermediates(x), naive.run_graph(graph, x)):
        assert np.array_equal(got, want)


def test_first_stage_stores_pre_pool_signs_when_a_pool_and_sign_follow():
    # one bit per 1x1-bconv channel crosses the stage boundary (int32 words), only for the conv pixels the
    # pool reads: hb_like's 47x47 input -> 10x10 conv -> 5x5 VALID 2x2 pool reads all 10x10; hb_ints_wide's
    # 39x43 -> 8x9 conv -> 4x4 pool reads 8x8; hb_ints_signed's 29x26 -> 15x13 conv, SAME 3x3/2 pool reads every cell
    for make, shape in ((hb_like, (2, 10, 10, 2)), (hb_ints_wide, (2, 8, 8, 2)), (hb_ints_signed, (2, 15, 13, 2)),
                        (hb_table, (2, 10, 10, 2))):
        for parallel in (True, False):
            plan = Plan(make(), 2, parallel=parallel)
            step = plan.steps[0]
            cells = [c.cell_contents for c in step.run.__closure__]
            cells += [a for c in cells if isinstance(c, tuple) for a in c]  # the bound kernel's arguments
            signs = [c for c in cells if isinstance(c, np.ndarray) and c.ndim == 4]
            assert [(a.dtype, a.shape) for a in signs] == [(np.int32, shape)], make.__name__
            assert step.stage == "first" and plan.steps[1].stage == "rest"


def test_plan_fuses_the_hb_patterns_within_stages():
    plan = Plan(hb_like(), 1)
    assert [s.name for s in plan.steps] == [
        "conv1_dw+conv1_sign+conv1", "pool1+bn2_mul+bn2_add+conv2_sign",
        "conv2+pool2+bn3_mul+bn3_add+conv3_sign", "conv3+pool3"]
    assert [s.stage for s in plan.steps] == ["first", "rest", "rest", "rest"]
    fused = Plan(hb_like(), 1, fuse_stages=True)
    assert [s.name for s in fused.steps] == [
        "conv1_dw+conv1_sign", "conv1+pool1+bn2_mul+bn2_add+conv2_sign",
        "conv2+pool2+bn3_mul+bn3_add+conv3_sign", "conv3+pool3"]
    assert [s.stage for s in fused.steps] == ["first", "first", "rest", "rest"]


def test_graph_validation_names_the_bad_op():
    g = hb_like()
    g.ops[7].params["channels_in"] = 41
    with pytest.raises(HbvprError, match="conv2.*channels_in"):
        EngineModel(g)
    g = hb_like()
    g.ops[0].arrays["bias"] = g.ops[0].arrays["bias"][:-1]
    with pytest.raises(HbvprError, match="conv1_dw.*bias"):
        EngineModel(g)
    g = hb_like()
    g.ops.insert(1, Op("softmax", "sm"))
    with pytest.raises(HbvprError, match="unsupported op kind"):
        EngineModel(g)
    g = hb_like()
    del g.ops[1]
    with pytest.raises(HbvprError, match="bit-packed input"):
        EngineModel(g)


def test_spec_round_trip_is_lossless():
    g = hb_like()
    spec, arrays = g.to_spec()
    import json

    spec = json.loads(json.dumps(spec))
    g2 = EngineGraph.from_spec(spec, arrays)
    x = RNG.random((1, 47, 47, 3), dtype=np.float32)
    assert np.array_equal(EngineModel(g2).forward(x), EngineModel(g).forward(x))
    with pytest.raises(HbvprError, match="malformed"):
        EngineGraph.from_spec({"ops": [{"kind": "mul"}]}, {})
