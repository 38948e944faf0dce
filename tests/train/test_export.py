"""`hbvpr export` of a trained checkpoint: engine and .tflite outputs identical and equal to PyTorch eval."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hbvpr.cli import main
from hbvpr.formats import load_model
from hbvpr.errors import HbvprError
from hbvpr.formats.tflite_read import read_tflite
from hbvpr.train.export import checkpoint_to_torch, export_model


@pytest.fixture(scope="module")
def exported(trained_run, tmp_path_factory):
    out = tmp_path_factory.mktemp("export")
    assert main(["export", str(trained_run / "last.pt"), "--format", "engine", "-o", str(out / "m.hbvpr")]) == 0
    assert main(["export", str(trained_run / "last.pt"), "--format", "tflite", "-o", str(out / "m.tflite")]) == 0
    return out


def test_engine_and_tflite_equal_and_match_pytorch(exported, trained_run, golden_dir):
    x = np.load(golden_dir / "lce_outputs.npz")["inputs_uint8"].astype(np.float32) / np.float32(255)
    engine_out = load_model(exported / "m.hbvpr").forward(x)
    tflite_out = load_model(exported / "m.tflite").forward(x)
    assert engine_out.shape == (11, 6, 6, 256)
    assert np.array_equal(engine_out, tflite_out)
    model = checkpoint_to_torch(trained_run / "last.pt")
    with torch.no_grad():
        ref = model(torch.from_numpy(np.ascontiguousarray(x.transpose(0, 3, 1, 2)))).numpy().transpose(0, 2, 3, 1)
    a, b = engine_out.reshape(11, -1).astype(np.float64), ref.reshape(11, -1).astype(np.float64)
    cosine = (a * b).sum(1) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1)
    assert cosine.mean() >= 0.999, cosine
    # pool5 of a BNN: exact even integers in [-2304, 2304]
    assert np.all(engine_out == np.round(engine_out)) and np.abs(engine_out).max() <= 2304


def test_exported_tflite_structure(exported):
    graph = read_tflite(exported / "m.tflite")
    assert [op.kind for op in graph.ops][:3] == ["depthwise_conv2d", "quantize", "bconv2d"]
    assert graph.ops[0].params["depth_multiplier"] == 1
    assert graph.ops[2].params["channels_in"] == 3


def test_export_bad_input(trained_run, tmp_path, capsys):
    with pytest.raises(HbvprError, match="output folder does not exist"):
        export_model(trained_run / "last.pt", tmp_path / "missing" / "m.tflite")
    with pytest.raises(HbvprError, match="cannot tell the format"):
        export_model(trained_run / "last.pt", tmp_path / "m.onnx")
    broken = tmp_path / "broken.pt"
    broken.write_bytes(b"not a checkpoint")
    assert main(["export", str(broken), "-o", str(tmp_path / "m.hbvpr")]) == 2
    assert "broken.pt is corrupt" in capsys.readouterr().err
    assert not (tmp_path / "m.hbvpr").exists()
