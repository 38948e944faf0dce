"""Each checked op (hbvpr.engine.ops) against its slow reference in tests/naive.py, exact equality."""

import numpy as np
import pytest

import naive
from hbvpr.engine.kernels.conv2d import products_exact
from hbvpr.engine import ops
from hbvpr.errors import HbvprError

RNG = np.random.default_rng(20261213)


def _bits(shape, channels):
    """Random packed activations with zero padding bits."""
    x = RNG.standard_normal(shape[:-1] + (channels,)).astype(np.float32)
    return naive.quantize(x)


@pytest.mark.parametrize("h,w,c,m,k,stride,padding", [
    (227, 227, 3, 12, 11, 4, "VALID"),   # HB12 first layer
    (23, 19, 3, 1, 11, 4, "VALID"),
    (17, 16, 2, 3, 3, 1, "SAME"),
    (15, 20, 4, 2, 5, 2, "SAME"),
    (9, 9, 5, 1, 2, 3, "VALID"),
    (12, 7, 1, 17, 4, (2, 1), "SAME"),
    (20, 21, 2, 31, 3, 2, "SAME"),       # register blocks of 12 + 12 + 4 + 2 + 1 outputs
    (19, 23, 3, 8, 5, 3, "VALID"),
])
def test_depthwise_conv2d_is_bit_exact(h, w, c, m, k, stride, padding):
    x = RNG.random((2, h, w, c), dtype=np.float32)
    wts = RNG.standard_normal((k, k, c * m)).astype(np.float32)
    bias = RNG.standard_normal(c * m).astype(np.float32)
    s = stride if isinstance(stride, tuple) else (stride, stride)
    got = ops.depthwise_conv2d(x, wts, bias, s, padding, m)
    ref = naive.depthwise_conv2d(x, wts, bias, s, padding, m)
    assert got.shape == ref.shape
    assert np.array_equal(got, ref)


def test_depthwise_order_matters_so_the_check_can_fail():
    # the reference in float64 differs from the float32 TFLite order: the exact test is not vacuous
    x = RNG.random((1, 40, 40, 3), dtype=np.float32)
    wts = RNG.standard_normal((11, 11, 36)).astype(np.float32)
    bias = RNG.standard_normal(36).astype(np.float32)
    got = ops.depthwise_conv2d(x, wts, bias, (4, 4), "VALID", 12)
    xr = np.repeat(x, 12, axis=3).astype(np.float64)
    f64 = np.zeros_like(got, dtype=np.float64) + bias
    for ky in range(11):
        for kx in range(11):
            f64 += xr[:, ky:ky + 29:4, kx:kx + 29:4] * wts[ky, kx]
    assert np.abs(got - f64).max() < 1e-4
    assert not np.array_equal(got, f64.astype(np.float32))


@pytest.mark.parametrize("h,w,ci,o,k,stride,padding", [
    (31, 31, 3, 96, 11, 4, "VALID"),
    (10, 13, 5, 7, 3, 1, "SAME"),
    (12, 12, 2, 33, 4, 3, "SAME"),
])
def test_conv2d_is_bit_exact(h, w, ci, o, k, stride, padding):
    x = RNG.random((2, h, w, ci), dtype=np.float32)
    wts = RNG.standard_normal((o, k, k, ci)).astype(np.float32)
    bias = RNG.standard_normal(o).astype(np.float32)
    got = ops.conv2d(x, wts, bias, (stride, stride), padding)
    assert np.array_equal(got, naive.conv2d(x, wts, bias, (stride, stride), padding))
    # +-1 (and 0) weights run the FMA-contracted twin: exact products, so the same bits as mul then add
    signs = np.sign(wts).astype(np.float32)
    signs[0, 0, 0, 0] = 0.0
    assert products_exact(signs) and not products_exact(wts) and not products_exact(signs * 0.5 + 0.25)
    got = ops.conv2d(x, signs, bias, (stride, stride), padding)
    assert np.array_equal(got, naive.conv2d(x, signs, bias, (stride, stride), padding))


@pytest.mark.parametrize("h,w,cin,o,k,stride,padding,act", [
    (27, 27, 96, 256, 5, 1, "SAME", "NONE"),
    (13, 13, 256, 256, 3, 1, "SAME", "NONE"),
    (11, 9, 36, 96, 1, 1, "VALID", "NONE"),
    (10, 11, 3, 5, 3, 2, "SAME", "RELU"),
    (9, 8, 45, 17, 2, 1, "SAME", "RELU6"),
    (12, 7, 70, 31, 3, (2, 1), "VALID", "RELU_N1_TO_1"),
    (6, 6, 33, 40, 4, 3, "SAME", "NONE"),
])
def test_bconv2d_popcount_and_transform_are_exact(h, w, cin, o, k, stride, padding, act):
    s = stride if isinstance(stride, tuple) else (stride, stride)
    xb = _bits((2, h, w, 0), cin)
    fb = _bits((o, k, k, 0), cin)
    mult = RNG.standard_normal(o).astype(np.float32)
    bias = RNG.standard_normal(o).astype(np.float32)
    got = ops.bconv2d(xb, fb, mult, bias, cin, s, padding, act)
    ref = naive.bconv2d(xb, fb, mult, bias, cin, s, padding, act)
    assert np.array_equal(got, ref)
    # with m = 1, b = 0 the output is the exact ±1 dot product with +1 padding
    ones, zeros = np.ones(o, np.float32), np.zeros(o, np.float32)
    y = ops.bconv2d(xb, fb, ones, zeros, cin, s, padding, "NONE")
    xs = naive.unpack(xb, cin)
    ws = naive.unpack(fb, cin)
    oh, pt, pb = naive._pads(h, k, s[0], padding)
    ow, pl, pr = naive._pads(w, k, s[1], padding)
    xp = np.pad(xs, ((0, 0), (pt, pb), (pl, pr), (0, 0)), constant_values=1.0)
    dot = np.zeros((2, oh, ow, o), np.float64)
    for ky in range(k):
        for kx in range(k):
            patch = xp[:, ky:ky + (oh - 1) * s[0] + 1:s[0], kx:kx + (ow - 1) * s[1] + 1:s[1]]
            dot += patch.astype(np.float64) @ ws[:, ky, kx, :].T.astype(np.float64)
    assert np.array_equal(y, dot.astype(np.float32))


def test_bconv_hand_worked_1x1():
    # HB1 conv1 word 0x3: weights for channels (0, 1, 2) are (-1, -1, +1); input (+1, -1, -1) -> word 0b110
    x = np.array([[[[0b110]]]], np.int32)
    f = np.array([[[[0x3]]]], np.int32)
    y = ops.bconv2d(x, f, np.ones(1, np.float32), np.zeros(1, np.float32), 3, (1, 1), "VALID")
    assert y.ravel().tolist() == [-1.0]  # (+1)(-1) + (-1)(-1) + (-1)(+1) = -1


@pytest.mark.parametrize("f,s,padding", [((2, 2), (2, 2), "VALID"), ((3, 3), (2, 2), "SAME"),
                                         ((2, 3), (1, 2), "SAME"), ((3, 3), (3, 3), "VALID")])
def test_max_pool2d_is_exact(f, s, padding):
    x = RNG.standard_normal((2, 13, 11, 20)).astype(np.float32)
    assert np.array_equal(ops.max_pool2d(x, f, s, padding), naive.max_pool2d(x, f, s, padding))


def test_mul_add_flush_subnormals_like_lce():
    # FLT_MIN = 1.18e-38: 1e-39 and 1e-38 are subnormal inputs/constants, 1.2e-38 * 0.5 a subnormal product
    x = np.array([1.5, 1e-39, -1e-39, 2.0, 1.2e-38], np.float32).reshape(1, 1, 1, 5)
    c = np.array([2.0, 1.0, 1.0, 1e-38, 0.5], np.float32)
    got_mul = ops.mul(x, c)
    assert np.array_equal(got_mul, naive.mul(x, c))
    assert got_mul.ravel().tolist() == [3.0, 0.0, 0.0, 0.0, 0.0]
    assert np.signbit(got_mul.ravel()[2])
    got_add = ops.add(x, c)
    assert np.array_equal(got_add, naive.add(x, c))
    y = RNG.standard_normal((2, 4, 5, 7)).astype(np.float32)
    k = RNG.standard_normal(7).astype(np.float32)
    assert np.array_equal(ops.mul(y, k), y * k)
    assert np.array_equal(ops.add(y, k), y + k)


def test_wrappers_reject_bad_input():
    with pytest.raises(HbvprError, match="float32"):
        ops.quantize(np.zeros((1, 2, 2, 3), np.float64))
    with pytest.raises(HbvprError, match="4-D"):
        ops.max_pool2d(np.zeros((2, 2, 3), np.float32), (2, 2), (2, 2), "VALID")
    with pytest.raises(HbvprError, match="channels_in"):
        ops.bconv2d(np.zeros((1, 3, 3, 1), np.int32), np.zeros((4, 1, 1, 1), np.int32),
                    np.ones(4, np.float32), np.zeros(4, np.float32), 40, (1, 1), "VALID")
    with pytest.raises(HbvprError, match="does not fit"):
        ops.conv2d(np.zeros((1, 3, 3, 1), np.float32), np.zeros((2, 5, 5, 1), np.float32),
                   np.zeros(2, np.float32), (1, 1), "VALID")
    with pytest.raises(HbvprError, match="channels"):
        ops.mul(np.zeros((1, 2, 2, 3), np.float32), np.zeros(4, np.float32))
