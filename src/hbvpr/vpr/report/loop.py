"""The report of a loop-closure run (``hbvpr loop --report DIR``): timeline, trajectory, loop events.

A :class:`LoopRun` holds the run as plain arrays (``maps/report.py`` builds it from the ``LoopCloser``'s
events); :func:`write_loop_report` writes the page: the summary, the decision timeline (inline SVG: the
decision score of every frame coloured by status, the threshold, wrong loops crossed, a strip with every
frame's status), the trajectory with a line per loop closure when the frames carry positions, and a table
of the loop events (``class="event"``, ``data-frame-index``, ``data-correct`` with ground truth) with the
frame's and the matched place's thumbnails.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import page, svg
from .thumbs import ThumbWriter


@dataclass
class LoopRun:
    """One run: per frame ``names``, ``images`` (keys for thumbnails; None: none), ``statuses`` str,
    ``scores`` float64 [n] (NaN: no candidate), ``ids`` int64 [n] (candidate place, -1 none), ``correct``
    bool [n] (the candidate is a correct place) or None; ``place_names``/``place_images`` {place id: ...}
    for the places of loop events; ``xy`` float64 [n, 2] metres (NaN: none) or None, ``place_xy``
    {place id: (x, y)}."""

    label: str
    names: list
    images: list
    statuses: list
    scores: np.ndarray
    ids: np.ndarray
    threshold: float
    place_names: dict
    place_images: dict
    correct: np.ndarray | None = None
    xy: np.ndarray | None = None
    place_xy: dict | None = None


def _loops(run: LoopRun) -> np.ndarray:
    return np.flatnonzero((np.asarray(run.statuses) == "loop") & (np.asarray(run.ids) >= 0))


def _rows(run: LoopRun, thumbs: ThumbWriter) -> tuple[list, dict]:
    rows, places = [], {}
    for f in _loops(run):
        pid = int(run.ids[f])
        if str(pid) not in places:
            places[str(pid)] = [str(run.place_names.get(pid, pid)), thumbs.href(run.place_images.get(pid))]
        correct = None if run.correct is None else bool(run.correct[f])
        rows.append([int(f), str(run.names[f]), thumbs.href(run.images[f]), round(float(run.scores[f]), 6), pid,
                     correct])
    return rows, places


def _timeline(run: LoopRun) -> str:
    st = np.asarray(run.statuses)
    wrong = None if run.correct is None else (st == "loop") & ~np.asarray(run.correct, bool)
    counts = Counter(run.statuses)
    items = [(c, f"{s.replace('_', ' ')} ({counts[s]})") for s, c in svg.STATUS_COLOURS.items() if counts.get(s)]
    if wrong is not None:
        items.append((svg.WRONG, f"wrong loop, crossed ({int(wrong.sum())})"))
    items.append(("#000", f"threshold {run.threshold:.6g} (dashed)"))
    caption = (f"{svg.esc(run.label)}: the decision score of each frame's best candidate (frames without a "
               "candidate have none), coloured by decision; the strip below gives every frame's decision")
    return (f'<figure class="timeline">{svg.timeline_svg(run.scores, run.statuses, run.threshold, wrong)}'
            f"<figcaption>{caption}{svg.legend_html(items)}</figcaption></figure>")


def _trajectory(run: LoopRun) -> str:
    if run.xy is None or np.isfinite(run.xy).all(axis=1).sum() < 2:
        return ""
    segments = []
    for f in _loops(run):
        place = (run.place_xy or {}).get(int(run.ids[f]))
        if place is not None and np.isfinite(run.xy[f]).all():
            segments.append((tuple(run.xy[f]), place, None if run.correct is None else bool(run.correct[f])))
    good = sum(1 for s in segments if s[2] is True)
    bad = sum(1 for s in segments if s[2] is False)
    items = [("#666", "route")] + ([(svg.STATUS_COLOURS["loop"], f"loop closure, correct ({good})"),
                                    (svg.WRONG, f"loop closure, wrong ({bad})")] if run.correct is not None
                                   else [(svg.STATUS_COLOURS["new_place"], f"loop closure ({len(segments)})")])
    return (f'<figure class="trajectory">{svg.trajectory_svg(run.xy, segments)}'
            f"<figcaption>route (x, y in metres) with a line from each loop's frame to its matched place"
            f"{svg.legend_html(items)}</figcaption></figure>")


def write_loop_report(out_dir, run: LoopRun, title: str, summary: tuple[list, list], notes=(),
                      thumbs: ThumbWriter | None = None) -> Path:
    """Write the loop report of ``run`` into ``out_dir``; return ``index.html``.

    ``summary``: (column names, rows of values) for the summary table; ``notes``: lines shown under it;
    ``thumbs``: the writer that held the stream's frames without files (default: a new one for ``out_dir``).
    """
    out = page.prepare_dir(out_dir)
    thumbs = thumbs or ThumbWriter(out)
    rows, places = _rows(run, thumbs)
    columns = ["frame", "frame image", "", "matched place", "score"]
    notes = list(notes) + ([f"{len(thumbs.unreadable)} image(s) could not be read for thumbnails"]
                           if thumbs.unreadable else [])
    body = [page.summary_table(*summary), "".join(f'<p class="muted">{svg.esc(n)}</p>' for n in notes),
            "<h2>Decisions per frame</h2>", '<div class="figures">' + _timeline(run) + _trajectory(run) + "</div>",
            f"<h2>Loop events ({len(rows)})</h2>", page.controls_html([], run.correct is not None),
            page.table_html(columns)]
    return page.write_page(out, title, "\n".join(body), {"kind": "loop", "places": places, "rows": rows})
