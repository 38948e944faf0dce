"""SeqSLAM (Milford & Wyeth, ICRA 2012) as a baseline: its image pipeline plus its sequence step.

Image pipeline (OpenSeqSLAM, Suenderhauf 2013, ``doPreprocessing.m``/``patchNormalize.m``), per image:

1. grayscale (``cv2.COLOR_RGB2GRAY``), resized to W x H = 32 x 16 by default (``seqslam_size="WxH"``;
   OpenSeqSLAM's default is 64 x 32) with ``cv2.INTER_AREA`` (OpenSeqSLAM: MATLAB ``imresize`` lanczos3,
   which also low-passes when shrinking);
2. patch normalisation in 8 x 8 patches (W and H must be multiples of 8): each patch becomes
   ``(p - mean(p)) / std(p)`` with the sample std (N - 1); a constant patch becomes 0. OpenSeqSLAM adds 127
   and rounds to integers (uint8 images); hbvpr keeps the float32 z-scores (the offset cancels in the SAD).

Descriptor: the normalised image flattened row-major, float32 [W * H]. Matching (the ``similarity``
hook): the sum of absolute differences turned into a similarity (higher = more similar)::

    S[q, r] = -(1 / D) * sum_k |a_q[k] - a_r[k]|        (D = W * H; float32 sums in order k = 0 .. D-1)

i.e. minus OpenSeqSLAM's difference matrix (which divides by the number of images instead of D: a
constant factor). The sequence step (``default_sequence`` hook) is the original's: centred window of
10 frames (OpenSeqSLAM's ds = 10 spans 11), local contrast normalisation over R = 10 references,
velocities 0.8, 0.9, 1.0, 1.1, 1.2 (vmin, vskip, vmax); see :mod:`hbvpr.vpr.sequence` for the formula.
``hbvpr evaluate --sequence ...`` replaces it, so SeqSLAM and every other method share one sequence step.
"""

from __future__ import annotations

import re

import cv2
import numpy as np
from numba import njit, prange

from ...contracts import prepared_batch, rgb_uint8
from ...errors import HbvprError
from ..sequence import SequenceConfig, sequence_config
from .base import BaseDescriber

PATCH_PX = 8
DEFAULT_SIZE = (32, 16)  # (width, height) pixels
SEQUENCE_LENGTH = 10
CONTRAST_WINDOW = 10
VELOCITIES = (0.8, 0.9, 1.0, 1.1, 1.2)
_REF_BLOCK = 256  # references per SAD tile (D x 256 float32 stays in L2)


def parse_size(text) -> tuple[int, int]:
    """Return (width, height) from "WxH" (or a pair); both positive multiples of the 8-pixel patch."""
    if text is None:
        return DEFAULT_SIZE
    if isinstance(text, str):
        m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
        if m is None:
            raise HbvprError(f"seqslam_size must be WxH in pixels (e.g. 32x16), got {text!r}")
        w, h = int(m.group(1)), int(m.group(2))
    else:
        try:
            w, h = (int(v) for v in text)
        except (TypeError, ValueError):
            raise HbvprError(f"seqslam_size must be WxH in pixels (e.g. 32x16), got {text!r}") from None
    if w <= 0 or h <= 0 or w % PATCH_PX or h % PATCH_PX:
        raise HbvprError(f"seqslam_size {w}x{h}: width and height must be positive multiples of the "
                         f"{PATCH_PX}-pixel patch")
    return w, h


@njit(cache=True)
def _patch_normalise(img, patch, out):  # pragma: no cover - numba
    """Write the 8x8 patch z-scores of float64 img [H, W] into float32 out [H, W] (sample std; constant -> 0)."""
    h, w = img.shape
    n = patch * patch
    for y0 in range(0, h, patch):
        for x0 in range(0, w, patch):
            s = 0.0
            for y in range(y0, y0 + patch):
                for x in range(x0, x0 + patch):
                    s += img[y, x]
            mu = s / n
            ss = 0.0
            for y in range(y0, y0 + patch):
                for x in range(x0, x0 + patch):
                    d = img[y, x] - mu
                    ss += d * d
            sd = np.sqrt(ss / (n - 1))
            for y in range(y0, y0 + patch):
                for x in range(x0, x0 + patch):
                    out[y, x] = (img[y, x] - mu) / sd if sd > 0 else 0.0


@njit(parallel=True, cache=True)
def _sad_similarity(q, ref_t, block, out):  # pragma: no cover - numba
    """Write out[i, j] = -sum_k |q[i, k] - ref_t[k, j]| / D (float32, k ascending) for q [n_q, D], ref_t [D, n_r]."""
    n_q, d = q.shape
    n_r = ref_t.shape[1]
    inv = np.float32(1.0) / np.float32(d)
    n_chunks = min(n_q, 64)
    for ch in prange(n_chunks):
        acc = np.empty(block, np.float32)
        for j0 in range(0, n_r, block):
            w = min(block, n_r - j0)
            for i in range(n_q * ch // n_chunks, n_q * (ch + 1) // n_chunks):
                acc[:w] = 0.0
                for k in range(d):
                    qk = q[i, k]
                    row = ref_t[k, j0:j0 + w]
                    for j in range(w):
                        acc[j] += abs(qk - row[j])
                dst = out[i, j0:j0 + w]
                for j in range(w):
                    dst[j] = -(acc[j] * inv)


class SeqSlamDescriber(BaseDescriber):
    """SeqSLAM: patch-normalised thumbnails (float32 [N, W*H]), SAD similarity, its own sequence step."""

    kind = "trainless"
    hooks = frozenset({"similarity", "default_sequence"})

    def __init__(self, name: str = "SeqSLAM", size=None):
        self.name = name
        self.size = parse_size(size)
        self.descriptor_dim = self.size[0] * self.size[1]
        self._sequence = sequence_config(SEQUENCE_LENGTH, mode="centred", contrast=CONTRAST_WINDOW,
                                         velocities=VELOCITIES)

    def cache_key(self) -> dict:
        """Return every parameter that changes the descriptor (JSON-able)."""
        return {"method": "SeqSLAM", "size_wh": list(self.size), "patch_px": PATCH_PX,
                "gray": "cv2.COLOR_RGB2GRAY", "resize": "cv2.INTER_AREA", "normalise": "patch z-score, sample std",
                "opencv": cv2.__version__}

    def prepare(self, image_rgb: np.ndarray) -> np.ndarray:
        """Return the grayscale thumbnail uint8 [H, W] of an RGB image uint8 [h, w, 3]."""
        image = rgb_uint8(image_rgb, self.name)
        return cv2.resize(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY), self.size, interpolation=cv2.INTER_AREA)

    def describe(self, batch: np.ndarray) -> np.ndarray:
        """Return float32 [N, W*H]: patch-normalised thumbnails (module docstring), row-major."""
        w, h = self.size
        batch = prepared_batch(batch, self.name, (h, w))
        out = np.empty((len(batch), h, w), np.float32)
        for i in range(len(batch)):
            _patch_normalise(np.ascontiguousarray(batch[i], dtype=np.float64), PATCH_PX, out[i])
        return out.reshape(len(batch), -1)

    def similarity(self, query: np.ndarray, ref: np.ndarray) -> np.ndarray:
        """Return float32 [n_q, n_r] = -mean_k |query[i, k] - ref[j, k]| (descriptors [n, D])."""
        q = np.ascontiguousarray(query, dtype=np.float32)
        r = np.ascontiguousarray(np.asarray(ref, dtype=np.float32).T)
        if q.ndim != 2 or r.ndim != 2 or q.shape[1] != r.shape[0]:
            raise HbvprError(f"{self.name}: similarity needs [n_q, D] and [n_r, D] descriptors, got "
                             f"{np.shape(query)} and {np.shape(ref)}")
        out = np.empty((q.shape[0], r.shape[1]), np.float32)
        if q.shape[0] and r.shape[1]:
            _sad_similarity(q, r, _REF_BLOCK, out)
        return out

    def default_sequence(self) -> SequenceConfig:
        """Return the original's sequence step: centred, 10 frames, R = 10, velocities 0.8 .. 1.2."""
        return self._sequence


def create(variant: str = "original", seqslam_size=None) -> SeqSlamDescriber:
    """Return the SeqSLAM describer ("original" pipeline; ``seqslam_size`` "WxH", default 32x16)."""
    if variant != "original":
        raise HbvprError(f"unknown SeqSLAM variant {variant!r} (only 'original')")
    return SeqSlamDescriber("SeqSLAM", seqslam_size)
