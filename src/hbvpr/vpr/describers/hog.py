"""HOG baseline: one OpenCV ``HOGDescriptor`` window over the whole resized image, cosine matching.

Two configurations (``../shared/specs/vpr_metrics.md`` section 3):

- ``"paper"`` (method ``HOG``): what Ferrarini et al. state -- grayscale, 256x256, cell 16x16, block 32x32,
  9 bins. The block stride is not stated; the default is the Dalal-Triggs half block (16 px), giving
  15*15 blocks * 4 cells * 9 bins = 8100 dims. ``block_stride_px=32`` gives 2304 dims.
- ``"vprbench"`` (method ``HOG-vprbench``): VPR-Bench's ``HOG_VPR.py`` -- the colour BGR image (OpenCV takes
  the channel with the largest gradient per pixel), 512x512, block 16x16 = cell 16x16, stride 8, 9 bins:
  63*63*9 = 35721 dims.

Both resize with ``cv2.resize`` (bilinear, aspect ratio not kept). Every other ``HOGDescriptor`` argument is
OpenCV's default: derivative aperture 1, Gaussian block window sigma (block_w + block_h) / 8, L2-Hys block
normalisation (clip 0.2), no gamma correction, unsigned gradients (0-180 degrees).

Images arrive RGB; the paper variant converts with ``COLOR_RGB2GRAY`` before resizing (the same weights as
VPR-Bench's ``BGR2GRAY`` on a BGR image), the vprbench variant flips to BGR so the channel order -- and so
the per-pixel channel choice on ties -- is VPR-Bench's.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ...contracts import prepared_batch, rgb_uint8
from ...errors import HbvprError
from .base import BaseDescriber

VARIANTS = ("paper", "vprbench")


@dataclass(frozen=True)
class HogConfig:
    """HOG window geometry (pixels) and colour handling."""

    window_px: int
    block_px: int
    block_stride_px: int
    cell_px: int
    nbins: int
    colour: bool  # True: 3-channel BGR input (VPR-Bench); False: grayscale

    def descriptor_dim(self) -> int:
        """Return the descriptor length: blocks_per_side^2 * (block/cell)^2 * nbins."""
        blocks = (self.window_px - self.block_px) // self.block_stride_px + 1
        cells = (self.block_px // self.cell_px) ** 2
        return blocks * blocks * cells * self.nbins


def _check_config(config: HogConfig) -> None:
    """Raise HbvprError for a geometry OpenCV's HOGDescriptor would reject with an assertion."""
    for field in ("window_px", "block_px", "block_stride_px", "cell_px", "nbins"):
        if int(getattr(config, field)) <= 0:
            raise HbvprError(f"HOG option {field} must be a positive integer, got {getattr(config, field)}")
    if config.block_px > config.window_px:
        raise HbvprError(f"HOG block ({config.block_px} px) is larger than the window ({config.window_px} px)")
    if config.block_px % config.cell_px:
        raise HbvprError(f"HOG block ({config.block_px} px) must be a multiple of the cell ({config.cell_px} px)")
    if config.block_px % config.block_stride_px or (config.window_px - config.block_px) % config.block_stride_px:
        raise HbvprError(
            f"HOG block stride {config.block_stride_px} px must divide the block ({config.block_px} px) "
            f"and window - block ({config.window_px - config.block_px} px)"
        )


class HogDescriber(BaseDescriber):
    """Describer: resized image -> OpenCV HOG vector (float32 [N, D]); matched by cosine similarity."""

    kind = "trainless"

    def __init__(self, name: str, config: HogConfig):
        _check_config(config)
        self.name = name
        self.config = config
        c = config
        self._hog = cv2.HOGDescriptor(
            (c.window_px, c.window_px), (c.block_px, c.block_px), (c.block_stride_px, c.block_stride_px),
            (c.cell_px, c.cell_px), c.nbins,
        )
        self.descriptor_dim = c.descriptor_dim()

    def cache_key(self) -> dict:
        """Return every parameter that changes the descriptor (JSON-able)."""
        c = self.config
        return {
            "method": "HOG", "name": self.name, "window_px": c.window_px, "block_px": c.block_px,
            "block_stride_px": c.block_stride_px, "cell_px": c.cell_px, "nbins": c.nbins,
            "colour": "bgr" if c.colour else "gray", "resize": "cv2.INTER_LINEAR",
            "opencv": cv2.__version__,
        }

    def prepare(self, image_rgb: np.ndarray) -> np.ndarray:
        """Convert and resize an RGB image: uint8 [H, W, 3] -> uint8 [S, S] (gray) or [S, S, 3] (BGR)."""
        image = rgb_uint8(image_rgb, self.name)
        size = (self.config.window_px, self.config.window_px)
        if self.config.colour:
            return cv2.resize(cv2.cvtColor(image, cv2.COLOR_RGB2BGR), size)
        return cv2.resize(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY), size)

    def describe(self, batch: np.ndarray) -> np.ndarray:
        """Compute HOG vectors: prepared uint8 [N, S, S(, 3)] -> float32 [N, D] (D = descriptor_dim)."""
        s = self.config.window_px
        batch = prepared_batch(batch, self.name, (s, s, 3) if self.config.colour else (s, s), np.uint8)
        out = np.empty((batch.shape[0], self.descriptor_dim), dtype=np.float32)
        for i in range(batch.shape[0]):
            out[i] = self._hog.compute(np.ascontiguousarray(batch[i])).reshape(-1)
        return out


def config_for(variant: str, block_stride_px: int | None = None) -> HogConfig:
    """Return the HogConfig of a named variant ("paper" or "vprbench"), optionally with another block stride."""
    if variant == "paper":
        config = HogConfig(window_px=256, block_px=32, block_stride_px=16, cell_px=16, nbins=9, colour=False)
    elif variant == "vprbench":
        config = HogConfig(window_px=512, block_px=16, block_stride_px=8, cell_px=16, nbins=9, colour=True)
    else:
        raise HbvprError(f"unknown HOG variant {variant!r}; choose one of {', '.join(VARIANTS)}")
    if block_stride_px is not None:
        config = HogConfig(config.window_px, config.block_px, int(block_stride_px), config.cell_px,
                           config.nbins, config.colour)
    return config


def create(variant: str = "paper", block_stride_px: int | None = None) -> HogDescriber:
    """Return the HOG describer of a variant: "paper" (method HOG, 8100-D) or "vprbench" (HOG-vprbench, 35721-D)."""
    name = "HOG" if variant == "paper" else f"HOG-{variant}"
    return HogDescriber(name, config_for(variant, block_stride_px))
