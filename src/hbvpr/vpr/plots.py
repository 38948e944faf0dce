"""Figures (PNG; matplotlib imported lazily, Agg backend): PR curves, similarity matrices, loop events.

- ``plot_pr_curves``: one PR figure per dataset with every method.
- ``plot_similarity``: a ``[n_query, n_ref]`` similarity matrix with the ground-truth band and each
  query's chosen (best) reference marked correct or wrong.
- ``plot_loop_events``: a loop-closure run's score per frame, coloured by decision, with the threshold.
- ``plot_trajectory``: positions in metres with one line per loop closure (green correct, red wrong).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ..errors import HbvprError
from ..fileio import make_folder, save_figure
from .metrics import PrCurve


def _safe(name: str) -> str:
    """Return a readable file-name part: ``live->map`` -> ``live_to_map``, other odd characters -> ``_``."""
    name = name.replace("->", "_to_")
    return re.sub(r"_+", "_", re.sub(r"[^A-Za-z0-9_.-]+", "_", name)).strip("_.") or "dataset"


def plot_pr_curves(curves: dict[str, list[tuple[str, PrCurve, float]]], out_dir) -> list[Path]:
    """Write ``pr_<dataset>.png`` per dataset; ``curves[dataset] = [(method, curve, auc), ...]``.

    Each curve is drawn through the (recall 0, precision 1) end point, as its AUC is computed.
    """
    plt = pyplot()
    out_dir = plot_dir(out_dir)
    written = []
    for dataset, items in curves.items():
        fig, ax = plt.subplots(figsize=(5.5, 4.5), dpi=120)
        for method, curve, auc in items:
            ax.plot(np.r_[0.0, curve.recall], np.r_[1.0, curve.precision], label=f"{method} (AUC {auc:.3f})")
        ax.set_xlabel("recall")
        ax.set_ylabel("precision")
        ax.set_xlim(0, 1.02)
        ax.set_ylim(0, 1.02)
        ax.set_title(f"{dataset}: precision-recall (VPR-Bench)")
        ax.grid(alpha=0.3)
        ax.legend(loc="lower left", fontsize=8)
        path = out_dir / f"pr_{_safe(dataset)}.png"
        save_figure(fig, path)
        written.append(path)
    return written


def pyplot(needed_by: str = "--plot"):
    """Return ``matplotlib.pyplot`` on the Agg backend; HbvprError naming ``needed_by`` and the extra if missing."""
    try:
        import matplotlib

        matplotlib.use("Agg", force=True)
        import matplotlib.pyplot as plt
    except ImportError:
        raise HbvprError(f"{needed_by} needs matplotlib: pip install matplotlib") from None
    return plt


def plot_dir(out_dir) -> Path:
    """Create the figure folder ``out_dir`` (and parents); HbvprError if it cannot be made."""
    return make_folder(out_dir, "plot folder")


def safe_name(name: str) -> str:
    """Return ``name`` with every run of characters other than letters, digits, ``_.-`` as one ``_``."""
    return _safe(name)


def _block_max(a: np.ndarray, max_side: int) -> tuple[np.ndarray, int, int]:
    """Downsample ``a`` [H, W] by the maximum over blocks so that no side exceeds ``max_side``."""
    fy = max(1, -(-a.shape[0] // max_side))
    fx = max(1, -(-a.shape[1] // max_side))
    if fy == 1 and fx == 1:
        return a, 1, 1
    h, w = -(-a.shape[0] // fy) * fy, -(-a.shape[1] // fx) * fx
    pad = np.full((h, w), -np.inf if a.dtype.kind == "f" else 0, dtype=a.dtype)
    pad[: a.shape[0], : a.shape[1]] = a
    return pad.reshape(h // fy, fy, w // fx, fx).max(axis=(1, 3)), fy, fx


def similarity_figure(similarity: np.ndarray, gt, out_dir, dataset: str, method: str, sequence=None) -> Path:
    """Write ``similarity_<dataset>_<method>.png`` (``plot_similarity``) for one evaluation result.

    ``gt`` a ``GroundTruth``; ``sequence`` the sequence step applied (its ``as_dict()`` goes in the title).
    """
    seq = "" if sequence is None else " after sequence " + ", ".join(f"{k} {v}" for k, v in sequence.as_dict().items()
                                                                       if v is not None)
    path = plot_dir(out_dir) / f"similarity_{_safe(dataset)}_{_safe(method)}.png"
    return plot_similarity(similarity, gt.to_dense(), path, title=f"{method} on {dataset}: similarity{seq}")


def plot_similarity(similarity: np.ndarray, gt: np.ndarray | None, path, *, title: str,
                    max_side: int = 800, ref_starts=(), query_starts=()) -> Path:
    """Draw a similarity matrix ``[n_query, n_ref]`` (higher = more similar) as an image.

    The ground truth (bool ``[n_query, n_ref]``) is outlined in white; each query's best reference
    (argmax, ties to the lowest index) is a dot: green where ``gt`` says correct, red where wrong,
    white without ground truth. Large matrices are shown by the maximum over blocks (``max_side`` pixels
    per axis at most), so a bright match is never averaged away. ``ref_starts`` / ``query_starts``: indices
    where another traversal starts (dashed lines). The legend sits below the axes, never over the data;
    an empty matrix is drawn with a note saying so.
    """
    path = Path(path)
    save_figure(_similarity_figure(similarity, gt, title, max_side, ref_starts, query_starts), path)
    return path


def _similarity_figure(similarity, gt, title: str, max_side: int, ref_starts=(), query_starts=()):
    """Return the matplotlib figure of :func:`plot_similarity`."""
    plt = pyplot()
    s = np.asarray(similarity, dtype=np.float32)
    s = s if s.ndim == 2 else np.zeros((0, 0), np.float32)
    nq, nr = s.shape
    fig, ax = plt.subplots(figsize=(7, 7 * min(2.0, max(0.3, nq / max(nr, 1)))), dpi=120)
    ax.set_title(title, fontsize=9)
    if nq == 0 or nr == 0 or not np.isfinite(s).any():
        _empty_note(ax, f"no scores to show ({nq} queries x {nr} references)")
        return fig
    shown, fy, fx = _block_max(s, max_side)
    finite = shown[np.isfinite(shown)]
    lo, hi = float(np.percentile(finite, 1)), float(np.percentile(finite, 99.5))
    im = ax.imshow(shown, cmap="viridis", vmin=lo, vmax=hi if hi > lo else lo + 1e-6, aspect="auto",
                   interpolation="nearest", extent=(-0.5, nr - 0.5, nq - 0.5, -0.5))
    fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04, label="similarity (higher = more similar)")
    size = 14 if nq <= 100 else (6 if nq <= 1000 else 2)
    _best_matches(ax, s, gt, size, max_side)
    _traversal_lines(ax, ref_starts, query_starts)
    ax.set_xlim(-0.5, nr - 0.5)
    ax.set_ylim(nq - 0.5, -0.5)
    ax.set_xlabel(f"reference index (0..{nr - 1})")
    ax.set_ylabel(f"query index (0..{nq - 1})")
    if fy > 1 or fx > 1:
        ax.set_title(f"{title} (block max {fy}x{fx})", fontsize=9)
    ax.set_facecolor("black")
    from matplotlib.transforms import offset_copy

    below_label = offset_copy(ax.transAxes, fig=fig, y=-34, units="points")  # under the tick labels and x label
    leg = ax.legend(loc="upper center", bbox_to_anchor=(0.5, 0.0), bbox_transform=below_label, ncol=3, fontsize=7,
                    markerscale=max(1.0, 20.0 / size))  # below the axes: no match is hidden
    leg.get_frame().set_facecolor("gray")  # the white ground-truth and traversal lines stay visible
    return fig


def _best_matches(ax, s: np.ndarray, gt, size: float, max_side: int) -> None:
    """Mark each query's best reference (green correct / red wrong, white without ``gt``), outline ``gt``."""
    nq, nr = s.shape
    best = np.argmax(np.where(np.isnan(s), -np.inf, s), axis=1)
    q = np.arange(nq)
    if gt is None:
        ax.scatter(best, q, s=size, c="white", marker="o", linewidths=0, label="best match")
        return
    g = np.asarray(gt, dtype=bool)
    gshown, _, _ = _block_max(g.astype(np.uint8), max_side)
    if gshown.shape[0] > 1 and gshown.shape[1] > 1 and gshown.any():
        ax.contour(np.linspace(0, nr - 1, gshown.shape[1]), np.linspace(0, nq - 1, gshown.shape[0]), gshown,
                   levels=[0.5], colors="white", linewidths=0.8)
    ok = g[q, best]
    ax.scatter(best[ok], q[ok], s=size, c="limegreen", marker="o", linewidths=0,
               label=f"best match correct ({int(ok.sum())}/{nq})")
    ax.scatter(best[~ok], q[~ok], s=size, c="red", marker="o", linewidths=0,
               label=f"best match wrong ({int((~ok).sum())}/{nq})")
    ax.plot([], [], color="white", lw=0.8, label="ground truth")


def _traversal_lines(ax, ref_starts=(), query_starts=()) -> None:
    """Draw a dashed line where each further traversal starts (references: vertical, queries: horizontal)."""
    for i, x in enumerate(ref_starts):
        ax.axvline(x - 0.5, color="white", ls="--", lw=0.9, label="next traversal starts" if i == 0 else None)
    for i, y in enumerate(query_starts):
        ax.axhline(y - 0.5, color="white", ls=":", lw=0.9,
                   label="next query traversal starts" if i == 0 else None)


def _empty_note(ax, text: str) -> None:
    ax.text(0.5, 0.5, text, transform=ax.transAxes, ha="center", va="center", fontsize=10, color="0.3")
    ax.set_xticks([])
    ax.set_yticks([])


STATUS_COLOURS = {"loop": "tab:green", "new_place": "tab:blue", "too_recent": "lightgray",
                  "low_score": "tab:orange", "inconsistent": "tab:purple"}


def plot_loop_events(scores: np.ndarray, statuses: list[str], threshold: float | None, path, *,
                     title: str, correct: np.ndarray | None = None, traversal_starts=()) -> Path:
    """Draw a loop-closure run: the best-candidate score of every frame over the frame index.

    ``scores`` float ``[n_frames]`` (NaN where a frame had no candidate), ``statuses`` one decision per frame
    (``loop``, ``new_place``, ``too_recent``, ``low_score``, ``inconsistent``), the decision ``threshold`` as a
    line; ``correct`` bool ``[n_frames]`` (for loop events, from the ground truth): loops are then counted
    and drawn as correct (green) and wrong (red cross). ``traversal_starts``: frame indices where another
    traversal starts (dashed lines). A run without any score says so on the figure.
    """
    path = Path(path)
    save_figure(_loop_events_figure(scores, statuses, threshold, title, correct, traversal_starts), path)
    return path


def _loop_events_figure(scores, statuses, threshold, title: str, correct=None, traversal_starts=()):
    """Return the matplotlib figure of :func:`plot_loop_events`."""
    plt = pyplot()
    sc = np.asarray(scores, dtype=np.float64)
    st = np.asarray(statuses)
    idx = np.arange(sc.size)
    fig, ax = plt.subplots(figsize=(10, 3.6), dpi=120)
    ok = np.ones(sc.size, bool) if correct is None else np.asarray(correct, dtype=bool)
    for status, colour in STATUS_COLOURS.items():
        m = (st == status) & np.isfinite(sc) & (ok if status == "loop" else True)
        name = "loop, correct" if status == "loop" and correct is not None else status.replace("_", " ")
        if m.any():
            ax.scatter(idx[m], sc[m], s=4 if status != "loop" else 7, c=colour, linewidths=0,
                       label=f"{name} ({int(m.sum())})")
        elif status == "new_place" and (st == status).any():  # no candidate, so no score to draw
            ax.scatter([], [], s=4, c=colour, label=f"no candidate ({int((st == status).sum())}, no score)")
    wrong = (st == "loop") & ~ok & np.isfinite(sc)
    if wrong.any():
        ax.scatter(idx[wrong], sc[wrong], s=30, c="red", marker="x", linewidths=1.0,
                   label=f"loop, wrong ({int(wrong.sum())})")
    if not np.isfinite(sc).any():
        _empty_note(ax, f"no frame had a candidate place ({sc.size} frames): nothing to score")
    if threshold is not None and np.isfinite(threshold):
        ax.axhline(threshold, color="black", lw=0.8, ls="--", label=f"threshold {threshold:.4g}")
    for i, x in enumerate(traversal_starts):
        ax.axvline(x - 0.5, color="0.3", ls=":", lw=1.0, label="next traversal starts" if i == 0 else None)
    ax.set_xlim(-0.5, max(sc.size, 1) - 0.5)
    ax.set_xlabel("frame index")
    ax.set_ylabel("score of the best candidate")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="center left", bbox_to_anchor=(1.0, 0.5), fontsize=7)  # outside: no score hidden
    return fig


def plot_trajectory(xy: np.ndarray, segments: list, path, *, title: str) -> Path:
    """Draw the route ``xy`` float ``[n_frames, 2]`` (metres) with a line per loop closure.

    ``segments``: ``((x, y) of the frame, (x, y) of the matched place, correct)``; green where correct, red
    where wrong, blue where no ground truth says (None). Frames without a position (NaN) leave gaps.
    """
    plt = pyplot()
    path = Path(path)
    p = np.asarray(xy, dtype=np.float64)
    fig, ax = plt.subplots(figsize=(6.5, 6.5), dpi=120)
    ax.plot(p[:, 0], p[:, 1], color="0.4", lw=1.0, label="trajectory")
    counts = {True: 0, False: 0, None: 0}
    colours = {True: "limegreen", False: "red", None: "tab:blue"}
    for a, b, correct in segments:
        counts[correct] += 1
        ax.plot([a[0], b[0]], [a[1], b[1]], color=colours[correct], lw=0.8, alpha=0.8)
    for key, label in ((True, "loop closure, correct"), (False, "loop closure, wrong"), (None, "loop closure")):
        if counts[key]:
            ax.plot([], [], color=colours[key], lw=0.8, label=f"{label} ({counts[key]})")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    if not np.isfinite(p).all(axis=1).any():
        _empty_note(ax, "no frame has a position")
    ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=7)  # outside: the route stays visible
    save_figure(fig, path)
    return path
