"""LCE .tflite writer: import -> export -> import of the authors' models is lossless and bit-exact vs LCE."""

from __future__ import annotations

import numpy as np
import pytest
import tflite
from flatbuffers import flexbuffers

from hbvpr.ir import EngineGraph, Op
from hbvpr.formats import load_model
from hbvpr.errors import HbvprError
from hbvpr.formats.tflite_read import parse_tflite, read_tflite
from hbvpr.formats.tflite_write import serialize_tflite, write_tflite

MODELS = ["HB1-FN", "HB4-FN", "HB8-FN", "HB12-FN", "HB24-FN", "HB48-FN", "FloppyNet"]


def _model(data: bytes):
    return tflite.Model.GetRootAsModel(data, 0)


def _ops(m):
    """Per operator: (resolved opcode, custom code, builtin options type, custom options, #inputs)."""
    g = m.Subgraphs(0)
    rows = []
    for i in range(g.OperatorsLength()):
        op = g.Operators(i)
        code = m.OperatorCodes(op.OpcodeIndex())
        custom = bytes(op.CustomOptionsAsNumpy()) if op.CustomOptionsLength() else b""
        rows.append((max(code.BuiltinCode(), code.DeprecatedBuiltinCode()), code.CustomCode(),
                     op.BuiltinOptionsType(), flexbuffers.Loads(custom) if custom else None,
                     list(op.InputsAsNumpy())[4:] if op.InputsLength() == 5 else None))
    return rows


@pytest.mark.parametrize("name", MODELS)
def test_roundtrip_is_bit_exact_against_lce(name, lce_model_path, golden_dir, tmp_path):
    original = read_tflite(lce_model_path(name))
    path = write_tflite(original, tmp_path / f"{name}.tflite")
    again = read_tflite(path)
    assert [op.spec() for op in again.ops] == [op.spec() for op in original.ops]
    for a, b in zip(original.ops, again.ops):
        for key in a.arrays:
            assert a.arrays[key].dtype == b.arrays[key].dtype and np.array_equal(a.arrays[key], b.arrays[key])
    golden = np.load(golden_dir / "lce_outputs.npz")
    x = golden["inputs_uint8"].astype(np.float32) / np.float32(255)
    out = load_model(path).forward(x)
    assert np.array_equal(out, golden[name]), f"{name}: exported file differs from LCE's outputs"


@pytest.mark.parametrize("name", ["HB1-FN", "HB48-FN", "FloppyNet"])
def test_file_layout_matches_the_authors_files(name, lce_model_path):
    src = lce_model_path(name).read_bytes()
    data = serialize_tflite(parse_tflite(src, name))
    m, ref = _model(data), _model(src)
    assert data[4:8] == b"TFL3" and m.Version() == 3 and m.SubgraphsLength() == 1
    # same operators, options and custom options (flexbuffer maps) as the converter wrote
    assert _ops(m) == _ops(ref)
    for i in range(m.OperatorCodesLength()):
        code = m.OperatorCodes(i)
        assert code.BuiltinCode() == code.DeprecatedBuiltinCode()  # both fields set
        if code.BuiltinCode() == tflite.BuiltinOperator.CUSTOM:
            assert code.CustomCode() in (b"LceQuantize", b"LceBconv2d")
    g = m.Subgraphs(0)
    for i in range(g.OperatorsLength()):
        op = g.Operators(i)
        code = m.OperatorCodes(op.OpcodeIndex()).CustomCode()
        if code == b"LceQuantize":
            assert op.CustomOptionsLength() == 0
        if code == b"LceBconv2d":
            assert op.InputsAsNumpy()[4] == -1  # no thresholds: float output
            assert op.CustomOptionsFormat() == tflite.CustomOptionsFormat.FLEXBUFFERS
    meta = {m.Metadata(i).Name(): m.Metadata(i).Buffer() for i in range(m.MetadataLength())}
    assert bytes(m.Buffers(meta[b"min_runtime_version"]).DataAsNumpy()).rstrip(b"\0") == b"1.5.0"
    sig = m.SignatureDefs(0)
    assert sig.SignatureKey() == b"serving_default" and sig.Inputs(0).TensorIndex() == g.Inputs(0)
    assert sig.Outputs(0).TensorIndex() == g.Outputs(0)
    # constant data 16-byte aligned in the file, buffer 0 is the empty sentinel
    assert m.Buffers(0).DataLength() == 0
    for i in range(1, m.BuffersLength()):
        buf = m.Buffers(i)
        if buf.DataLength():
            start = buf._tab.Vector(buf._tab.Offset(4))
            assert start % 16 == 0
    out = g.Tensors(g.Outputs(0))
    assert list(out.ShapeAsNumpy()) == [1, 6, 6, 256] and list(out.ShapeSignatureAsNumpy()) == [-1, 6, 6, 256]


def test_shared_constants_are_stored_once(lce_model_path):
    graph = read_tflite(lce_model_path("HB12-FN"))
    m = _model(serialize_tflite(graph))
    g = m.Subgraphs(0)
    # conv2 and conv3 share their (all-ones) multiplier and (all-zero) bias, as in the converter's file
    bconvs = [g.Operators(i) for i in range(g.OperatorsLength()) if g.Operators(i).InputsLength() == 5]
    assert bconvs[1].InputsAsNumpy()[2] == bconvs[2].InputsAsNumpy()[2]
    assert bconvs[1].InputsAsNumpy()[3] == bconvs[2].InputsAsNumpy()[3]


def test_hand_built_graph_values(tmp_path):
    """A tiny graph: every constant and option survives, with the TFLite enum encodings."""
    rng = np.random.default_rng(0)
    ops = [
        Op("conv2d", "c1", "first", {"stride": [2, 1], "padding": "SAME"},
           {"weights": rng.standard_normal((40, 3, 3, 3)).astype(np.float32),
            "bias": rng.standard_normal(40).astype(np.float32)}),
        Op("quantize", "q1"),
        Op("bconv2d", "b1", "rest", {"channels_in": 40, "stride": [1, 2], "padding": "SAME", "pad_values": 1,
                                     "activation": "RELU"},
           {"filter_bits": rng.integers(-2**31, 2**31, (8, 3, 3, 2), dtype=np.int64).astype(np.int32)
            & np.array([-1, 0xFF], dtype=np.int32),
            "post_multiplier": rng.standard_normal(8).astype(np.float32),
            "post_bias": rng.standard_normal(8).astype(np.float32)}),
        Op("max_pool2d", "p1", "rest", {"filter": [3, 2], "stride": [2, 2], "padding": "VALID"}),
    ]
    graph = EngineGraph("tiny", (9, 8, 3), ops)
    data = serialize_tflite(graph)
    m = _model(data)
    rows = _ops(m)
    assert rows[0][:3] == (tflite.BuiltinOperator.CONV_2D, None, tflite.BuiltinOptions.Conv2DOptions)
    assert rows[2][3] == {"channels_in": 40, "dilation_height_factor": 1, "dilation_width_factor": 1,
                          "fused_activation_function": 1, "pad_values": 1, "padding": 0,
                          "stride_height": 1, "stride_width": 2}
    g = m.Subgraphs(0)
    conv_opts = tflite.Conv2DOptions()
    op0 = g.Operators(0).BuiltinOptions()
    conv_opts.Init(op0.Bytes, op0.Pos)
    assert (conv_opts.StrideH(), conv_opts.StrideW(), conv_opts.Padding()) == (2, 1, tflite.Padding.SAME)
    pool = tflite.Pool2DOptions()
    op3 = g.Operators(3).BuiltinOptions()
    pool.Init(op3.Bytes, op3.Pos)
    assert (pool.FilterHeight(), pool.FilterWidth(), pool.Padding()) == (3, 2, tflite.Padding.VALID)
    quant = g.Tensors(g.Operators(1).OutputsAsNumpy()[0])
    assert quant.Type() == tflite.TensorType.INT32 and list(quant.ShapeAsNumpy()) == [1, 5, 8, 2]
    back = parse_tflite(data, "tiny")
    for a, b in zip(graph.ops, back.ops):
        assert (a.kind, a.params) == (b.kind, b.params)
        for key in a.arrays:
            assert np.array_equal(a.arrays[key], b.arrays[key])
    weights = g.Tensors(g.Operators(0).InputsAsNumpy()[1])
    raw = m.Buffers(weights.Buffer()).DataAsNumpy().tobytes()
    assert np.array_equal(np.frombuffer(raw, "<f4").reshape(40, 3, 3, 3), ops[0].arrays["weights"])


def test_invalid_graph_and_bad_path(tmp_path):
    bad = EngineGraph("bad", (8, 8, 3), [Op("bconv2d", "b", "rest", {}, {})])
    with pytest.raises(HbvprError, match="bconv2d"):
        serialize_tflite(bad)
    good = EngineGraph("ok", (8, 8, 3), [Op("max_pool2d", "p", "rest",
                                            {"filter": [2, 2], "stride": [2, 2], "padding": "VALID"})])
    with pytest.raises(HbvprError, match="does not exist"):
        write_tflite(good, tmp_path / "no" / "such" / "m.tflite")
    path = write_tflite(good, tmp_path / "m.tflite")
    assert read_tflite(path).ops[0].params["filter"] == [2, 2]
