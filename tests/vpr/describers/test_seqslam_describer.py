"""SeqSLAM baseline: patch normalisation, SAD similarity, its default sequence step, options and errors."""

from __future__ import annotations

import numpy as np
import pytest

from hbvpr.errors import HbvprError
from hbvpr.vpr.describers import get_describer, method_kind
from hbvpr.vpr.describers.seqslam import SeqSlamDescriber, parse_size
from hbvpr.vpr.evaluate import evaluate


def test_patch_normalisation_hand_worked():
    d = SeqSlamDescriber(size="16x8")
    img = np.zeros((8, 16), np.uint8)
    img[:, :8] = np.arange(64, dtype=np.uint8).reshape(8, 8)  # left patch 0..63, right patch constant 0
    (a,) = d.describe(img[None])
    left = a.reshape(8, 16)[:, :8]
    v = np.arange(64, dtype=np.float64).reshape(8, 8)
    want = (v - 31.5) / np.sqrt(((v - 31.5) ** 2).sum() / 63)  # sample std
    np.testing.assert_allclose(left, want, rtol=0, atol=1e-6)
    assert np.all(a.reshape(8, 16)[:, 8:] == 0)  # constant patch -> 0
    assert a.dtype == np.float32 and a.shape == (128,)


def test_prepare_gray_resize(data_dir):
    import cv2

    d = SeqSlamDescriber()
    rgb = cv2.cvtColor(cv2.imread(str(sorted((data_dir / "nordland_sample" / "summer").iterdir())[0])),
                       cv2.COLOR_BGR2RGB)
    x = d.prepare(rgb)
    assert x.shape == (16, 32) and x.dtype == np.uint8
    want = cv2.resize(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), (32, 16), interpolation=cv2.INTER_AREA)
    np.testing.assert_array_equal(x, want)
    assert d.describe(x[None]).shape == (1, 512)
    with pytest.raises(HbvprError, match="RGB uint8"):
        d.prepare(np.zeros((4, 4), np.uint8))
    with pytest.raises(HbvprError, match=r"\[N, 16, 32\]"):
        d.describe(np.zeros((1, 8, 8), np.uint8))


def test_sad_similarity_equals_numpy():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(7, 512)).astype(np.float32)
    r = rng.normal(size=(300, 512)).astype(np.float32)  # more references than one SAD tile
    got = SeqSlamDescriber().similarity(q, r)
    want = -np.abs(q[:, None, :].astype(np.float64) - r[None, :, :]).mean(axis=2)
    assert got.shape == (7, 300) and got.dtype == np.float32
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    assert np.all(np.diag(SeqSlamDescriber().similarity(q, q)) == 0)  # identical -> best possible score


def test_sizes():
    assert parse_size(None) == (32, 16) and parse_size("64x32") == (64, 32) and parse_size((24, 8)) == (24, 8)
    for bad in ("30x16", "32", "0x8", "axb", "-8x8"):
        with pytest.raises(HbvprError, match="seqslam_size"):
            parse_size(bad)
    assert get_describer("seqslam", seqslam_size="64x32").size == (64, 32)
    assert method_kind("SeqSLAM") == "trainless"


def test_default_sequence_and_override(small_folders, cache_env):
    ref, query = small_folders
    (res,) = evaluate(["SeqSLAM"], ref=ref, query=query, tolerance=1, progress=False)
    assert res["sequence"] == {"length": 10, "mode": "centred", "contrast": 10,
                               "velocities": [0.8, 0.9, 1.0, 1.1, 1.2]}
    assert res["similarity"] == "describer" and res["descriptor_dim"] == 512 and res["sequence_s"] >= 0
    (single,) = evaluate(["SeqSLAM"], ref=ref, query=query, tolerance=1, progress=False, sequence=1)
    assert single["sequence"]["length"] == 1 and single["sequence"]["contrast"] is None
    (causal,) = evaluate(["SeqSLAM"], ref=ref, query=query, tolerance=1, progress=False, sequence=3, contrast=4)
    assert causal["sequence"] == {"length": 3, "mode": "causal", "contrast": 4, "velocities": [1.0]}
    from hbvpr.cli.evaluate import format_table

    assert "SeqSLAM [seq 10 centred, R 10, v 0.8-1.2]" in format_table([res])
    with pytest.raises(HbvprError, match="seqslam_size applies to method SeqSLAM only"):
        evaluate(["HOG"], ref=ref, query=query, tolerance=1, progress=False, seqslam_size="64x32")
