"""The float max-pool and the sign-pack kernels against numpy on special values (NaN, -inf, -0, subnormals,
the -FLT_MIN boundary): both are written branch-free or through a scratch row (no masked stores, slow on
AMD), which must not change a bit."""

import numpy as np

from hbvpr.engine.kernels import depthwise, epilogue
from hbvpr.engine.kernels.params import Pool, epilogue as make_epilogue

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


def test_pack_tile_sets_bit_b_iff_value_is_at_most_minus_flt_min():
    rng = np.random.default_rng(4)
    acc = _special_values(rng, (36, 64))
    bits = np.full((2, 64), -1, np.int32)
    depthwise.pack_tile(acc, bits)
    want = np.zeros((2, 64), np.uint32)
    for ch in range(36):
        want[ch // 32] |= (acc[ch] <= -FLT_MIN).astype(np.uint32) << np.uint32(ch % 32)
    assert np.array_equal(bits.view(np.uint32), want)
