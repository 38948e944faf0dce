"""VPR metrics with VPR-Bench semantics (``performance_comparison.py``), vectorized numpy, no sklearn.

Inputs per query q: the best match ``b_q = argmax_r S[q, r]`` (ties -> lowest reference index), its score
``s_q`` and whether it is correct, ``y_q = b_q in GT(q)`` (a query without GT is always wrong).

- **TP%** = 100 * sum(y) / n_query.
- **PR curve** (``sklearn.metrics.precision_recall_curve(y, s)`` semantics): one point per *distinct* best
  score t (queries tied at t are accepted together), accepted = ``s_q >= t``;
  P(t) = TP/(TP+FP), R(t) = TP / D with D = sum(y) (``recall_denominator="correct"``, VPR-Bench: recall
  reaches 1) or D = number of queries with a GT match (``"queries"``, VPR_Tutorial single-match style).
  If D = 0 the recall of every point is 1 for ``"correct"`` (sklearn's artefact: AUC 0.5, EP 0) and 0 for
  ``"queries"``.
- **P_R0** = P at the highest threshold; **R_P100** = largest R with P == 1, defined as 0 when P_R0 < 1;
  **EP** = (P_R0 + R_P100) / 2.
- **AUC** = trapezoid rule over the (R, P) points with the end point (R=0, P=1) included (``sklearn.metrics.auc``).
- **Recall@N** (N in ``RECALL_NS``) = fraction of *all* queries with a correct reference among their N
  highest-scoring references (order: score descending, then reference index ascending).
- **Precision@N** = mean over *all* queries of (correct references among the N highest-scoring) / N (the
  same order; reported for N <= n_ref, and for N <= k when only a top-k list is kept). Precision@1 =
  TP% / 100.
- **Per query**: ``correct`` (best match correct) and ``first_correct_rank`` (0-based rank of the
  best-ranked correct reference; -1 when the query has none, or none in the kept top-k).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import HbvprError

RECALL_NS = (1, 5, 10, 20)
RECALL_DENOMINATORS = ("correct", "queries")
DEFAULT_RECALL_DENOMINATOR = "correct"  # pr_curve's, compute_metrics' and EvaluateConfig's default


@dataclass
class PrCurve:
    """PR points in decreasing-threshold order, without the artificial (R=0, P=1) point.

    ``thresholds``, ``precision``, ``recall``: float64 [n_distinct_scores].
    """

    thresholds: np.ndarray
    precision: np.ndarray
    recall: np.ndarray


@dataclass
class VprMetrics:
    """Metrics of one method on one dataset (see the module docstring for the formulas)."""

    tp_pct: float
    ep: float
    p_r0: float
    r_p100: float
    auc: float
    recall_at: dict[str, float]
    curve: PrCurve = field(repr=False)
    precision_at: dict[str, float] = field(default_factory=dict)
    correct: np.ndarray = field(default=None, repr=False)             # bool [n_query]
    first_correct_rank: np.ndarray = field(default=None, repr=False)  # int64 [n_query], -1 = none/unknown

    def as_dict(self) -> dict:
        """Return the JSON-able metric values (without the curve and the per-query arrays)."""
        return {"tp_pct": self.tp_pct, "ep": self.ep, "p_r0": self.p_r0, "r_p100": self.r_p100,
                "auc": self.auc, "recall_at": dict(self.recall_at), "precision_at": dict(self.precision_at)}


def pr_curve(best_score: np.ndarray, correct: np.ndarray, *,
             recall_denominator: str = DEFAULT_RECALL_DENOMINATOR,
             n_with_match: int | None = None) -> PrCurve:
    """Return the single-best-match PR curve over distinct best scores (ties enter together).

    ``best_score`` float [n_query], ``correct`` bool [n_query]; ``n_with_match`` = number of queries with a
    GT match (for ``recall_denominator="queries"``; default n_query).
    """
    if recall_denominator not in RECALL_DENOMINATORS:
        raise HbvprError(f"recall_denominator must be one of {RECALL_DENOMINATORS}, got {recall_denominator!r}")
    score = np.asarray(best_score, dtype=np.float64)
    y = np.asarray(correct, dtype=bool)
    if score.shape != y.shape or score.ndim != 1 or score.size == 0:
        raise HbvprError(f"best scores {score.shape} and correctness {y.shape} must be equal non-empty 1-D arrays")
    if not np.all(np.isfinite(score)):
        raise HbvprError("best-match scores contain NaN or infinite values")
    order = np.argsort(-score, kind="stable")
    s = score[order]
    tp_all = np.cumsum(y[order])
    last = np.r_[np.flatnonzero(np.diff(s) != 0), len(s) - 1]
    tp = tp_all[last].astype(np.float64)
    accepted = (last + 1).astype(np.float64)
    precision = tp / accepted
    if recall_denominator == "correct":
        denom = float(y.sum())
        recall = tp / denom if denom > 0 else np.ones_like(tp)
    else:
        denom = float(len(y) if n_with_match is None else n_with_match)
        recall = tp / denom if denom > 0 else np.zeros_like(tp)
    return PrCurve(s[last].copy(), precision, recall)


def pr_summary(curve: PrCurve) -> tuple[float, float, float, float]:
    """Return (P_R0, R_P100, EP, AUC) of a PR curve (formulas in the module docstring)."""
    p, r = curve.precision, curve.recall
    p_r0 = float(p[0])
    if p_r0 < 1.0:
        r_p100 = 0.0
    else:
        n_perfect = int(np.argmin(p == 1.0)) if not np.all(p == 1.0) else len(p)
        r_p100 = float(r[n_perfect - 1])
    rr = np.r_[0.0, r]
    pp = np.r_[1.0, p]
    auc = float(np.sum(np.diff(rr) * (pp[1:] + pp[:-1]) * 0.5))
    return p_r0, r_p100, (p_r0 + r_p100) / 2.0, auc


def first_correct_rank_dense(similarity: np.ndarray, gt, block_rows: int = 1024) -> np.ndarray:
    """Return int64 [n_query]: rank (0-based) of the best-ranked correct reference, n_ref if none.

    Order: score descending, then reference index ascending. ``similarity`` [n_query, n_ref]; computed
    in row blocks (memory O(block_rows * n_ref)).
    """
    n_q, n_r = similarity.shape
    counts = np.diff(gt.indptr)
    rows = np.repeat(np.arange(n_q), counts)
    vals = np.asarray(similarity[rows, gt.indices], dtype=np.float64) if len(rows) else np.zeros(0)
    g = np.full(n_q, -np.inf)
    np.maximum.at(g, rows, vals)
    rstar = np.full(n_q, n_r, dtype=np.int64)
    at_max = vals == g[rows]
    np.minimum.at(rstar, rows[at_max], gt.indices[at_max])
    rank = np.full(n_q, n_r, dtype=np.int64)
    cols = np.arange(n_r)
    for a in range(0, n_q, block_rows):
        b = min(a + block_rows, n_q)
        blk = np.asarray(similarity[a:b])
        gb = g[a:b, None]
        above = np.count_nonzero(blk > gb, axis=1)
        tied_before = np.count_nonzero((blk == gb) & (cols[None, :] < rstar[a:b, None]), axis=1)
        rank[a:b] = above + tied_before
    rank[counts == 0] = n_r
    return rank


def correct_in_top_dense(similarity: np.ndarray, gt, ns) -> dict[int, np.ndarray]:
    """Return {N: int64 [n_query]}: number of correct references among each query's N highest-ranked.

    Order: score descending, then reference index ascending: the rank of a correct pair (q, r) is
    ``#(S[q] > S[q, r]) + #(S[q] == S[q, r] and index < r)`` (numba, each row scan capped at max(N)).
    """
    n_q = similarity.shape[0]
    if not ns or len(gt.indices) == 0:
        return {n: np.zeros(n_q, np.int64) for n in ns}
    from .rank_kernels import pair_ranks_capped

    rows = np.repeat(np.arange(n_q, dtype=np.int64), np.diff(gt.indptr))
    sim = np.ascontiguousarray(similarity)
    if sim.dtype not in (np.float32, np.float64):
        sim = sim.astype(np.float64)
    ranks = pair_ranks_capped(sim, rows, gt.indices, max(ns))
    return {n: np.bincount(rows[ranks < n], minlength=n_q).astype(np.int64) for n in ns}


def first_correct_rank_topk(topk_index: np.ndarray, gt, best_correct: np.ndarray) -> np.ndarray:
    """Return int64 [n_query]: position of the first correct ref in ``topk_index`` [n_query, k], k if none.

    ``best_correct`` forces rank 0 where the argmax is correct (consistent with TP% under ties).
    """
    n_q, k = topk_index.shape
    hits = gt.contains(np.arange(n_q)[:, None], topk_index)
    rank = np.where(hits.any(axis=1), np.argmax(hits, axis=1), k).astype(np.int64)
    rank[np.asarray(best_correct, bool)] = 0
    return rank


def compute_metrics(best_index: np.ndarray, best_score: np.ndarray, gt, *, similarity: np.ndarray | None = None,
                    topk_index: np.ndarray | None = None, recall_ns=RECALL_NS,
                    recall_denominator: str = DEFAULT_RECALL_DENOMINATOR) -> VprMetrics:
    """Return all metrics from best matches (and ``similarity`` or ``topk_index`` for Recall@N).

    ``best_index`` int [n_query], ``best_score`` float [n_query], ``gt`` a GroundTruth [n_query, n_ref];
    ``similarity`` [n_query, n_ref] (exact ranks) or ``topk_index`` [n_query, k] (Recall@N for N <= k).
    """
    best_index = np.asarray(best_index, dtype=np.int64)
    n_q = len(best_index)
    if gt.n_query != n_q:
        raise HbvprError(f"ground truth has {gt.n_query} queries but there are {n_q} best matches")
    correct = gt.contains(np.arange(n_q), best_index)
    curve = pr_curve(best_score, correct, recall_denominator=recall_denominator,
                     n_with_match=int(gt.has_match().sum()))
    p_r0, r_p100, ep, auc = pr_summary(curve)
    recall_at: dict[str, float] = {}
    if similarity is not None:
        rank = first_correct_rank_dense(similarity, gt)
        rank[correct] = 0
        max_n = gt.n_ref
    elif topk_index is not None:
        rank = first_correct_rank_topk(np.asarray(topk_index), gt, correct)
        max_n = gt.n_ref if topk_index.shape[1] >= gt.n_ref else topk_index.shape[1]
    else:
        rank, max_n = np.where(correct, 0, gt.n_ref), 1
    has_match = gt.has_match()
    for n in recall_ns:
        if n >= gt.n_ref:
            recall_at[str(n)] = float(np.mean(has_match))
        elif n <= max_n:
            recall_at[str(n)] = float(np.mean(rank < n))
    precision_at = _precision_at(gt, best_index, correct, similarity, topk_index, recall_ns)
    first = np.where(rank < min(max_n if similarity is None else gt.n_ref, gt.n_ref), rank, -1)
    first[correct] = 0
    return VprMetrics(100.0 * float(correct.mean()), ep, p_r0, r_p100, auc, recall_at, curve, precision_at,
                      correct, first.astype(np.int64))


def _precision_at(gt, best_index, correct, similarity, topk_index, ns) -> dict[str, float]:
    """Return {"N": Precision@N} (module docstring) for the N that the available ranking covers."""
    ns = [n for n in ns if n <= gt.n_ref]
    if similarity is not None:
        counts = correct_in_top_dense(similarity, gt, ns)
    elif topk_index is not None:
        k = topk_index.shape[1]
        ns = [n for n in ns if n <= k]
        topk = np.asarray(topk_index)
        hits = gt.contains(np.arange(gt.n_query)[:, None], topk) & (topk != best_index[:, None])
        hits[:, 0] = correct  # rank 0 is the best match (its tie rule), as for TP%
        counts = {n: np.count_nonzero(hits[:, :n], axis=1) for n in ns}
    else:
        counts = {1: correct.astype(np.int64)} if 1 in ns else {}
    return {str(n): float(np.mean(c / n)) for n, c in counts.items()}
