"""Training augmentation equal to Keras' ``ImageDataGenerator`` (the authors' six settings), one warp per image.

The authors (``HB-DS/training_utility.py`` and ``FloppyNet_TRO/training_utility.py``, lines 54-59) used
``ImageDataGenerator(horizontal_flip=True, zoom_range=0.2, shear_range=0.2, width_shift_range=0.3,
height_shift_range=0.3, rotation_range=35)`` with the default ``fill_mode='nearest'`` on images loaded at
227x227. Keras' semantics (``get_random_transform`` / ``apply_affine_transform``), reproduced here:

- ``theta ~ U(-rotation, rotation)`` degrees; ``tx ~ U(-h_shift, h_shift) * rows`` and
  ``ty ~ U(-w_shift, w_shift) * cols`` pixels (a shift below 1 is a fraction of the size);
  ``shear ~ U(-shear, shear)`` **degrees**; ``zx, zy ~ U(1 - zoom, 1 + zoom)`` independently;
  flip with probability 0.5.
- In (row, col) coordinates, the matrix ``M = R(theta) @ T(tx, ty) @ S(shear) @ Z(zx, zy)`` with
  ``R = [[cos, -sin], [sin, cos]]``, ``T`` adding ``(tx, ty)``, ``S = [[1, -sin(shear)], [0, cos(shear)]]``,
  ``Z = diag(zx, zy)``, centred at ``(rows / 2 + 0.5, cols / 2 + 0.5)``, maps each *output* pixel to the
  *input* position it samples (``scipy.ndimage.affine_transform``, bilinear, ``mode='nearest'``: the
  edge pixels extend outwards). The horizontal flip follows the warp.

Here the resize to 227x227 (cv2 ``INTER_LINEAR`` pixel-centre mapping), the Keras matrix and the flip
are composed into one 2x3 matrix and applied by a single ``cv2.warpAffine`` (bilinear,
``BORDER_REPLICATE`` = Keras' ``nearest`` fill) from the decoded image to the 227x227 output.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from ..errors import HbvprError


@dataclass(frozen=True)
class AugmentSettings:
    """The six ``ImageDataGenerator`` settings (Keras' names and units)."""

    horizontal_flip: bool = True
    zoom_range: float = 0.2
    shear_range_deg: float = 0.2
    width_shift_range: float = 0.3
    height_shift_range: float = 0.3
    rotation_range_deg: float = 35.0

    def __post_init__(self) -> None:
        checks = [(0 <= self.zoom_range < 1, "zoom_range must be in [0, 1)"),
                  (0 <= self.shear_range_deg <= 89, "shear_range must be in [0, 89] degrees"),
                  (0 <= self.width_shift_range < 1, "width_shift_range must be a fraction in [0, 1)"),
                  (0 <= self.height_shift_range < 1, "height_shift_range must be a fraction in [0, 1)"),
                  (0 <= self.rotation_range_deg <= 180, "rotation_range must be in [0, 180] degrees")]
        for ok, message in checks:
            if not ok:
                raise HbvprError(f"augmentation: {message}")


@dataclass(frozen=True)
class KerasTransform:
    """One sampled transform in Keras' terms: degrees, pixels (``tx`` rows, ``ty`` columns), zoom factors."""

    theta_deg: float = 0.0
    tx: float = 0.0
    ty: float = 0.0
    shear_deg: float = 0.0
    zx: float = 1.0
    zy: float = 1.0
    flip: bool = False


def sample_transform(rng: np.random.Generator, settings: AugmentSettings, rows: int, cols: int) -> KerasTransform:
    """Draw one transform for a ``rows x cols`` image as Keras' ``get_random_transform`` does (same order)."""
    s = settings
    theta = float(rng.uniform(-s.rotation_range_deg, s.rotation_range_deg)) if s.rotation_range_deg else 0.0
    tx = float(rng.uniform(-s.height_shift_range, s.height_shift_range)) * rows if s.height_shift_range else 0.0
    ty = float(rng.uniform(-s.width_shift_range, s.width_shift_range)) * cols if s.width_shift_range else 0.0
    shear = float(rng.uniform(-s.shear_range_deg, s.shear_range_deg)) if s.shear_range_deg else 0.0
    if s.zoom_range:
        zx, zy = (float(v) for v in rng.uniform(1 - s.zoom_range, 1 + s.zoom_range, 2))
    else:
        zx = zy = 1.0
    flip = bool(rng.random() < 0.5) if s.horizontal_flip else False
    return KerasTransform(theta, tx, ty, shear, zx, zy, flip)


def keras_matrix(t: KerasTransform, rows: int, cols: int) -> np.ndarray:
    """Return Keras' float64 ``[3, 3]`` matrix mapping output (row, col) to input (row, col), flip excluded.

    ``offset(c) @ R @ T @ S @ Z @ offset(-c)`` with ``c = (rows / 2 + 0.5, cols / 2 + 0.5)``.
    """
    theta, shear = math.radians(t.theta_deg), math.radians(t.shear_deg)
    rotation = np.array([[math.cos(theta), -math.sin(theta), 0], [math.sin(theta), math.cos(theta), 0], [0, 0, 1]])
    shift = np.array([[1, 0, t.tx], [0, 1, t.ty], [0, 0, 1]], dtype=np.float64)
    shear_m = np.array([[1, -math.sin(shear), 0], [0, math.cos(shear), 0], [0, 0, 1]])
    zoom = np.array([[t.zx, 0, 0], [0, t.zy, 0], [0, 0, 1]], dtype=np.float64)
    o_r, o_c = rows / 2 + 0.5, cols / 2 + 0.5
    offset = np.array([[1, 0, o_r], [0, 1, o_c], [0, 0, 1]])
    reset = np.array([[1, 0, -o_r], [0, 1, -o_c], [0, 0, 1]])
    return offset @ rotation @ shift @ shear_m @ zoom @ reset


def warp_matrix(t: KerasTransform, src_rows: int, src_cols: int, size: int) -> np.ndarray:
    """Return the float64 ``[2, 3]`` inverse map for ``cv2.warpAffine``: output (x, y) -> source (x, y).

    Composes: flip of the ``size x size`` output (``col -> size - 1 - col``), Keras' matrix on the
    ``size x size`` image, and the resize from ``src_rows x src_cols`` (pixel centres:
    ``src = (p + 0.5) * src / size - 0.5``, as ``cv2.resize``), all in (row, col), then swaps to (x, y).
    """
    flip = np.array([[1, 0, 0], [0, -1, size - 1], [0, 0, 1]], dtype=np.float64) if t.flip else np.eye(3)
    sr, sc = src_rows / size, src_cols / size
    resize = np.array([[sr, 0, 0.5 * sr - 0.5], [0, sc, 0.5 * sc - 0.5], [0, 0, 1]])
    rc = resize @ keras_matrix(t, size, size) @ flip
    swap = np.array([[0, 1, 0], [1, 0, 0], [0, 0, 1]], dtype=np.float64)
    return (swap @ rc @ swap)[:2]


def augment_image(image: np.ndarray, t: KerasTransform, size: int) -> np.ndarray:
    """Return ``image`` (uint8 ``[H, W, C]``) resized to ``size x size`` and transformed by ``t`` in one warp.

    ``cv2.warpAffine`` with ``INTER_LINEAR | WARP_INVERSE_MAP`` and ``BORDER_REPLICATE``; dtype kept.
    """
    matrix = warp_matrix(t, image.shape[0], image.shape[1], size)
    return cv2.warpAffine(image, matrix, (size, size), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                          borderMode=cv2.BORDER_REPLICATE)
