"""The engine reproduces LCE 0.16 bit for bit on the authors' seven models (golden files in ../shared)."""

import json
import platform

import numpy as np
import pytest

from hbvpr.engine.kernels import variants
from hbvpr.engine.kernels.isa import build_isa
from hbvpr.engine.kernels.amx import amx_available
from hbvpr.errors import HbvprError
from hbvpr.formats import load_model

MODELS = ["HB1-FN", "HB4-FN", "HB8-FN", "HB12-FN", "HB24-FN", "HB48-FN", "FloppyNet"]


@pytest.fixture(scope="module")
def golden(golden_dir):
    with np.load(golden_dir / "lce_outputs.npz") as z:
        return {k: z[k] for k in z.files}


@pytest.fixture(scope="module")
def inputs(golden):
    return (golden["inputs_uint8"] / np.float32(255)).astype(np.float32)


@pytest.mark.parametrize("use_amx", [False, True], ids=["avx512", "amx"])
@pytest.mark.parametrize("name", MODELS)
def test_forward_is_bit_exact_batched_and_single_1_and_2_threads(name, use_amx, lce_model_path, golden, inputs):
    if use_amx and not amx_available():
        pytest.skip("no AMX tiles on this CPU/OS")
    model = load_model(lce_model_path(name), threads=1, use_amx=use_amx)
    ref = golden[name]
    assert ref.shape == (11, 6, 6, 256)
    out = model.forward(inputs)
    assert out.dtype == np.float32 and out.shape == ref.shape
    assert np.array_equal(out, ref), f"max abs err {np.abs(out - ref).max()}"
    model.threads = 2
    assert np.array_equal(model.forward(inputs), ref)
    singles = np.concatenate([model.forward(inputs[i:i + 1]) for i in (0, 8, 10)])
    assert np.array_equal(singles, ref[[0, 8, 10]])
    # values are exact even integers in [-2304, 2304] (conv3: K - 2 popc with K = 2304)
    assert np.all(out % 2 == 0) and np.abs(out).max() <= 2304


_STEP_KIND = {"bconv2d": "bconv2d", "first_stage": "depthwise_conv2d+quantize+bconv2d"}


@pytest.mark.parametrize("op,variant", [(op, v.name) for op in _STEP_KIND for v in variants.variants(op)])
@pytest.mark.parametrize("name", MODELS)
def test_every_variant_the_host_supports_is_bit_exact(name, op, variant, lce_model_path, golden, inputs):
    try:
        model = load_model(lce_model_path(name), kernels={op: variant})
    except HbvprError as err:
        pytest.skip(f"{op}:{variant} does not run on this build: {err}")
    assert np.array_equal(model.forward(inputs), golden[name])
    assert np.array_equal(model.forward(inputs[3:4]), golden[name][3:4])
    used = {t["variant"] for t in model.layer_times() if t["kind"].startswith(_STEP_KIND[op])}
    if op == "first_stage" and not used:
        pytest.skip(f"{name} has no HB-DS first stage")
    assert used == {variant}


@pytest.mark.parametrize("name", ["HB1-FN", "HB12-FN", "HB48-FN"])
def test_cross_stage_fusion_is_bit_exact_too(name, lce_model_path, golden, inputs):
    model = load_model(lce_model_path(name), fuse_stages=True)
    assert np.array_equal(model.forward(inputs), golden[name])
    assert model.layer_times()[1]["name"].startswith("conv1+pool1")


@pytest.mark.parametrize("name", ["HB12-FN", "HB48-FN", "FloppyNet"])
def test_every_intermediate_matches_lce(name, lce_model_path, golden_dir):
    model = load_model(lce_model_path(name))
    with np.load(golden_dir / f"lce_intermediates_{name}.npz") as z:
        meta = json.loads(str(z["meta_json"]))
        outs = model.forward_intermediates(z["input"])
        assert len(outs) == len(meta) == len(model.graph.ops)
        for i, (got, m) in enumerate(zip(outs, meta)):
            ref = z[f"op{i:02d}"]
            assert list(got.shape) == m["shape"] and got.dtype == ref.dtype, m
            assert np.array_equal(got, ref), f"op {i} ({m['op']}) differs"


def test_describe_of_the_real_image_is_the_normalized_golden_output(data_dir, lce_model_path, golden):
    model = load_model(lce_model_path("HB12-FN"))
    path = data_dir / "nordland_sample" / "summer" / "17901.jpg"
    desc = model.describe([path])
    ref = golden["HB12-FN"][0].reshape(-1).astype(np.float64)
    ref = (ref / np.linalg.norm(ref)).astype(np.float32)
    assert desc.shape == (1, 9216) and desc.dtype == np.float32
    assert np.array_equal(desc[0], ref)
    # the same image as a uint8 array (any size), and as the golden prepared input
    from hbvpr.imagefile import read_rgb as load_image_rgb

    rgb = load_image_rgb(path)
    assert rgb.shape == (360, 640, 3)
    assert np.array_equal(model.describe([rgb, str(path)]), np.stack([ref, ref]))
    assert np.array_equal(model.prepare(rgb) * 255, golden["inputs_uint8"][0].astype(np.float32))


def test_layer_times_cover_both_stages(lce_model_path, inputs):
    model = load_model(lce_model_path("HB12-FN"))
    assert model.layer_times() == []
    model.forward(inputs[:2])
    times = model.layer_times()
    assert {t["stage"] for t in times} == {"first", "rest"}
    assert all(set(t) == {"name", "kind", "stage", "variant", "ms"} and t["ms"] >= 0 for t in times)
    registered = {v.name for op in variants.OPS for v in variants.variants(op)}
    assert all(t["variant"] in registered for t in times)
    assert times[0]["variant"] == ("avx2-table" if build_isa() == "avx2" else "popc-ge16")
    assert times[1]["variant"] == "generic"
    names = "+".join(t["name"] for t in times).split("+")
    assert names == [op.name for op in model.graph.ops]
    assert model.first_stage_ms == pytest.approx(sum(t["ms"] for t in times if t["stage"] == "first"))
    assert times[0]["kind"].startswith("depthwise_conv2d")


@pytest.mark.skipif(platform.machine().lower() not in ("x86_64", "amd64"),
                    reason="NUMBA_CPU_NAME=haswell is an x86 CPU (LLVM aborts on other machines)")
def test_avx2_build_is_avx2_and_bit_exact(lce_model_path, golden_dir, tmp_path):
    # NUMBA_CPU_NAME=haswell (the portability row): the kernels must really be AVX2 code (numba takes the
    # host's features unless told otherwise; kernels/jit.py) and still reproduce LCE; fresh cache: compiled here
    import os
    import subprocess
    import sys

    code = f"""
import re, sys
import numpy as np
from hbvpr.formats import load_model
from hbvpr.engine.kernels.jit import SERIAL
from hbvpr.engine.kernels.amx import amx_available
with np.load({str(golden_dir / "lce_outputs.npz")!r}) as z:
    x = (z["inputs_uint8"][:2] / np.float32(255)).astype(np.float32)
    ref = {{k: z[k][:2] for k in ("HB12-FN", "FloppyNet")}}
assert not amx_available()
for name in ref:
    m = load_model({str(lce_model_path("HB12-FN").parent)!r} + "/" + name + ".tflite")
    assert np.array_equal(m.forward(x), ref[name]), name
for kernel in ("conv2d", "depthwise_bconv1x1"):
    k = SERIAL[kernel]
    if k.signatures:
        asm = k.inspect_asm(k.signatures[0])
        assert "zmm" not in asm and "ymm" in asm, kernel
print("ok")
"""
    env = dict(os.environ, NUMBA_CPU_NAME="haswell", NUMBA_CACHE_DIR=str(tmp_path / "numba"))
    env.pop("NUMBA_CPU_FEATURES", None)
    res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stderr[-3000:]
    assert res.stdout.strip().endswith("ok")
