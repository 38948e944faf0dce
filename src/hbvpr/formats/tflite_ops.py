"""Decode one TFLite/LCE operator into an engine ``Op``: options, constants, and the per-op checks.

:class:`OpDecoder` is the op half of ``tflite_read._Reader`` (the other half gives bounds-checked access to
the file: ``tensor``, ``_check_offset``, ``_length``, ``source``, ``tfl``). One method per supported op
(``MAX_POOL_2D``, ``DEPTHWISE_CONV_2D``, ``CONV_2D``, ``LceBconv2d``, ``MUL``/``ADD``) checks what the
engine cannot run (dilation, fused activations, thresholds, grouped bconvs, non-constant weights) and
raises ``HbvprError`` naming the op.
"""

from __future__ import annotations

import numpy as np

from ..engine.packing import packed_words
from ..errors import HbvprError
from ..ir.graph import Op

__all__ = ["OpDecoder"]

_PADDING = {0: "SAME", 1: "VALID"}
_ACTIVATIONS = {0: "NONE", 1: "RELU", 2: "RELU_N1_TO_1", 3: "RELU6"}
_BCONV_KEYS = {"channels_in", "dilation_height_factor", "dilation_width_factor", "fused_activation_function",
               "pad_values", "padding", "stride_height", "stride_width"}


class OpDecoder:
    """Per-op decoding for a reader with ``tensor(index, desc)``, ``_check_offset``, ``_length``, ``source``, ``tfl``."""

    # ---- builtin options ------------------------------------------------------------------
    def _options(self, op, cls_name: str, desc: str):
        expected = getattr(self.tfl.BuiltinOptions, cls_name)
        otype = op.BuiltinOptionsType()
        table = op.BuiltinOptions()
        if otype != expected or table is None:
            raise HbvprError(f"{self.source}: {desc}: missing or unexpected builtin options "
                             f"(type {otype}, expected {cls_name})")
        self._check_offset(table.Pos, 4, f"{desc} options")
        opts = getattr(self.tfl, cls_name)()
        opts.Init(table.Bytes, table.Pos)
        return opts

    def _padding(self, value: int, desc: str) -> str:
        if value not in _PADDING:
            raise HbvprError(f"{self.source}: {desc}: unsupported padding value {value}")
        return _PADDING[value]

    def _no_activation(self, value: int, desc: str) -> None:
        if value != 0:
            raise HbvprError(f"{self.source}: {desc}: unsupported fused activation "
                             f"{_ACTIVATIONS.get(value, value)}; only NONE is supported")

    def _const(self, ins: list, k: int, desc: str, what: str, dtype=np.float32) -> np.ndarray:
        if len(ins) <= k or ins[k] < 0:
            raise HbvprError(f"{self.source}: {desc}: missing {what}")
        t = self.tensor(ins[k], desc)
        if t["const"] is None:
            raise HbvprError(f"{self.source}: {desc}: {what} (tensor {ins[k]}) is not a constant; "
                             "only constant weights are supported")
        if t["dtype"] != dtype:
            raise HbvprError(f"{self.source}: {desc}: {what} has dtype {np.dtype(t['dtype']).name}, "
                             f"expected {np.dtype(dtype).name}")
        return t["const"]

    def _max_pool(self, op, desc: str, counters: dict) -> Op:
        o = self._options(op, "Pool2DOptions", desc)
        self._no_activation(o.FusedActivationFunction(), desc)
        params = {"filter": [int(o.FilterHeight()), int(o.FilterWidth())],
                  "stride": [int(o.StrideH()), int(o.StrideW())],
                  "padding": self._padding(o.Padding(), desc)}
        return Op("max_pool2d", f"pool{max(counters['conv'], 1)}", params=params)

    def _depthwise(self, op, desc: str, ins: list, counters: dict) -> Op:
        o = self._options(op, "DepthwiseConv2DOptions", desc)
        self._no_activation(o.FusedActivationFunction(), desc)
        if o.DilationHFactor() != 1 or o.DilationWFactor() != 1:
            raise HbvprError(f"{self.source}: {desc}: dilation is not supported")
        w = self._const(ins, 1, desc, "filter")
        if w.ndim != 4 or w.shape[0] != 1:
            raise HbvprError(f"{self.source}: {desc}: filter shape {list(w.shape)} is not [1, KH, KW, C*M]")
        bias = self._bias(ins, 2, w.shape[3], desc)
        params = {"stride": [int(o.StrideH()), int(o.StrideW())], "padding": self._padding(o.Padding(), desc),
                  "depth_multiplier": int(o.DepthMultiplier())}
        return Op("depthwise_conv2d", f"conv{counters['conv'] + 1}_dw", params=params,
                  arrays={"weights": np.ascontiguousarray(w[0]), "bias": bias})

    def _bias(self, ins: list, k: int, channels: int, desc: str) -> np.ndarray:
        if len(ins) <= k or ins[k] < 0:
            return np.zeros(channels, np.float32)
        bias = self._const(ins, k, desc, "bias")
        if bias.size != channels:
            raise HbvprError(f"{self.source}: {desc}: bias has {bias.size} values, expected {channels}")
        return np.ascontiguousarray(bias.reshape(channels))

    def _conv2d(self, op, desc: str, ins: list, counters: dict) -> Op:
        o = self._options(op, "Conv2DOptions", desc)
        self._no_activation(o.FusedActivationFunction(), desc)
        if o.DilationHFactor() != 1 or o.DilationWFactor() != 1:
            raise HbvprError(f"{self.source}: {desc}: dilation is not supported")
        w = self._const(ins, 1, desc, "filter")
        if w.ndim != 4:
            raise HbvprError(f"{self.source}: {desc}: filter shape {list(w.shape)} is not [O, KH, KW, I]")
        counters["conv"] += 1
        params = {"stride": [int(o.StrideH()), int(o.StrideW())], "padding": self._padding(o.Padding(), desc)}
        return Op("conv2d", f"conv{counters['conv']}", params=params,
                  arrays={"weights": np.ascontiguousarray(w), "bias": self._bias(ins, 2, w.shape[0], desc)})

    def _bconv(self, op, desc: str, ins: list, counters: dict) -> Op:
        opts = self._custom_options(op, desc)
        missing = _BCONV_KEYS - set(opts)
        if missing:
            raise HbvprError(f"{self.source}: {desc}: custom options lack {sorted(missing)}")
        if opts["dilation_height_factor"] != 1 or opts["dilation_width_factor"] != 1:
            raise HbvprError(f"{self.source}: {desc}: dilation is not supported")
        act = opts["fused_activation_function"]
        if act not in _ACTIVATIONS:
            raise HbvprError(f"{self.source}: {desc}: unsupported fused activation {act}")
        if len(ins) > 4 and ins[4] >= 0:
            raise HbvprError(f"{self.source}: {desc}: thresholds (bit-packed output) are not supported")
        fbits = self._const(ins, 1, desc, "filter", np.int32)
        if fbits.ndim != 4:
            raise HbvprError(f"{self.source}: {desc}: filter shape {list(fbits.shape)} is not [O, KH, KW, words]")
        cin = opts["channels_in"]
        if not isinstance(cin, int) or cin < 1:
            raise HbvprError(f"{self.source}: {desc}: invalid channels_in {cin!r}")
        if fbits.shape[3] != packed_words(cin):
            raise HbvprError(f"{self.source}: {desc}: filter has {fbits.shape[3]} words for channels_in={cin}"
                             " (grouped binary convolutions are not supported)")
        o_ch = fbits.shape[0]
        mult = self._const(ins, 2, desc, "post_activation_multiplier")
        bias = self._const(ins, 3, desc, "post_activation_bias")
        if mult.size != o_ch or bias.size != o_ch:
            raise HbvprError(f"{self.source}: {desc}: post-activation multiplier/bias must have {o_ch} values")
        counters["conv"] += 1
        params = {"channels_in": int(cin), "stride": [int(opts["stride_height"]), int(opts["stride_width"])],
                  "padding": self._padding(opts["padding"], desc), "pad_values": int(opts["pad_values"]),
                  "activation": _ACTIVATIONS[act]}
        return Op("bconv2d", f"conv{counters['conv']}", params=params,
                  arrays={"filter_bits": np.ascontiguousarray(fbits),
                          "post_multiplier": np.ascontiguousarray(mult.reshape(o_ch)),
                          "post_bias": np.ascontiguousarray(bias.reshape(o_ch))})

    def _custom_options(self, op, desc: str) -> dict:
        from flatbuffers import flexbuffers

        if op.CustomOptionsFormat() != 0:
            raise HbvprError(f"{self.source}: {desc}: custom options are not flexbuffers")
        n = self._length(op.CustomOptionsLength(), "custom option bytes", 1)
        if n == 0:
            raise HbvprError(f"{self.source}: {desc}: custom options are empty")
        blob = op.CustomOptionsAsNumpy().tobytes()
        # check the shape of the map before decoding it all: a map of a few scalar values
        root = flexbuffers.GetRoot(blob)
        if not root.IsMap:
            raise HbvprError(f"{self.source}: {desc}: custom options are not a flexbuffer map")
        fmap = root.AsMap
        if len(fmap) > 32:
            raise HbvprError(f"{self.source}: {desc}: custom options map has {len(fmap)} entries")
        for k in range(len(fmap)):
            if not (fmap.Values[k].IsInt or fmap.Values[k].IsBool):
                raise HbvprError(f"{self.source}: {desc}: custom option {k} is not an integer")
        opts = flexbuffers.Loads(blob)
        if not isinstance(opts, dict):
            raise HbvprError(f"{self.source}: {desc}: custom options are not a map")
        return {str(k): int(v) for k, v in opts.items()}

    def _elementwise(self, op, kind: str, desc: str, ins: list, current: int, counters: dict) -> Op:
        cls = "MulOptions" if kind == "MUL" else "AddOptions"
        if op.BuiltinOptionsType() != 0:
            o = self._options(op, cls, desc)
            self._no_activation(o.FusedActivationFunction(), desc)
        if len(ins) != 2 or current not in ins:
            raise HbvprError(f"{self.source}: {desc} must combine the previous op's output with a constant")
        k = 1 if ins[0] == current else 0
        x = self.tensor(current, desc)
        const = self._const(ins, k, desc, "constant operand")
        c = x["shape"][-1] if x["shape"] else 0
        if const.size != c or (const.ndim and const.shape[-1] != c):
            raise HbvprError(f"{self.source}: {desc}: constant of shape {list(const.shape)} does not "
                             f"broadcast over the last axis ({c} channels)")
        name = f"bn{counters['conv'] + 1}_{kind.lower()}"
        return Op(kind.lower(), name, arrays={"constant": np.ascontiguousarray(const.reshape(c))})
