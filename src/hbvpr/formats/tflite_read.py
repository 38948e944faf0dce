"""Read a Larq Compute Engine ``.tflite`` flatbuffer into an ``EngineGraph`` (no TensorFlow needed).

Parses with the ``flatbuffers`` package and the ``tflite`` package's generated schema classes; custom
options (``LceBconv2d``) with ``flatbuffers.flexbuffers``. Supported: one subgraph forming a single
chain of ``DEPTHWISE_CONV_2D``, ``CONV_2D``, ``MAX_POOL_2D``, ``MUL``, ``ADD`` (float32, no fused
activation) and the custom ``LceQuantize`` and ``LceBconv2d`` (float32 output). Anything else -- other
ops, dtypes, quantized tensors, dilation, grouped or bit-packed-output bconvs -- is rejected with an
``HbvprError`` naming the op (each op's options and constants: :mod:`.tflite_ops`). Truncated or corrupted files raise ``HbvprError`` too: every vector length
and buffer range is checked against the file size before use (see specs/lce_tflite.md, section 1).
"""

from __future__ import annotations

import hashlib
import struct
from pathlib import Path

import numpy as np

from ..ir.graph import EngineGraph, Op
from ..errors import HbvprError, printable
from .tflite_ops import OpDecoder

# TFLite enums used here (schema.fbs)
_OPS = {0: "ADD", 3: "CONV_2D", 4: "DEPTHWISE_CONV_2D", 17: "MAX_POOL_2D", 18: "MUL", 32: "CUSTOM"}
_CUSTOM_OPS = ("LceQuantize", "LceBconv2d")
_TENSOR_TYPES = {0: "FLOAT32", 2: "INT32"}
_MAX_FILE_BYTES = 1 << 30
_MAX_DIM = 1 << 14  # largest accepted spatial/channel size of the graph input
_MAX_ELEMENTS = 1 << 26  # largest accepted input tensor (elements per image)

# exceptions the flatbuffers/flexbuffers readers raise on malformed bytes
_PARSE_ERRORS = (struct.error, IndexError, ValueError, TypeError, KeyError, OverflowError,
                 UnicodeDecodeError, RecursionError, AttributeError)


def read_tflite(path) -> EngineGraph:
    """Parse an LCE ``.tflite`` file into an ``EngineGraph``; raise HbvprError on anything unsupported."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise HbvprError(f"cannot read model file {path}: {exc.strerror or exc}") from None
    if len(data) > _MAX_FILE_BYTES:
        raise HbvprError(f"model file {path} is too large ({len(data)} bytes)")
    return parse_tflite(data, name=path.stem, source=str(path))


def parse_tflite(data: bytes, name: str = "model", source: str = "<bytes>") -> EngineGraph:
    """Parse ``.tflite`` bytes into an ``EngineGraph`` named ``name`` (``source`` appears in errors)."""
    data = bytes(data)
    if len(data) < 16 or data[4:8] != b"TFL3":
        raise HbvprError(f"{source} is not a TFLite flatbuffer (missing 'TFL3' identifier)")
    try:
        reader = _Reader(data, source)
        ops = reader.read_ops()
        input_shape = reader.input_shape
    except HbvprError:
        raise
    except _PARSE_ERRORS as exc:
        raise HbvprError(f"{source} is corrupted or truncated ({type(exc).__name__}: {exc})") from None
    _assign_stages(ops)
    graph = EngineGraph(name=name, input_shape=input_shape, ops=ops,
                        metadata={"source": source, "format": "tflite",
                                  "sha256": hashlib.sha256(data).hexdigest()})
    try:
        inferred = graph.validate()
    except HbvprError as exc:
        raise HbvprError(f"{source}: {exc}") from None
    for op, shape, declared in zip(ops, inferred, reader.out_shapes):
        if [1, *shape] != declared:
            raise HbvprError(f"{source}: op {op.name!r} ({op.kind}) computes shape {[1, *shape]} but the file "
                             f"declares {declared}; file corrupted or unsupported")
    return graph


class _Reader(OpDecoder):
    """Bounds-checked access to one subgraph of a TFLite model; the op chain (each op by ``OpDecoder``)."""

    def __init__(self, data: bytes, source: str):
        import tflite  # generated schema classes (package ``tflite``)

        self.tfl = tflite
        self.data = data
        self.source = source
        root = struct.unpack_from("<I", data, 0)[0]
        self._check_offset(root, 4, "root table")
        self.model = tflite.Model.GetRootAsModel(data, 0)
        if self.model.Version() != 3:
            raise HbvprError(f"{source}: unsupported TFLite schema version {self.model.Version()}")
        n_sub = self._length(self.model.SubgraphsLength(), "subgraphs")
        if n_sub != 1:
            raise HbvprError(f"{source}: expected exactly 1 subgraph, found {n_sub}")
        self.sub = self.model.Subgraphs(0)
        self.n_tensors = self._length(self.sub.TensorsLength(), "tensors")
        self.n_buffers = self._length(self.model.BuffersLength(), "buffers")
        self.n_codes = self._length(self.model.OperatorCodesLength(), "operator codes")
        self.tensors = {}

    # ---- low-level checks ----------------------------------------------------------------
    def _check_offset(self, offset: int, size: int, what: str) -> None:
        if offset < 0 or size < 0 or offset + size > len(self.data):
            raise HbvprError(f"{self.source}: {what} lies outside the file (truncated or corrupted)")

    def _length(self, n: int, what: str, item_bytes: int = 4) -> int:
        if n < 0 or n * item_bytes > len(self.data):
            raise HbvprError(f"{self.source}: implausible number of {what} ({n}); file corrupted")
        return int(n)

    def _int_vector(self, obj, method: str, what: str) -> list:
        n = self._length(getattr(obj, method + "Length")(), what)
        return [int(v) for v in getattr(obj, method + "AsNumpy")()] if n else []

    # ---- tensors ---------------------------------------------------------------------------
    def tensor(self, index: int, op_desc: str) -> dict:
        """Return {index, name, shape, dtype, const (array or None)} for tensor ``index``."""
        if index in self.tensors:
            return self.tensors[index]
        if not 0 <= index < self.n_tensors:
            raise HbvprError(f"{self.source}: {op_desc} refers to tensor {index}, "
                             f"but the model has {self.n_tensors} tensors")
        t = self.sub.Tensors(index)
        tname = printable((t.Name() or b"").decode("utf-8", "replace"))
        ttype = t.Type()
        if ttype not in _TENSOR_TYPES:
            raise HbvprError(f"{self.source}: {op_desc}: tensor {index} ({tname}) has unsupported dtype "
                             f"{_enum_name(self.tfl.TensorType, ttype)}; only FLOAT32 and INT32 are supported")
        q = t.Quantization()
        if q is not None and (q.ScaleLength() > 0 or q.ZeroPointLength() > 0 or q.DetailsType() != 0):
            raise HbvprError(f"{self.source}: {op_desc}: tensor {index} ({tname}) is quantized; "
                             "quantized models are not supported")
        if t.Sparsity() is not None:
            raise HbvprError(f"{self.source}: {op_desc}: tensor {index} ({tname}) is sparse; not supported")
        shape = self._int_vector(t, "Shape", "shape dims")
        if any(d < 0 for d in shape) or len(shape) > 8:
            raise HbvprError(f"{self.source}: tensor {index} ({tname}) has invalid shape {shape}")
        dtype = np.float32 if ttype == 0 else np.int32
        const = self._buffer(t.Buffer(), index, tname, shape, dtype)
        info = {"index": index, "name": tname, "shape": shape, "dtype": dtype, "const": const}
        self.tensors[index] = info
        return info

    def _buffer(self, bidx: int, tindex: int, tname: str, shape: list, dtype):
        if not 0 <= bidx < self.n_buffers:
            raise HbvprError(f"{self.source}: tensor {tindex} ({tname}) refers to missing buffer {bidx}")
        if bidx == 0:
            return None
        buf = self.model.Buffers(bidx)
        offset, size = int(buf.Offset()), int(buf.Size())
        if offset > 1:  # data stored outside the flatbuffer (large models)
            self._check_offset(offset, size, f"buffer {bidx}")
            raw = self.data[offset:offset + size]
        else:
            n = self._length(buf.DataLength(), f"bytes in buffer {bidx}", 1)
            if n == 0:
                return None
            raw = buf.DataAsNumpy().tobytes()
            if len(raw) != n:
                raise HbvprError(f"{self.source}: buffer {bidx} is truncated")
        count = int(np.prod(shape)) if shape else 1
        if len(raw) != count * 4:
            raise HbvprError(f"{self.source}: tensor {tindex} ({tname}): buffer holds {len(raw)} bytes, "
                             f"shape {shape} needs {count * 4}")
        return np.frombuffer(raw, dtype=np.dtype(dtype).newbyteorder("<")).astype(dtype).reshape(shape)

    # ---- graph ------------------------------------------------------------------------------
    def read_ops(self) -> list:
        inputs = self._int_vector(self.sub, "Inputs", "graph inputs")
        outputs = self._int_vector(self.sub, "Outputs", "graph outputs")
        if len(inputs) != 1 or len(outputs) != 1:
            raise HbvprError(f"{self.source}: expected 1 graph input and 1 output, found "
                             f"{len(inputs)} and {len(outputs)}")
        inp = self.tensor(inputs[0], "graph input")
        if inp["dtype"] != np.float32 or len(inp["shape"]) != 4 or inp["const"] is not None:
            raise HbvprError(f"{self.source}: graph input must be a float32 NHWC tensor, got "
                             f"{np.dtype(inp['dtype']).name} {inp['shape']}")
        if inp["shape"][0] != 1:
            raise HbvprError(f"{self.source}: graph input batch must be 1 in the file, got {inp['shape']}")
        self.input_shape = tuple(inp["shape"][1:])
        if max(self.input_shape) > _MAX_DIM or int(np.prod(self.input_shape)) > _MAX_ELEMENTS:
            raise HbvprError(f"{self.source}: implausible input shape {inp['shape']}")
        self.out_shapes = []
        n_ops = self._length(self.sub.OperatorsLength(), "operators")
        ops = []
        current = inputs[0]
        counters = {"conv": 0}
        for i in range(n_ops):
            op, out = self._read_op(i, current, counters)
            ops.append(op)
            self.out_shapes.append(list(self.tensors[out]["shape"]))
            current = out
        if current != outputs[0]:
            raise HbvprError(f"{self.source}: the op chain does not end at the graph output tensor "
                             f"{outputs[0]} (the engine supports single-chain graphs only)")
        return ops

    def _opcode(self, op, desc: str) -> tuple:
        idx = op.OpcodeIndex()
        if not 0 <= idx < self.n_codes:
            raise HbvprError(f"{self.source}: {desc} has opcode index {idx} out of range")
        code = self.model.OperatorCodes(idx)
        builtin = max(int(code.BuiltinCode()), int(code.DeprecatedBuiltinCode()))
        custom = code.CustomCode()
        custom = printable(custom.decode("utf-8", "replace"), 200) if custom else None
        return builtin, custom

    def _read_op(self, i: int, current: int, counters: dict):
        op = self.sub.Operators(i)
        builtin, custom = self._opcode(op, f"operator {i}")
        kind = custom if builtin == 32 else _OPS.get(builtin)
        if builtin == 32 and custom not in _CUSTOM_OPS:
            raise HbvprError(f"{self.source}: operator {i}: unsupported custom op {custom!r}; "
                             f"supported: {', '.join(_CUSTOM_OPS)}")
        if kind is None:
            raise HbvprError(f"{self.source}: operator {i}: unsupported op "
                             f"{_enum_name(self.tfl.BuiltinOperator, builtin)}; supported: "
                             f"{', '.join(v for v in _OPS.values() if v != 'CUSTOM')}, {', '.join(_CUSTOM_OPS)}")
        desc = f"operator {i} ({kind})"
        ins = self._int_vector(op, "Inputs", "op inputs")
        outs = self._int_vector(op, "Outputs", "op outputs")
        if len(outs) != 1:
            raise HbvprError(f"{self.source}: {desc} has {len(outs)} outputs; expected 1")
        out = self.tensor(outs[0], desc)
        if out["const"] is not None:
            raise HbvprError(f"{self.source}: {desc} writes to a constant tensor")
        want_out = np.int32 if kind == "LceQuantize" else np.float32
        if out["dtype"] != want_out:
            what = "a bit-packed int32 (thresholded) output" if kind == "LceBconv2d" else \
                f"output dtype {np.dtype(out['dtype']).name}"
            raise HbvprError(f"{self.source}: {desc} has {what}; not supported")
        if kind in ("MUL", "ADD"):
            return self._elementwise(op, kind, desc, ins, current, counters), outs[0]
        if not ins or ins[0] != current:
            raise HbvprError(f"{self.source}: {desc} does not read the previous op's output "
                             "(the engine supports single-chain graphs only)")
        x = self.tensor(ins[0], desc)
        if kind == "LceQuantize":
            if len(ins) != 1 or x["dtype"] != np.float32:
                raise HbvprError(f"{self.source}: {desc} must have a single float32 input")
            return Op("quantize", f"conv{counters['conv'] + 1}_sign"), outs[0]
        if kind == "MAX_POOL_2D":
            return self._max_pool(op, desc, counters), outs[0]
        if kind == "DEPTHWISE_CONV_2D":
            return self._depthwise(op, desc, ins, counters), outs[0]
        if kind == "CONV_2D":
            return self._conv2d(op, desc, ins, counters), outs[0]
        return self._bconv(op, desc, ins, counters), outs[0]


def _assign_stages(ops: list) -> None:
    """Tag the first-stage ops: a leading CONV_2D, or a leading depthwise + quantize + 1x1 bconv."""
    if not ops:
        return
    if ops[0].kind == "conv2d":
        ops[0].stage = "first"
    elif ops[0].kind == "depthwise_conv2d":
        ops[0].stage = "first"
        if len(ops) >= 3 and ops[1].kind == "quantize" and ops[2].kind == "bconv2d" \
                and ops[2].arrays["filter_bits"].shape[1:3] == (1, 1):
            ops[1].stage = "first"
            ops[2].stage = "first"


def _enum_name(enum_cls, value: int) -> str:
    for key, val in vars(enum_cls).items():
        if not key.startswith("_") and val == value:
            return f"{key} ({value})"
    return f"code {value}"
