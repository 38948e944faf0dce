"""BinaryConv2d equals a float conv on sign(x), sign(w) with +1 padding; HBDS; latent-weight clipping."""

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from hbvpr.errors import HbvprError
from hbvpr.nn import HBDS, BinaryConv2d, BinaryDense, clip_latent_weights, same_padding


def _naive_binary_conv(x, w, stride, pad_tb, pad_lr):
    """Slow reference: loops over every output pixel; padded taps are +1."""
    sx = np.where(x < 0, -1.0, 1.0)
    sw = np.where(w < 0, -1.0, 1.0)
    n, c, h, wd = sx.shape
    o, _, kh, kw = sw.shape
    padded = np.ones((n, c, h + sum(pad_tb), wd + sum(pad_lr)))
    padded[:, :, pad_tb[0]:pad_tb[0] + h, pad_lr[0]:pad_lr[0] + wd] = sx
    oh = (padded.shape[2] - kh) // stride + 1
    ow = (padded.shape[3] - kw) // stride + 1
    out = np.zeros((n, o, oh, ow))
    for b in range(n):
        for oc in range(o):
            for i in range(oh):
                for j in range(ow):
                    patch = padded[b, :, i * stride:i * stride + kh, j * stride:j * stride + kw]
                    out[b, oc, i, j] = np.sum(patch * sw[oc])
    return out


def test_hand_worked_corner_counts_padding_as_plus_one():
    layer = BinaryConv2d(1, 1, 3, padding="same")
    with torch.no_grad():
        layer.weight.fill_(-0.5)  # all weights -> -1
    x = -torch.ones(1, 1, 3, 3)  # all inputs -> -1
    y = layer(x)[0, 0]
    # corner: 4 real taps (+1 each: -1 * -1) and 5 padded taps (+1 * -1): 4 - 5 = -1
    # edge: 6 real, 3 padded: 3; centre: 9 real: 9
    assert torch.equal(y, torch.tensor([[-1.0, 3.0, -1.0], [3.0, 9.0, 3.0], [-1.0, 3.0, -1.0]]))


@pytest.mark.parametrize("kernel,stride,size", [(5, 1, 9), (3, 1, 7), (3, 2, 8), (4, 2, 7), (1, 1, 5)])
def test_equals_float_conv_on_signs_with_plus_one_padding(kernel, stride, size):
    torch.manual_seed(kernel * 10 + stride + size)
    layer = BinaryConv2d(5, 4, kernel, stride=stride, padding="same")
    x = torch.randn(2, 5, size, size)
    x[0, 0, 0, 0] = 0.0  # 0 -> +1
    y = layer(x).detach().numpy()
    pad_tb = same_padding(size, kernel, stride)
    ref = _naive_binary_conv(x.numpy(), layer.weight.detach().numpy(), stride, pad_tb, pad_tb)
    assert y.shape == ref.shape == (2, 4, -(-size // stride), -(-size // stride))
    np.testing.assert_array_equal(y, ref)
    # and the same through torch's own conv on sign(x) padded with +1
    sx = F.pad(torch.where(x < 0, -1.0, 1.0), (pad_tb[0], pad_tb[1]) * 2, value=1.0)
    ref_t = F.conv2d(sx, torch.where(layer.weight < 0, -1.0, 1.0), stride=stride)
    assert torch.equal(layer(x), ref_t)


def test_same_padding_puts_odd_pixel_after():
    assert same_padding(8, 3, 2) == (0, 1)
    assert same_padding(27, 5, 1) == (2, 2)
    assert same_padding(13, 3, 1) == (1, 1)
    assert same_padding(7, 4, 1) == (1, 2)


def test_valid_and_full_precision_input_variant():
    layer = BinaryConv2d(3, 2, 3, stride=2, padding="valid", input_quantizer=None)
    x = torch.rand(1, 3, 9, 9)
    ref = F.conv2d(x, torch.where(layer.weight < 0, -1.0, 1.0), stride=2)
    assert torch.allclose(layer(x), ref, atol=1e-6)
    assert not layer.binary_input and layer.binary_kernel


def test_wrong_input_channels_is_hbvpr_error():
    with pytest.raises(HbvprError, match=r"\[N, 5, H, W\]"):
        BinaryConv2d(5, 4, 3)(torch.zeros(1, 4, 8, 8))
    with pytest.raises(HbvprError, match="padding"):
        BinaryConv2d(5, 4, 3, padding="full")


def test_binary_dense_is_sign_matmul():
    layer = BinaryDense(6, 3)
    x = torch.randn(4, 6)
    ref = torch.where(x < 0, -1.0, 1.0) @ torch.where(layer.weight < 0, -1.0, 1.0).T
    assert torch.equal(layer(x), ref)


def test_clip_latent_weights_only_binary_kernels():
    torch.manual_seed(0)
    block = HBDS(3, 8, 3, 1, depth_multiplier=2)
    with torch.no_grad():
        block.pointwise.weight.mul_(10.0)
        block.depthwise.weight.fill_(5.0)
    assert block.pointwise.weight.abs().max() > 1
    assert clip_latent_weights(block) == 1
    assert block.pointwise.weight.abs().max() <= 1.0
    assert torch.all(block.pointwise.weight.abs() > 0)  # clipped, not zeroed
    assert torch.all(block.depthwise.weight == 5.0)  # full-precision depthwise untouched


def test_hbds_shapes_and_depthwise_channel_order():
    block = HBDS(3, 96, 11, 4, depth_multiplier=4).eval()
    x = torch.zeros(2, 3, 227, 227)
    assert block(x).shape == (2, 96, 55, 55)
    # output channel c*d + m reads input channel c (TFLite's DEPTHWISE_CONV_2D order)
    x[:, 1] = 1.0
    dw = block.depthwise(x)
    nonzero = [oc for oc in range(12) if dw[:, oc].abs().sum() > 0]
    assert nonzero == [4, 5, 6, 7]
    with pytest.raises(HbvprError, match="depth multiplier"):
        HBDS(depth_multiplier=0)


def test_hbds_pointwise_outputs_are_integers_with_parity_of_k():
    block = HBDS(3, 16, 3, 1, depth_multiplier=1)
    y = block(torch.randn(2, 3, 10, 10))  # K = 3: outputs in {-3, -1, 1, 3}
    assert set(torch.unique(y).tolist()) <= {-3.0, -1.0, 1.0, 3.0}
