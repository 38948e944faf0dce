"""The explicit-vector helpers (kernels/simd.py) and the first stage's sign thresholds against plain numpy."""

import numpy as np
from numba import njit

from hbvpr.engine.kernels.first_stage import sign_thresholds
from hbvpr.engine.kernels.masks import ge_mask16, popc_ge_mask16, popc_ge_words

RNG = np.random.default_rng(7)


@njit(cache=False)
def _masks(f, fo, r, ro, b, a, ao):
    return popc_ge_mask16(f, fo, r, ro, b), ge_mask16(a, ao, r, ro)


@njit(cache=False)
def _words3(f, r, ro, b, out, do):
    popc_ge_words(f, r, ro, b, out, do, 3)


def _popc32(v):
    return np.array([bin(int(x) & 0xFFFFFFFF).count("1") for x in np.ravel(v)]).reshape(np.shape(v))


def test_mask16_helpers_match_numpy_at_flat_offsets_of_2d_arrays():
    f = RNG.integers(-2**31, 2**31, (3, 48), dtype=np.int64).astype(np.int32)
    r = RNG.integers(-2, 35, (4, 48)).astype(np.int32)
    a = RNG.integers(0, 33, (2, 48)).astype(np.int32)
    for fo, ro, ao in ((0, 0, 0), (16, 48 + 32, 17), (3 * 48 - 16, 4 * 48 - 16, 2 * 48 - 16)):
        b = np.int32(RNG.integers(-2**31, 2**31))
        got_p, got_a = _masks(f, fo, r, ro, b, a, ao)
        pc = _popc32(f.ravel()[fo:fo + 16] ^ b)
        want_p = sum(1 << i for i in range(16) if pc[i] >= r.ravel()[ro + i])
        want_a = sum(1 << i for i in range(16) if a.ravel()[ao + i] >= r.ravel()[ro + i])
        assert (got_p, got_a) == (want_p, want_a)


def test_popc_ge_words_packs_32_channels_per_word_at_flat_offsets():
    f = RNG.integers(-2**31, 2**31, (2, 96), dtype=np.int64).astype(np.int32)
    r = RNG.integers(-2, 35, (16, 96)).astype(np.int32)
    out = np.zeros((5, 3), np.int32)
    b = np.int32(RNG.integers(-2**31, 2**31))
    _words3(f, r, 7 * 96, b, out, 6)  # row 7 of r, pixel 2 of out
    pc = _popc32(f[0] ^ b)
    want = [sum(1 << i for i in range(32) if pc[32 * w + i] >= r[7, 32 * w + i]) for w in range(3)]
    assert out[2].view(np.uint32).tolist() == want and not out[[0, 1, 3, 4]].any()


def _sign_after_pool_chain(p, mult, bias, lo, hi, scale, shift):
    """The float chain of pool1 -> bn2 -> sign for one channel and popcounts p (numpy float32, two roundings)."""
    f32 = np.float32
    y = np.clip(2 * p, lo, hi).astype(f32) * mult + bias
    ftz = lambda v: np.where(np.abs(v) < np.finfo(f32).tiny, v * f32(0), v)  # noqa: E731
    v = ftz(ftz(ftz(y) * scale) + shift)
    return y, v <= -np.finfo(f32).tiny


def test_sign_thresholds_reproduce_the_pooled_sign_of_every_window():
    # 36 input channels (2 words, the last one in the table), 40 outputs, signed multipliers and scales
    words, o_ch, cin = 2, 40, 36
    filt = RNG.integers(-2**31, 2**31, (words, o_ch), dtype=np.int64).astype(np.int32)
    filt[1] &= 0xF  # the padding bits of the last word, as the packer leaves them
    mult = RNG.normal(0, 1, o_ch).astype(np.float32)
    bias = RNG.normal(0, 20, o_ch).astype(np.float32)
    scale = RNG.normal(0, 1, o_ch).astype(np.float32)
    scale[:3] = 0
    shift = RNG.normal(0, 1, o_ch).astype(np.float32)
    lo, hi = 2, 60
    filt2, thr, inv = sign_thresholds(filt, cin, mult, bias, lo, hi, scale, shift)
    assert thr.shape == (16, o_ch) and inv.shape == (2,)
    bits = np.stack([RNG.integers(-2**31, 2**31, 4 * 500, dtype=np.int64).astype(np.int32),
                     RNG.integers(0, 16, 4 * 500).astype(np.int32)]).reshape(2, 500, 4)  # 500 windows of 4
    inv_bit = (inv.view(np.uint32)[np.arange(o_ch) // 32] >> (np.arange(o_ch) % 32)) & 1
    for o in range(o_ch):
        p = _popc32(bits[0] ^ filt[0, o]) + _popc32(bits[1] ^ filt[1, o])  # [windows, 4]
        y, s = _sign_after_pool_chain(p, mult[o], bias[o], lo, hi, scale[o], shift[o])
        _, want = _sign_after_pool_chain(np.take_along_axis(p, y.argmax(1)[:, None], 1)[:, 0], mult[o], bias[o],
                                         lo, hi, scale[o], shift[o])  # sign of the max-pooled value
        c = _popc32(bits[0] ^ filt2[0, o]) >= thr[bits[1], o]
        assert np.array_equal(c.any(1) ^ bool(inv_bit[o]), want), o
