"""Result dicts of ``hbvpr.evaluate``: their assembly, PR-curve points, per-query rows and display labels.

The keys of a result are listed in :mod:`hbvpr.vpr.evaluate`; every table, plot and report names a result by
:func:`result_label`, so accuracy computed with random weights is never shown without the mark.
"""

from __future__ import annotations

import numpy as np

__all__ = ["make_result", "per_query_rows", "pr_curve_points", "result_label", "weights_of"]


def pr_curve_points(curve) -> dict:
    """Return {"recall": [0, R_1, ...], "precision": [1, P_1, ...]} (floats) of a metrics ``PrCurve``.

    The (R=0, P=1) end point first, then one point per distinct best score, decreasing threshold.
    """
    return {"recall": [0.0] + [float(v) for v in curve.recall],
            "precision": [1.0] + [float(v) for v in curve.precision],
            "threshold": [None] + [float(v) for v in curve.thresholds]}


def per_query_rows(query_names, ref_names, best_index, best_score, metrics, gt) -> list[dict]:
    """Return one dict per query: its best reference, score, correctness and first correct rank.

    Keys: ``query``, ``query_index``, ``best_ref``, ``best_ref_index``, ``score`` (the best-match
    similarity), ``correct``, ``first_correct_rank`` (1 = the best match is correct; None when the query
    has no correct reference, or none among the kept top-k), ``n_correct_refs`` (its ground-truth size).
    """
    n_correct = np.diff(gt.indptr)
    rows = []
    for q, (b, score) in enumerate(zip(np.asarray(best_index), np.asarray(best_score, np.float64))):
        rank = int(metrics.first_correct_rank[q])
        rows.append({"query": query_names[q], "query_index": q, "best_ref": ref_names[int(b)],
                     "best_ref_index": int(b), "score": float(score), "correct": bool(metrics.correct[q]),
                     "first_correct_rank": rank + 1 if rank >= 0 else None, "n_correct_refs": int(n_correct[q])})
    return rows


def weights_of(describer, kind: str) -> str | None:
    """Return ``"random"`` (the describer's cache key says ``random_weights``), ``"pretrained"``, or None.

    None for methods without learned weights (trainless baselines, precomputed scores).
    """
    if describer.cache_key().get("random_weights"):
        return "random"
    return "pretrained" if kind in ("BNN", "CNN") else None


def result_label(result: dict) -> str:
    """Return a result's display name: the method, ``(binary)`` for Hamming, ``(random weights)``.

    Every table, plot and report shows results by this label, so accuracy computed with random weights
    is never shown without the mark.
    """
    label = result["method"]
    if result.get("similarity") == "hamming":
        label += " (binary)"
    if result.get("weights") == "random":
        label += " (random weights)"
    return label


def make_result(method: str, kind: str, dataset: str, n_ref: int, n_query: int, metrics, **extra) -> dict:
    """Return one result dict: the identification keys, ``metrics.as_dict()``, ``extra`` and ``pr_curve``."""
    out = {"method": method, "type": kind, "dataset": dataset, "n_ref": n_ref, "n_query": n_query}
    out.update(metrics.as_dict())
    out.update(extra)
    out["pr_curve"] = pr_curve_points(metrics.curve)
    return out
