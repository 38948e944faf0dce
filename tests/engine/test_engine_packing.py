"""Bit contract of engine/packing.py and the quantize kernel: hand-worked words and edge values."""

import numpy as np
import pytest

import naive
from hbvpr.engine import ops
from hbvpr.engine.packing import pack_signs, packed_words, padding_bits_clear, unpack_bits
from hbvpr.errors import HbvprError

TINY = np.finfo(np.float32).tiny


def test_spec_example_word_is_5():
    x = np.array([-0.5, 0.3, -2.0, 0.0], np.float32)
    assert pack_signs(x).tolist() == [5]
    assert ops.quantize(x.reshape(1, 1, 1, 4))[0, 0, 0].tolist() == [5]


def test_edge_values_follow_lce_x86():
    # +0, -0, NaN, -NaN, +inf -> +1 (bit 0); -inf, -FLT_MIN, -1.5 FLT_MIN -> -1 (bit 1); negative subnormals -> +1
    values = [0.0, -0.0, np.nan, -np.nan, np.inf, -np.inf, -TINY, -1.5 * TINY, -1e-40, -1e-45, -TINY * 0.999]
    x = np.array(values, np.float32)
    expected_bits = [0, 0, 0, 0, 0, 1, 1, 1, 0, 0, 0]
    expected = sum(b << i for i, b in enumerate(expected_bits))
    assert pack_signs(x).view(np.uint32).tolist() == [expected]
    assert ops.quantize(x.reshape(1, 1, 1, -1)).view(np.uint32).ravel().tolist() == [expected]
    assert naive.quantize(x).view(np.uint32).tolist() == [expected]


def test_channel_33_goes_to_word_1_bit_0_and_padding_is_zero():
    x = np.ones(33, np.float32)
    x[32] = -1
    x[31] = -1
    words = pack_signs(x).view(np.uint32)
    assert words.tolist() == [1 << 31, 1]
    assert padding_bits_clear(words.view(np.int32), 33)
    assert not padding_bits_clear(np.array([0, 2], np.int32), 33)
    assert packed_words(33) == 2 and packed_words(32) == 1 and packed_words(1) == 1


@pytest.mark.parametrize("c", [1, 3, 31, 32, 33, 96, 144, 256])
def test_quantize_kernel_matches_naive_and_roundtrips(c):
    rng = np.random.default_rng(c)
    x = rng.standard_normal((2, 3, 5, c)).astype(np.float32)
    x[0, 0, 0, :] = 0.0
    fast = ops.quantize(x)
    assert np.array_equal(fast, naive.quantize(x))
    assert np.array_equal(fast, pack_signs(x))
    signs = np.where(x <= -TINY, -1.0, 1.0).astype(np.float32)
    assert np.array_equal(unpack_bits(fast, c), signs)
    assert np.array_equal(naive.unpack(fast, c), signs)


def test_unpack_rejects_wrong_word_count():
    with pytest.raises(HbvprError, match="words"):
        unpack_bits(np.zeros((4, 2), np.int32), 70)
