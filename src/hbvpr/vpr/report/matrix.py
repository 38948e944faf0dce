"""The similarity matrix of a report as a PNG: block maximum, ground truth outlined, best matches as dots.

:func:`matrix_preview` reduces a ``[n_query, n_ref]`` similarity (higher = more similar) to at most
``max_side`` blocks per axis by the maximum over each block (``vpr.plots._block_max``: a bright match is
never averaged away), and the ground truth to "some correct reference in the block". :func:`matrix_png`
draws it with OpenCV (viridis colours between the 1st and 99.5th percentile; white outline around the
ground truth; each query's best reference as a green (correct) or red (wrong) dot, white without ground
truth); the legend is HTML beside the image, so it never covers a match.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..plots import _block_max

MAX_BLOCKS = 400


@dataclass
class MatrixPreview:
    """A reduced similarity matrix: ``values`` float32 [h, w], ``gt`` bool [h, w] or None, block sizes
    ``fy`` x ``fx``, the full shape ``n_query`` x ``n_ref``, and per query ``best`` int64 [n_query] (its best
    reference) and ``ok`` bool [n_query] (best is correct) or None."""

    values: np.ndarray
    gt: np.ndarray | None
    fy: int
    fx: int
    n_query: int
    n_ref: int
    best: np.ndarray
    ok: np.ndarray | None


def gt_blocks(indptr, indices, n_query: int, n_ref: int, fy: int, fx: int) -> np.ndarray:
    """Return bool [ceil(n_query/fy), ceil(n_ref/fx)]: the block holds a correct (query, ref) pair (CSR input)."""
    out = np.zeros((-(-n_query // fy), -(-n_ref // fx)), bool)
    rows = np.repeat(np.arange(n_query, dtype=np.int64), np.diff(np.asarray(indptr, np.int64)))
    out[rows // fy, np.asarray(indices, np.int64) // fx] = True
    return out


def matrix_preview(similarity: np.ndarray, gt=None, correct=None, max_side: int = MAX_BLOCKS) -> MatrixPreview:
    """Return the :class:`MatrixPreview` of a similarity [n_query, n_ref] and its ``GroundTruth`` (or None).

    ``correct`` bool [n_query]: the best match of each query is correct (None: no ground truth).
    """
    s = np.asarray(similarity, np.float32)
    shown, fy, fx = _block_max(s, max_side)
    best = np.argmax(np.where(np.isnan(s), -np.inf, s), axis=1).astype(np.int64)
    g = None if gt is None else gt_blocks(gt.indptr, gt.indices, s.shape[0], s.shape[1], fy, fx)
    ok = None if correct is None else np.asarray(correct, bool)
    return MatrixPreview(np.ascontiguousarray(shown, np.float32), g, fy, fx, s.shape[0], s.shape[1], best, ok)


def _colours(values: np.ndarray) -> np.ndarray:
    """Return uint8 BGR [h, w, 3]: viridis of the values between their 1st and 99.5th percentile (NaN black)."""
    import cv2

    finite = np.isfinite(values)
    lo, hi = (float(np.percentile(values[finite], 1)), float(np.percentile(values[finite], 99.5))) \
        if finite.any() else (0.0, 1.0)
    scaled = np.clip((np.nan_to_num(values, nan=lo, neginf=lo) - lo) / max(hi - lo, 1e-9), 0, 1)
    bgr = cv2.applyColorMap((scaled * 255).astype(np.uint8), cv2.COLORMAP_VIRIDIS)
    bgr[~finite] = 0
    return bgr


def matrix_png(p: MatrixPreview, min_side_px: int = 360) -> bytes:
    """Return PNG bytes of the preview: cells scaled up by a whole factor to at least ``min_side_px``."""
    import cv2

    h, w = p.values.shape
    z = max(1, -(-min_side_px // max(h, w)))
    img = np.repeat(np.repeat(_colours(p.values), z, axis=0), z, axis=1)
    if p.gt is not None:
        mask = np.repeat(np.repeat(p.gt, z, axis=0), z, axis=1).astype(np.uint8)
        edge = mask & ~cv2.erode(mask, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=0)
        img[edge.astype(bool)] = 255
    radius = max(1, min(4, z // 2))
    for q, r in enumerate(p.best):
        colour = (255, 255, 255) if p.ok is None else ((60, 205, 50) if p.ok[q] else (40, 40, 230))
        centre = (int((r // p.fx) * z + z // 2), int((q // p.fy) * z + z // 2))
        cv2.circle(img, centre, radius, colour, thickness=-1, lineType=cv2.LINE_AA)
    ok, buf = cv2.imencode(".png", img)
    if not ok:  # pragma: no cover - OpenCV encodes any uint8 BGR image
        raise RuntimeError("cannot encode the similarity matrix as PNG")
    return buf.tobytes()
