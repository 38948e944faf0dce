"""Engine graph records: an ordered list of ``Op`` on a single tensor chain, plus their constants.

An ``EngineGraph`` is what every format reader/writer produces or consumes (``tflite_read``,
``tflite_write``, ``hbvpr_file``, ``torch_bridge``). It is plain data: each ``Op`` holds a
JSON-serializable ``params`` dict (ints, strings, lists of ints) and an ``arrays`` dict of numpy
arrays. The runner in ``engine/model.py`` compiles a graph into numba kernels.

Op kinds, their ``params`` and ``arrays`` (shapes per image, NHWC, batch axis omitted):

- ``depthwise_conv2d``: params ``stride`` [sh, sw], ``padding`` "SAME"|"VALID", ``depth_multiplier`` M;
  arrays ``weights`` float32 [KH, KW, C*M], ``bias`` float32 [C*M].
  ``y[oy, ox, c*M+m] = bias + sum_{ky,kx} x[oy*sh+ky-pt, ox*sw+kx-pl, c] * w[ky, kx, c*M+m]``
  (float32, ky outer, kx inner, separate mul and add; zero padding).
- ``conv2d``: params ``stride``, ``padding``; arrays ``weights`` float32 [O, KH, KW, I], ``bias`` float32 [O].
  ``y = (sum over (ky, kx, ic) in that order of x*w) + bias`` (float32, zero padding).
- ``quantize``: no params. float32 [..., C] -> int32 [..., ceil(C/32)], bit = (x <= -FLT_MIN).
- ``bconv2d``: params ``channels_in``, ``stride``, ``padding``, ``pad_values`` (1: pad with +1, i.e. zero
  words; 0 only allowed where no padding happens), ``activation`` "NONE"|"RELU"|"RELU6"|"RELU_N1_TO_1";
  arrays ``filter_bits`` int32 [O, KH, KW, ceil(Cin/32)], ``post_multiplier``, ``post_bias`` float32 [O].
  ``popc = sum popcount(x_bits XOR w_bits)``, ``K = KH*KW*Cin``, output float32 through LCE's transform
  ``f32(f32(clamp(2*popc, K-act_max, K-act_min)) * f32(-m) + f32(b + K*m))``.
- ``max_pool2d``: params ``filter`` [fh, fw], ``stride`` [sh, sw], ``padding``. Padded cells are excluded.
- ``mul`` / ``add``: arrays ``constant`` float32 [C], broadcast over the last axis (flush-to-zero).

Every op has a ``name`` (e.g. ``conv1``) and a ``stage``: ``"first"`` for the first-stage ops (HB-DS
depthwise + quantize + 1x1 bconv, or FloppyNet's float conv), ``"rest"`` otherwise.

``validate()`` is strict, so a graph that passes it runs with bounded memory: every integer parameter is
a true int (no bool, float or scalar-for-pair) in a range sane for a 227x227 network (``MAX_*`` below:
the authors' models use strides <= 4, kernels <= 11, depth multipliers <= 48, <= 256 channels); every
tensor of one image and every kernel intermediate (a padded copy of a conv input) must fit
``limits.max_tensor_bytes``; every float array must be finite (a NaN/inf weight, bias, batch-norm
constant or multiplier is refused naming the op and the array: the kernel paths would disagree on it).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .. import limits
from ..errors import HbvprError

OP_KINDS = ("depthwise_conv2d", "conv2d", "quantize", "bconv2d", "max_pool2d", "mul", "add")
PADDINGS = ("SAME", "VALID")
ACTIVATIONS = ("NONE", "RELU", "RELU6", "RELU_N1_TO_1")
STAGES = ("first", "rest")
MAX_INPUT_SIDE = 4096
MAX_CHANNELS = 65536
MAX_KERNEL = 64
MAX_STRIDE = 16
MAX_DEPTH_MULTIPLIER = 256
MAX_OPS = 1024
MAX_NAME_CHARS = 200

# kind -> (required params, {array name: dtype})
_SCHEMA: dict[str, tuple[tuple[str, ...], dict[str, type]]] = {
    "depthwise_conv2d": (("stride", "padding", "depth_multiplier"),
                         {"weights": np.float32, "bias": np.float32}),
    "conv2d": (("stride", "padding"), {"weights": np.float32, "bias": np.float32}),
    "quantize": ((), {}),
    "bconv2d": (("channels_in", "stride", "padding", "pad_values", "activation"),
                {"filter_bits": np.int32, "post_multiplier": np.float32, "post_bias": np.float32}),
    "max_pool2d": (("filter", "stride", "padding"), {}),
    "mul": ((), {"constant": np.float32}),
    "add": ((), {"constant": np.float32}),
}


@dataclass
class Op:
    """One engine operation: ``kind``, ``name``, ``stage``, JSON-able ``params``, numpy ``arrays``."""

    kind: str
    name: str
    stage: str = "rest"
    params: dict = field(default_factory=dict)
    arrays: dict = field(default_factory=dict)

    def spec(self) -> dict:
        """Return the JSON-serializable part of the op (everything but the arrays' data)."""
        return {"kind": self.kind, "name": self.name, "stage": self.stage, "params": dict(self.params),
                "arrays": sorted(self.arrays)}


@dataclass
class EngineGraph:
    """An op chain: input float32 NHWC ``input_shape`` [H, W, C] -> ``ops`` in order -> output.

    ``name`` is the model name (e.g. ``"HB12-FN"``); ``metadata`` is a JSON-able dict (source file,
    sha256, ...).
    """

    name: str
    input_shape: tuple
    ops: list
    metadata: dict = field(default_factory=dict)

    # ---- serialization helpers (used by formats/hbvpr_file.py) -------------------------------
    def to_spec(self) -> tuple[dict, dict]:
        """Return (JSON-able dict, flat arrays dict with keys ``"<op index>/<array name>"``)."""
        spec = {"name": self.name, "input_shape": [int(v) for v in self.input_shape],
                "metadata": dict(self.metadata), "ops": [op.spec() for op in self.ops]}
        arrays = {f"{i}/{key}": np.ascontiguousarray(arr)
                  for i, op in enumerate(self.ops) for key, arr in op.arrays.items()}
        return spec, arrays

    @classmethod
    def from_spec(cls, spec: dict, arrays: dict) -> "EngineGraph":
        """Rebuild a graph from ``to_spec()`` output (strictly typed); raise HbvprError when inconsistent."""
        if not isinstance(spec, dict) or not isinstance(spec.get("ops"), list):
            raise HbvprError("malformed engine graph: expected an object with an 'ops' list")
        if len(spec["ops"]) > MAX_OPS:
            raise HbvprError(f"malformed engine graph: {len(spec['ops'])} ops (at most {MAX_OPS})")
        ops = []
        for i, o in enumerate(spec["ops"]):
            if (not isinstance(o, dict) or not isinstance(o.get("params", {}), dict)
                    or not isinstance(o.get("arrays", []), list)
                    or not all(isinstance(k, str) for k in o.get("arrays", []))):
                raise HbvprError(f"malformed engine graph: op {i} is not {{kind, name, stage, params, arrays}}")
            missing = [k for k in o.get("arrays", []) if f"{i}/{k}" not in arrays]
            if "kind" not in o or "name" not in o or missing:
                raise HbvprError(f"malformed engine graph: op {i} lacks {'kind/name' if not missing else missing}")
            ops.append(Op(kind=o["kind"], name=o["name"], stage=o.get("stage", "rest"), params=dict(o.get("params", {})),
                          arrays={k: np.asarray(arrays[f"{i}/{k}"]) for k in o["arrays"]}))
        shape = spec.get("input_shape")
        if not isinstance(shape, list) or not all(type(v) is int for v in shape):
            raise HbvprError(f"malformed engine graph: input_shape must be a list of integers, got {shape!r:.80}")
        metadata = spec.get("metadata", {})
        if not isinstance(metadata, dict):
            raise HbvprError("malformed engine graph: metadata must be an object")
        graph = cls(name=spec.get("name"), input_shape=tuple(shape), ops=ops, metadata=dict(metadata))
        graph.validate()
        return graph

    # ---- checks -------------------------------------------------------------------------------
    def validate(self) -> list:
        """Check every op's params/arrays and the shape chain; return per-op output shapes [H, W, C].

        Raises HbvprError naming the op at fault.
        """
        if not isinstance(self.name, str) or not 0 < len(self.name) <= MAX_NAME_CHARS:
            raise HbvprError(f"model name must be a string of 1..{MAX_NAME_CHARS} characters, got {self.name!r:.80}")
        if not isinstance(self.input_shape, (list, tuple)) or len(self.input_shape) != 3:
            raise HbvprError(f"model {self.name}: input shape {self.input_shape!r:.80} is not [H, W, C]")
        desc = f"model {self.name}: input shape"
        shape = (_int(desc, self.input_shape[0], "height", 1, MAX_INPUT_SIDE),
                 _int(desc, self.input_shape[1], "width", 1, MAX_INPUT_SIDE),
                 _int(desc, self.input_shape[2], "channels", 1, MAX_CHANNELS))
        _check_bytes(f"model {self.name}: input", shape[0] * shape[1] * shape[2] * 4)
        packed = False  # whether the current tensor is bit-packed int32
        channels = shape[2]  # logical channels (for packed tensors: number of ±1 channels)
        shapes = []
        if not isinstance(self.ops, list) or not self.ops:
            raise HbvprError(f"model {self.name}: graph has no ops")
        if len(self.ops) > MAX_OPS:
            raise HbvprError(f"model {self.name}: {len(self.ops)} ops, at most {MAX_OPS} are supported")
        for op in self.ops:
            shape, packed, channels = _check_op(self.name, op, shape, packed, channels)
            _check_bytes(f"model {self.name}: output of op {op.name!r}", shape[0] * shape[1] * shape[2] * 4)
            shapes.append(shape)
        if packed:
            raise HbvprError(f"model {self.name}: graph output is bit-packed; only float32 output is supported")
        return shapes


def conv_output_size(size: int, kernel: int, stride: int, padding: str) -> tuple[int, int]:
    """Return (output size, padding before) for one spatial axis, TFLite's rule.

    VALID: out = (in - k + s) // s, pad 0. SAME: out = ceil(in / s),
    pad_total = max((out-1)*s + k - in, 0), pad_before = pad_total // 2.
    """
    if padding == "VALID":
        return (size - kernel + stride) // stride, 0
    out = -(-size // stride)
    pad_total = max((out - 1) * stride + kernel - size, 0)
    return out, pad_total // 2


def _is_int(value) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def _int(desc: str, value, what: str, lo: int, hi: int) -> int:
    """Return ``value`` as int when it is a true integer in [lo, hi]; HbvprError naming ``what`` otherwise."""
    if not _is_int(value) or not lo <= value <= hi:
        raise HbvprError(f"{desc}: {what} must be an integer in {lo}..{hi}, got {value!r:.80}")
    return int(value)


def _pair(op_desc: str, value, what: str, hi: int) -> tuple[int, int]:
    if (not isinstance(value, (list, tuple)) or len(value) != 2
            or not all(_is_int(v) and 1 <= v <= hi for v in value)):
        raise HbvprError(f"{op_desc}: {what} must be a pair [h, w] of integers in 1..{hi}, got {value!r:.80}")
    return int(value[0]), int(value[1])


def _check_bytes(what: str, nbytes: int) -> None:
    lim = limits.current().max_tensor_bytes
    if nbytes > lim:
        raise HbvprError(f"{what} needs {limits.format_bytes(nbytes)} per image, above the limit of "
                         f"{limits.format_bytes(lim)} (max_tensor_bytes; --max-tensor-bytes or HBVPR_MAX_TENSOR_BYTES)")


def _check_finite(desc: str, op: "Op") -> None:
    for key, arr in op.arrays.items():
        if isinstance(arr, np.ndarray) and arr.dtype.kind == "f":
            bad = ~np.isfinite(arr)
            if bad.any():
                where = np.unravel_index(int(np.argmax(bad)), arr.shape)
                raise HbvprError(f"{desc}: array {key!r} holds {int(bad.sum())} non-finite value(s) (NaN or "
                                 f"infinity), the first at {list(map(int, where))}: {arr[where]}")


def _check_array(op_desc: str, op: Op, key: str, dtype, shape: tuple) -> None:
    arr = op.arrays.get(key)
    if not isinstance(arr, np.ndarray):
        raise HbvprError(f"{op_desc}: missing array {key!r}")
    if arr.dtype != dtype:
        raise HbvprError(f"{op_desc}: array {key!r} has dtype {arr.dtype}, expected {np.dtype(dtype)}")
    if tuple(arr.shape) != tuple(shape):
        raise HbvprError(f"{op_desc}: array {key!r} has shape {list(arr.shape)}, expected {list(shape)}")


def _ohwi_kernel(desc: str, op: Op, name: str, dtype, inner: int, per_channel: tuple) -> tuple[int, int, int]:
    """Check an [O, KH, KW, inner] kernel array and its float32 [O] per-channel arrays; return (O, KH, KW)."""
    arr = op.arrays[name]
    if arr.ndim != 4:
        raise HbvprError(f"{desc}: {name} must be [O, KH, KW, {inner}], got shape {list(arr.shape)}")
    out_c, kh, kw = arr.shape[:3]
    _check_array(desc, op, name, dtype, (out_c, kh, kw, inner))
    for key in per_channel:
        _check_array(desc, op, key, np.float32, (out_c,))
    return out_c, kh, kw


def _check_op(model: str, op: Op, shape: tuple, packed: bool, channels: int):
    """Check one op against the incoming tensor; return (out shape, out packed, out channels)."""
    if not isinstance(op, Op) or not isinstance(op.name, str) or not isinstance(op.kind, str):
        raise HbvprError(f"model {model}: malformed op {op!r:.120} (kind and name must be strings)")
    if not isinstance(op.params, dict) or not isinstance(op.arrays, dict):
        raise HbvprError(f"model {model}: op {op.name!r:.80}: params and arrays must be dicts")
    desc = f"model {model}: op {op.name[:MAX_NAME_CHARS]!r} ({op.kind[:40]})"
    if op.kind not in _SCHEMA:
        raise HbvprError(f"{desc}: unsupported op kind; supported: {', '.join(OP_KINDS)}")
    if op.stage not in STAGES:
        raise HbvprError(f"{desc}: stage must be 'first' or 'rest', got {op.stage!r:.80}")
    required, dtypes = _SCHEMA[op.kind]
    for key in required:
        if key not in op.params:
            raise HbvprError(f"{desc}: missing parameter {key!r}")
    for key, dtype in dtypes.items():
        if not isinstance(op.arrays.get(key), np.ndarray):
            raise HbvprError(f"{desc}: missing array {key!r}")
    _check_finite(desc, op)
    if "padding" in op.params and (not isinstance(op.params["padding"], str) or op.params["padding"] not in PADDINGS):
        raise HbvprError(f"{desc}: padding must be SAME or VALID, got {op.params['padding']!r:.80}")
    h, w, c = shape
    if op.kind in ("depthwise_conv2d", "conv2d", "max_pool2d", "mul", "add") and packed:
        raise HbvprError(f"{desc}: expects a float32 input but gets a bit-packed tensor")
    if op.kind == "bconv2d" and not packed:
        raise HbvprError(f"{desc}: expects a bit-packed input (add a quantize op before it)")
    if op.kind == "quantize":
        if packed:
            raise HbvprError(f"{desc}: input is already bit-packed")
        return (h, w, (c + 31) // 32), True, c
    if op.kind in ("mul", "add"):
        _check_array(desc, op, "constant", np.float32, (c,))
        return shape, False, c
    stride = _pair(desc, op.params["stride"], "stride", MAX_STRIDE)
    if op.kind == "max_pool2d":
        fh, fw = _pair(desc, op.params["filter"], "filter", MAX_KERNEL)
        kh, kw = fh, fw
        out_c = c
    elif op.kind == "depthwise_conv2d":
        mult = _int(desc, op.params["depth_multiplier"], "depth_multiplier", 1, MAX_DEPTH_MULTIPLIER)
        wts = op.arrays["weights"]
        if wts.ndim != 3:
            raise HbvprError(f"{desc}: weights must be [KH, KW, C*M], got shape {list(wts.shape)}")
        kh, kw = wts.shape[:2]
        out_c = c * int(mult)
        _check_array(desc, op, "weights", np.float32, (kh, kw, out_c))
        _check_array(desc, op, "bias", np.float32, (out_c,))
    elif op.kind == "conv2d":
        out_c, kh, kw = _ohwi_kernel(desc, op, "weights", np.float32, c, ("bias",))
    else:  # bconv2d
        cin = op.params["channels_in"]
        if not _is_int(cin) or cin != channels:
            raise HbvprError(f"{desc}: channels_in {cin!r:.80} does not match the input's {channels} channels")
        if not isinstance(op.params["activation"], str) or op.params["activation"] not in ACTIVATIONS:
            raise HbvprError(f"{desc}: unsupported activation {op.params['activation']!r:.80}")
        _int(desc, op.params["pad_values"], "pad_values", 0, 1)
        out_c, kh, kw = _ohwi_kernel(desc, op, "filter_bits", np.int32, c, ("post_multiplier", "post_bias"))
    if kh < 1 or kw < 1 or out_c < 1:
        raise HbvprError(f"{desc}: empty kernel or no output channels")
    if kh > MAX_KERNEL or kw > MAX_KERNEL or out_c > MAX_CHANNELS:
        raise HbvprError(f"{desc}: kernel {kh}x{kw} with {out_c} output channels is beyond the supported "
                         f"{MAX_KERNEL}x{MAX_KERNEL} kernels and {MAX_CHANNELS} channels")
    # c: float channels, or int32 words of a bit-packed input (4 bytes each either way)
    _check_bytes(f"{desc}: padded input copy", c * (h + kh + stride[0]) * (w + kw + stride[1]) * 4)
    oh, pt = conv_output_size(h, kh, stride[0], op.params["padding"])
    ow, pl = conv_output_size(w, kw, stride[1], op.params["padding"])
    if oh < 1 or ow < 1:
        raise HbvprError(f"{desc}: kernel {kh}x{kw} does not fit the {h}x{w} input")
    padded = (oh - 1) * stride[0] + kh > h or (ow - 1) * stride[1] + kw > w
    if op.kind == "bconv2d" and op.params["pad_values"] == 0 and padded:
        raise HbvprError(f"{desc}: zero padding (pad_values=0) of a SAME binary conv is not supported")
    return (oh, ow, out_c), False, out_c
