"""ste_sign: forward values (0 -> +1), straight-through backward with the |x| <= 1 edges, registry."""

import math

import pytest
import torch

from hbvpr.errors import HbvprError
from hbvpr.nn import get_quantizer, list_quantizers, register_quantizer, ste_sign


def test_forward_values_zero_is_plus_one():
    x = torch.tensor([-2.0, -1.0, -1e-7, -0.0, 0.0, 1e-7, 0.5, 3.0, math.nan, -math.inf, math.inf])
    expected = torch.tensor([-1.0, -1.0, -1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, -1.0, 1.0])
    assert torch.equal(ste_sign(x), expected)


def test_backward_straight_through_inside_clip_edges_inclusive():
    x = torch.tensor([-2.0, -1.0001, -1.0, -0.3, 0.0, 0.7, 1.0, 1.0001, 5.0], requires_grad=True)
    upstream = torch.arange(1.0, 10.0)
    ste_sign(x).backward(upstream)
    expected = upstream * torch.tensor([0.0, 0.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.0, 0.0])
    assert torch.equal(x.grad, expected)


def test_backward_respects_clip_value():
    x = torch.tensor([-2.5, -1.5, 1.5, 2.0, 2.5], requires_grad=True)
    ste_sign(x, clip_value=2.0).sum().backward()
    assert torch.equal(x.grad, torch.tensor([0.0, 1.0, 1.0, 1.0, 0.0]))


def test_registered_by_name_like_larq():
    assert get_quantizer("ste_sign") is ste_sign
    assert get_quantizer(None) is None
    assert "ste_sign" in list_quantizers()
    with pytest.raises(HbvprError, match="unknown quantizer 'ste_sgn'"):
        get_quantizer("ste_sgn")
    with pytest.raises(HbvprError, match="already registered"):
        register_quantizer("ste_sign", lambda t: t)
