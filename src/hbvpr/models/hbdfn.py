"""HB{d}-FN: FloppyNet with its first layer replaced by the HB-DS module (Ferrarini et al., IROS 2022).

``HB-DS(kernel 11, stride 4, 96 outputs, depth multiplier d)`` on the 227x227x3 input, then the
FloppyNet body (see :mod:`hbvpr.models.floppynet`). The authors trained d = 1, 4, 8, 12, 24, 48
(``hbvpr.catalog.PAPER_DEPTH_MULTIPLIERS``).
"""

from __future__ import annotations

from ..errors import HbvprError
from ..nn import HBDS
from .floppynet import PLACES365_CLASSES, FNNetwork
from .heads import HeadSpec

MAX_DEPTH_MULTIPLIER = 1024


class HBdFN(FNNetwork):
    """HB{d}-FN network: ``[N, 3, 227, 227]`` -> ``pool5`` ``[N, 256, 6, 6]`` (``classify``: logits).

    First stage: depthwise 11x11/4 VALID (3 -> 3d channels, no bias) -> BatchNorm(3d) ->
    binary 1x1 conv 3d -> 96 (``ste_sign`` on input and weights).
    """

    def __init__(self, depth_multiplier: int, num_classes: int | None = PLACES365_CLASSES,
                 head: HeadSpec | None = None) -> None:
        d = int(depth_multiplier)
        if not 1 <= d <= MAX_DEPTH_MULTIPLIER:
            raise HbvprError(f"depth multiplier of HB{{d}}-FN must be in 1..{MAX_DEPTH_MULTIPLIER}, "
                             f"got {depth_multiplier!r}")
        super().__init__(f"HB{d}-FN", HBDS(3, 96, 11, 4, d), num_classes, head)
        self.depth_multiplier = d
