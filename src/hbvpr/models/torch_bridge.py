"""Torch bridge: a hbvpr PyTorch network (HB{d}-FN, FloppyNet) <-> engine graph. Imports torch.

``torch_to_graph(model)`` exports the descriptor network (up to ``pool5``) in eval-mode semantics
(running batch-norm statistics), as the LCE converter lays it out (``specs/lce_tflite.md`` s. 2):

- HB-DS batch norm folded into the depthwise conv, per output channel ``c`` (float32):
  ``s = gamma / sqrt(var + eps)``, ``w'[..., c] = w[..., c] * s``, ``b'[c] = beta - mean * s``;
- later batch norms as ``mul`` (``s``) then ``add`` (``beta - mean * s``), both float32 ``[C]``;
- binary weights bit-packed (bit 1 = negative, LSB first along input channels, OHWI) with
  ``post_multiplier = 1`` and ``post_bias = 0``; FloppyNet's first conv as a float ``conv2d``
  with weights ``sign(w)`` (+-1) and zero bias.

``graph_to_torch(graph)`` goes the other way (e.g. from an authors' ``.tflite``) so their networks
can be fine-tuned: binary weights become +-1 latent weights; the folded depthwise weights become
the depthwise weights, with its bias in an identity batch norm (gamma 1, beta = bias, mean 0,
var = 1 - eps); each mul/add pair becomes a batch norm (gamma = scale, beta = shift, mean 0,
var = 1 - eps). A graph the torch architecture cannot represent raises ``HbvprError``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import nn

from ..ir.graph import EngineGraph, Op
from ..engine.packing import pack_bool, unpack_bits
from ..errors import HbvprError
from .floppynet import PLACES365_CLASSES, FloppyNet, FNNetwork
from .hbdfn import HBdFN
from ..nn import HBDS, BinaryConv2d, ste_sign

INPUT_SHAPE_HWC = (227, 227, 3)
_F32 = np.float32

# engine op kinds of the two layouts (the authors' LCE files), used to recognise a graph
HB_KINDS = ["depthwise_conv2d", "quantize", "bconv2d", "max_pool2d", "mul", "add", "quantize",
            "bconv2d", "max_pool2d", "mul", "add", "quantize", "bconv2d", "max_pool2d"]
FLOPPYNET_KINDS = ["conv2d", "max_pool2d", "mul", "add", "quantize", "bconv2d", "max_pool2d",
                   "mul", "add", "quantize", "bconv2d", "max_pool2d"]


# ---- torch -> engine ----------------------------------------------------------------------------
def _np(t: torch.Tensor) -> np.ndarray:
    return t.detach().cpu().numpy().astype(_F32)


def bn_scale_shift(bn: nn.modules.batchnorm._BatchNorm) -> tuple[np.ndarray, np.ndarray]:
    """Return float32 ``(scale, shift)`` of an eval-mode batch norm: ``y = x * scale + shift``.

    ``scale = gamma / sqrt(running_var + eps)``, ``shift = beta - running_mean * scale``.
    """
    if bn.running_mean is None or bn.running_var is None:
        raise HbvprError("batch norm without running statistics cannot be exported")
    c = bn.num_features
    gamma = _np(bn.weight) if bn.weight is not None else np.ones(c, _F32)
    beta = _np(bn.bias) if bn.bias is not None else np.zeros(c, _F32)
    scale = (gamma / np.sqrt(_np(bn.running_var) + _F32(bn.eps))).astype(_F32)
    shift = (beta - _np(bn.running_mean) * scale).astype(_F32)
    return scale, shift


def _check_binary(layer: BinaryConv2d, what: str, binary_input: bool = True) -> None:
    if not isinstance(layer, BinaryConv2d) or layer.kernel_quantizer is not ste_sign \
            or (layer.input_quantizer is ste_sign) != binary_input \
            or (binary_input is False and layer.input_quantizer is not None):
        raise HbvprError(f"cannot export {what}: expected a BinaryConv2d with ste_sign quantizers")
    if layer.padding == "same" and layer.pad_value != 1.0:
        raise HbvprError(f"cannot export {what}: SAME padding with pad_value {layer.pad_value} "
                         "(the engine pads binary convs with +1)")


def _bconv_op(layer: BinaryConv2d, name: str, stage: str) -> Op:
    w_ohwi = layer.weight.detach().cpu().permute(0, 2, 3, 1).numpy()
    out = layer.out_channels
    params = {"channels_in": layer.in_channels, "stride": list(layer.stride),
              "padding": layer.padding.upper(), "pad_values": 1 if layer.padding == "same" else 0,
              "activation": "NONE"}
    arrays = {"filter_bits": pack_bool(w_ohwi < 0), "post_multiplier": np.ones(out, _F32),
              "post_bias": np.zeros(out, _F32)}
    return Op("bconv2d", name, stage, params, arrays)


def _pool_op(pool: nn.Module, name: str) -> Op:
    if not isinstance(pool, nn.MaxPool2d) or pool.kernel_size not in (2, (2, 2)) \
            or pool.stride not in (2, (2, 2)) or pool.padding not in (0, (0, 0)) or pool.ceil_mode:
        raise HbvprError(f"cannot export {name}: expected MaxPool2d(2, 2)")
    return Op("max_pool2d", name, "rest", {"filter": [2, 2], "stride": [2, 2], "padding": "VALID"})


def _bn_ops(bn: nn.Module, index: int) -> list[Op]:
    scale, shift = bn_scale_shift(bn)
    return [Op("mul", f"bn{index}_mul", "rest", {}, {"constant": scale}),
            Op("add", f"bn{index}_add", "rest", {}, {"constant": shift})]


def _first_stage_ops(model: FNNetwork) -> list[Op]:
    first = model.first_stage
    if isinstance(first, HBDS):
        dw = first.depthwise
        if dw.bias is not None or dw.padding not in (0, (0, 0)) or dw.dilation not in (1, (1, 1)):
            raise HbvprError("cannot export the HB-DS depthwise conv: expected VALID, no bias")
        scale, shift = bn_scale_shift(first.bn)
        w = _np(dw.weight)[:, 0] * scale[:, None, None]  # [C*M, KH, KW]
        dw_op = Op("depthwise_conv2d", "conv1_dw", "first",
                   {"stride": list(dw.stride), "padding": "VALID",
                    "depth_multiplier": first.depth_multiplier},
                   {"weights": np.ascontiguousarray(w.astype(_F32).transpose(1, 2, 0)),
                    "bias": shift})
        _check_binary(first.pointwise, "the HB-DS pointwise conv")
        return [dw_op, Op("quantize", "conv1_sign", "first"),
                _bconv_op(first.pointwise, "conv1", "first")]
    if isinstance(first, BinaryConv2d):
        _check_binary(first, "FloppyNet's first conv", binary_input=False)
        w = np.where(first.weight.detach().cpu().permute(0, 2, 3, 1).numpy() < 0, -1.0, 1.0)
        return [Op("conv2d", "conv1", "first", {"stride": list(first.stride),
                                                 "padding": first.padding.upper()},
                   {"weights": np.ascontiguousarray(w.astype(_F32)),
                    "bias": np.zeros(first.out_channels, _F32)})]
    raise HbvprError(f"cannot export first stage of type {type(first).__name__}")


def torch_to_graph(model: nn.Module) -> EngineGraph:
    """Export an HB{d}-FN/FloppyNet torch model to an ``EngineGraph`` (input NHWC 227x227x3, pool5 out).

    Uses eval-mode semantics (running statistics) whatever ``model.training`` is; the model is
    not modified. The classification head is not exported.
    """
    if not isinstance(model, FNNetwork):
        raise HbvprError(f"cannot export {type(model).__name__}: only HB{{d}}-FN and FloppyNet "
                         "models export to the engine")
    with torch.no_grad():
        ops = _first_stage_ops(model)
        ops.append(_pool_op(model.pool1, "pool1"))
        for index, (bn, conv, pool) in enumerate(
                [(model.bn2, model.conv2, model.pool2), (model.bn3, model.conv3, model.pool5)], 2):
            _check_binary(conv, f"conv{index}")
            ops += _bn_ops(bn, index)
            ops.append(Op("quantize", f"conv{index}_sign", "rest"))
            ops.append(_bconv_op(conv, f"conv{index}", "rest"))
            ops.append(_pool_op(pool, f"pool{index}"))
    graph = EngineGraph(name=model.name, input_shape=INPUT_SHAPE_HWC, ops=ops,
                        metadata={"format": "torch", "source": f"hbvpr torch model {model.name}"})
    graph.validate()
    return graph


# ---- engine -> torch ----------------------------------------------------------------------------
def _need(cond: bool, graph: EngineGraph, why: str) -> None:
    if not cond:
        raise HbvprError(f"model {graph.name}: cannot load into the torch HB{{d}}-FN/FloppyNet "
                         f"architecture: {why}")


def _set_identity_bn(bn: nn.modules.batchnorm._BatchNorm, scale: np.ndarray,
                     shift: np.ndarray) -> None:
    """Make ``bn`` compute ``x * scale + shift`` in eval mode (mean 0, var = 1 - eps)."""
    bn.weight.copy_(torch.from_numpy(np.ascontiguousarray(scale, _F32)))
    bn.bias.copy_(torch.from_numpy(np.ascontiguousarray(shift, _F32)))
    bn.running_mean.zero_()
    bn.running_var.fill_(1.0 - bn.eps)


def _load_bconv(graph: EngineGraph, op: Op, layer: BinaryConv2d, kernel: int, padding: str) -> None:
    p, a = op.params, op.arrays
    fb = a["filter_bits"]
    _need(fb.shape[0] == layer.out_channels and tuple(fb.shape[1:3]) == (kernel, kernel)
          and p["channels_in"] == layer.in_channels,
          graph, f"op {op.name!r} has filter {list(fb.shape)} with channels_in {p['channels_in']}")
    _need(p["padding"] == padding and list(p["stride"]) == [1, 1] and p["activation"] == "NONE"
          and (padding == "VALID" or p["pad_values"] == 1), graph,
          f"op {op.name!r} has options {p}; expected stride 1, {padding}, +1 padding, no activation")
    _need(np.all(a["post_multiplier"] == 1.0) and np.all(a["post_bias"] == 0.0), graph,
          f"op {op.name!r} has a post-activation multiplier/bias other than 1/0")
    signs = unpack_bits(fb, p["channels_in"])  # [O, KH, KW, Cin] +-1
    layer.weight.copy_(torch.from_numpy(np.ascontiguousarray(signs.transpose(0, 3, 1, 2))))


def _check_pool(graph: EngineGraph, op: Op) -> None:
    p = op.params
    _need(list(p["filter"]) == [2, 2] and list(p["stride"]) == [2, 2] and p["padding"] == "VALID",
          graph, f"op {op.name!r} is not a 2x2/2 VALID max pool")


def graph_to_torch(graph: EngineGraph, name: str | None = None,
                   num_classes: int | None = PLACES365_CLASSES) -> FNNetwork:
    """Load an engine graph (e.g. ``read_tflite("HB12-FN.tflite")``) into the torch network.

    ``name``: expected model name (``"HB12-FN"``, ``"FloppyNet"``); ``None`` infers it from the
    graph. Returns the model in eval mode; ``model(x)`` on NCHW ``[N, 3, 227, 227]`` reproduces the
    graph's ``pool5`` (transposed to NCHW) up to float rounding in the first layer. The
    classification head (``num_classes``) is freshly initialised.
    """
    graph.validate()
    kinds = [op.kind for op in graph.ops]
    _need(tuple(graph.input_shape) == INPUT_SHAPE_HWC, graph,
          f"input shape {list(graph.input_shape)} is not [227, 227, 3]")
    ops = graph.ops
    if kinds == HB_KINDS:
        dw = ops[0]
        d = int(dw.params["depth_multiplier"])
        _need(dw.params["padding"] == "VALID" and list(dw.params["stride"]) == [4, 4]
              and dw.arrays["weights"].shape[:2] == (11, 11), graph,
              "the depthwise conv is not 11x11, stride 4, VALID")
        model: FNNetwork = HBdFN(d, num_classes=num_classes)
        rest = ops[3:]
    elif kinds == FLOPPYNET_KINDS:
        conv = ops[0]
        w = conv.arrays["weights"]
        _need(w.shape == (96, 11, 11, 3) and list(conv.params["stride"]) == [4, 4]
              and conv.params["padding"] == "VALID", graph,
              "the first conv is not 11x11x3 -> 96, stride 4, VALID")
        _need(bool(np.all(np.abs(w) == 1.0)) and bool(np.all(conv.arrays["bias"] == 0.0)), graph,
              "FloppyNet's first conv must have weights +-1 and zero bias (binary kernel)")
        model = FloppyNet(num_classes=num_classes)
        rest = ops[1:]
    else:
        raise HbvprError(f"model {graph.name}: op sequence {kinds} is neither the HB{{d}}-FN nor "
                         "the FloppyNet layout")
    if name is not None and name != model.name:
        raise HbvprError(f"model {graph.name}: the graph is a {model.name}, not {name}")
    with torch.no_grad():
        if kinds == HB_KINDS:
            first = model.first_stage
            first.depthwise.weight.copy_(torch.from_numpy(
                np.ascontiguousarray(ops[0].arrays["weights"].transpose(2, 0, 1)[:, None])))
            _set_identity_bn(first.bn, np.ones(3 * d, _F32), ops[0].arrays["bias"])
            _load_bconv(graph, ops[2], first.pointwise, 1, "VALID")
        else:
            model.first_stage.weight.copy_(torch.from_numpy(
                np.ascontiguousarray(ops[0].arrays["weights"].transpose(0, 3, 1, 2))))
        layers = [(model.bn2, model.conv2, 5), (model.bn3, model.conv3, 3)]
        _check_pool(graph, rest[0])
        for i, (bn, conv, kernel) in enumerate(layers):
            mul, add, _, bconv, pool = rest[1 + 5 * i: 6 + 5 * i]
            _set_identity_bn(bn, mul.arrays["constant"], add.arrays["constant"])
            _load_bconv(graph, bconv, conv, kernel, "SAME")
            _check_pool(graph, pool)
    return model.eval()


# ---- file-level helpers -------------------------------------------------------------------------
def export_hbvpr(model: nn.Module, path: str | Path) -> Path:
    """Export a torch HB{d}-FN/FloppyNet model to the engine's ``.hbvpr`` file; return its path."""
    from ..formats.hbvpr_file import write_hbvpr

    return write_hbvpr(torch_to_graph(model), path)


def load_torch_model(path: str | Path, name: str | None = None,
                     num_classes: int | None = PLACES365_CLASSES) -> FNNetwork:
    """Load a ``.tflite`` (e.g. the authors' ``HB12-FN.tflite``) or ``.hbvpr`` file into torch.

    Returns the eval-mode torch network (see :func:`graph_to_torch`), ready to fine-tune.
    """
    from ..formats.loader import read_model_graph

    return graph_to_torch(read_model_graph(path), name=name, num_classes=num_classes)
