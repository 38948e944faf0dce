"""Figures of map queries and loop-closure runs (``--plot DIR``), drawn by ``vpr.plots`` from plain arrays.

- ``query_figure``: ``similarity_<label>.png``, queries x map places with the ground truth and each query's
  best place marked correct/wrong (maps of at most ``MAX_FIGURE_PLACES`` places: the whole rows are needed).
- ``loop_figures``: ``loop_events_<label>.png`` (decision score per frame, coloured by status, threshold
  line; with ground truth, loops counted as correct (green) and wrong (red cross)) and, when the frames carry positions (``x``, ``y``:
  a ``--meta`` CSV or a bag's ``--positions-topic``), ``loop_trajectory_<label>.png`` (the route in metres,
  one line per loop closure from the frame to its matched place, green correct / red wrong / blue unknown).

Dashed lines mark where a further traversal starts (``traversal_starts``: the frames' folder or video
changes); a figure with nothing to show says so.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..vpr import plots
from .truth import xy_of

MAX_FIGURE_PLACES = 50_000


def traversal_starts(metas) -> list[int]:
    """Return the indices (> 0) where a new traversal starts: the frame's folder, or its video/bag and topic,
    differs from the one before (a map built from ``summer/`` and grown with ``winter/``; a stream of both)."""
    def group(meta: dict):
        if meta.get("path"):
            return ("folder", str(Path(meta["path"]).parent))
        return ("stream", meta.get("video"), meta.get("topic"))

    groups = [group(meta) for meta in metas]
    return [i for i in range(1, len(groups)) if groups[i] != groups[i - 1]]


def query_figure(rows: np.ndarray, gt: np.ndarray | None, out_dir, label: str, title: str, m=None,
                 query_metas=()) -> Path:
    """Write the similarity figure of a map query: ``rows`` float [n_query, n_places], ``gt`` bool or None.

    With the map ``m`` and the queries' metadata, dashed lines mark where further traversals start.
    """
    path = plots.plot_dir(out_dir) / f"similarity_{plots.safe_name(label)}.png"
    ref_starts = traversal_starts(m.meta(i) for i in range(len(m))) if m is not None else []
    return plots.plot_similarity(rows, gt, path, title=title, ref_starts=ref_starts,
                                 query_starts=traversal_starts(query_metas))


def loop_figures(m, records, threshold: float, out_dir, label: str, correct: np.ndarray | None = None) -> list[Path]:
    """Write the loop-event figure and, with positions, the trajectory figure of a ``run_records`` run."""
    out = plots.plot_dir(out_dir)
    events = [rec[1] for rec in records]
    scores = np.array([np.nan if e.score is None else e.score for e in events], np.float64)
    statuses = [e.status for e in events]
    n_loops = sum(s == "loop" for s in statuses)
    title = f"{label}: {len(events)} frames, {n_loops} loop events"
    if correct is not None:
        title += f" ({int(np.sum(np.asarray(correct) & (np.asarray(statuses) == 'loop')))} correct)"
    written = [plots.plot_loop_events(scores, statuses, threshold, out / f"loop_events_{plots.safe_name(label)}.png",
                                      title=title, correct=correct,
                                      traversal_starts=traversal_starts(rec[0] for rec in records))]
    xy = np.array([xy_of(rec[0]) or (np.nan, np.nan) for rec in records], np.float64)
    if np.isfinite(xy).all(axis=1).sum() >= 2:
        segments = []
        for k, e in enumerate(events):
            if e.status == "loop" and e.id is not None:
                place = xy_of(m.meta(int(e.id)))
                if place is not None and np.isfinite(xy[k]).all():
                    segments.append((tuple(xy[k]), place, None if correct is None else bool(correct[k])))
        written.append(plots.plot_trajectory(xy, segments, out / f"loop_trajectory_{plots.safe_name(label)}.png",
                                             title=f"{label}: route and loop closures"))
    return written
