"""HTML reports of map queries and loop-closure runs (``--report DIR``): maps data -> ``vpr.report`` arrays.

- :func:`loop_report`: a ``run_records`` run (+ its ``Scored`` ground truth) -> ``vpr.report.loop.LoopRun``;
- :class:`QueryReport`: collects the hits of ``hbvpr map query`` frame by frame (with ground truth from a
  ``PlaceTruth``), then writes the query page (``vpr.report.queries``).
Images: a frame or place with a ``path`` is read from its file; video and bag frames of the stream are
held as thumbnails while they pass (``vpr.report.capture``), keyed ``video#frame`` as in the map's metadata.
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np

from ..vpr.report import ThumbWriter, capture
from ..vpr.report.loop import LoopRun, write_loop_report
from ..vpr.report.matrix import MatrixPreview, gt_blocks
from ..vpr.report.queries import QueryRun, gt_middle, write_query_report
from ..vpr.plots import _block_max
from .truth import xy_of as _xy

__all__ = ["QueryReport", "frame_key", "loop_report", "report_frames"]

MAX_MATRIX_BLOCKS = 400


def frame_key(meta: dict) -> str | None:
    """Return the image key of a frame/place metadata row: its ``path``, or ``video#frame``; None without."""
    if meta.get("path"):
        return str(meta["path"])
    if meta.get("video") is not None:
        return f"{meta['video']}#{meta.get('frame')}"
    return None


def _name(meta: dict) -> str:
    """Return the display name of a frame/place: ``folder/file`` (or ``video#frame``), "?" without."""
    key = frame_key(meta)
    if key is None:
        return "?"
    p = Path(key)
    return f"{p.parent.name}/{p.name}" if p.parent.name else p.name


def report_frames(frames, out_dir):
    """Return (frames that hold thumbnails of file-less frames as they pass, the ThumbWriter of ``out_dir``)."""
    thumbs = ThumbWriter(out_dir)
    return capture(frames, thumbs), thumbs


def loop_report(out_dir, m, records, summary: dict, label: str, correct=None, thumbs: ThumbWriter | None = None):
    """Write the loop report of ``run_records`` records; return index.html.

    ``summary``: ``hbvpr loop``'s summary dict (frames, threshold, statuses, accuracy); ``correct`` bool
    [n_frames] (``Scored.correct``) or None; ``thumbs``: the writer that held the stream's frames.
    """
    metas = [rec[0] for rec in records]
    events = [rec[1] for rec in records]
    ids = np.array([-1 if e.id is None else int(e.id) for e in events], np.int64)
    loop_ids = sorted({int(i) for i, e in zip(ids, events) if e.status == "loop" and i >= 0})
    place_meta = {i: m.meta(i) for i in loop_ids}
    xy = np.array([_xy(meta) or (np.nan, np.nan) for meta in metas], np.float64)
    run = LoopRun(label=label, names=[_name(meta) for meta in metas], images=[frame_key(meta) for meta in metas],
                  statuses=[e.status for e in events],
                  scores=np.array([np.nan if e.score is None else e.score for e in events], np.float64),
                  ids=ids, threshold=float(summary["threshold"]),
                  place_names={i: _name(p) for i, p in place_meta.items()},
                  place_images={i: frame_key(p) for i, p in place_meta.items()},
                  correct=None if correct is None else np.asarray(correct, bool),
                  xy=xy if np.isfinite(xy).all(axis=1).any() else None,
                  place_xy={i: _xy(p) for i, p in place_meta.items() if _xy(p) is not None})
    columns = ["source", "frames", "threshold", "sequence", "contrast", "exclude recent", "decisions"]
    counts = Counter(run.statuses)
    row = [label, len(events), f"{run.threshold:.6f}", summary.get("sequence"), summary.get("contrast") or "none",
           summary.get("exclude_recent"), ", ".join(f"{k} {v}" for k, v in sorted(counts.items()))]
    notes = [f"map model {m.identity.get('name')}; {len(m)} places after the run"]
    acc = summary.get("accuracy")
    if acc:
        columns += ["precision", "recall"]
        row += [f"{acc['precision']:.4f} ({acc['correct']} of {acc['loops']} loops)",
                f"{acc['recall']:.4f} ({acc['with_match']} frames with a match)"]
    return write_loop_report(out_dir, run, f"hbvpr loop: {label}", (columns, [row]), notes, thumbs=thumbs)


class QueryReport:
    """Collect a map query for the report: per frame its top-k hits, ground truth, and a reduced matrix row.

    ``truth``: a ``PlaceTruth`` or None; ``k`` the hits shown; whole rows (all of the map's places, ``add``
    given scores for every place) feed the similarity matrix (block maximum over ``MAX_MATRIX_BLOCKS``).
    """

    def __init__(self, m, truth, k: int):
        self.m, self.truth, self.k = m, truth, int(k)
        self.fx = max(1, -(-len(m) // MAX_MATRIX_BLOCKS))
        self.metas, self.top_i, self.top_s, self.top_ok, self.gt_lists, self.blocks = [], [], [], [], [], []

    def add(self, meta: dict, scores, ids) -> None:
        """Add one frame: its hits (scores float [k'], place ids int [k'], descending)."""
        i = len(self.metas)
        ids = np.asarray(ids, np.int64)
        self.metas.append(meta)
        self.top_i.append(ids[: self.k])
        self.top_s.append(np.asarray(scores, np.float64)[: self.k])
        if len(ids) == len(self.m):  # a whole row: a line of the matrix figure
            row = np.full(len(self.m), np.nan, np.float32)
            row[ids] = scores
            self.blocks.append(_block_max(row[None, :], MAX_MATRIX_BLOCKS)[0][0])
        if self.truth is not None:
            ok_all = self.truth.correct(self.m, i, meta, np.arange(len(self.m)))
            self.gt_lists.append(np.flatnonzero(ok_all))
            self.top_ok.append(ok_all[ids[: self.k]])

    def _matrix(self) -> MatrixPreview | None:
        if not self.blocks or len(self.blocks) != len(self.metas):
            return None
        values, fy, _ = _block_max(np.stack(self.blocks), MAX_MATRIX_BLOCKS)
        best = np.array([int(t[0]) if len(t) else 0 for t in self.top_i], np.int64)
        gt = ok = None
        if self.truth is not None:
            indptr = np.cumsum([0] + [len(g) for g in self.gt_lists])
            indices = np.concatenate(self.gt_lists) if self.gt_lists else np.zeros(0, np.int64)
            gt = gt_blocks(indptr, indices, len(self.metas), len(self.m), fy, self.fx)
            ok = np.array([bool(len(t)) and bool(t[0]) for t in self.top_ok], bool)
        return MatrixPreview(values, gt, fy, self.fx, len(self.metas), len(self.m), best, ok)

    def write(self, out_dir, map_path, source_label: str, thumbs: ThumbWriter | None = None):
        """Write the query page; return index.html."""
        k = max([len(t) for t in self.top_i] + [1])
        top_i = np.array([np.pad(t, (0, k - len(t)), constant_values=-1) for t in self.top_i], np.int64)
        top_s = np.array([np.pad(t, (0, k - len(t)), constant_values=np.nan) for t in self.top_s], np.float64)
        places = sorted({int(i) for i in top_i.ravel() if i >= 0} | {int(i) for g in self.gt_lists for i in g})
        metas = {i: self.m.meta(i) for i in places}
        ref_names = {i: _name(p) for i, p in metas.items()}  # indexed by place id, like a list
        ref_images = {i: frame_key(p) for i, p in metas.items()}
        run = QueryRun(label=str(self.m.identity.get("name")), dataset=source_label,
                       query_names=[_name(meta) for meta in self.metas],
                       query_images=[frame_key(meta) for meta in self.metas], ref_names=ref_names,
                       ref_images=ref_images, topk_index=top_i, topk_score=top_s, matrix=self._matrix())
        if self.truth is not None:
            run.topk_correct = np.array([np.pad(t, (0, k - len(t))) for t in self.top_ok], bool)
            run.correct = run.topk_correct[:, 0]
            indptr = np.cumsum([0] + [len(g) for g in self.gt_lists])
            run.gt_ref, run.gt_count = gt_middle(indptr, np.concatenate(self.gt_lists + [np.zeros(0, np.int64)]))
        columns = ["map", "places", "model", "source", "queries", "k"]
        row = [str(map_path), len(self.m), run.label, source_label, len(self.metas), self.k]
        if run.correct is not None:
            columns.append("top-1 correct")
            row.append(f"{int(run.correct.sum())} of {len(run.correct)}")
        return write_query_report(out_dir, [run], f"hbvpr map query: {source_label}", (columns, [row]),
                                  thumbs=thumbs)

