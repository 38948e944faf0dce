"""LCE .tflite importer: structure of the seven files, unsupported content, corrupted bytes."""

import struct

import numpy as np
import pytest

from hbvpr.engine import EngineModel
from hbvpr.errors import HbvprError
from hbvpr.formats.tflite_read import parse_tflite, read_tflite

HB = {"HB1-FN": 1, "HB4-FN": 4, "HB8-FN": 8, "HB12-FN": 12, "HB24-FN": 24, "HB48-FN": 48}


@pytest.mark.parametrize("name,d", sorted(HB.items()))
def test_hb_structure(name, d, lce_model_path):
    g = read_tflite(lce_model_path(name))
    assert g.name == name and g.input_shape == (227, 227, 3)
    kinds = [op.kind for op in g.ops]
    assert kinds == ["depthwise_conv2d", "quantize", "bconv2d", "max_pool2d", "mul", "add", "quantize",
                     "bconv2d", "max_pool2d", "mul", "add", "quantize", "bconv2d", "max_pool2d"]
    assert [op.stage for op in g.ops] == ["first"] * 3 + ["rest"] * 11
    dw, conv1, conv2, conv3 = g.ops[0], g.ops[2], g.ops[7], g.ops[12]
    assert dw.params == {"stride": [4, 4], "padding": "VALID", "depth_multiplier": d}
    assert dw.arrays["weights"].shape == (11, 11, 3 * d)
    assert conv1.params == {"channels_in": 3 * d, "stride": [1, 1], "padding": "VALID", "pad_values": 0,
                            "activation": "NONE"}
    assert conv1.arrays["filter_bits"].shape == (96, 1, 1, (3 * d + 31) // 32)
    assert conv2.params["padding"] == "SAME" and conv2.params["pad_values"] == 1
    assert conv2.arrays["filter_bits"].shape == (256, 5, 5, 3) and conv3.arrays["filter_bits"].shape == (256, 3, 3, 8)
    for conv in (conv1, conv2, conv3):
        assert np.all(conv.arrays["post_multiplier"] == 1) and np.all(conv.arrays["post_bias"] == 0)
    assert g.validate()[-1] == (6, 6, 256)
    assert [op.name for op in g.ops][:3] == ["conv1_dw", "conv1_sign", "conv1"]


def test_hb1_filter_word_example(lce_model_path):
    # spec: HB1 conv1 packed padding bits are zero (Cin = 3 -> only bits 0..2 used)
    fb = read_tflite(lce_model_path("HB1-FN")).ops[2].arrays["filter_bits"]
    assert np.all(fb.view(np.uint32) < 8)


def test_floppynet_structure(lce_model_path):
    g = read_tflite(lce_model_path("FloppyNet"))
    assert [op.kind for op in g.ops][:5] == ["conv2d", "max_pool2d", "mul", "add", "quantize"]
    conv = g.ops[0]
    assert conv.stage == "first" and all(op.stage == "rest" for op in g.ops[1:])
    assert conv.arrays["weights"].shape == (96, 11, 11, 3)
    assert set(np.unique(conv.arrays["weights"])) == {-1.0, 1.0}
    assert conv.params == {"stride": [4, 4], "padding": "VALID"}


@pytest.fixture(scope="module")
def hb12_bytes(lce_model_path):
    return lce_model_path("HB12-FN").read_bytes()


def _field_pos(table, slot: int) -> int:
    off = table._tab.Offset(4 + 2 * slot)
    assert off, "field not present"
    return table._tab.Pos + off


def _patch(data: bytes, pos: int, fmt: str, value) -> bytes:
    buf = bytearray(data)
    struct.pack_into(fmt, buf, pos, value)
    return bytes(buf)


def _model(data):
    import tflite

    return tflite.Model.GetRootAsModel(data, 0)


def test_unsupported_builtin_op_is_named(hb12_bytes):
    m = _model(hb12_bytes)
    code = m.OperatorCodes(m.Subgraphs(0).Operators(3).OpcodeIndex())  # MAX_POOL_2D
    data = _patch(hb12_bytes, _field_pos(code, 0), "<b", 22)  # deprecated_builtin_code -> RESHAPE
    data = _patch(data, _field_pos(code, 3), "<i", 22)
    with pytest.raises(HbvprError, match="unsupported op RESHAPE"):
        parse_tflite(data)


def test_unsupported_custom_op_is_named(hb12_bytes):
    i = hb12_bytes.index(b"LceBconv2d")
    data = hb12_bytes[:i] + b"LceBconvXd" + hb12_bytes[i + 10:]
    with pytest.raises(HbvprError, match="unsupported custom op 'LceBconvXd'"):
        parse_tflite(data)


def test_unsupported_dtype_is_named(hb12_bytes):
    m = _model(hb12_bytes)
    t = m.Subgraphs(0).Tensors(15)  # conv1_sign output (INT32: the type field is stored)
    data = _patch(hb12_bytes, _field_pos(t, 1), "<b", 1)  # FLOAT16
    with pytest.raises(HbvprError, match="FLOAT16"):
        parse_tflite(data)


def _bconv_option_values_pos(data: bytes) -> int:
    """Position of conv1's flexbuffer option values [channels_in=36, dil_h, dil_w, act, pad_values, padding, sh, sw]."""
    op = _model(data).Subgraphs(0).Operators(2)
    start = op._tab.Vector(op._tab.Offset(14))  # slot 5: custom_options
    blob = data[start:start + op.CustomOptionsLength()]
    k = blob.index(bytes([36, 1, 1, 0, 0, 1, 1, 1]))
    return start + k


@pytest.mark.parametrize("index,value,match", [(3, 9, "unsupported fused activation 9"), (1, 2, "dilation"),
                                               (5, 7, "padding value 7")])
def test_unsupported_bconv_options_are_named(hb12_bytes, index, value, match):
    pos = _bconv_option_values_pos(hb12_bytes)
    data = _patch(hb12_bytes, pos + index, "<B", value)
    with pytest.raises(HbvprError, match=match):
        parse_tflite(data)


def test_bconv_relu_is_read_as_supported_activation(hb12_bytes):
    pos = _bconv_option_values_pos(hb12_bytes)
    g = parse_tflite(_patch(hb12_bytes, pos + 3, "<B", 1))
    assert g.ops[2].params["activation"] == "RELU"


def test_unknown_padding_on_a_builtin_op_is_rejected(hb12_bytes):
    m = _model(hb12_bytes)
    op = m.Subgraphs(0).Operators(0)
    import tflite

    opts = tflite.DepthwiseConv2DOptions()
    table = op.BuiltinOptions()
    opts.Init(table.Bytes, table.Pos)
    data = _patch(hb12_bytes, _field_pos(opts, 0), "<b", 5)  # padding enum 5: unknown
    with pytest.raises(HbvprError, match="padding"):
        parse_tflite(data)


def test_thresholded_bconv_is_rejected(hb12_bytes):
    m = _model(hb12_bytes)
    op = m.Subgraphs(0).Operators(2)  # conv1 LceBconv2d, inputs [15, 3, 12, 13, -1]
    vec = op._tab.Vector(op._tab.Offset(6))
    data = _patch(hb12_bytes, vec + 4 * 4, "<i", 13)
    with pytest.raises(HbvprError, match="thresholds"):
        parse_tflite(data)


def test_not_a_tflite_file(tmp_path):
    p = tmp_path / "x.tflite"
    p.write_bytes(b"hello world, this is not a flatbuffer")
    with pytest.raises(HbvprError, match="TFL3"):
        read_tflite(p)
    with pytest.raises(HbvprError, match="cannot read"):
        read_tflite(tmp_path / "missing.tflite")


def _check_mutant(data: bytes, ran: list) -> None:
    """A mutated file either raises HbvprError or yields a valid graph that runs."""
    try:
        g = parse_tflite(data)
    except HbvprError:
        return
    if len(ran) < 3:  # run a few surviving mutants end to end: no crash, defined output shape
        out = EngineModel(g).forward(np.zeros((1, *g.input_shape), np.float32))
        assert out.shape[1:] == tuple(g.validate()[-1])
        ran.append(1)


def test_truncated_files_raise_clear_errors(hb12_bytes):
    n = len(hb12_bytes)
    for cut in [0, 4, 8, 15, 16, 100, 1000, n // 4, n // 2, n - 2000, n - 100, n - 1]:
        with pytest.raises(HbvprError):
            parse_tflite(hb12_bytes[:cut])


def test_random_bytes_and_flipped_bytes_never_crash(hb12_bytes):
    rng = np.random.default_rng(20261213)
    ran = []
    for _ in range(20):
        junk = rng.integers(0, 256, rng.integers(16, 5000), dtype=np.uint8).tobytes()
        _check_mutant(junk[:4] + b"TFL3" + junk[8:], ran)
    head = len(hb12_bytes) - sum(a.nbytes for a in [])  # whole file
    for _ in range(150):
        buf = bytearray(hb12_bytes)
        for pos in rng.integers(0, head, rng.integers(1, 8)):
            buf[pos] ^= int(rng.integers(1, 256))
        _check_mutant(bytes(buf), ran)
    # flips concentrated on the metadata region at the end of the file (tables, vectors, options)
    tail = len(hb12_bytes) - 4000
    for _ in range(150):
        buf = bytearray(hb12_bytes)
        for pos in rng.integers(tail, len(hb12_bytes), rng.integers(1, 4)):
            buf[pos] ^= int(rng.integers(1, 256))
        _check_mutant(bytes(buf), ran)
