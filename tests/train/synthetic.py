"""Generate a small Places365-style dataset with class-dependent patterns (for the training tests).

Class k of ``n_classes`` gets stripes of orientation ``k * 180 / n_classes`` degrees and a dominant colour
channel ``k % 3`` (plus noise), drawn at 64x64 and saved as JPEG (PNG for ``png=True``), so a BNN can tell
the classes apart within a few dozen steps.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np


def make_image(label: int, n_classes: int, rng: np.random.Generator, size: int = 64) -> np.ndarray:
    """Return one uint8 BGR [size, size, 3] image of class ``label``."""
    angle = np.pi * label / n_classes
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32)
    phase = rng.uniform(0, 2 * np.pi)
    freq = rng.uniform(0.25, 0.4)
    stripes = np.sin(freq * (xx * np.cos(angle) + yy * np.sin(angle)) + phase)
    img = np.empty((size, size, 3), np.float32)
    for c in range(3):
        base = 0.75 if c == label % 3 else 0.3
        img[:, :, c] = base + 0.2 * stripes
    img += rng.normal(0, 0.05, img.shape).astype(np.float32)
    return (np.clip(img, 0, 1) * 255).astype(np.uint8)


def make_dataset(root: Path, n_classes: int = 4, n_train: int = 48, n_val: int = 12, seed: int = 0) -> Path:
    """Write ``root/train/<class>/*.jpg`` and ``root/val/<class>/*.jpg``; return ``root``."""
    rng = np.random.default_rng(seed)
    for split, n in (("train", n_train), ("val", n_val)):
        for k in range(n_classes):
            folder = Path(root) / split / f"class_{k}"
            folder.mkdir(parents=True, exist_ok=True)
            for i in range(n):
                cv2.imwrite(str(folder / f"{i:05d}.jpg"), make_image(k, n_classes, rng))
    return Path(root)
