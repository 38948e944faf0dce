"""The report of queries against references (``evaluate``, ``map query``): one row per query.

A :class:`QueryRun` holds one (dataset, method) result as plain arrays; :func:`write_query_report`
writes the page: the summary table, PR curves (inline SVG, one per dataset), the similarity matrix of
each run (PNG, ground truth outlined), and the rows (``class="query"``, ``data-query-index``,
``data-correct="true|false"`` where ground truth exists) with the query thumbnail, its top-k references
and scores (green border correct, red wrong), and the middle reference of its ground truth.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ...fileio import write_bytes
from . import page, svg
from .matrix import MatrixPreview, matrix_png
from .thumbs import ThumbWriter

TOP_K = 5


@dataclass
class QueryRun:
    """One result for the report: names and image keys (paths or held frame names; None: no image).

    ``topk_index`` int64 [n_query, k] (descending score), ``topk_score`` float64 [n_query, k],
    ``topk_correct`` bool [n_query, k] or None (no ground truth), ``correct`` bool [n_query] (best match
    correct) or None, ``gt_ref`` int64 [n_query] (the middle correct reference, -1 none) and ``gt_count``
    int64 [n_query] (number of correct references), or None; ``pr`` (recall, precision) lists or None.
    """

    label: str
    dataset: str
    query_names: list
    query_images: list
    ref_names: list
    ref_images: list
    topk_index: np.ndarray
    topk_score: np.ndarray
    topk_correct: np.ndarray | None = None
    correct: np.ndarray | None = None
    gt_ref: np.ndarray | None = None
    gt_count: np.ndarray | None = None
    matrix: MatrixPreview | None = None
    pr: tuple | None = None
    extra: dict = field(default_factory=dict)


def topk_of_rows(similarity: np.ndarray, k: int = TOP_K) -> tuple[np.ndarray, np.ndarray]:
    """Return (int64 [n, k'], float64 [n, k']) of the k largest values per row, descending, ties to the lower index."""
    s = np.asarray(similarity)
    k = min(int(k), s.shape[1])
    part = np.argpartition(-s, k - 1, axis=1)[:, :k] if k < s.shape[1] else np.tile(np.arange(s.shape[1]), (len(s), 1))
    vals = np.take_along_axis(s, part, axis=1)
    order = np.lexsort((part, -vals), axis=1)
    idx = np.take_along_axis(part, order, axis=1).astype(np.int64)
    return idx, np.take_along_axis(s, idx, axis=1).astype(np.float64)


def gt_middle(indptr, indices) -> tuple[np.ndarray, np.ndarray]:
    """Return (int64 [n_query] middle correct reference or -1, int64 [n_query] count) of a CSR ground truth."""
    indptr = np.asarray(indptr, np.int64)
    counts = np.diff(indptr)
    mid = np.full(len(counts), -1, np.int64)
    has = counts > 0
    mid[has] = np.asarray(indices, np.int64)[indptr[:-1][has] + (counts[has] - 1) // 2]
    return mid, counts


def _rows_data(run_index: int, run: QueryRun, thumbs: ThumbWriter, refs: dict) -> list:
    rows = []
    for q in range(len(run.query_names)):
        hits = []
        for j, (r, s) in enumerate(zip(run.topk_index[q], run.topk_score[q])):
            if r < 0 or not np.isfinite(s):  # fewer than k hits
                continue
            ok = None if run.topk_correct is None else bool(run.topk_correct[q, j])
            hits.append([int(r), round(float(s), 6), ok])
            _ref(refs, run, int(r), thumbs)
        gt = None
        if run.gt_ref is not None and run.gt_ref[q] >= 0:
            gt = [int(run.gt_ref[q]), int(run.gt_count[q])]
            _ref(refs, run, int(run.gt_ref[q]), thumbs)
        correct = None if run.correct is None else bool(run.correct[q])
        rows.append([run_index, q, str(run.query_names[q]), thumbs.href(run.query_images[q]), correct, hits, gt])
    return rows


def _ref(refs: dict, run: QueryRun, r: int, thumbs: ThumbWriter) -> None:
    if str(r) not in refs:
        refs[str(r)] = [str(run.ref_names[r]), thumbs.href(run.ref_images[r])]


def _pr_section(runs: list[QueryRun]) -> str:
    out = []
    for dataset in dict.fromkeys(r.dataset for r in runs if r.pr is not None):
        group = [r for r in runs if r.dataset == dataset and r.pr is not None]
        curves = [(r.label, r.pr[0], r.pr[1]) for r in group]
        legend = svg.legend_html((svg.PALETTE[i % len(svg.PALETTE)], r.label) for i, r in enumerate(group))
        out.append(f'<figure class="pr">{svg.pr_svg(curves, f"{dataset}: precision-recall")}'
                   f"<figcaption>{svg.esc(dataset)}: precision-recall (VPR-Bench){legend}</figcaption></figure>")
    return "".join(out)


def _matrix_section(out_dir: Path, runs: list[QueryRun]) -> str:
    out = []
    for i, r in enumerate(runs):
        p = r.matrix
        if p is None:
            continue
        name = f"matrix_{i + 1}.png"
        write_bytes(out_dir / name, matrix_png(p), "report figure")
        note = f", block maximum {p.fy}x{p.fx}" if p.fy > 1 or p.fx > 1 else ""
        items = [("#fff", "ground truth (outline)")] if p.gt is not None else []
        if p.ok is not None:
            items += [("#32cd3c", f"best match correct ({int(p.ok.sum())}/{p.n_query})"),
                      ("#e62828", f"best match wrong ({int((~p.ok).sum())}/{p.n_query})")]
        else:
            items.append(("#fff", "best match"))
        out.append(f'<figure class="matrix"><img src="{name}" alt="similarity matrix {svg.esc(r.label)}">'
                   f"<figcaption>{svg.esc(r.label)} on {svg.esc(r.dataset)}: similarity, {p.n_query} queries (rows) x "
                   f"{p.n_ref} references (columns){svg.esc(note)}; brighter = more similar"
                   f"{svg.legend_html(items)}</figcaption></figure>")
    return "".join(out)


def write_query_report(out_dir, runs: list[QueryRun], title: str, summary: tuple[list, list],
                       notes: list[str] = (), thumbs: ThumbWriter | None = None) -> Path:
    """Write the query report of ``runs`` into ``out_dir``; return ``index.html``.

    ``summary``: (column names, rows of values) for the summary table; ``notes``: lines shown under it;
    ``thumbs``: the writer that held frames without files (default: a new one for ``out_dir``).
    """
    out = page.prepare_dir(out_dir)
    thumbs = thumbs or ThumbWriter(out)
    runs_data, rows = [], []
    for i, run in enumerate(runs):
        refs: dict = {}
        rows.extend(_rows_data(i, run, thumbs, refs))
        runs_data.append({"label": run.label, "dataset": run.dataset, "gt": run.correct is not None, "refs": refs})
    has_truth = any(r.correct is not None for r in runs)
    columns = ["#", "query", "", f"top-{max((r.topk_index.shape[1] for r in runs), default=0)} references "
               "(similarity; green correct, red wrong)", "ground truth (middle correct reference)"]
    if len(runs) > 1:
        columns.append("method")
    notes = list(notes) + ([f"{len(thumbs.unreadable)} image(s) could not be read for thumbnails"]
                           if thumbs.unreadable else [])
    body = [page.summary_table(*summary), "".join(f'<p class="muted">{svg.esc(n)}</p>' for n in notes),
            '<div class="figures">' + _pr_section(runs) + _matrix_section(out, runs) + "</div>",
            f"<h2>Queries ({len(rows)})</h2>", page.controls_html([r.label for r in runs], has_truth),
            page.table_html(columns)]
    return page.write_page(out, title, "\n".join(body), {"kind": "queries", "runs": runs_data, "rows": rows})
