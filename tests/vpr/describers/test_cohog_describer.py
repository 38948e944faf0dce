"""CoHOG baseline: fast descriptor vs a loop re-implementation of the authors' code, mask, matcher, edge cases."""

from __future__ import annotations

import math
import warnings

import cv2
import numpy as np
import pytest

from hbvpr.errors import HbvprError
from hbvpr.vpr.describers import cohog

pytest.importorskip("skimage")
from skimage.filters.rank import entropy  # noqa: E402
from skimage.morphology import disk  # noqa: E402


def slow_cohog(gray: np.ndarray, size: int, threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """The authors' hog.pyx + CoHOG.py steps as plain loops (float32 where their Cython declares float)."""
    f32 = np.float32
    image = np.sqrt(gray / float(np.max(gray))) * 255
    gx = cv2.Sobel(image, cv2.CV_64F, 1, 0, ksize=5)
    gy = cv2.Sobel(image, cv2.CV_64F, 0, 1, ksize=5)
    magnitude = abs(cv2.addWeighted(gx, 0.5, gy, 0.5, 0))
    angle = cv2.phase(gx, gy, angleInDegrees=True)
    n = size // 16
    cells = np.zeros((n, n, 8))
    for i in range(n):
        for j in range(n):
            for y in range(16 * i, 16 * i + 16):
                for x in range(16 * j, 16 * j + 16):
                    strength, theta = f32(magnitude[y, x]), f32(angle[y, x])
                    idx = int(theta / f32(45))
                    mod = f32(math.fmod(theta, 45.0))
                    low, high = (idx - 1, idx % 8) if idx == 8 else (idx, (idx + 1) % 8)
                    cells[i, j, low] += f32(strength * f32(f32(1) - f32(mod / f32(45))))
                    cells[i, j, high] += f32(strength * f32(mod / f32(45)))
    regions = []
    for i in range(n - 1):
        for j in range(n - 1):
            vector = list(cells[i, j]) + list(cells[i, j + 1]) + list(cells[i + 1, j]) + list(cells[i + 1, j + 1])
            norm = float(f32(math.sqrt(sum(v ** 2 for v in vector))))
            if norm != 0:
                vector = [v / norm for v in vector]
            regions.append(vector)
    ent = cv2.resize(entropy(cv2.resize(gray, (100, 100)), disk(5)), (size, size))
    mask = np.zeros((n - 1, n - 1), np.float32)
    local = np.zeros((n - 1, n - 1))
    for a in range(n - 1):
        for b in range(n - 1):
            local[a, b] = np.sum(ent[a * 16:a * 16 + 32, b * 16:b * 16 + 32]) / (8 * (16 * 4 * 16))
            mask[a, b] = 1 if local[a, b] >= threshold else 0
    return np.asarray(regions, np.float32), mask.reshape(-1), local.reshape(-1)


def slow_similarity(query_regions, query_mask, ref_regions) -> np.ndarray:
    """Per pair, float64: best ref region per query region, mean over kept regions (all if none kept)."""
    out = np.zeros((len(query_regions), len(ref_regions)))
    for qi, (q, g) in enumerate(zip(query_regions, query_mask)):
        weights = g if g.sum() > 0 else np.ones_like(g)
        for ri, r in enumerate(ref_regions):
            best = (q.astype(np.float64) @ r.astype(np.float64).T).max(axis=1)
            out[qi, ri] = (best * weights).sum() / weights.sum()
    return out


def textured(seed: int, size: int) -> np.ndarray:
    """Return a smooth random gray texture: uint8 [size, size]."""
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, (size // 8, size // 8), dtype=np.uint8)
    return cv2.resize(small, (size, size), interpolation=cv2.INTER_CUBIC)


def test_fast_descriptor_matches_the_loop_reference():
    gray = textured(1, 128)
    gray[:40, :50] = 90  # a flat patch: some regions fail the entropy threshold
    config = cohog.CohogConfig(size_px=128, entropy_threshold=0.5)
    regions, mask = cohog.describe_image(gray, config)
    want_regions, want_mask, local = slow_cohog(gray, 128, 0.5)
    assert regions.shape == (49, 32) and regions.dtype == np.float32
    np.testing.assert_allclose(regions, want_regions, rtol=0, atol=1e-7)
    np.testing.assert_array_equal(mask, want_mask)
    assert 0 < mask.sum() < 49
    fast_local = cohog.region_entropy(gray, config)
    np.testing.assert_allclose(fast_local, local, rtol=1e-12)
    # a threshold equal to one region's entropy keeps that region (>=) and drops the ones below it
    threshold = float(np.sort(fast_local)[20])
    _, mask_at = cohog.describe_image(gray, cohog.CohogConfig(size_px=128, entropy_threshold=threshold))
    np.testing.assert_array_equal(mask_at, (fast_local >= threshold).astype(np.float32))
    assert mask_at.sum() == 49 - np.sum(fast_local < threshold) and mask_at.sum() < 49


def test_histogram_binning_by_hand():
    # One 16x16 cell; only four pixels carry gradient (magnitude 2): 0, 22.5, 350 and exactly 360 degrees.
    magnitude = np.zeros((16, 16))
    angle = np.zeros((16, 16))
    for (y, x), theta in zip([(0, 0), (3, 4), (7, 1), (15, 15)], [0.0, 22.5, 350.0, 360.0]):
        magnitude[y, x], angle[y, x] = 2.0, theta
    hist = cohog.cell_histograms(magnitude, angle, cohog.CohogConfig(size_px=16))
    want = np.zeros(8)
    want[0] += 2.0                      # 0 deg: all to bin 0
    want[0] += 1.0; want[1] += 1.0      # 22.5 deg: half and half
    f = 35.0 / 45.0                     # 350 deg: k = 7, f = 35/45 -> bins 7 and 0
    want[7] += 2 * (1 - f); want[0] += 2 * f
    want[7] += 2.0                      # 360 deg: k = 8 -> bins 7 and 0 with f = 0 (the reference's quirk)
    np.testing.assert_allclose(hist[0, 0], want, rtol=1e-6)


def test_region_shapes_at_512_and_256():
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (120, 200, 3), dtype=np.uint8)
    for size, regions in [(512, 961), (256, 225)]:
        describer = cohog.create("authors", size_px=size)
        prepared = describer.prepare(rgb)
        assert prepared.shape == (size, size) and prepared.dtype == np.uint8
        desc = describer.describe(prepared[None])
        assert desc.shape == (1, regions * 33) and desc.dtype == np.float32
        region_part, mask = describer.split(desc, "query")
        assert region_part.shape == (1, regions, 32) and mask.shape == (1, regions)
    assert cohog.create("authors").config.entropy_threshold == 0.5
    assert cohog.create("vprbench").config.entropy_threshold == 0.4
    assert cohog.create("vprbench").name == "CoHOG-vprbench"
    assert cohog.create("authors-256").name == "CoHOG-256" and cohog.create("authors-256").config.n_regions == 225
    assert cohog.create("vprbench-256").config == cohog.CohogConfig(size_px=256, entropy_threshold=0.4)


def test_entropy_mask_flat_half_and_noisy_half():
    rng = np.random.default_rng(5)
    gray = np.full((512, 512), 128, np.uint8)
    gray[:, 256:] = rng.integers(0, 256, (512, 256), dtype=np.uint8)
    config = cohog.CohogConfig(size_px=512, entropy_threshold=0.5)
    e = cohog.region_entropy(gray, config).reshape(31, 31)
    # disk(5) at 100 px reaches ~26 px at 512: windows ending left of 256-32 see only the flat half.
    assert np.all(e[:, :13] == 0.0)
    assert np.all(e[:, 18:] >= 0.5) and np.all(e <= 1.0)
    _, mask = cohog.describe_image(gray, config)
    mask = mask.reshape(31, 31)
    assert np.all(mask[:, :13] == 0) and np.all(mask[:, 18:] == 1)


def test_self_similarity_is_one_and_matcher_matches_slow_reference(monkeypatch):
    describer = cohog.create("authors", size_px=128)
    images = np.stack([textured(s, 128) for s in range(4)])
    images[3] = 100 + (np.arange(128)[None, :] // 43).astype(np.uint8)  # three flat bands: no region kept
    desc = describer.describe(images)
    regions, mask = describer.split(desc, "query")
    assert mask[3].sum() == 0 and mask[:3].sum(axis=1).min() > 0
    want = slow_similarity(regions, mask, regions)
    got = describer.similarity(desc, desc)
    assert got.shape == (4, 4) and got.dtype == np.float32
    np.testing.assert_allclose(got, want, atol=2e-6)
    np.testing.assert_allclose(np.diag(got)[:3], 1.0, atol=1e-6)
    monkeypatch.setattr(cohog, "_MATCH_BLOCK_FLOATS", 1)  # one reference per block
    monkeypatch.setattr(cohog, "_MATCH_ROWS", 5)  # several row blocks per query
    monkeypatch.setattr(cohog, "_MATCH_GROUP_FLOATS", 1)  # one reference per transposed group
    np.testing.assert_allclose(describer.similarity(desc[:2], desc), got[:2], atol=1e-7)
    monkeypatch.setattr(cohog, "match_threads", lambda: 1)
    serial = describer.similarity(desc, desc)
    monkeypatch.setattr(cohog, "match_threads", lambda: 3)  # one group per thread, disjoint columns
    np.testing.assert_array_equal(describer.similarity(desc, desc), serial)


def test_no_region_and_black_queries_give_finite_scores():
    describer = cohog.create("vprbench", size_px=256)
    constant = np.full((256, 256), 77, np.uint8)
    black = np.zeros((256, 256), np.uint8)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        desc = describer.describe(np.stack([constant, black, textured(2, 256)]))
        scores = describer.similarity(desc, desc)
    assert np.all(np.isfinite(scores))
    assert desc[0].max() == 0 and desc[1].max() == 0  # no gradient, no region kept
    np.testing.assert_array_equal(scores[:2], 0.0)
    assert scores[2, 2] == pytest.approx(1.0, abs=1e-6)


def test_bad_options_and_descriptors_raise_hbvpr_errors():
    with pytest.raises(HbvprError, match="unknown CoHOG variant 'py2'"):
        cohog.create("py2")
    with pytest.raises(HbvprError, match="size_px=200"):
        cohog.create("authors", size_px=200)
    with pytest.raises(HbvprError, match="unknown CoHOG variant 'authors-big'"):
        cohog.create("authors-big")
    describer = cohog.create("authors", size_px=256)
    with pytest.raises(HbvprError, match="reference descriptors must be \\[N, 7425\\]"):
        describer.similarity(np.zeros((1, 7425), np.float32), np.zeros((1, 31713), np.float32))
    with pytest.raises(HbvprError, match="uint8 \\[N, 256, 256\\]"):
        describer.describe(np.zeros((1, 512, 512), np.uint8))
