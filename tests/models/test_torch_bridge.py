"""Torch bridge: the authors' LCE weights in the torch model, and torch -> .hbvpr -> engine round trips."""

import importlib.util
from pathlib import Path

import numpy as np
import pytest
import torch

import hbvpr
from hbvpr.engine.packing import unpack_bits
from hbvpr.errors import HbvprError
from hbvpr.formats.hbvpr_file import read_hbvpr, write_hbvpr
from hbvpr.formats.tflite_read import read_tflite
from hbvpr.models.torch_bridge import graph_to_torch, torch_to_graph
from hbvpr.nn import BinaryConv2d

PAPER = ["HB1-FN", "HB4-FN", "HB8-FN", "HB12-FN", "HB24-FN", "HB48-FN", "FloppyNet"]


def _engine_pool5(path: Path, x_nhwc: np.ndarray) -> np.ndarray:
    """Run a model file on the engine; before the engine exists, on tests/naive.py's reference."""
    try:
        from hbvpr.formats import load_model
    except ImportError:
        spec = importlib.util.spec_from_file_location("naive", Path(__file__).parents[1] / "naive.py")
        naive = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(naive)
        graph = read_tflite(path) if path.suffix == ".tflite" else read_hbvpr(path)
        return naive.run_graph(graph, x_nhwc)[-1]
    return np.asarray(load_model(str(path)).forward(x_nhwc))


def _torch_pool5_nhwc(model, x_nhwc: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        y = model(torch.from_numpy(x_nhwc).permute(0, 3, 1, 2).contiguous())
    return y.permute(0, 2, 3, 1).numpy()


def _cosines(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a = a.reshape(len(a), -1).astype(np.float64)
    b = b.reshape(len(b), -1).astype(np.float64)
    return (a * b).sum(1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))


@pytest.fixture(scope="module")
def golden(golden_dir):
    with np.load(golden_dir / "lce_outputs.npz") as npz:
        data = {key: npz[key] for key in npz.files}
    data["x"] = (data["inputs_uint8"] / np.float32(255)).astype(np.float32)
    return data


@pytest.mark.parametrize("name", PAPER)
def test_authors_weights_in_torch_match_lce(name, lce_model_path, golden):
    model = graph_to_torch(read_tflite(lce_model_path(name)), name)
    assert model.name == name and not model.training
    cos = _cosines(_torch_pool5_nhwc(model, golden["x"]), golden[name])
    assert cos.mean() >= 0.999 and cos.min() >= 0.998, cos


def test_hb12_torch_vs_engine_on_golden_inputs(lce_model_path, golden):
    model = graph_to_torch(read_tflite(lce_model_path("HB12-FN")))
    engine = _engine_pool5(lce_model_path("HB12-FN"), golden["x"])
    np.testing.assert_array_equal(engine, golden["HB12-FN"])
    cos = _cosines(_torch_pool5_nhwc(model, golden["x"]), engine)
    assert cos.mean() >= 0.999, cos


@pytest.mark.parametrize("name", ["HB12-FN", "FloppyNet"])
def test_import_then_export_gives_back_the_authors_graph(name, lce_model_path):
    graph = read_tflite(lce_model_path(name))
    model = graph_to_torch(graph)
    for module in model.modules():
        if isinstance(module, BinaryConv2d):
            assert set(torch.unique(module.weight).tolist()) == {-1.0, 1.0}  # signs as latent weights
    back = torch_to_graph(model)
    assert [op.kind for op in back.ops] == [op.kind for op in graph.ops]
    for a, b in zip(graph.ops, back.ops):
        assert (a.name, a.stage, a.params) == (b.name, b.stage, b.params)
        for key in a.arrays:
            np.testing.assert_array_equal(a.arrays[key], b.arrays[key], err_msg=f"{a.name}/{key}")


def _calibrated(name: str, images: np.ndarray, seed: int):
    """Random model, non-trivial gamma/beta, running stats measured on real images; eval mode."""
    torch.manual_seed(seed)
    model = hbvpr.create_model(name, num_classes=None)
    with torch.no_grad():
        for bn in (m for m in model.modules() if isinstance(m, torch.nn.BatchNorm2d)):
            bn.weight.uniform_(0.5, 1.5)
            bn.weight[::5] *= -1.0
            bn.bias.normal_(0.0, 0.3)
            bn.reset_running_stats()
            bn.momentum = None  # cumulative average over the calibration batch
        model.train()(torch.from_numpy(images).permute(0, 3, 1, 2).contiguous())
    return model.eval()


@torch.no_grad()
def test_export_folds_batch_norm_as_the_converter(golden):
    model = _calibrated("HB12-FN", golden["x"][:6], seed=3)
    graph = torch_to_graph(model)
    bn = model.first_stage.bn
    s = bn.weight.double() / torch.sqrt(bn.running_var.double() + bn.eps)
    assert bn.running_mean.abs().max() > 0.01 and (bn.running_var - 1).abs().max() > 0.01
    w = (model.first_stage.depthwise.weight.double()[:, 0] * s[:, None, None]).permute(1, 2, 0)
    dw = graph.ops[0]
    np.testing.assert_allclose(dw.arrays["weights"], w.numpy(), rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(dw.arrays["bias"],
                               (bn.bias.double() - bn.running_mean.double() * s).numpy(),
                               rtol=1e-6, atol=1e-6)
    bn2 = model.bn2
    s2 = bn2.weight.double() / torch.sqrt(bn2.running_var.double() + bn2.eps)
    np.testing.assert_allclose(graph.ops[4].arrays["constant"], s2.numpy(), rtol=1e-6)
    np.testing.assert_allclose(graph.ops[5].arrays["constant"],
                               (bn2.bias.double() - bn2.running_mean.double() * s2).numpy(),
                               rtol=1e-5, atol=1e-6)
    conv2 = graph.ops[7]
    signs = unpack_bits(conv2.arrays["filter_bits"], 96).transpose(0, 3, 1, 2)
    np.testing.assert_array_equal(signs, torch.where(model.conv2.weight < 0, -1.0, 1.0).numpy())
    assert [op.stage for op in graph.ops[:4]] == ["first", "first", "first", "rest"]


@pytest.mark.parametrize("name,seed", [("HB12-FN", 5), ("HB1-FN", 6), ("FloppyNet", 7)])
def test_exported_model_round_trips_through_file_and_engine(name, seed, golden, tmp_path):
    model = _calibrated(name, golden["x"][:8], seed)
    x = golden["x"][[0, 3, 6, 8]]  # three real images and one random
    path = write_hbvpr(torch_to_graph(model), tmp_path / f"{name}.hbvpr")
    cos = _cosines(_torch_pool5_nhwc(model, x), _engine_pool5(path, x))
    assert cos.mean() >= 0.999, cos
    back = graph_to_torch(read_hbvpr(path), name)  # and back into torch
    cos_back = _cosines(_torch_pool5_nhwc(back, x), _torch_pool5_nhwc(model, x))
    assert cos_back.mean() >= 0.999, cos_back


def test_bridge_errors_name_the_problem(lce_model_path):
    with pytest.raises(HbvprError, match="only HB"):
        torch_to_graph(torch.nn.Linear(2, 2))
    graph = read_tflite(lce_model_path("HB4-FN"))
    with pytest.raises(HbvprError, match="is a HB4-FN, not HB12-FN"):
        graph_to_torch(graph, "HB12-FN")
    graph.ops[7].arrays["post_multiplier"] = np.full(256, 2.0, np.float32)
    with pytest.raises(HbvprError, match="post-activation multiplier"):
        graph_to_torch(graph)
    graph.ops = graph.ops[:-1]
    with pytest.raises(HbvprError, match="neither the HB"):
        graph_to_torch(graph)
    model = hbvpr.create_model("HB1-FN", num_classes=None)
    model.conv2.pad_value = 0.0
    with pytest.raises(HbvprError, match="pad_value"):
        torch_to_graph(model)


def test_file_helpers(tmp_path, lce_model_path, golden):
    from hbvpr.models.torch_bridge import export_hbvpr, load_torch_model

    model = load_torch_model(lce_model_path("HB8-FN"), num_classes=None)
    assert model.name == "HB8-FN" and model.head is None
    path = export_hbvpr(model, tmp_path / "hb8.hbvpr")
    again = load_torch_model(path, "HB8-FN")
    x = golden["x"][:2]
    np.testing.assert_array_equal(_torch_pool5_nhwc(again, x), _torch_pool5_nhwc(model, x))
    with pytest.raises(HbvprError, match="expected a .tflite or .hbvpr"):
        load_torch_model(tmp_path / "model.onnx")
