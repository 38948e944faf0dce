"""Array contracts of the describer protocol shared by every describer (``vpr`` and ``models`` alike).

- :func:`rgb_uint8`: what ``prepare`` takes, one decoded image, uint8 RGB [H, W, 3];
- :func:`prepared_batch`: what ``describe`` takes, ``prepare`` outputs stacked as [N, *shape].
Both raise ``HbvprError`` naming the describer and what it got.
"""

from __future__ import annotations

import numpy as np

from .errors import HbvprError

__all__ = ["prepared_batch", "rgb_uint8"]


def rgb_uint8(image, who: str) -> np.ndarray:
    """Return ``image`` as an array if it is uint8 RGB [H, W, 3], else raise HbvprError naming ``who``."""
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise HbvprError(f"{who}: expected an RGB uint8 image [H, W, 3], got {image.dtype} {image.shape}")
    return image


def prepared_batch(batch, who: str, shape: tuple[int, ...], dtype=None) -> np.ndarray:
    """Return ``batch`` as an array if it is [N, *shape] (of ``dtype`` when given), else raise HbvprError."""
    batch = np.asarray(batch)
    if batch.ndim != len(shape) + 1 or tuple(batch.shape[1:]) != tuple(shape) or (
            dtype is not None and batch.dtype != dtype):
        kind = f"{np.dtype(dtype)} " if dtype is not None else ""
        raise HbvprError(f"{who}: describe() expects prepare() outputs stacked as "
                         f"{kind}[N, {', '.join(map(str, shape))}], got {batch.dtype} {batch.shape}")
    return batch
