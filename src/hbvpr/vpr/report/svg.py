"""Inline SVG figures of a report: PR curves, the loop-decision timeline, the trajectory with loop lines.

Each function returns an ``<svg>`` element as text (every label escaped); legends are HTML beside the
figure (``legend_html``), so no legend covers data. Coordinates are rounded to 0.1 px.
"""

from __future__ import annotations

import html

import numpy as np

PALETTE = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f")
STATUS_COLOURS = {"loop": "#2ca02c", "new_place": "#1f77b4", "too_recent": "#b0b0b0",
                  "low_score": "#ff7f0e", "inconsistent": "#9467bd"}
WRONG = "#e00000"


def esc(text) -> str:
    """Return ``text`` escaped for HTML text and attribute values."""
    return html.escape(str(text), quote=True)


def _n(v: float) -> str:
    return f"{v:.1f}".rstrip("0").rstrip(".")


def legend_html(items) -> str:
    """Return ``<ul class="legend">`` of (colour, label) pairs (labels escaped)."""
    lis = "".join(f'<li><span class="swatch" style="background:{esc(c)}"></span>{esc(t)}</li>' for c, t in items)
    return f'<ul class="legend">{lis}</ul>'


class _Axes:
    """A plot area of ``w`` x ``h`` px with margins, mapping data x in [x0, x1] and y in [y0, y1]."""

    def __init__(self, w, h, x_range, y_range, left=48, right=12, top=10, bottom=36):
        self.w, self.h, self.left, self.top = w, h, left, top
        self.pw, self.ph = w - left - right, h - top - bottom
        self.x0, self.x1 = x_range
        self.y0, self.y1 = y_range

    def x(self, v):
        return self.left + (np.asarray(v, np.float64) - self.x0) / max(self.x1 - self.x0, 1e-12) * self.pw

    def y(self, v):
        return self.top + (1 - (np.asarray(v, np.float64) - self.y0) / max(self.y1 - self.y0, 1e-12)) * self.ph

    def frame(self, x_label: str, y_label: str, x_ticks, y_ticks, fmt_x="{:g}", fmt_y="{:g}") -> list[str]:
        out = [f'<rect x="{self.left}" y="{self.top}" width="{self.pw}" height="{self.ph}" fill="#fff" '
               'stroke="#444"/>']
        for t in x_ticks:
            px = _n(float(self.x(t)))
            bottom = self.top + self.ph
            out.append(f'<line x1="{px}" y1="{self.top}" x2="{px}" y2="{bottom}" stroke="#e4e4e4"/>'
                       f'<text x="{px}" y="{bottom + 14}" text-anchor="middle">{esc(fmt_x.format(t))}</text>')
        for t in y_ticks:
            py = _n(float(self.y(t)))
            out.append(f'<line x1="{self.left}" y1="{py}" x2="{self.left + self.pw}" y2="{py}" stroke="#e4e4e4"/>'
                       f'<text x="{self.left - 4}" y="{py}" text-anchor="end" dominant-baseline="middle">'
                       f'{esc(fmt_y.format(t))}</text>')
        out.append(f'<text x="{self.left + self.pw / 2:.0f}" y="{self.h - 4}" text-anchor="middle">'
                   f'{esc(x_label)}</text>'
                   f'<text transform="translate(11 {self.top + self.ph / 2:.0f}) rotate(-90)" text-anchor="middle">'
                   f'{esc(y_label)}</text>')
        return out


def _svg(w: int, h: int, parts: list[str], label: str) -> str:
    return (f'<svg xmlns="http://www.w3.org/2000/svg" class="figure" width="{w}" height="{h}" '
            f'viewBox="0 0 {w} {h}" role="img" aria-label="{esc(label)}">' + "".join(parts) + "</svg>")


def pr_svg(curves, title: str, w: int = 420, h: int = 320) -> str:
    """Return the PR curves ``[(label, recall [n], precision [n]), ...]`` (recall on x, both in [0, 1])."""
    ax = _Axes(w, h, (0.0, 1.0), (0.0, 1.02))
    ticks = [0.0, 0.2, 0.4, 0.6, 0.8, 1.0]
    parts = ax.frame("recall", "precision", ticks, ticks)
    for i, (label, recall, precision) in enumerate(curves):
        pts = " ".join(f"{_n(float(x))},{_n(float(y))}" for x, y in zip(ax.x(recall), ax.y(precision)))
        parts.append(f'<polyline fill="none" stroke="{PALETTE[i % len(PALETTE)]}" stroke-width="2" '
                     f'points="{pts}"><title>{esc(label)}</title></polyline>')
    return _svg(w, h, parts, title)


def _ticks(lo: float, hi: float, n: int = 5) -> list[float]:
    if not np.isfinite(lo) or not np.isfinite(hi) or hi <= lo:
        return [lo] if np.isfinite(lo) else []
    raw = (hi - lo) / n
    step = 10 ** np.floor(np.log10(raw))
    step *= next(m for m in (1, 2, 5, 10) if raw <= m * step)
    return [round(float(v), 12) + 0.0 for v in np.arange(np.ceil(lo / step) * step, hi + step * 1e-9, step)]


def timeline_svg(scores, statuses, threshold, wrong=None, w: int = 1000, h: int = 300) -> str:
    """Return the decision timeline: score per frame coloured by status, threshold line, wrong loops crossed.

    ``scores`` float [n] (NaN: no candidate, e.g. ``new_place``), ``statuses`` str [n], ``threshold`` float,
    ``wrong`` bool [n] or None (loops whose match is wrong). A strip under the plot shows every frame's
    status, scored or not.
    """
    sc = np.asarray(scores, np.float64)
    st = np.asarray(statuses)
    n = len(sc)
    fin = sc[np.isfinite(sc)]
    thr = [float(threshold)] if threshold is not None and np.isfinite(threshold) else []
    lo = min([float(fin.min()) if fin.size else 0.0, *thr])
    hi = max([float(fin.max()) if fin.size else 1.0, *thr])
    pad = 0.04 * max(hi - lo, 1e-6)
    ax = _Axes(w, h, (-0.5, max(n - 0.5, 0.5)), (lo - pad, hi + pad), bottom=52)
    parts = ax.frame("frame index", "decision score", _ticks(0, n - 1, 8), _ticks(lo, hi), "{:.0f}", "{:.3g}")
    xs, ys = ax.x(np.arange(n)), ax.y(sc)
    strip_y = ax.top + ax.ph + 20
    for status, colour in STATUS_COLOURS.items():
        sel = st == status
        dots = sel & np.isfinite(sc)
        if dots.any():
            d = "".join(f"M{_n(x)},{_n(y)}h0" for x, y in zip(xs[dots], ys[dots]))
            parts.append(f'<path class="status-{status}" d="{d}" stroke="{colour}" stroke-width="3" '
                         'stroke-linecap="round"/>')
        if sel.any():
            d = "".join(f"M{_n(x)},{strip_y}v8" for x in xs[sel])
            parts.append(f'<path d="{d}" stroke="{colour}" stroke-width="{max(1.0, ax.pw / max(n, 1)):.2f}"/>')
    if wrong is not None and np.any(wrong):
        sel = np.asarray(wrong, bool) & np.isfinite(sc)
        d = "".join(f"M{_n(x - 4)},{_n(y - 4)}l8,8m0,-8l-8,8" for x, y in zip(xs[sel], ys[sel]))
        parts.append(f'<path class="wrong-loops" d="{d}" stroke="{WRONG}" stroke-width="1.6"/>')
    if not thr:
        return _svg(w, h, parts, "loop decisions per frame")
    ty = _n(float(ax.y(thr[0])))
    parts.append(f'<line class="threshold" x1="{ax.left}" y1="{ty}" x2="{ax.left + ax.pw}" y2="{ty}" stroke="#000" '
                 f'stroke-dasharray="6 4"><title>threshold {threshold:.6g}</title></line>')
    return _svg(w, h, parts, "loop decisions per frame")


def trajectory_svg(xy, segments, w: int = 520, h: int = 520) -> str:
    """Return the route ``xy`` float [n, 2] (metres; NaN rows are gaps) with a line per loop closure.

    ``segments``: ``((x, y) of the frame, (x, y) of the matched place, correct True/False/None)``.
    """
    p = np.asarray(xy, np.float64)
    ok = np.isfinite(p).all(axis=1)
    lo, hi = p[ok].min(axis=0), p[ok].max(axis=0)
    span = float(max(hi[0] - lo[0], hi[1] - lo[1], 1e-6))
    cx, cy = (lo + hi) / 2
    ax = _Axes(w, h, (cx - span / 2, cx + span / 2), (cy - span / 2, cy + span / 2), left=56, bottom=40)
    parts = ax.frame("x [m]", "y [m]", _ticks(cx - span / 2, cx + span / 2), _ticks(cy - span / 2, cy + span / 2),
                     "{:.4g}", "{:.4g}")
    d, pen = [], False
    for (x, y), good in zip(zip(ax.x(p[:, 0]), ax.y(p[:, 1])), ok):
        if good:
            d.append(f"{'L' if pen else 'M'}{_n(x)},{_n(y)}")
        pen = bool(good)
    parts.append(f'<path d="{"".join(d)}" fill="none" stroke="#666" stroke-width="1.2"/>')
    colours = {True: STATUS_COLOURS["loop"], False: WRONG, None: STATUS_COLOURS["new_place"]}
    for (a, b, correct) in segments:
        parts.append(f'<line x1="{_n(float(ax.x(a[0])))}" y1="{_n(float(ax.y(a[1])))}" x2="{_n(float(ax.x(b[0])))}" '
                     f'y2="{_n(float(ax.y(b[1])))}" stroke="{colours[correct]}" stroke-width="1" opacity="0.8"/>')
    return _svg(w, h, parts, "trajectory with loop closures")
