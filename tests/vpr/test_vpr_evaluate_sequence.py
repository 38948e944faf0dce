"""`hbvpr evaluate --sequence ...`: sequence step for every method, saved similarity, errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from hbvpr.cli import main
from hbvpr.vpr import groundtruth as gtmod
from hbvpr.vpr.evaluate import evaluate
from hbvpr.vpr.matching import matches_from_similarity
from hbvpr.vpr.metrics import compute_metrics
from hbvpr.vpr.sequence import sequence_similarity

METRIC_KEYS = ("tp_pct", "ep", "p_r0", "r_p100", "auc", "recall_at", "pr_curve")


def _err(capsys, argv) -> str:
    assert main(argv) == 2
    return capsys.readouterr().err


def _route(tmp_path, n_q=40, n_r=50, seed=0):
    """A synthetic route: query q sees reference q + 3, noisy scores; returns (S path, GT path, S, GT)."""
    rng = np.random.default_rng(seed)
    S = rng.normal(0, 1, (n_q, n_r)).astype(np.float32)
    S[np.arange(n_q), np.arange(n_q) + 3] += 1.5
    gt = np.zeros((n_q, n_r), bool)
    for q in range(n_q):
        gt[q, max(0, q + 2):q + 5] = True
    s_path, gt_path = tmp_path / "S.npy", tmp_path / "gt.npy"
    np.save(s_path, S)
    np.save(gt_path, gt)
    return s_path, gt_path, S, gt


@pytest.mark.parametrize("matcher", ["dense", "blocked"])
def test_sequence_one_equals_single_image(tiny, pairwise, small_folders, cache_env, matcher):
    ref, query = small_folders
    single = evaluate([tiny, pairwise], ref=ref, query=query, tolerance=1, progress=False, matcher=matcher)
    seq1 = evaluate([tiny, pairwise], ref=ref, query=query, tolerance=1, progress=False, matcher=matcher,
                    sequence=1)
    for a, b in zip(single, seq1):
        assert a["sequence"] is None and a["sequence_s"] is None
        assert b["sequence"] == {"length": 1, "mode": "causal", "contrast": None, "velocities": [1.0]}
        for k in METRIC_KEYS:
            assert a[k] == b[k], k


@pytest.mark.parametrize("matcher", ["dense", "blocked"])
def test_saved_similarity_gives_the_reported_metrics(tiny, small_folders, cache_env, tmp_path, matcher):
    ref, query = small_folders
    out = tmp_path / "final.npy"
    kw = dict(ref=ref, query=query, tolerance=1, progress=False, sequence=3, contrast=4, velocities=(0.8, 1.0, 1.2))
    if matcher == "blocked":  # no dense matrix to save; the scores still equal the dense path's
        (res_b,) = evaluate([tiny], matcher="blocked", **kw)
        (res_d,) = evaluate([tiny], matcher="dense", **kw)
        for k in METRIC_KEYS:
            assert res_b[k] == res_d[k], k
        return
    (res,) = evaluate([tiny], save_similarity=out, **kw)
    assert res["similarity_file"] == str(out) and res["sequence"]["contrast"] == 4 and res["sequence_s"] >= 0
    S = np.load(out)
    assert S.shape == (6, 12) and S.dtype == np.float32
    gt = gtmod.from_tolerance(np.arange(6), np.arange(12), 1)
    m = matches_from_similarity(S)
    met = compute_metrics(m.best_index, m.best_score, gt, similarity=S)
    assert met.tp_pct == res["tp_pct"] and met.ep == res["ep"] and met.auc == res["auc"]
    assert met.recall_at == res["recall_at"]
    # and the saved matrix is the sequence step of the single-image one
    single = tmp_path / "single.npy"
    evaluate([tiny], ref=ref, query=query, tolerance=1, progress=False, save_similarity=single)
    np.testing.assert_array_equal(S, sequence_similarity(np.load(single), 3, contrast=4,
                                                         velocities=(0.8, 1.0, 1.2)))


def test_cli_similarity_input_with_sequence(tmp_path, capsys):
    s_path, gt_path, S, gt = _route(tmp_path)
    out, saved = tmp_path / "out.json", tmp_path / "final.npy"
    argv = ["evaluate", "--similarity", str(s_path), "--gt", str(gt_path), "--json", str(out)]
    assert main(argv) == 0
    single = json.loads(out.read_text())["results"][0]
    assert main(argv + ["--sequence", "8", "--contrast", "6", "--sequence-mode", "centred", "--velocities",
                        "0.9,1.0,1.1", "--save-similarity", str(saved)]) == 0
    seq = json.loads(out.read_text())["results"][0]
    assert seq["sequence"] == {"length": 8, "mode": "centred", "contrast": 6, "velocities": [0.9, 1.0, 1.1]}
    assert seq["tp_pct"] > single["tp_pct"]  # the sequence evidence lifts the noisy single-image scores
    assert "[seq 8 centred, R 6, v 0.9-1.1]" in capsys.readouterr().out
    final = np.load(saved)
    np.testing.assert_array_equal(final, sequence_similarity(S, 8, mode="centred", contrast=6,
                                                             velocities=(0.9, 1.0, 1.1)))
    m = matches_from_similarity(final)
    met = compute_metrics(m.best_index, m.best_score, gtmod.GroundTruth.from_dense(gt), similarity=final)
    assert (met.tp_pct, met.ep, met.auc) == (seq["tp_pct"], seq["ep"], seq["auc"])
    assert main(argv[:-2] + ["--sequence", "1"]) == 0  # no --json: exit 0; numbers checked above via API


def test_cli_sequence_errors(tmp_path, capsys):
    s_path, gt_path, S, gt = _route(tmp_path, n_q=30, n_r=40)
    base = ["evaluate", "--similarity", str(s_path), "--gt", str(gt_path)]
    assert "integer >= 1" in _err(capsys, base + ["--sequence", "0"])
    assert "integer >= 1" in _err(capsys, base + ["--sequence", "-3"])
    assert "integer >= 1 (frames per sequence), got '2.5'" in _err(capsys, base + ["--sequence", "2.5"])
    assert "contrast window must be an integer" in _err(capsys, base + ["--sequence", "3", "--contrast", "x"])
    assert "larger than the map (40 references)" in _err(capsys, base + ["--sequence", "5", "--contrast", "41"])
    assert "contrast window must be" in _err(capsys, base + ["--sequence", "5", "--contrast", "1"])
    assert "> 0" in _err(capsys, base + ["--sequence", "5", "--velocities", "0,1"])
    assert "> 0" in _err(capsys, base + ["--sequence", "5", "--velocities", "-1"])
    assert "comma-separated" in _err(capsys, base + ["--sequence", "5", "--velocities", "fast"])
    assert "unknown sequence mode" in _err(capsys, base + ["--sequence", "5", "--sequence-mode", "future"])
    assert "--contrast without --sequence: give --sequence L too" in _err(capsys, base + ["--contrast", "10"])
    assert ".npy" in _err(capsys, base + ["--save-similarity", str(tmp_path / "x.csv")])
    # a ground truth that is not ordered along a route: shuffle the queries
    perm = np.random.default_rng(1).permutation(30)
    np.save(gt_path, gt[perm])
    err = _err(capsys, base + ["--sequence", "5"])
    assert "traversal order" in err and "hbvpr: error:" in err
    assert main(base) == 0  # single-image scores need no order


def test_save_similarity_names_and_blocked_error(tiny, pairwise, small_folders, cache_env, tmp_path):
    from hbvpr.errors import HbvprError

    ref, query = small_folders
    out = tmp_path / "S.npy"
    results = evaluate([tiny, pairwise], ref=ref, query=query, tolerance=1, progress=False, sequence=2,
                       save_similarity=out)
    names = sorted(p.name for p in tmp_path.glob("S.*.npy"))
    assert len(names) == 2 and all(n.endswith((".tiny.npy", ".pairwise.npy")) for n in names)
    for r in results:
        S = np.load(r["similarity_file"])
        m = matches_from_similarity(S)
        met = compute_metrics(m.best_index, m.best_score, gtmod.from_tolerance(np.arange(6), np.arange(12), 1),
                              similarity=S)
        assert (met.tp_pct, met.auc) == (r["tp_pct"], r["auc"])
    with pytest.raises(HbvprError, match="needs the dense matrix"):
        evaluate([tiny], ref=ref, query=query, tolerance=1, progress=False, matcher="blocked", sequence=2,
                 save_similarity=out)
