"""Quantizers registered by name, as in Larq (``input_quantizer="ste_sign"``).

``ste_sign`` is Larq's straight-through-estimator sign: forward ``sign(x)`` with ``sign(0) = +1``,
backward ``grad * 1[|x| <= clip_value]``. It matches LCE's ``LceQuantize`` bit rule
(bit 1 iff ``x < 0``; ``+0``, ``-0`` and NaN give +1); negative subnormals give -1 here and +1 in
LCE (DAZ), which never occurs in real activations.
"""

from __future__ import annotations

from typing import Callable

import torch

from ..errors import HbvprError

Quantizer = Callable[[torch.Tensor], torch.Tensor]


class _SteSign(torch.autograd.Function):
    """Sign forward (0 -> +1), straight-through gradient inside ``|x| <= clip_value``."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, clip_value: float) -> torch.Tensor:
        ctx.save_for_backward(x)
        ctx.clip_value = clip_value
        one = torch.ones((), dtype=x.dtype, device=x.device)
        return torch.where(x < 0, -one, one)

    @staticmethod
    def backward(ctx, grad_output: torch.Tensor):
        (x,) = ctx.saved_tensors
        passes = (x.abs() <= ctx.clip_value).to(grad_output.dtype)
        return grad_output * passes, None


def ste_sign(x: torch.Tensor, clip_value: float = 1.0) -> torch.Tensor:
    """Binarize ``x`` to +-1 with a straight-through estimator.

    Any shape/float dtype. Forward: ``q = +1 if x >= 0 (or NaN) else -1``.
    Backward: ``dL/dx = dL/dq * 1[|x| <= clip_value]`` (Larq ``ste_sign``).
    """
    return _SteSign.apply(x, float(clip_value))


_QUANTIZERS: dict[str, Quantizer] = {"ste_sign": ste_sign}


def register_quantizer(name: str, fn: Quantizer) -> None:
    """Register a quantizer ``fn(x) -> x_q`` under ``name`` (Larq-style lookup by string)."""
    if name in _QUANTIZERS and _QUANTIZERS[name] is not fn:
        raise HbvprError(f"quantizer {name!r} is already registered")
    _QUANTIZERS[name] = fn


def get_quantizer(spec: str | Quantizer | None) -> Quantizer | None:
    """Resolve a quantizer given by name, callable or ``None`` (no quantization)."""
    if spec is None or callable(spec):
        return spec
    try:
        return _QUANTIZERS[spec]
    except KeyError:
        raise HbvprError(
            f"unknown quantizer {spec!r}; registered: {', '.join(sorted(_QUANTIZERS))}"
        ) from None


def list_quantizers() -> list[str]:
    """Return the registered quantizer names, sorted."""
    return sorted(_QUANTIZERS)
