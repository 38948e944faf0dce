"""FloppyNet (Ferrarini et al., T-RO 2022) and the network body it shares with HB{d}-FN.

Body, NCHW, input float ``[N, 3, 227, 227]`` RGB in [0, 1] (``uint8 / 255``)::

    first_stage            -> [N, 96, 55, 55]   (FloppyNet: conv 11x11/4 VALID, binary weights,
                                                 full-precision input; HB{d}-FN: HB-DS block)
    pool1  MaxPool 2x2/2   -> [N, 96, 27, 27]
    bn2    BatchNorm(96)
    conv2  binary 5x5 SAME, +1 padding -> [N, 256, 27, 27]
    pool2  MaxPool 2x2/2   -> [N, 256, 13, 13]
    bn3    BatchNorm(256)
    conv3  binary 3x3 SAME, +1 padding -> [N, 256, 13, 13]
    pool5  MaxPool 2x2/2   -> [N, 256, 6, 6]      = the VPR descriptor ("pool5")

This is the op order of the authors' LCE files (docs: ``specs/lce_tflite.md`` section 2): the
batch norms sit *after* each pool, so LCE keeps them as explicit MUL + ADD ops.

Classification head (training on Places365 only; not part of the descriptor nor of the LCE
files): :mod:`hbvpr.models.heads`, by default the authors' full-precision head
(``pool5_bn -> flatten -> Linear 256 -> BN -> ReLU -> Linear 256 -> BN -> ReLU -> Linear classes -> BN``).

API: ``model(x)`` always returns ``pool5`` ``[N, 256, 6, 6]``; ``model.classify(x)`` returns the
logits ``[N, num_classes]`` and needs a model built with ``num_classes`` (default 365);
``num_classes=None`` builds the descriptor network only; ``head`` (a :class:`HeadSpec`, default the
authors' head) picks the head.
"""

from __future__ import annotations

import torch
from torch import nn

from ..errors import HbvprError
from ..nn import BN_EPS, BN_MOMENTUM, BinaryConv2d
from .heads import ClassifierHead, HeadSpec

PLACES365_CLASSES = 365


def _bn2d(channels: int) -> nn.BatchNorm2d:
    return nn.BatchNorm2d(channels, eps=BN_EPS, momentum=BN_MOMENTUM)


class FNNetwork(nn.Module):
    """FloppyNet-family network: ``first_stage`` then the shared binary body up to ``pool5``.

    ``forward``: float ``[N, 3, H, W]`` (227x227 for the paper's models) -> ``pool5``
    float ``[N, 256, 6, 6]``. ``classify``: -> logits ``[N, num_classes]``.
    Attributes ``input_shape = (3, 227, 227)`` and ``output_shape = (256, 6, 6)`` (per sample).
    """

    input_shape = (3, 227, 227)
    output_shape = (256, 6, 6)
    kind = "BNN"

    def __init__(self, name: str, first_stage: nn.Module,
                 num_classes: int | None = PLACES365_CLASSES, head: HeadSpec | None = None) -> None:
        super().__init__()
        self.name = name
        self.first_stage = first_stage
        self.pool1 = nn.MaxPool2d(2, 2)
        self.bn2 = _bn2d(96)
        self.conv2 = BinaryConv2d(96, 256, 5, padding="same", pad_value=1.0)
        self.pool2 = nn.MaxPool2d(2, 2)
        self.bn3 = _bn2d(256)
        self.conv3 = BinaryConv2d(256, 256, 3, padding="same", pad_value=1.0)
        self.pool5 = nn.MaxPool2d(2, 2)
        self.num_classes = None if num_classes is None else int(num_classes)
        self.head = None if num_classes is None else ClassifierHead(head, num_classes=num_classes)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() != 4 or x.shape[1] != 3:
            raise HbvprError(f"{self.name} expects NCHW input [N, 3, 227, 227], got {list(x.shape)}")
        x = self.pool1(self.first_stage(x))
        x = self.pool2(self.conv2(self.bn2(x)))
        return self.pool5(self.conv3(self.bn3(x)))

    def classify(self, x: torch.Tensor) -> torch.Tensor:
        """Return class logits ``[N, num_classes]`` for input ``[N, 3, 227, 227]``."""
        if self.head is None:
            raise HbvprError(f"{self.name} was built with num_classes=None: it has no "
                             "classification head")
        return self.head(self.forward(x))


class FloppyNet(FNNetwork):
    """FloppyNet: first layer conv 11x11/4 VALID 3 -> 96 with binarized weights, FP input, no bias.

    The first layer's weights are binarized (``ste_sign``, clipped latent weights) but its input
    is the full-precision image, as in the authors' Larq model (``input_quantizer=None``); the
    LCE file stores it as a float ``CONV_2D`` with weights exactly +-1 and bias 0.
    """

    def __init__(self, num_classes: int | None = PLACES365_CLASSES, head: HeadSpec | None = None) -> None:
        conv1 = BinaryConv2d(3, 96, 11, stride=4, padding="valid", input_quantizer=None,
                             kernel_quantizer="ste_sign")
        super().__init__("FloppyNet", conv1, num_classes, head)
