"""Image preprocessing as the authors' device code: cv2 INTER_LINEAR resize to 227x227, RGB, /255 in float32.

OpenCV is imported lazily (only when an image is prepared), so ``hbvpr.engine`` itself needs only
numpy and numba.
"""

from __future__ import annotations

import numpy as np

from ..errors import HbvprError

INPUT_SIZE = 227


def prepare_image(rgb: np.ndarray, size=INPUT_SIZE) -> np.ndarray:
    """Resize an RGB uint8 image [H, W, 3] (or gray [H, W]) to float32 [h, w, 3] in [0, 1].

    ``size`` is an int or (h, w); y = f32(cv2.resize(rgb, (w, h), INTER_LINEAR)) / 255 (aspect ratio
    not kept).
    """
    import cv2

    if not isinstance(rgb, np.ndarray):
        raise HbvprError(f"image must be a numpy array, got {type(rgb).__name__}")
    if rgb.dtype != np.uint8:
        raise HbvprError(f"image must be uint8 RGB, got dtype {rgb.dtype}")
    if rgb.ndim == 2:
        rgb = np.repeat(rgb[:, :, None], 3, axis=2)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.shape[0] < 1 or rgb.shape[1] < 1:
        raise HbvprError(f"image must have shape [H, W, 3], got {list(rgb.shape)}")
    h, w = (size, size) if isinstance(size, (int, np.integer)) else (int(size[0]), int(size[1]))
    resized = cv2.resize(np.ascontiguousarray(rgb), (w, h), interpolation=cv2.INTER_LINEAR)
    return resized.astype(np.float32) / np.float32(255.0)
