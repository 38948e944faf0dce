"""Metrics: the spec's worked examples, VPR-Bench Corridor regression values, a slow reference, speed."""

from __future__ import annotations

import time

import numpy as np
import pytest

from hbvpr.errors import HbvprError
from hbvpr.vpr.groundtruth import GroundTruth, from_tolerance
from hbvpr.vpr.matching import matches_from_similarity
from hbvpr.vpr.metrics import compute_metrics, pr_curve, pr_summary


def _summary(scores, correct, **kw):
    return pr_summary(pr_curve(np.array(scores, float), np.array(correct, bool), **kw))


def test_example_a_ties_enter_together():
    curve = pr_curve(np.array([0.9, 0.8, 0.8, 0.7, 0.6, 0.5]), np.array([1, 1, 0, 1, 0, 1], bool))
    np.testing.assert_allclose(curve.precision, [1, 2 / 3, 3 / 4, 3 / 5, 4 / 6])
    np.testing.assert_allclose(curve.recall, [0.25, 0.5, 0.75, 0.75, 1.0])
    p_r0, r_p100, ep, auc = pr_summary(curve)
    assert (p_r0, r_p100, ep) == (1.0, 0.25, 0.625)
    assert auc == pytest.approx(0.79375, abs=1e-12)


def test_example_a_tutorial_denominator():
    curve = pr_curve(np.array([0.9, 0.8, 0.8, 0.7, 0.6, 0.5]), np.array([1, 1, 0, 1, 0, 1], bool),
                     recall_denominator="queries")
    np.testing.assert_allclose(curve.recall, np.array([1, 2, 3, 3, 4]) / 6)


def test_example_b_tie_at_top():
    p_r0, r_p100, ep, auc = _summary([0.9, 0.9, 0.8, 0.7], [1, 0, 1, 1])
    assert (p_r0, r_p100, ep) == (0.5, 0.0, 0.25)
    assert auc == pytest.approx(0.6806, abs=1e-4)


def test_example_c_top_query_wrong():
    p_r0, r_p100, ep, auc = _summary([0.9, 0.8, 0.7], [0, 1, 1])
    assert (p_r0, ep) == (0.0, 0.0)
    assert auc == pytest.approx(0.4167, abs=1e-4)


def test_all_wrong_and_all_correct_edge_cases():
    assert _summary([0.3, 0.2], [0, 0]) == (0.0, 0.0, 0.0, 0.5)  # sklearn's artefact, as VPR-Bench reports
    assert _summary([0.3, 0.2], [1, 1]) == (1.0, 1.0, 1.0, 1.0)


def test_nan_scores_are_refused():
    with pytest.raises(HbvprError, match="NaN"):
        pr_curve(np.array([0.5, np.nan]), np.array([True, False]))


# spec section 1.5, regression values from VPR-Bench's own precomputed corridor scores
CORRIDOR = {
    "HOG": (47.7, 0.697, 0.519, 1.0, 0.038, 0.477, 0.721),
    "CoHOG": (62.2, 0.687, 0.522, 1.0, 0.043, 0.622, 0.892),
    "CALC": (32.4, 0.788, 0.611, 1.0, 0.222, 0.324, 0.486),
    "NetVLAD": (67.6, 0.822, 0.553, 1.0, 0.107, 0.676, 0.937),
}


@pytest.mark.parametrize("technique", sorted(CORRIDOR))
def test_corridor_regression(data_dir, technique):
    z = np.load(data_dir / "vprbench_corridor_scores" / f"{technique}.npz")
    s, gt = z["similarity"], GroundTruth.from_dense(z["gt"])
    m = matches_from_similarity(s)
    r = compute_metrics(m.best_index, m.best_score, gt, similarity=s)
    tp, auc, ep, p_r0, r_p100, r1, r5 = CORRIDOR[technique]
    assert round(r.tp_pct, 1) == tp
    assert round(r.auc, 3) == auc
    assert round(r.ep, 3) == ep
    assert (round(r.p_r0, 3), round(r.r_p100, 3)) == (p_r0, r_p100)
    assert (round(r.recall_at["1"], 3), round(r.recall_at["5"], 3)) == (r1, r5)


def _slow_metrics(s, gt_dense):
    """Obviously-correct reference: loops over thresholds and queries."""
    n_q, n_r = s.shape
    best = [int(np.flatnonzero(row == row.max())[0]) for row in s]
    score = np.array([s[q, best[q]] for q in range(n_q)])
    y = np.array([gt_dense[q, best[q]] for q in range(n_q)])
    pts = []
    for t in sorted(set(score.tolist()), reverse=True):
        acc = score >= t
        tp = int((acc & y).sum())
        pts.append((tp / max(y.sum(), 1), tp / acc.sum()))
    r = np.array([0.0] + [p[0] for p in pts])
    p = np.array([1.0] + [p[1] for p in pts])
    auc = sum((r[i + 1] - r[i]) * (p[i + 1] + p[i]) / 2 for i in range(len(r) - 1))
    p_r0 = p[1]
    r_p100 = max(r[i] for i in range(1, len(r)) if p[i] == 1) if p_r0 == 1 else 0.0
    recall_at = {}
    for n in (1, 5, 10):
        hits = 0
        for q in range(n_q):
            order = sorted(range(n_r), key=lambda j: (-s[q, j], j))[:n]
            hits += any(gt_dense[q, j] for j in order)
        recall_at[str(n)] = hits / n_q
    return 100 * y.mean(), (p_r0 + r_p100) / 2, auc, recall_at


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_slow_reference_with_ties(seed):
    rng = np.random.default_rng(seed)
    s = rng.integers(0, 6, size=(40, 30)).astype(float)  # many ties in scores and in best matches
    gt_dense = rng.random((40, 30)) < 0.15
    gt_dense[:3] = False  # queries without any correct reference
    m = matches_from_similarity(s)
    r = compute_metrics(m.best_index, m.best_score, GroundTruth.from_dense(gt_dense), similarity=s)
    tp, ep, auc, rec = _slow_metrics(s, gt_dense)
    assert r.tp_pct == pytest.approx(tp)
    assert r.ep == pytest.approx(ep)
    assert r.auc == pytest.approx(auc)
    for n in ("1", "5", "10"):
        assert r.recall_at[n] == pytest.approx(rec[n])
    assert r.recall_at["20"] >= r.recall_at["10"]


def test_topk_recall_equals_dense_recall():
    rng = np.random.default_rng(5)
    s = rng.random((200, 500))
    gt = GroundTruth.from_dense(rng.random((200, 500)) < 0.02)
    m = matches_from_similarity(s)
    dense = compute_metrics(m.best_index, m.best_score, gt, similarity=s)
    topk = np.argsort(-s, axis=1, kind="stable")[:, :20]
    sparse = compute_metrics(m.best_index, m.best_score, gt, topk_index=topk)
    assert dense.recall_at == sparse.recall_at
    assert dense.as_dict() == sparse.as_dict()


def test_metrics_10k_by_10k_under_2s():
    rng = np.random.default_rng(0)
    s = rng.random((10_000, 10_000), dtype=np.float32)
    s[np.arange(0, 10_000, 2), np.arange(0, 10_000, 2)] += 1.0  # even queries find their place
    gt = from_tolerance(np.arange(10_000), np.arange(10_000), 1)
    times = []
    for _ in range(2):
        t = time.perf_counter()
        m = matches_from_similarity(s)
        r = compute_metrics(m.best_index, m.best_score, gt, similarity=s)
        times.append(time.perf_counter() - t)
    assert 50.0 <= r.tp_pct < 50.2  # even queries + ~3 lucky odd ones per 10,000 refs
    assert r.recall_at["1"] == pytest.approx(r.tp_pct / 100)
    assert r.recall_at["20"] > r.recall_at["1"]
    assert min(times) <= 2.0, times


def test_precision_at_n_hand_worked_example():
    # q0 ranks refs 0 (0.9), 1 (0.8), 3 (0.5), 2 (0.1); correct {0, 3}
    # q1 ranks refs 2 (0.4), 1 (0.3), 0 (0.2), 3 (0.1); correct {1, 2}
    # P@1 = (1/1 + 1/1) / 2 = 1; P@2 = (1/2 + 2/2) / 2 = 0.75; P@3 = (2/3 + 2/3) / 2 = 0.667
    s = np.array([[0.9, 0.8, 0.1, 0.5], [0.2, 0.3, 0.4, 0.1]])
    gt = GroundTruth.from_lists([[0, 3], [1, 2]], 4)
    m = matches_from_similarity(s)
    r = compute_metrics(m.best_index, m.best_score, gt, similarity=s, recall_ns=(1, 2, 3, 5))
    assert r.precision_at == pytest.approx({"1": 1.0, "2": 0.75, "3": 2 / 3})  # N=5 > n_ref: not reported
    assert r.as_dict()["precision_at"] == r.precision_at
    topk = np.array([[0, 1, 3], [2, 1, 0]])
    sparse = compute_metrics(m.best_index, m.best_score, gt, topk_index=topk, recall_ns=(1, 2, 3, 5))
    assert sparse.precision_at == r.precision_at
    assert r.correct.tolist() == [True, True] and r.first_correct_rank.tolist() == [0, 0]


def test_precision_at_n_ties_go_to_the_lowest_index_and_first_correct_rank():
    # q0: all tied -> order 0, 1, 2; correct {2}: P@1 = 0, P@2 = 0, rank 2. q1: no correct reference.
    s = np.array([[0.5, 0.5, 0.5], [0.1, 0.3, 0.2]])
    gt = GroundTruth.from_lists([[2], []], 3)
    m = matches_from_similarity(s)
    r = compute_metrics(m.best_index, m.best_score, gt, similarity=s, recall_ns=(1, 2, 3))
    assert r.precision_at == pytest.approx({"1": 0.0, "2": 0.0, "3": (1 / 3 + 0) / 2})
    assert r.first_correct_rank.tolist() == [2, -1]
    assert r.precision_at["1"] == pytest.approx(r.tp_pct / 100)


@pytest.mark.parametrize("seed", [3, 4])
def test_precision_at_n_matches_slow_reference(seed):
    rng = np.random.default_rng(seed)
    s = rng.integers(0, 6, size=(40, 30)).astype(float)
    gt_dense = rng.random((40, 30)) < 0.3
    m = matches_from_similarity(s)
    r = compute_metrics(m.best_index, m.best_score, GroundTruth.from_dense(gt_dense), similarity=s)
    for n in (1, 5, 10, 20):
        slow = np.mean([sum(gt_dense[q, j] for j in sorted(range(30), key=lambda j: (-s[q, j], j))[:n]) / n
                        for q in range(40)])
        assert r.precision_at[str(n)] == pytest.approx(slow)
