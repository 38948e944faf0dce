"""Keras-equivalent augmentation: sampled ranges (Keras' documented semantics) and warps vs Keras' own maths."""

from __future__ import annotations

import numpy as np
import pytest

from hbvpr.errors import HbvprError
from hbvpr.train.augment import AugmentSettings, KerasTransform, augment_image, sample_transform

from .keras_reference import keras_apply_affine_transform

N_DRAWS = 4000


def _smooth_image(size: int, seed: int = 0) -> np.ndarray:
    """uint8 [size, size, 3]: low-frequency patterns, so bilinear sampling differences stay small."""
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float64) / size
    rng = np.random.default_rng(seed)
    chans = [0.5 + 0.4 * np.sin(2 * np.pi * (a * xx + b * yy) + p) for a, b, p in rng.uniform(0.5, 2, (3, 3))]
    return np.round(np.stack(chans, axis=2) * 255).astype(np.uint8)


def test_sampled_ranges_follow_keras_documented_semantics():
    """rotation_range / shear_range in degrees, U(-r, r); shifts: fraction (< 1) of the size, U(-f, f) * size;
    zoom_range z: zx, zy ~ U(1 - z, 1 + z) independently; horizontal_flip with probability 0.5."""
    rng = np.random.default_rng(0)
    draws = [sample_transform(rng, AugmentSettings(), 227, 200) for _ in range(N_DRAWS)]
    theta, tx, ty, shear, zx, zy, flip = (np.array([getattr(d, f) for d in draws], dtype=np.float64)
                                          for f in ("theta_deg", "tx", "ty", "shear_deg", "zx", "zy", "flip"))
    for values, bound in ((theta, 35.0), (tx, 0.3 * 227), (ty, 0.3 * 200), (shear, 0.2)):
        assert values.min() >= -bound and values.max() <= bound
        assert values.min() < -0.98 * bound and values.max() > 0.98 * bound  # fills the whole range
        assert abs(values.mean()) < 0.05 * bound
        # uniform: each quarter of the range holds about a quarter of the draws
        counts = np.histogram(values, bins=4, range=(-bound, bound))[0] / N_DRAWS
        assert np.all(np.abs(counts - 0.25) < 0.03), counts
    for values in (zx, zy):
        assert values.min() >= 0.8 and values.max() <= 1.2 and values.min() < 0.81 and values.max() > 1.19
    assert abs(np.corrcoef(zx, zy)[0, 1]) < 0.05  # two independent draws, not one isotropic zoom
    assert 0.47 < flip.mean() < 0.53
    # a zero range draws nothing
    none = sample_transform(rng, AugmentSettings(False, 0, 0, 0, 0, 0), 227, 227)
    assert none == KerasTransform()


def test_hand_worked_transforms():
    """Integer shifts and flips sample whole pixels: exact. ``tx`` shifts rows, ``ty`` columns (Keras)."""
    img = _smooth_image(64)
    shifted = augment_image(img, KerasTransform(tx=5, ty=-3), 64)  # out[r, c] = in[r + 5, c - 3]
    assert np.array_equal(shifted[:59, 3:], img[5:, :61])
    assert np.array_equal(shifted[60:, 3:], np.repeat(img[63:64, :61], 4, axis=0))  # nearest fill: edge repeated
    assert np.array_equal(augment_image(img, KerasTransform(flip=True), 64), img[:, ::-1])
    # rotation by 90 degrees about the centre, as scipy.ndimage with Keras' matrix
    rot = augment_image(img, KerasTransform(theta_deg=90), 64).astype(int)
    ref = keras_apply_affine_transform(img.astype(np.float64), theta=90)
    assert np.abs(rot - ref).max() <= 1


@pytest.mark.parametrize("seed", range(6))
def test_warp_matches_keras_apply_affine_transform(seed):
    """One cv2.warpAffine == Keras' scipy.ndimage transform then flip, up to cv2's 1/32-pixel bilinear table."""
    size = 96
    img = _smooth_image(size, seed)
    t = sample_transform(np.random.default_rng(seed), AugmentSettings(shear_range_deg=20.0), size, size)
    ours = augment_image(img, t, size).astype(np.float64)
    ref = keras_apply_affine_transform(img.astype(np.float64), t.theta_deg, t.tx, t.ty, t.shear_deg, t.zx, t.zy)
    if t.flip:
        ref = ref[:, ::-1]
    diff = np.abs(ours - ref)
    assert diff.max() <= 3.0 and diff.mean() < 0.6, (diff.max(), diff.mean())


def test_resize_is_folded_into_the_warp():
    """Decoded image of another size: the warp equals resize-then-Keras-transform (bilinear both ways)."""
    import cv2

    img = _smooth_image(160, 3)
    t = KerasTransform(theta_deg=20, tx=10, ty=-7, shear_deg=5, zx=0.9, zy=1.1, flip=True)
    ours = augment_image(img, t, 96).astype(np.float64)
    resized = cv2.resize(img, (96, 96), interpolation=cv2.INTER_LINEAR).astype(np.float64)
    ref = keras_apply_affine_transform(resized, t.theta_deg, t.tx, t.ty, t.shear_deg, t.zx, t.zy)[:, ::-1]
    diff = np.abs(ours - ref)
    assert diff.max() <= 4.0 and diff.mean() < 1.0, (diff.max(), diff.mean())


def test_bad_settings_are_clear_errors():
    with pytest.raises(HbvprError, match="zoom_range must be in"):
        AugmentSettings(zoom_range=1.5)
    with pytest.raises(HbvprError, match="width_shift_range must be a fraction"):
        AugmentSettings(width_shift_range=3)
