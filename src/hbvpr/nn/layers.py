"""Binary layers (Larq ``QuantConv2D``/``QuantDense`` semantics), the HB-DS block, latent-weight clipping.

Tensors are NCHW float32 as usual in PyTorch. "Binary" means the value passes through a
quantizer (default ``ste_sign``) in the forward pass; the stored ("latent") weights stay float and
are clipped to ``[-clip_value, clip_value]`` after each optimizer step by
:func:`clip_latent_weights` (Larq ``WeightClip(1)``).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from ..errors import HbvprError
from .quantizers import Quantizer, get_quantizer

BN_EPS = 1e-3
"""Keras' BatchNormalization epsilon, used by the authors' networks (and by the torch bridge)."""


def keras_bn_momentum(keras_momentum: float) -> float:
    """Return the PyTorch BatchNorm ``momentum`` equal to a Keras one: ``1 - keras_momentum``.

    Keras: ``moving = moving * m + batch * (1 - m)``; PyTorch: ``running = running * (1 - p) + batch * p``.
    """
    return round(1.0 - float(keras_momentum), 12)


BN_MOMENTUM = keras_bn_momentum(0.9)
"""PyTorch momentum of the authors' conv-part batch norms (Keras ``momentum=0.9``, passed explicitly)."""
HEAD_BN_MOMENTUM = keras_bn_momentum(0.99)
"""PyTorch momentum of the authors' dense-head batch norms (Keras' default ``momentum=0.99``)."""


def _pair(value: int | tuple[int, int], what: str) -> tuple[int, int]:
    pair = (value, value) if isinstance(value, int) else tuple(value)
    if len(pair) != 2 or any(int(v) < 1 for v in pair):
        raise HbvprError(f"{what} must be a positive int or a pair of them, got {value!r}")
    return int(pair[0]), int(pair[1])


def same_padding(size: int, kernel: int, stride: int) -> tuple[int, int]:
    """Return TF/TFLite SAME padding ``(before, after)`` for one spatial axis.

    ``out = ceil(size / stride)``; ``total = max((out - 1) * stride + kernel - size, 0)``;
    ``before = total // 2`` (the odd pixel goes after, i.e. bottom/right).
    """
    out = -(-size // stride)
    total = max((out - 1) * stride + kernel - size, 0)
    return total // 2, total - total // 2


def _pad_same(x: torch.Tensor, kernel: tuple[int, int], stride: tuple[int, int],
              value: float) -> torch.Tensor:
    top, bottom = same_padding(x.shape[-2], kernel[0], stride[0])
    left, right = same_padding(x.shape[-1], kernel[1], stride[1])
    if top == bottom == left == right == 0:
        return x
    return F.pad(x, (left, right, top, bottom), mode="constant", value=value)


class _QuantizedLayer(nn.Module):
    """Shared part of the binary layers: input/kernel quantizers, clip range, quantized weights."""

    def _set_quantizers(self, input_quantizer, kernel_quantizer, clip_value) -> None:
        self.input_quantizer = get_quantizer(input_quantizer)
        self.kernel_quantizer = get_quantizer(kernel_quantizer)
        self.clip_value = None if clip_value is None else float(clip_value)

    @property
    def binary_input(self) -> bool:
        """True when the input is binarized."""
        return self.input_quantizer is not None

    @property
    def binary_kernel(self) -> bool:
        """True when the weights are binarized."""
        return self.kernel_quantizer is not None

    def quantized_weight(self) -> torch.Tensor:
        """Return the weights as used in the forward pass (latent weights through the kernel quantizer)."""
        return self.weight if self.kernel_quantizer is None else self.kernel_quantizer(self.weight)


class BinaryConv2d(_QuantizedLayer):
    """Convolve binarized input with binarized latent weights, no bias (Larq ``QuantConv2D``).

    Input float ``[N, C_in, H, W]`` -> output float ``[N, C_out, H_out, W_out]``:
    ``y = conv2d(pad(q_in(x), pad_value), q_k(w), stride)`` where ``q_in``/``q_k`` are the input and
    kernel quantizers (``"ste_sign"`` by default; ``None`` = full precision) and SAME padding
    follows TF (``out = ceil(H / stride)``, odd pixel at the bottom/right) with padded pixels equal
    to ``pad_value`` *after* input quantization: ``+1`` as Larq ``pad_values=1.0`` and LCE's
    ``pad_values = 1``. With both quantizers set, every output is an integer
    ``K - 2 * (#disagreeing signs)``, ``K = C_in * KH * KW``.

    ``weight``: float32 ``[C_out, C_in, KH, KW]`` latent weights, kept in ``[-clip_value, clip_value]``
    by :func:`clip_latent_weights`.
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int | tuple[int, int],
                 stride: int | tuple[int, int] = 1, padding: str = "same", pad_value: float = 1.0,
                 input_quantizer: str | Quantizer | None = "ste_sign",
                 kernel_quantizer: str | Quantizer | None = "ste_sign",
                 clip_value: float | None = 1.0) -> None:
        super().__init__()
        if padding not in ("same", "valid"):
            raise HbvprError(f"padding must be 'same' or 'valid', got {padding!r}")
        if in_channels < 1 or out_channels < 1:
            raise HbvprError(f"channels must be >= 1, got in={in_channels}, out={out_channels}")
        self.in_channels = int(in_channels)
        self.out_channels = int(out_channels)
        self.kernel_size = _pair(kernel_size, "kernel_size")
        self.stride = _pair(stride, "stride")
        self.padding = padding
        self.pad_value = float(pad_value)
        self.input_quantizer_name = input_quantizer if isinstance(input_quantizer, str) else None
        self.kernel_quantizer_name = kernel_quantizer if isinstance(kernel_quantizer, str) else None
        self._set_quantizers(input_quantizer, kernel_quantizer, clip_value)
        self.weight = nn.Parameter(torch.empty(out_channels, in_channels, *self.kernel_size))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Initialise latent weights Glorot-uniform (Keras default), clipped to the clip range."""
        nn.init.xavier_uniform_(self.weight)
        if self.clip_value is not None:
            with torch.no_grad():
                self.weight.clamp_(-self.clip_value, self.clip_value)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() != 4 or x.shape[1] != self.in_channels:
            raise HbvprError(f"BinaryConv2d expects [N, {self.in_channels}, H, W], "
                             f"got {list(x.shape)}")
        if self.input_quantizer is not None:
            x = self.input_quantizer(x)
        if self.padding == "same":
            x = _pad_same(x, self.kernel_size, self.stride, self.pad_value)
        return F.conv2d(x, self.quantized_weight(), stride=self.stride)

    def extra_repr(self) -> str:
        return (f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, "
                f"stride={self.stride}, padding={self.padding!r}, pad_value={self.pad_value}, "
                f"binary_input={self.binary_input}, binary_kernel={self.binary_kernel}")


class BinaryDense(_QuantizedLayer):
    """Multiply binarized input by binarized latent weights, no bias (Larq ``QuantDense``).

    Input float ``[N, in_features]`` -> ``[N, out_features]``: ``y = q_in(x) @ q_k(W).T``,
    ``W`` float32 ``[out_features, in_features]`` clipped like :class:`BinaryConv2d`.
    """

    def __init__(self, in_features: int, out_features: int,
                 input_quantizer: str | Quantizer | None = "ste_sign",
                 kernel_quantizer: str | Quantizer | None = "ste_sign",
                 clip_value: float | None = 1.0) -> None:
        super().__init__()
        self.in_features = int(in_features)
        self.out_features = int(out_features)
        self._set_quantizers(input_quantizer, kernel_quantizer, clip_value)
        self.weight = nn.Parameter(torch.empty(out_features, in_features))
        nn.init.xavier_uniform_(self.weight)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.input_quantizer is not None:
            x = self.input_quantizer(x)
        return F.linear(x, self.quantized_weight())

    def extra_repr(self) -> str:
        return (f"{self.in_features}, {self.out_features}, binary_input={self.binary_input}, "
                f"binary_kernel={self.binary_kernel}")


class HBDS(nn.Module):
    """Half-Binary Depthwise Separable module: FP depthwise conv -> BatchNorm -> binary 1x1 conv.

    Input float ``[N, C_in, H, W]`` -> float ``[N, out_channels, H', W']`` with
    ``H' = (H - kernel) // stride + 1`` (VALID). Steps (Ferrarini et al., IROS 2022, Fig. 2):

    1. ``depthwise``: full-precision ``kernel x kernel`` conv, stride ``stride``, depth multiplier
       ``d``, no bias: ``C_in -> C_in * d`` channels; output channel ``c * d + m`` reads input ``c``
       (same order as TFLite's ``DEPTHWISE_CONV_2D``). Weight ``[C_in * d, 1, k, k]``.
    2. ``bn``: ``BatchNorm2d(C_in * d)`` (eps 1e-3 as Keras); LCE folds it into the depthwise
       weights/bias.
    3. ``pointwise``: :class:`BinaryConv2d` 1x1, ``ste_sign`` on input and weights:
       ``C_in * d -> out_channels``.

    Paper defaults: ``kernel_size=11, stride=4, out_channels=96``; ``HB{d}-FN`` uses ``C_in = 3``.
    """

    def __init__(self, in_channels: int = 3, out_channels: int = 96, kernel_size: int = 11,
                 stride: int = 4, depth_multiplier: int = 1) -> None:
        super().__init__()
        if int(depth_multiplier) < 1:
            raise HbvprError(f"depth multiplier must be >= 1, got {depth_multiplier!r}")
        self.in_channels = int(in_channels)
        self.out_channels = int(out_channels)
        self.depth_multiplier = int(depth_multiplier)
        mid = self.in_channels * self.depth_multiplier
        self.depthwise = nn.Conv2d(self.in_channels, mid, kernel_size, stride=stride,
                                   groups=self.in_channels, bias=False)
        self.bn = nn.BatchNorm2d(mid, eps=BN_EPS, momentum=BN_MOMENTUM)
        self.pointwise = BinaryConv2d(mid, self.out_channels, 1, padding="valid")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() != 4 or x.shape[1] != self.in_channels:
            raise HbvprError(f"HBDS expects [N, {self.in_channels}, H, W], got {list(x.shape)}")
        return self.pointwise(self.bn(self.depthwise(x)))


def clip_latent_weights(model: nn.Module) -> int:
    """Clip the latent weights of every binary layer to ``[-clip_value, clip_value]`` in place.

    Call after each ``optimizer.step()`` (Larq ``kernel_constraint=WeightClip(1)``). Only layers
    with a kernel quantizer and a ``clip_value`` are touched. Returns the number of layers clipped.
    """
    clipped = 0
    with torch.no_grad():
        for module in model.modules():
            if isinstance(module, (BinaryConv2d, BinaryDense)) and module.binary_kernel \
                    and module.clip_value is not None:
                module.weight.clamp_(-module.clip_value, module.clip_value)
                clipped += 1
    return clipped

