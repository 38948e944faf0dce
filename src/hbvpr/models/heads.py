"""Classification heads on ``pool5`` for training on Places365 (not part of the descriptor nor of the LCE files).

``authors`` (default): the authors' full-precision head, Larq ``QuantDense`` without quantizers
(``HB-DS/models/Lce_SeparableInputKernels.py`` ``_fully_connected``; FloppyNet:
``FloppyNet_TRO/models/Lce_HybridShallow.py`` ``_fully_connected``), ``units = 256``
(``model_factory.py`` of both repositories)::

    pool5_bn BatchNorm2d(256)  (Keras "bnf" / "pool5_bn", momentum 0.9 -> PyTorch 0.1)
    -> flatten (9216) -> fc6 Linear(9216, units) -> bn6 BatchNorm1d -> ReLU
    -> fc7 Linear(units, units) -> bn7 BatchNorm1d -> ReLU
    -> fc8 Linear(units, num_classes) -> bn8 BatchNorm1d = logits (Keras applies softmax; the loss here
       is cross-entropy on the logits)

  The dense layers have a bias (Keras ``Dense`` default), Glorot-uniform weights and zero bias (Keras'
  initialisers); the three head batch norms use Keras' default ``momentum=0.99`` (PyTorch 0.01); every
  batch norm has Keras' ``epsilon=1e-3``. Flatten order: PyTorch flattens ``pool5`` as CHW, Keras as
  HWC, so ``fc6`` weights copied from Keras need their input axis permuted (a test does this).

``binary``: the same layout with binary dense layers (``ste_sign`` on input and weights, no bias) and no
ReLU (a ReLU before a sign would make every input +1), for experiments.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from ..errors import HbvprError
from ..nn import BN_EPS, BN_MOMENTUM, HEAD_BN_MOMENTUM, BinaryDense

HEAD_KINDS = ("authors", "binary")
DEFAULT_HEAD_UNITS = 256
MAX_HEAD_UNITS = 1 << 16


@dataclass(frozen=True)
class HeadSpec:
    """Which head to build: ``kind`` in :data:`HEAD_KINDS` and the hidden width ``units``."""

    kind: str = "authors"
    units: int = DEFAULT_HEAD_UNITS

    def __post_init__(self) -> None:
        if self.kind not in HEAD_KINDS:
            raise HbvprError(f"head must be one of {', '.join(HEAD_KINDS)}, got {self.kind!r}")
        if isinstance(self.units, bool) or not isinstance(self.units, int) \
                or not 1 <= self.units <= MAX_HEAD_UNITS:
            raise HbvprError(f"head units must be an integer in 1..{MAX_HEAD_UNITS}, got {self.units!r}")

    def describe(self, num_classes: int | None = None) -> dict:
        """Return a JSON-able description: kind, units, precision, activation, layer sequence."""
        classes = "classes" if num_classes is None else str(int(num_classes))
        u = self.units
        if self.kind == "authors":
            dense, act = "float Linear (bias)", "relu"
            layers = (f"bnf BN -> flatten -> Linear(9216, {u}) -> BN -> ReLU -> Linear({u}, {u}) -> BN -> "
                      f"ReLU -> Linear({u}, {classes}) -> BN -> logits")
        else:
            dense, act = "binary dense (ste_sign input and weights, no bias)", None
            layers = (f"bnf BN -> flatten -> BinaryDense(9216, {u}) -> BN -> BinaryDense({u}, {u}) -> BN -> "
                      f"BinaryDense({u}, {classes}) -> BN -> logits")
        return {"kind": self.kind, "units": u, "precision": "float32" if self.kind == "authors" else "1-bit",
                "dense": dense, "activation": act, "layers": layers,
                "bn_momentum_torch": {"bnf": BN_MOMENTUM, "dense": HEAD_BN_MOMENTUM}, "bn_eps": BN_EPS}


def _bn1d(features: int) -> nn.BatchNorm1d:
    return nn.BatchNorm1d(features, eps=BN_EPS, momentum=HEAD_BN_MOMENTUM)


def _keras_linear(in_features: int, out_features: int) -> nn.Linear:
    """Return ``nn.Linear`` initialised as Keras ``Dense``: Glorot-uniform weights, zero bias."""
    layer = nn.Linear(in_features, out_features, bias=True)
    nn.init.xavier_uniform_(layer.weight)
    nn.init.zeros_(layer.bias)
    return layer


class ClassifierHead(nn.Module):
    """Map ``pool5`` float ``[N, C, S, S]`` (256, 6, 6) to logits ``[N, num_classes]`` (see the module doc).

    ``pool5_bn -> flatten -> fc6 -> bn6 [-> ReLU] -> fc7 -> bn7 [-> ReLU] -> fc8 -> bn8``; the ReLUs
    only in the ``authors`` head.
    """

    def __init__(self, spec: HeadSpec | None, num_classes: int, in_channels: int = 256,
                 in_size: int = 6) -> None:
        super().__init__()
        spec = spec or HeadSpec()
        if isinstance(num_classes, bool) or int(num_classes) < 1:
            raise HbvprError(f"num_classes must be >= 1 or None, got {num_classes!r}")
        units, classes = spec.units, int(num_classes)
        self.spec = spec
        self.pool5_bn = nn.BatchNorm2d(in_channels, eps=BN_EPS, momentum=BN_MOMENTUM)
        self.flatten = nn.Flatten()
        dense = _keras_linear if spec.kind == "authors" else BinaryDense
        act = nn.ReLU if spec.kind == "authors" else nn.Identity
        self.fc6 = dense(in_channels * in_size * in_size, units)
        self.bn6 = _bn1d(units)
        self.act6 = act()
        self.fc7 = dense(units, units)
        self.bn7 = _bn1d(units)
        self.act7 = act()
        self.fc8 = dense(units, classes)
        self.bn8 = _bn1d(classes)

    def forward(self, pool5: torch.Tensor) -> torch.Tensor:
        x = self.flatten(self.pool5_bn(pool5))
        x = self.act6(self.bn6(self.fc6(x)))
        x = self.act7(self.bn7(self.fc7(x)))
        return self.bn8(self.fc8(x))
