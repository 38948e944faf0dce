"""HOG baseline: pinned against a slow re-implementation of OpenCV's HOG and hand-derived ramp images."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from hbvpr.errors import HbvprError
from hbvpr.vpr.describers import hog


def slow_opencv_hog(image: np.ndarray, win: int, block: int, stride: int, cell: int, nbins: int) -> np.ndarray:
    """OpenCV HOGDescriptor.compute with default options, one window, written as plain loops.

    Gradients: centred differences, BORDER_REFLECT_101, per pixel the channel of largest magnitude;
    angle from cv2.cartToPolar (OpenCV's own approximate atan), unsigned, bin centres (k + 0.5) 180/nbins;
    bilinear vote into the block's cells, Gaussian block window sigma = block / 4;
    L2-Hys: v / (|v| + 0.1 len(v)), clip 0.2, v / (|v| + 1e-3); blocks x-major, cells x-major.
    """
    img = image.astype(np.float64)
    if img.ndim == 2:
        img = img[:, :, None]
    h, w, channels = img.shape
    ys = np.array([1] + list(range(h)) + [h - 2])  # reflect-101 padding by one pixel
    xs = np.array([1] + list(range(w)) + [w - 2])
    pad = img[ys][:, xs]
    dx_all = pad[1:-1, 2:] - pad[1:-1, :-2]
    dy_all = pad[2:, 1:-1] - pad[:-2, 1:-1]
    dx = np.zeros((h, w), np.float32)
    dy = np.zeros((h, w), np.float32)
    for y in range(h):
        for x in range(w):
            best = -1.0
            for c in range(channels):
                m2 = dx_all[y, x, c] ** 2 + dy_all[y, x, c] ** 2
                if m2 > best:
                    best = m2
                    dx[y, x], dy[y, x] = dx_all[y, x, c], dy_all[y, x, c]
    mag, ang = cv2.cartToPolar(dx, dy)
    n_cells = block // cell
    sigma = block / 4.0
    n_blocks = (win - block) // stride + 1
    out = []
    for bx in range(n_blocks):
        for by in range(n_blocks):
            hist = np.zeros((n_cells, n_cells, nbins))
            for py in range(block):
                for px in range(block):
                    y, x = by * stride + py, bx * stride + px
                    gauss = math.exp(-((px - block / 2) ** 2 + (py - block / 2) ** 2) / (2 * sigma * sigma))
                    a = float(ang[y, x]) * nbins / math.pi - 0.5
                    h0 = math.floor(a)
                    f = a - h0
                    b0, b1 = h0 % nbins, (h0 + 1) % nbins
                    cx_pos, cy_pos = (px + 0.5) / cell - 0.5, (py + 0.5) / cell - 0.5
                    for cx in range(n_cells):
                        for cy in range(n_cells):
                            wgt = max(0.0, 1 - abs(cx_pos - cx)) * max(0.0, 1 - abs(cy_pos - cy))
                            vote = wgt * gauss * float(mag[y, x])
                            hist[cx, cy, b0] += vote * (1 - f)
                            hist[cx, cy, b1] += vote * f
            v = hist.ravel()
            v = v / (math.sqrt((v * v).sum()) + 0.1 * v.size)
            v = np.minimum(v, 0.2)
            v = v / (math.sqrt((v * v).sum()) + 1e-3)
            out.append(v)
    return np.concatenate(out)


@pytest.mark.parametrize("colour", [False, True])
def test_describe_matches_slow_reference_on_a_tiny_window(colour):
    rng = np.random.default_rng(3)
    shape = (32, 32, 3) if colour else (32, 32)
    image = rng.integers(0, 256, shape, dtype=np.uint8)
    describer = hog.HogDescriber("tiny", hog.HogConfig(32, 16, 8, 8, 9, colour=colour))
    got = describer.describe(image[None])
    want = slow_opencv_hog(image, 32, 16, 8, 8, 9)
    assert got.shape == (1, 3 * 3 * 4 * 9) == (1, describer.descriptor_dim)
    assert got.dtype == np.float32
    np.testing.assert_allclose(got[0], want, atol=1e-6)


def test_vertical_ramp_puts_everything_in_the_90_degree_bin():
    # I = 3 y: gradient (0, 6) inside, angle 90 deg -> 90 * 9/180 - 0.5 = 4.0: bin 4 (centre 90 deg), no split.
    # Inside blocks the four cells get equal votes; first pass v/(|v| + 3.6) > 0.2, so every value clips to
    # 0.2, and the second pass gives 0.2 / (sqrt(4 * 0.04) + 1e-3) = 0.2 / 0.401.
    image = np.repeat((3 * np.arange(64))[:, None], 64, axis=1).astype(np.uint8)
    describer = hog.HogDescriber("ramp", hog.HogConfig(64, 16, 8, 8, 9, colour=False))
    blocks = describer.describe(image[None]).reshape(7, 7, 2, 2, 9)  # [bx, by, cx, cy, bin]
    others = np.delete(blocks, 4, axis=-1)
    assert np.all(others == 0)
    interior = blocks[:, 1:-1, :, :, 4]  # blocks clear of the top/bottom rows (zero dy by reflection)
    np.testing.assert_allclose(interior, 0.2 / 0.401, rtol=1e-6)


def test_horizontal_ramp_splits_between_the_bins_next_to_zero_degrees():
    # I = 4 x: angle 0 -> 0 * 9/180 - 0.5 = -0.5: half to bin 8 (170 deg) and half to bin 0 (10 deg).
    gray = np.repeat((4 * np.arange(64))[None, :], 64, axis=0).astype(np.uint8)
    describer = hog.HogDescriber("ramp", hog.HogConfig(64, 16, 8, 8, 9, colour=False))
    blocks = describer.describe(gray[None]).reshape(7, 7, 2, 2, 9)
    assert np.all(blocks[..., 1:8] == 0)
    np.testing.assert_allclose(blocks[..., 0], blocks[..., 8], rtol=1e-6)
    assert blocks[1:-1, :, :, :, 0].min() > 0.3


def test_paper_and_vprbench_dimensions_and_preprocessing():
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (90, 160, 3), dtype=np.uint8)
    paper = hog.create("paper")
    assert paper.name == "HOG" and paper.kind == "trainless"
    prepared = paper.prepare(rgb)
    assert prepared.shape == (256, 256) and prepared.dtype == np.uint8
    assert paper.describe(prepared[None]).shape == (1, 8100)
    assert hog.create("paper", block_stride_px=32).descriptor_dim == 2304

    bench = hog.create("vprbench")
    assert bench.name == "HOG-vprbench" and bench.descriptor_dim == 35721
    prepared = bench.prepare(rgb)
    bgr = cv2.resize(rgb[:, :, ::-1].copy(), (512, 512))
    np.testing.assert_array_equal(prepared, bgr)
    want = cv2.HOGDescriptor((512, 512), (16, 16), (8, 8), (16, 16), 9).compute(bgr).ravel()
    np.testing.assert_array_equal(bench.describe(prepared[None])[0], want)
    assert paper.cache_key() != hog.create("paper", block_stride_px=32).cache_key()


def test_bad_options_and_inputs_raise_hbvpr_errors():
    with pytest.raises(HbvprError, match="unknown HOG variant 'fast'"):
        hog.create("fast")
    with pytest.raises(HbvprError, match="block stride 12"):
        hog.create("paper", block_stride_px=12)
    describer = hog.create("paper")
    with pytest.raises(HbvprError, match="uint8 \\[N, 256, 256\\]"):
        describer.describe(np.zeros((1, 128, 128), np.uint8))
    with pytest.raises(HbvprError, match="RGB uint8"):
        describer.prepare(np.zeros((10, 10), np.uint8))
