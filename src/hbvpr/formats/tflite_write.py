"""Write an engine graph as a Larq Compute Engine (LCE) ``.tflite`` flatbuffer, without TensorFlow.

The file follows ``specs/lce_tflite.md`` sections 1-4, i.e. what the LCE converter produces for the
authors' networks, so LCE's interpreter and ARM runtime (``lce_benchmark_model``, ``lce_cnn``) run it:

- ``TFL3`` file identifier, schema ``version = 3``, one subgraph ``main``, metadata
  ``min_runtime_version = "1.5.0"`` and a ``serving_default`` SignatureDef (``input_1`` -> output).
- Operator codes set both ``builtin_code`` and ``deprecated_builtin_code`` (version 1).
- Engine op -> TFLite op (tensors NHWC, batch 1, ``shape_signature`` batch -1):

  ========================  ==========================================================================
  ``depthwise_conv2d``      ``DEPTHWISE_CONV_2D`` [x, W ``[1,KH,KW,C*M]``, bias], DepthwiseConv2DOptions
  ``conv2d``                ``CONV_2D`` [x, W ``[O,KH,KW,I]``, bias], Conv2DOptions
  ``quantize``              custom ``LceQuantize`` (empty custom options), int32 ``[...,ceil(C/32)]``
  ``bconv2d``               custom ``LceBconv2d`` [x, filter int32 OHWI, post_multiplier, post_bias, -1]
                            with a flexbuffer map of ``channels_in``, ``dilation_{height,width}_factor``,
                            ``fused_activation_function``, ``pad_values``, ``padding``, ``stride_{h,w}``
  ``max_pool2d``            ``MAX_POOL_2D``, Pool2DOptions
  ``mul`` / ``add``         ``MUL`` / ``ADD`` with the ``[C]`` constant, Mul/AddOptions
  ========================  ==========================================================================

  The TFLite enums are used throughout: padding SAME = 0, VALID = 1; activation NONE = 0, RELU = 1,
  RELU_N1_TO_1 = 2, RELU6 = 3. Identical constant arrays are stored once and shared (as the converter
  shares the bconvs' multiplier/bias).

Constant data is stored little-endian in 16-byte aligned buffers; buffer 0 is the empty sentinel.
"""

from __future__ import annotations

import os
from pathlib import Path

import flatbuffers
import numpy as np
import tflite
from flatbuffers import flexbuffers

from ..ir.graph import EngineGraph
from ..errors import HbvprError
from ..fileio import atomic_write

SCHEMA_VERSION = 3
MIN_RUNTIME_VERSION = "1.5.0"
FILE_IDENTIFIER = b"TFL3"

_BUILTIN = tflite.BuiltinOperator
_OPTIONS = tflite.BuiltinOptions
_PADDING = {"SAME": tflite.Padding.SAME, "VALID": tflite.Padding.VALID}
_ACTIVATION = {
    "NONE": tflite.ActivationFunctionType.NONE,
    "RELU": tflite.ActivationFunctionType.RELU,
    "RELU_N1_TO_1": tflite.ActivationFunctionType.RELU_N1_TO_1,
    "RELU6": tflite.ActivationFunctionType.RELU6,
}
_TENSOR_TYPE = {np.dtype(np.float32): tflite.TensorType.FLOAT32,
                np.dtype(np.int32): tflite.TensorType.INT32}


def _pair(value) -> tuple[int, int]:
    if isinstance(value, (int, np.integer)):
        return int(value), int(value)
    return int(value[0]), int(value[1])


class _TensorTable:
    """Collect tensors (name, shape, dtype, constant data) and opcode/buffer tables while ops are laid out."""

    def __init__(self):
        self.tensors: list[dict] = []
        self.buffers: list[bytes] = [b""]  # buffer 0: the empty sentinel
        self._constants: dict[tuple, int] = {}
        self.opcodes: list[tuple[int, str | None]] = []

    def activation(self, name: str, shape: tuple, dtype) -> int:
        """Add a non-constant tensor of one image ``shape`` [H, W, C] (stored as [1, H, W, C])."""
        self.tensors.append({"name": name, "shape": [1, *map(int, shape)], "dtype": np.dtype(dtype),
                             "buffer": 0, "signature": [-1, *map(int, shape)]})
        return len(self.tensors) - 1

    def constant(self, name: str, array: np.ndarray) -> int:
        """Add a constant tensor (or reuse an identical one already stored)."""
        array = np.ascontiguousarray(array)
        if array.dtype not in _TENSOR_TYPE:
            raise HbvprError(f"tflite writer: constant {name} has unsupported dtype {array.dtype}")
        data = array.astype(array.dtype.newbyteorder("<"), copy=False).tobytes()
        key = (array.dtype.str, array.shape, data)
        if key in self._constants:
            return self._constants[key]
        self.buffers.append(data)
        self.tensors.append({"name": name, "shape": list(array.shape), "dtype": array.dtype,
                             "buffer": len(self.buffers) - 1, "signature": None})
        self._constants[key] = len(self.tensors) - 1
        return len(self.tensors) - 1

    def opcode(self, builtin: int, custom: str | None = None) -> int:
        """Return the index of the operator code (added on first use)."""
        key = (int(builtin), custom)
        if key not in self.opcodes:
            self.opcodes.append(key)
        return self.opcodes.index(key)


def _bconv_options(op) -> bytes:
    p = op.params
    sh, sw = _pair(p["stride"])
    return bytes(flexbuffers.Dumps({
        "channels_in": int(p["channels_in"]),
        "dilation_height_factor": 1,
        "dilation_width_factor": 1,
        "fused_activation_function": int(_ACTIVATION[p["activation"]]),
        "pad_values": int(p["pad_values"]),
        "padding": int(_PADDING[p["padding"]]),
        "stride_height": sh,
        "stride_width": sw,
    }))


def _lay_out(graph: EngineGraph) -> tuple[_TensorTable, list[dict], int, int]:
    """Map engine ops to TFLite operators; return (table, operators, input tensor, output tensor)."""
    shapes = graph.validate()
    table = _TensorTable()
    current = table.activation("input_1", tuple(graph.input_shape), np.float32)
    graph_input = current
    operators: list[dict] = []
    for op, shape in zip(graph.ops, shapes):
        a = op.arrays
        out_dtype = np.int32 if op.kind == "quantize" else np.float32
        entry: dict = {"custom_options": None, "options": None}
        if op.kind == "depthwise_conv2d":
            w = a["weights"]
            inputs = [current, table.constant(f"{op.name}/weights", w.reshape(1, *w.shape)),
                      table.constant(f"{op.name}/bias", a["bias"])]
            entry.update(opcode=table.opcode(_BUILTIN.DEPTHWISE_CONV_2D),
                         options=("depthwise", op))
        elif op.kind == "conv2d":
            inputs = [current, table.constant(f"{op.name}/weights", a["weights"]),
                      table.constant(f"{op.name}/bias", a["bias"])]
            entry.update(opcode=table.opcode(_BUILTIN.CONV_2D), options=("conv", op))
        elif op.kind == "quantize":
            inputs = [current]
            entry.update(opcode=table.opcode(_BUILTIN.CUSTOM, "LceQuantize"), custom_options=b"")
        elif op.kind == "bconv2d":
            inputs = [current, table.constant(f"{op.name}/filter_bits", a["filter_bits"]),
                      table.constant(f"{op.name}/post_multiplier", a["post_multiplier"]),
                      table.constant(f"{op.name}/post_bias", a["post_bias"]), -1]
            entry.update(opcode=table.opcode(_BUILTIN.CUSTOM, "LceBconv2d"),
                         custom_options=_bconv_options(op))
        elif op.kind == "max_pool2d":
            inputs = [current]
            entry.update(opcode=table.opcode(_BUILTIN.MAX_POOL_2D), options=("pool", op))
        elif op.kind in ("mul", "add"):
            inputs = [current, table.constant(f"{op.name}/constant", a["constant"])]
            code = _BUILTIN.MUL if op.kind == "mul" else _BUILTIN.ADD
            entry.update(opcode=table.opcode(code), options=(op.kind, op))
        else:  # validate() already rejects unknown kinds
            raise HbvprError(f"tflite writer: op {op.name!r} has unsupported kind {op.kind!r}")
        current = table.activation(op.name, shape, out_dtype)
        entry.update(inputs=inputs, outputs=[current])
        operators.append(entry)
    return table, operators, graph_input, current


def _int_vector(builder: flatbuffers.Builder, values) -> int:
    return builder.CreateNumpyVector(np.asarray(values, dtype=np.int32))


def _byte_vector(builder: flatbuffers.Builder, data: bytes, alignment: int = 16) -> int:
    builder.StartVector(1, len(data), alignment)
    builder.head = builder.head - len(data)
    builder.Bytes[builder.head : builder.head + len(data)] = data
    return builder.EndVector()


def _builtin_options(builder: flatbuffers.Builder, spec) -> tuple[int, int]:
    """Build the builtin options table; return (BuiltinOptions union type, offset)."""
    kind, op = spec
    p = op.params
    act = tflite.ActivationFunctionType.NONE
    if kind == "depthwise":
        sh, sw = _pair(p["stride"])
        m = tflite
        m.DepthwiseConv2DOptionsStart(builder)
        m.DepthwiseConv2DOptionsAddPadding(builder, _PADDING[p["padding"]])
        m.DepthwiseConv2DOptionsAddStrideW(builder, sw)
        m.DepthwiseConv2DOptionsAddStrideH(builder, sh)
        m.DepthwiseConv2DOptionsAddDepthMultiplier(builder, int(p["depth_multiplier"]))
        m.DepthwiseConv2DOptionsAddFusedActivationFunction(builder, act)
        m.DepthwiseConv2DOptionsAddDilationWFactor(builder, 1)
        m.DepthwiseConv2DOptionsAddDilationHFactor(builder, 1)
        return _OPTIONS.DepthwiseConv2DOptions, m.DepthwiseConv2DOptionsEnd(builder)
    if kind == "conv":
        sh, sw = _pair(p["stride"])
        m = tflite
        m.Conv2DOptionsStart(builder)
        m.Conv2DOptionsAddPadding(builder, _PADDING[p["padding"]])
        m.Conv2DOptionsAddStrideW(builder, sw)
        m.Conv2DOptionsAddStrideH(builder, sh)
        m.Conv2DOptionsAddFusedActivationFunction(builder, act)
        m.Conv2DOptionsAddDilationWFactor(builder, 1)
        m.Conv2DOptionsAddDilationHFactor(builder, 1)
        return _OPTIONS.Conv2DOptions, m.Conv2DOptionsEnd(builder)
    if kind == "pool":
        sh, sw = _pair(p["stride"])
        fh, fw = _pair(p["filter"])
        m = tflite
        m.Pool2DOptionsStart(builder)
        m.Pool2DOptionsAddPadding(builder, _PADDING[p["padding"]])
        m.Pool2DOptionsAddStrideW(builder, sw)
        m.Pool2DOptionsAddStrideH(builder, sh)
        m.Pool2DOptionsAddFilterWidth(builder, fw)
        m.Pool2DOptionsAddFilterHeight(builder, fh)
        m.Pool2DOptionsAddFusedActivationFunction(builder, act)
        return _OPTIONS.Pool2DOptions, m.Pool2DOptionsEnd(builder)
    if kind == "mul":
        m = tflite
        m.MulOptionsStart(builder)
        m.MulOptionsAddFusedActivationFunction(builder, act)
        return _OPTIONS.MulOptions, m.MulOptionsEnd(builder)
    m = tflite
    m.AddOptionsStart(builder)
    m.AddOptionsAddFusedActivationFunction(builder, act)
    return _OPTIONS.AddOptions, m.AddOptionsEnd(builder)


def _build_tensor(builder: flatbuffers.Builder, t: dict) -> int:
    name = builder.CreateString(t["name"])
    shape = _int_vector(builder, t["shape"])
    signature = _int_vector(builder, t["signature"]) if t["signature"] is not None else None
    tflite.TensorStart(builder)
    tflite.TensorAddShape(builder, shape)
    tflite.TensorAddType(builder, _TENSOR_TYPE[t["dtype"]])
    tflite.TensorAddBuffer(builder, t["buffer"])
    tflite.TensorAddName(builder, name)
    if signature is not None:
        tflite.TensorAddShapeSignature(builder, signature)
    return tflite.TensorEnd(builder)


def _build_operator(builder: flatbuffers.Builder, entry: dict) -> int:
    inputs = _int_vector(builder, entry["inputs"])
    outputs = _int_vector(builder, entry["outputs"])
    options = _builtin_options(builder, entry["options"]) if entry["options"] is not None else None
    custom = None
    if entry["custom_options"] is not None:
        custom = _byte_vector(builder, entry["custom_options"], alignment=1)
    m = tflite
    m.OperatorStart(builder)
    m.OperatorAddOpcodeIndex(builder, entry["opcode"])
    m.OperatorAddInputs(builder, inputs)
    m.OperatorAddOutputs(builder, outputs)
    if options is not None:
        m.OperatorAddBuiltinOptionsType(builder, options[0])
        m.OperatorAddBuiltinOptions(builder, options[1])
    if custom is not None:
        m.OperatorAddCustomOptions(builder, custom)
        m.OperatorAddCustomOptionsFormat(builder, tflite.CustomOptionsFormat.FLEXBUFFERS)
    return m.OperatorEnd(builder)


def _vector_of_tables(builder: flatbuffers.Builder, offsets: list[int]) -> int:
    builder.StartVector(4, len(offsets), 4)
    for off in reversed(offsets):
        builder.PrependUOffsetTRelative(off)
    return builder.EndVector()


def _tensor_map(builder: flatbuffers.Builder, name: str, index: int) -> int:
    s = builder.CreateString(name)
    tflite.TensorMapStart(builder)
    tflite.TensorMapAddName(builder, s)
    tflite.TensorMapAddTensorIndex(builder, index)
    return tflite.TensorMapEnd(builder)


def serialize_tflite(graph: EngineGraph, *, description: str = "hbvpr") -> bytes:
    """Return the LCE ``.tflite`` flatbuffer bytes of ``graph`` (validated first; HbvprError if invalid)."""
    table, operators, graph_input, graph_output = _lay_out(graph)
    metadata_buffer = len(table.buffers)
    table.buffers.append(MIN_RUNTIME_VERSION.encode().ljust(16, b"\0"))
    output_name = graph.ops[-1].name

    builder = flatbuffers.Builder(1024 + sum(len(b) + 32 for b in table.buffers))
    # Buffers first (largest), so that the tables end up near the front of the file.
    buffer_offsets = []
    for data in table.buffers:
        vec = _byte_vector(builder, data) if data else None
        tflite.BufferStart(builder)
        if vec is not None:
            tflite.BufferAddData(builder, vec)
        buffer_offsets.append(tflite.BufferEnd(builder))
    buffers = _vector_of_tables(builder, buffer_offsets)

    tensors = _vector_of_tables(builder, [_build_tensor(builder, t) for t in table.tensors])
    ops = _vector_of_tables(builder, [_build_operator(builder, e) for e in operators])
    sg_inputs = _int_vector(builder, [graph_input])
    sg_outputs = _int_vector(builder, [graph_output])
    sg_name = builder.CreateString("main")
    tflite.SubGraphStart(builder)
    tflite.SubGraphAddTensors(builder, tensors)
    tflite.SubGraphAddInputs(builder, sg_inputs)
    tflite.SubGraphAddOutputs(builder, sg_outputs)
    tflite.SubGraphAddOperators(builder, ops)
    tflite.SubGraphAddName(builder, sg_name)
    subgraphs = _vector_of_tables(builder, [tflite.SubGraphEnd(builder)])

    code_offsets = []
    for builtin, custom in table.opcodes:
        custom_off = builder.CreateString(custom) if custom is not None else None
        tflite.OperatorCodeStart(builder)
        tflite.OperatorCodeAddDeprecatedBuiltinCode(builder, min(builtin, 127))
        if custom_off is not None:
            tflite.OperatorCodeAddCustomCode(builder, custom_off)
        tflite.OperatorCodeAddVersion(builder, 1)
        tflite.OperatorCodeAddBuiltinCode(builder, builtin)
        code_offsets.append(tflite.OperatorCodeEnd(builder))
    opcodes = _vector_of_tables(builder, code_offsets)

    meta_name = builder.CreateString("min_runtime_version")
    tflite.MetadataStart(builder)
    tflite.MetadataAddName(builder, meta_name)
    tflite.MetadataAddBuffer(builder, metadata_buffer)
    metadata = _vector_of_tables(builder, [tflite.MetadataEnd(builder)])

    sig_inputs = _vector_of_tables(builder, [_tensor_map(builder, "input_1", graph_input)])
    sig_outputs = _vector_of_tables(builder, [_tensor_map(builder, output_name, graph_output)])
    sig_key = builder.CreateString("serving_default")
    tflite.SignatureDefStart(builder)
    tflite.SignatureDefAddInputs(builder, sig_inputs)
    tflite.SignatureDefAddOutputs(builder, sig_outputs)
    tflite.SignatureDefAddSignatureKey(builder, sig_key)
    tflite.SignatureDefAddSubgraphIndex(builder, 0)
    signatures = _vector_of_tables(builder, [tflite.SignatureDefEnd(builder)])

    desc = builder.CreateString(description)
    tflite.ModelStart(builder)
    tflite.ModelAddVersion(builder, SCHEMA_VERSION)
    tflite.ModelAddOperatorCodes(builder, opcodes)
    tflite.ModelAddSubgraphs(builder, subgraphs)
    tflite.ModelAddDescription(builder, desc)
    tflite.ModelAddBuffers(builder, buffers)
    tflite.ModelAddMetadata(builder, metadata)
    tflite.ModelAddSignatureDefs(builder, signatures)
    model = tflite.ModelEnd(builder)
    builder.Finish(model, file_identifier=FILE_IDENTIFIER)
    return bytes(builder.Output())


def write_tflite(graph: EngineGraph, path: str | os.PathLike, *, description: str = "hbvpr") -> Path:
    """Write ``graph`` as an LCE ``.tflite`` file at ``path`` (atomically: temp file + rename)."""
    path = Path(path)
    data = serialize_tflite(graph, description=description)
    with atomic_write(path, "tflite file") as fh:
        fh.write(data)
    return path
