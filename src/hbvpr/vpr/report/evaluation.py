"""The report of ``hbvpr evaluate --report DIR``: a :class:`QueryRun` per result, built inside the evaluation.

``evaluation_run`` is called by ``vpr.evaluate`` (setting ``report``) while the final similarity, the
matches and the ground truth are at hand; the result dict carries it under ``report`` (not JSON) until
:func:`write_evaluate_report` writes the page.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .matrix import matrix_preview
from .queries import TOP_K, QueryRun, gt_middle, topk_of_rows, write_query_report


def evaluation_run(matches, similarity, gt, metrics, dataset, extractions, k: int = TOP_K) -> QueryRun:
    """Return the QueryRun of one evaluation (label and dataset filled in by ``write_evaluate_report``).

    ``matches``: ``vpr.matching.Matches`` after the sequence step; ``similarity`` the final dense
    [n_query, n_ref] matrix or None (blocked/faiss matching: the matches' own top-k, no matrix figure);
    ``gt`` the ``GroundTruth``; ``metrics`` their ``Metrics`` (``correct`` per query); ``dataset`` the
    ``Dataset`` and ``extractions`` its (reference, query) extractions: their ``keep`` masks select the
    images that are the matrix's columns and rows.
    """
    ref, qry = extractions
    query_paths = [p for p, keep in zip(dataset.query_paths, qry.keep) if keep]
    ref_paths = [p for p, keep in zip(dataset.ref_paths, ref.keep) if keep]
    if similarity is not None:
        top_i, top_s = topk_of_rows(similarity, k)
    elif matches.topk_index is not None and matches.topk_score is not None:
        top_i, top_s = matches.topk_index[:, :k].astype(np.int64), matches.topk_score[:, :k].astype(np.float64)
    else:
        top_i, top_s = matches.best_index[:, None].astype(np.int64), matches.best_score[:, None].astype(np.float64)
    rows = np.repeat(np.arange(len(top_i), dtype=np.int64)[:, None], top_i.shape[1], axis=1)
    mid, count = gt_middle(gt.indptr, gt.indices)
    correct = np.asarray(metrics.correct, bool)
    return QueryRun(label="", dataset="", query_names=[Path(p).name for p in query_paths],
                    query_images=[str(p) for p in query_paths], ref_names=[Path(p).name for p in ref_paths],
                    ref_images=[str(p) for p in ref_paths], topk_index=top_i, topk_score=top_s,
                    topk_correct=gt.contains(rows, top_i), correct=correct, gt_ref=mid, gt_count=count,
                    matrix=None if similarity is None else matrix_preview(similarity, gt, correct))


def _f(v, spec: str) -> str:
    return "-" if v is None or (isinstance(v, float) and not np.isfinite(v)) else format(v, spec)


def write_evaluate_report(out_dir, results: list[dict]) -> Path:
    """Write the report of evaluation results that carry ``report`` (popped from each); return index.html."""
    from ..results import result_label

    runs, table = [], []
    for r in results:
        run = r.pop("report", None)
        if run is None:
            continue
        run.label, run.dataset = result_label(r), r["dataset"]
        pr = r.get("pr_curve")
        run.pr = None if not pr else (pr["recall"], pr["precision"])
        runs.append(run)
        rec = r.get("recall_at", {})
        table.append([r["dataset"], run.label, r["type"], r["n_query"], r["n_ref"], _f(r.get("describe_ms"), ".2f"),
                      _f(r.get("ep"), ".3f"), _f(r.get("auc"), ".3f"), _f(r.get("tp_pct"), ".1f"),
                      _f(rec.get("1"), ".3f"), _f(rec.get("5"), ".3f"), _f(rec.get("10"), ".3f"),
                      int(np.sum(run.correct))])
    columns = ["dataset", "method", "type", "queries", "references", "T_i [ms]", "EP", "AUC", "TP%", "R@1", "R@5",
               "R@10", "correct"]
    rules = sorted({f"{r['dataset']}: correct when {r['gt_rule']}" for r in results if r.get("gt_rule")})
    rules += [f"{r.label} on {r.dataset}: no similarity matrix (matched in blocks or by faiss: the dense matrix "
              "was never formed)" for r in runs if r.matrix is None]
    datasets = ", ".join(dict.fromkeys(r.dataset for r in runs))
    return write_query_report(out_dir, runs, f"hbvpr evaluate: {datasets}", (columns, table), rules)
