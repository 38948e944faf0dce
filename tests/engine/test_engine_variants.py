"""The kernel-variant registry (engine/kernels/variants.py): every variant this build supports equals the
naive reference (tests/naive.py) on synthetic graphs, forcing works and fails clearly, steps name their variant.
(The golden LCE files are checked per variant in test_engine_lce_golden.py.)"""

import numpy as np
import pytest

import naive
from hbvpr.engine import EngineModel
from hbvpr.engine.kernels import variants
from hbvpr.engine.kernels.isa import build_isa
from hbvpr.engine.kernels.popcount_avx2 import split_filter, split_nibbles
from hbvpr.engine.kernels.popcount_table import TABLES, block_filter, nibble_bytes
from hbvpr.engine.runner import Plan
from hbvpr.errors import HbvprError
from hbvpr.ir import EngineGraph, Op
from test_engine_runner import _bconv, _bn, _f, _pool, _q, hb_like

RNG = np.random.default_rng(11)


def _host_bconv_variants(graph):
    """Names of the bconv2d variants that can run every binary conv step of graph on this build."""
    names = []
    for v in variants.variants("bconv2d"):
        try:
            EngineModel(graph, kernels={"bconv2d": v.name})
        except HbvprError:
            continue
        names.append(v.name)
    return names


def _signed(name, o, k, cin):
    """A pooled bconv whose multipliers have both signs, +0 and -0 (the AVX2 kernels pool popcounts)."""
    op = _bconv(name, o, k, cin, random_mb=True)
    op.arrays["post_multiplier"][:3] = np.array([0.0, -0.0, -1.5], np.float32)
    op.arrays["post_bias"][:2] = np.array([-0.0, 0.0], np.float32)
    return op


def wide_graph():
    """bconv widths the AVX2 variants block differently: 160 = 128 + 32 channels, 64, 32; partial SAME
    3x3 windows (1-9 cells: groups of 4 padded), a plain stride-2 conv, Cin not a multiple of 32."""
    ops = [Op("conv2d", "conv1", "first", {"stride": [2, 2], "padding": "VALID"},
              {"weights": np.sign(_f(40, 3, 3, 3)).astype(np.float32), "bias": _f(40)}),
           _pool("pool1"), *_bn("bn2", 40, 0.05), _q("conv2_sign"), _signed("conv2", 160, 3, 40),
           _pool("pool2", 3, 2, "SAME"), *_bn("bn3", 160, 0.02), _q("conv3_sign"),
           _bconv("conv3", 64, 3, 160, stride=2, random_mb=True, act="RELU"), *_bn("bn4", 64, 0.05), _q("conv4_sign"),
           _bconv("conv4", 32, 1, 64, "VALID", random_mb=True)]
    return EngineGraph("wide", (37, 41, 3), ops)


def hb_wide():
    """HB12's first stage (36 -> 96) with AVX2-sized binary convs (96 -> 128 -> 64 channels)."""
    graph = hb_like(d=12, c2=96, c3=128)
    k = next(i for i, op in enumerate(graph.ops) if op.name == "conv3")
    graph.ops[k] = _bconv("conv3", 64, 3, 128, random_mb=True, act="RELU")
    return graph


@pytest.mark.parametrize("make", [wide_graph, hb_wide])
def test_every_supported_bconv_variant_equals_naive(make):
    graph = make()
    h, w, c = graph.input_shape
    x = RNG.random((2, h, w, c), dtype=np.float32)
    ref = naive.run_graph(graph, x)[-1]
    names = _host_bconv_variants(graph)
    assert "popcount32" in names  # the reference every build has
    if build_isa() in ("avx2", "avx512", "avx512-amx"):
        assert {"avx2-nibble", "avx2-table"} <= set(names)
    for name in names:
        for threads in (1, 2):
            model = EngineModel(graph, threads=threads, kernels={"bconv2d": name})
            assert np.array_equal(model.forward(x), ref), (name, threads)
            steps = [t for t in model.layer_times() if t["kind"].startswith("bconv2d")]
            assert steps and all(t["variant"] == name for t in steps)


@pytest.mark.parametrize("d,c2", [(12, 96), (8, 64), (1, 32), (3, 40), (24, 96)])
def test_every_supported_first_stage_variant_equals_naive(d, c2):
    """HB-DS first stages: 36 channels (one word + a 4-bit table word), 24 (one word), 3 (a table word alone),
    72 (three words), 40 outputs (not a multiple of 32): the last three only popc-ge16."""
    graph = hb_like(d=d, c2=c2, size=63)
    x = RNG.random((2, *graph.input_shape), dtype=np.float32)
    ref = naive.run_graph(graph, x)[-1]
    ran = []
    for v in variants.variants("first_stage"):
        try:
            model = EngineModel(graph, kernels={"first_stage": v.name})
        except HbvprError:
            continue
        for threads in (1, 2):
            model.threads = threads
            assert np.array_equal(model.forward(x), ref), (v.name, threads)
            assert model.layer_times()[0]["variant"] == v.name
        ran.append(v.name)
    assert "popc-ge16" in ran
    words = -(-3 * d // 32)
    summed = words - 1 if 3 * d - 32 * (words - 1) <= 4 else words  # a <= 4-bit last word is a table row
    table_ok = build_isa() in ("avx2", "avx512", "avx512-amx") and summed == 1 and c2 % 32 == 0
    assert ("avx2-table" in ran) == table_ok


def test_table_ge_words_is_the_popcount_compare_it_claims():
    from hbvpr.engine.kernels.first_stage import sign_tables
    from hbvpr.engine.kernels.popcount_table import table_ge_words
    if build_isa() not in ("avx2", "avx512", "avx512-amx"):
        pytest.skip("vpshufb needs an x86 AVX2 build")
    from numba import njit

    @njit
    def run(tabs, ro, b, out):
        table_ge_words(tabs.tables, tabs.fnib, tabs.thr8, ro, b, out, 0, 3)

    filt = RNG.integers(-2**31, 2**31, (1, 96), dtype=np.int64).astype(np.int32)
    thr = RNG.integers(-3, 36, (2, 96)).astype(np.int32)
    tabs = sign_tables(filt, thr)
    for b in [0, -1, 0x12345678, *RNG.integers(-2**31, 2**31, 20)]:
        word = np.array([int(b) & 0xFFFFFFFF], np.uint32)
        pc = np.bitwise_count(filt[0].view(np.uint32) ^ word[0]).astype(np.int64)
        for r in (0, 1):
            out = np.zeros(3, np.int32)
            run(tabs, r * 96, word.view(np.int32)[0], out)
            want = pc >= thr[r]  # thresholds below 0 and above 32 included
            bits = np.unpackbits(out.view(np.uint8), bitorder="little").astype(bool)
            assert np.array_equal(bits, want), (b, r)


def test_nibble_words_and_bytes_keep_every_popcount():
    words = RNG.integers(-2**31, 2**31, (5, 7), dtype=np.int64).astype(np.int32)
    other = RNG.integers(-2**31, 2**31, (5, 7), dtype=np.int64).astype(np.int32)
    want = np.bitwise_count(words.view(np.uint32) ^ other.view(np.uint32)).sum(axis=1)
    a, b = split_nibbles(words).view(np.uint32), split_nibbles(other).view(np.uint32)
    assert np.all(a.view(np.uint8) < 16)
    assert np.array_equal(np.bitwise_count(a ^ b).sum(axis=1), want)
    filt = RNG.integers(-2**31, 2**31, (3, 32), dtype=np.int64).astype(np.int32)
    assert split_filter(filt).shape == (6, 32) and np.array_equal(split_filter(filt)[1::2].T, split_nibbles(filt.T)[:, 1::2])
    fb = nibble_bytes(filt, 1)  # [8T, O]: popcount(x ^ w) = sum over nibbles of TABLES[x nibble, w nibble]
    x = RNG.integers(0, 2**32, 3, dtype=np.uint64).astype(np.uint32)  # one input word per tap
    xb = x.view(np.uint8)  # the run of 12 bytes: low nibbles first, then high ones (nibble_bytes' order)
    x_nib = np.concatenate([xb & 15, xb >> 4])
    got = TABLES[x_nib[:, None], fb].sum(axis=0)
    assert np.array_equal(got, np.bitwise_count(filt.view(np.uint32) ^ x[:, None]).sum(axis=0))
    fb3 = nibble_bytes(np.tile(filt, (3, 1)), 3)  # three kernel rows: the same run order per row
    assert np.array_equal(fb3, np.tile(fb, (3, 1)))
    blk = block_filter(np.concatenate([fb, fb3[:24, ::-1], fb], axis=1), 64)  # 96 channels: blocks of 64, padded
    assert blk.shape == (2, 24, 64) and not blk[1, :, 32:].any()
    assert np.array_equal(blk[0], np.concatenate([fb, fb3[:24, ::-1]], axis=1)) and np.array_equal(blk[1, :, :32], fb)


def test_default_pick_is_the_best_supported_variant_per_step():
    plan = Plan(hb_wide(), 1)
    kinds = {s.name.split("+")[0]: s.variant for s in plan.steps}
    isa = build_isa()
    best = next(v.name for v in variants.supported("bconv2d", _job_of(plan, "conv2"))
                if v.preferred is None or isa in v.preferred)
    assert kinds["conv2"] == best
    assert kinds["conv1_dw"] == ("avx2-table" if isa == "avx2" else "popc-ge16") and kinds["pool1"] == "generic"
    if isa == "avx2":
        assert best == "avx2-table"
    elif isa in ("neon", "generic", "avx512"):  # AVX-512 builds keep vpopcntd / popcount32 by default
        assert best in ("popcount32", "vpopcntd")


def _job_of(plan, name):
    op = next(o for o in plan.ops if o.name == name)
    x = np.zeros((1, 4, 4, 4), np.int32)
    return plan._bconv_job(op, x, variants.BConvGeom(5, 5, 1, 1))


def test_forcing_unknown_or_unsupported_variants_is_a_clear_error(monkeypatch):
    graph = hb_like()  # conv widths 40, 70, 33: the AVX2 variants do not take them
    with pytest.raises(HbvprError, match="unknown bconv2d kernel variant 'avx2-hs'"):
        EngineModel(graph, kernels={"bconv2d": "avx2-hs"})
    with pytest.raises(HbvprError, match="unknown kernel op 'bconv3d'"):
        EngineModel(graph, kernels="bconv3d:popcount32")
    with pytest.raises(HbvprError, match="op:variant"):
        EngineModel(graph, kernels="bconv2d=popcount32")
    with pytest.raises(HbvprError, match="avx2-nibble.*does not support step conv2"):
        EngineModel(graph, kernels={"bconv2d": "avx2-nibble"})
    if build_isa() != "avx512-amx":
        with pytest.raises(HbvprError, match="'amx' does not support"):
            EngineModel(hb_wide(), kernels={"bconv2d": "amx"})
    monkeypatch.setenv(variants.ENV, "bconv2d:nope")
    with pytest.raises(HbvprError, match="unknown bconv2d kernel variant 'nope'"):
        EngineModel(graph)
    monkeypatch.setenv(variants.ENV, " bconv2d:popcount32 , first_stage:popc-ge16")
    model = EngineModel(graph)
    assert model.kernels == {"bconv2d": "popcount32", "first_stage": "popc-ge16"}
    x = RNG.random((1, *graph.input_shape), dtype=np.float32)
    model.forward(x)
    assert {t["variant"] for t in model.layer_times() if t["kind"].startswith("bconv2d")} == {"popcount32"}


def test_registry_rejects_duplicates_and_lists_every_op():
    assert set(variants.OPS) == {"bconv2d", "first_stage", "depthwise", "conv2d", "pool", "elementwise"}
    assert all(variants.variants(op) for op in variants.OPS)
    with pytest.raises(ValueError):
        variants.register(variants.Variant("bconv2d", "popcount32", 1, lambda job, isa: True, None))
    prios = [v.priority for v in variants.variants("bconv2d")]
    assert prios == sorted(prios, reverse=True)


@pytest.mark.skipif(build_isa() not in ("avx2", "avx512", "avx512-amx"), reason="x86 AVX2 intrinsics")
def test_peak_table_popc_is_the_lookup_chain_it_claims():
    import time

    from hbvpr.engine.kernels.popcount_avx2 import peak_table_popc_reference, run_peak_table_popc

    for reps in (0, 1, 7, 300):
        assert run_peak_table_popc(reps) == peak_table_popc_reference(reps)
    # register-only: a step costs a few cycles, never a memory access (loose: no timing ratio asserted)
    t0 = time.perf_counter()
    run_peak_table_popc(1_000_000)
    assert time.perf_counter() - t0 < 5.0
