"""load_model / EngineModel API: name resolution, bad input, NaN pixels, no torch, NUMBA_DISABLE_JIT."""

import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

import hbvpr
from hbvpr.formats import load_model
from hbvpr.engine.preprocess import prepare_image
from hbvpr.imagefile import read_rgb as load_image_rgb
from hbvpr.errors import HbvprError


@pytest.fixture(scope="module")
def hb1(lce_model_path):
    return load_model(lce_model_path("HB1-FN"))


def test_registered_name_resolves_under_hbvpr_models(models_dir, monkeypatch):
    monkeypatch.setenv("HBVPR_MODELS", str(models_dir))
    model = hbvpr.load_model("HB4-FN", threads=2)
    assert model.name == "HB4-FN" and model.threads == 2
    assert model.input_shape == (227, 227, 3) and model.output_shape == (6, 6, 256)
    assert model.descriptor_dim == 9216
    assert model.cache_key()["weights_sha256"] == model.graph.metadata["sha256"]


def test_unknown_name_lists_what_was_looked_for(tmp_path, monkeypatch):
    monkeypatch.setenv("HBVPR_MODELS", str(tmp_path))
    with pytest.raises(HbvprError) as err:
        load_model("HB99-FN")
    msg = str(err.value)
    assert "HB99-FN" in msg and str(tmp_path / "lce" / "HB99-FN.tflite") in msg
    with pytest.raises(HbvprError, match="not found"):
        load_model(tmp_path / "missing.tflite")
    (tmp_path / "model.onnx").write_bytes(b"x")
    with pytest.raises(HbvprError, match="unsupported model file type"):
        load_model(tmp_path / "model.onnx")
    with pytest.raises(HbvprError, match="path or a model name"):
        load_model(42)


def test_threads_are_checked(hb1):
    with pytest.raises(HbvprError, match="threads"):
        hb1.threads = 0
    with pytest.raises(HbvprError, match="threads"):
        load_model(hb1.graph, threads=10_000)


@pytest.mark.parametrize("x,match", [
    (np.zeros((1, 227, 227, 3), np.float64), "float32"),
    (np.zeros((1, 227, 227, 3), np.uint8), "float32"),
    (np.zeros((1, 224, 224, 3), np.float32), "shape"),
    (np.zeros((1, 227, 227), np.float32), "shape"),
    (np.zeros((0, 227, 227, 3), np.float32), "shape"),
    ([[0.0]], "numpy array"),
])
def test_forward_rejects_bad_input(hb1, x, match):
    with pytest.raises(HbvprError, match=match):
        hb1.forward(x)


def test_nan_and_inf_pixels_give_a_defined_finite_result(hb1):
    x = np.random.default_rng(0).random((2, 227, 227, 3), dtype=np.float32)
    x[0, 100:120, 50:90] = np.nan
    x[1, :10] = np.inf
    a = hb1.forward(x)
    assert np.isfinite(a).all()
    assert np.array_equal(a, hb1.forward(x))
    # a single image [227, 227, 3] is accepted as a batch of one
    assert np.array_equal(hb1.forward(x[0]), a[:1])
    # the latency path's one-go check falls back to the full one: Fortran-ordered and subclassed inputs
    assert np.array_equal(hb1.forward(np.asfortranarray(x[:1])), a[:1])
    assert np.array_equal(hb1.forward(np.ma.masked_array(x[:1])), a[:1])
    out = hb1.forward(x[1:])
    assert out.flags.c_contiguous and out.dtype == np.float32 and not np.shares_memory(out, hb1.forward(x[1:]))


def test_describe_inputs_and_errors(hb1, data_dir, tmp_path):
    rng = np.random.default_rng(1)
    small = rng.integers(0, 256, (40, 90, 3), dtype=np.uint8)
    big = rng.integers(0, 256, (500, 300, 3), dtype=np.uint8)
    d = hb1.describe([small, big])
    assert d.shape == (2, 9216) and d.dtype == np.float32
    assert np.allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-6)
    assert np.array_equal(hb1.describe(small), d[:1])
    prepared = np.stack([prepare_image(small), prepare_image(big)])
    assert np.array_equal(hb1.describe(prepared), d)
    assert np.array_equal(hb1.describe(prepared[1]), d[1:])  # one prepared image, as forward accepts it
    with pytest.raises(HbvprError, match="forward expects float32"):
        hb1.describe(prepared[:, :100])
    gray = rng.integers(0, 256, (30, 30), dtype=np.uint8)
    assert hb1.describe([gray]).shape == (1, 9216)
    bad = tmp_path / "bad.jpg"
    bad.write_bytes(b"not an image")
    with pytest.raises(HbvprError, match="cannot (read|decode) image"):
        hb1.describe([bad])
    with pytest.raises(HbvprError, match="none.png: No such file"):
        load_image_rgb(tmp_path / "none.png")
    with pytest.raises(HbvprError, match="uint8"):
        hb1.describe([small.astype(np.float64)])
    with pytest.raises(HbvprError, match="no images"):
        hb1.describe([])
    with pytest.raises(HbvprError, match="shape"):
        prepare_image(np.zeros((5, 5, 4), np.uint8))


def _run(code: str, **env) -> subprocess.CompletedProcess:
    full_env = dict(os.environ, **env)
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True,
                          env=full_env, timeout=600)


def test_engine_runs_without_importing_torch(lce_model_path):
    code = f"""
        import sys
        import numpy as np
        import hbvpr
        m = hbvpr.load_model({str(lce_model_path("HB1-FN"))!r})
        y = m.forward(np.zeros((1, 227, 227, 3), np.float32))
        assert y.shape == (1, 6, 6, 256)
        assert "torch" not in sys.modules, "torch was imported"
        print("ok")
    """
    res = _run(code)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "ok"


def test_kernels_run_as_python_with_jit_disabled():
    # pure-Python execution of every kernel on tiny graphs (coverage of the numba code), against naive
    code = """
        import numpy as np
        import naive
        from test_engine_runner import hb_like, floppy_like, odd_chain
        from hbvpr.engine import EngineModel
        for make in (hb_like, floppy_like, odd_chain):
            g = make()
            x = np.random.default_rng(0).random((1, *g.input_shape), dtype=np.float32)
            assert np.array_equal(EngineModel(g).forward(x), naive.run_graph(g, x)[-1]), g.name
        print("ok")
    """
    here = os.path.dirname(os.path.abspath(__file__))
    path = os.pathsep.join([here, os.path.dirname(here), os.environ.get("PYTHONPATH", "")])
    res = _run(code, NUMBA_DISABLE_JIT="1", PYTHONPATH=path)
    assert res.returncode == 0, res.stderr[-3000:]
    assert res.stdout.strip() == "ok"


def test_describe_color_bgr_frames_equal_rgb_arrays_and_files(lce_model_path, data_dir):
    import cv2

    model = load_model(lce_model_path("HB12-FN"))
    path = data_dir / "nordland_sample" / "summer" / "17901.jpg"
    bgr = cv2.imread(str(path))
    from_file = model.describe([path])
    assert np.array_equal(model.describe([bgr], color="bgr"), from_file)
    assert np.array_equal(model.describe([np.ascontiguousarray(bgr[:, :, ::-1])]), from_file)  # default rgb
    # a BGR frame passed as RGB gives another descriptor (what color= is for)
    assert float(model.describe([bgr])[0] @ from_file[0]) < 0.999
    with pytest.raises(HbvprError, match="color must be 'rgb' or 'bgr'"):
        model.describe([bgr], color="BGR ")
