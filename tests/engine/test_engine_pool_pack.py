"""The float max-pool and the sign-pack kernels against numpy on special values (NaN, -inf, -0, subnormals,
the -FLT_MIN boundary): both are written branch-free or through a scratch row (no masked stores, slow on
AMD), which must not change a bit."""

import numpy as np
import pytest

from hbvpr.engine.kernels import depthwise, epilogue
from hbvpr.engine.kernels.params import Depthwise, Pool, epilogue as make_epilogue

FLT_MIN = np.float32(np.finfo(np.float32).tiny)


def _special_values(rng, shape):
    x = rng.standard_normal(shape).astype(np.float32)
    flat = x.reshape(-1)
    picks = rng.choice(flat.size, size=flat.size // 4, replace=False)
    specials = np.array([np.nan, -np.inf, np.inf, -0.0, 0.0, -FLT_MIN, FLT_MIN, -1e-40, 1e-40,
                         np.finfo(np.float32).min], np.float32)
    flat[picks] = specials[rng.integers(0, specials.size, picks.size)]
    return x


def _std_max_pool(x, pool):
    """res = lowest; for each window cell in (fy, fx) order: res = (res < v) ? v : res (C++ std::max)."""
    n_img, h, w, c = x.shape
    out = np.empty((n_img, pool.oh, pool.ow, c), np.float32)
    for n in range(n_img):
        for oy in range(pool.oh):
            for ox in range(pool.ow):
                res = np.full(c, np.finfo(np.float32).min, np.float32)
                for fy in range(pool.fh):
                    for fx in range(pool.fw):
                        iy, ix = oy * pool.sh + fy - pool.pad_top, ox * pool.sw + fx - pool.pad_left
                        if 0 <= iy < h and 0 <= ix < w:
                            v = x[n, iy, ix]
                            res = np.where(res < v, v, res)
                out[n, oy, ox] = res
    return out


def test_float_max_pool_matches_std_max_bitwise_on_special_values():
    rng = np.random.default_rng(3)
    x = _special_values(rng, (1, 11, 11, 40))
    for fh, sh, pad in ((3, 2, 0), (2, 2, 1), (1, 1, 0)):  # odd and even window cell counts (scratch parity)
        oh = (11 + 2 * pad - fh) // sh + 1
        pool = Pool(fh, fh, sh, sh, pad, pad, 11, 11, oh, oh)
        out = np.empty((1, oh, oh, 40), np.float32)
        epilogue.max_pool(x, pool, make_epilogue(out=out))
        assert np.array_equal(out.view(np.uint32), _std_max_pool(x, pool).view(np.uint32))


def _packed_signs(acc):
    """bits uint32 [ceil(C/32), T]: bit c % 32 of word c // 32 = [acc[c] <= -FLT_MIN] (numpy)."""
    want = np.zeros(((acc.shape[0] + 31) // 32, acc.shape[1]), np.uint32)
    for ch in range(acc.shape[0]):
        want[ch // 32] |= (acc[ch] <= -FLT_MIN).astype(np.uint32) << np.uint32(ch % 32)
    return want


@pytest.mark.parametrize("k,stride,mult", [(1, 1, 12), (5, 2, 5), (3, 1, 1)])
def test_depthwise_tile_signs_are_the_signs_of_its_sums(k, stride, mult):
    """dw_any_tile into an int32 tile packs in registers what its float tile holds (1x1, weight 1, bias 0:
    the sums are the special values themselves: NaN, infinities, signed zeros, subnormals, -FLT_MIN)."""
    rng = np.random.default_rng(k)
    tile, row_len = 64, 16
    plane = tile + (k - 1) // stride * row_len + (k - 1) // stride + 16
    planes = _special_values(rng, (1, 3, stride, stride, plane))
    if k == 1:
        w, bias = np.ones((1, 1, 3 * mult), np.float32), np.zeros(3 * mult, np.float32)
    else:
        w, bias = rng.standard_normal((k, k, 3 * mult)).astype(np.float32), _special_values(rng, (3 * mult,))
    dw = Depthwise(w, bias, stride, stride, mult, row_len)
    acc = np.empty((3 * mult, tile), np.float32)
    depthwise.dw_any_tile(planes, 0, 0, dw, acc)
    if k == 1:  # 0 + x * 1 = x (+0 for -0)
        x = planes[0, :, 0, 0, :tile]
        want = np.repeat(x, mult, axis=0) + np.float32(0)
        assert np.array_equal(acc.view(np.uint32), want.view(np.uint32))
    bits = np.zeros(((3 * mult + 31) // 32, tile), np.int32)
    depthwise.dw_any_tile(planes, 0, 0, dw, bits)
    assert np.array_equal(bits.view(np.uint32), _packed_signs(acc))


def test_monotone_threshold_hand_worked():
    mt = epilogue.monotone_threshold
    assert mt(np.array([0, 0, 1, 1], bool)) == (1, 2)  # [j >= 2]
    assert mt(np.array([1, 1, 0], bool)) == (-1, -1)  # [j <= 1] = [-j >= -1]
    assert mt(np.array([0, 0, 0], bool)) == (1, 3)  # never
    assert mt(np.array([1, 1, 1], bool)) == (1, 0)  # always
    assert mt(np.array([0, 1, 0], bool)) is None


def test_pooled_sign_thresholds_reproduce_the_float_epilogue():
    """Hand-worked: T(q) = clamp(2q, 0, 10) * m + b, then [* scale] [+ shift], bit = [v <= -FLT_MIN]."""
    from hbvpr.engine.kernels.params import out_transform

    mult = np.array([1.0, -1.0, 0.0, 1.0, 2.0], np.float32)
    bias = np.array([-5.5, 3.5, -1.0, -5.5, -1e-39], np.float32)
    tr = out_transform(mult, bias, 0, 10)
    dst = np.zeros((1, 1, 1, 1), np.int32)
    no_bn = epilogue.pooled_sign_thresholds(tr, make_epilogue(dst=dst), 8)
    # ch0: 2q - 5.5 < 0 iff q <= 2; ch1: 3.5 - 2q < 0 iff q >= 2; ch2: always -1; ch3 as ch0;
    # ch4: 4q - 1e-39: q = 0 gives a negative subnormal (flushed: +0, bit 0), so [q >= 8] never
    assert no_bn.tolist() == [[-1, 1, 1, -1, 1], [-2, 2, 0, -2, 8]]
    scale = np.array([1, 1, 1, -1, 1], np.float32)
    shift = np.array([0, 0, 2, 0, 0], np.float32)
    bn = epilogue.pooled_sign_thresholds(tr, make_epilogue(scale, shift, dst=dst), 8)
    # ch2: -1 + 2 = 1 never negative; ch3: -(2q - 5.5) < 0 iff q >= 3 (q = 2.75 is not an integer)
    assert bn.tolist() == [[-1, 1, 1, 1, 1], [-2, 2, 8, 3, 8]]
    for sthr, ep in ((no_bn, make_epilogue(dst=dst)), (bn, make_epilogue(scale, shift, dst=dst))):
        for q in range(8):  # the thresholds against the float chain itself, q by q
            ys = np.empty((2, 5, 1), np.float32)
            epilogue.signs_of_q(tr.mult, tr.bias, tr.q, ep.scale, ep.shift, ep.mode.do_mul, ep.mode.do_add,
                                np.array([q]), ys)
            assert np.array_equal(ys[1, :, 0] > 0, sthr[0] * q >= sthr[1])
