"""Figures: similarity matrix, loop events, trajectory are written as real PNGs of sensible size."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("matplotlib")

from hbvpr.vpr import plots  # noqa: E402


def _png_size(path):
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big"), len(data)


def test_similarity_figure_large_matrix_is_block_max(tmp_path):
    rng = np.random.default_rng(1)
    s = rng.normal(size=(2000, 1500)).astype(np.float32)
    shown, fy, fx = plots._block_max(s, 800)
    assert (fy, fx) == (3, 2) and shown.shape == (667, 750)
    assert shown[0, 0] == s[:3, :2].max() and shown.max() == s.max()
    gt = np.abs(np.arange(2000)[:, None] * 0.75 - np.arange(1500)[None, :]) <= 2
    w, h, n = _png_size(plots.plot_similarity(s, gt, tmp_path / "sim.png", title="random"))
    assert w > 500 and h > 500 and n > 20_000


def test_loop_and_trajectory_figures(tmp_path):
    rng = np.random.default_rng(2)
    scores = rng.random(300)
    statuses = ["too_recent"] * 50 + ["new_place"] * 100 + ["loop"] * 150
    correct = np.r_[np.zeros(150, bool), rng.random(150) > 0.2]
    w, h, n = _png_size(plots.plot_loop_events(scores, statuses, 0.5, tmp_path / "ev.png", title="t", correct=correct))
    assert w > 800 and h > 300 and n > 10_000
    t = np.linspace(0, 2 * np.pi, 300)
    xy = np.stack([np.cos(t) * 100, np.sin(t) * 40], axis=1)
    xy[5] = np.nan
    loops = [(tuple(xy[i]), tuple(xy[i - 150]), bool(correct[i])) for i in range(150, 300, 10)] + \
        [(tuple(xy[6]), tuple(xy[200]), None)]
    w, h, n = _png_size(plots.plot_trajectory(xy, loops, tmp_path / "traj.png", title="t"))
    assert w > 500 and h > 500 and n > 10_000


def _legend_texts(fig):
    return [t.get_text() for t in fig.axes[0].get_legend().get_texts()]


def _legend_outside_axes(fig) -> bool:
    fig.canvas.draw()
    ax = fig.axes[0]
    leg = ax.get_legend().get_window_extent()
    box = ax.get_window_extent()
    return leg.y1 <= box.y0 + 1 or leg.x0 >= box.x1 - 1 or leg.x1 <= box.x0 + 1 or leg.y0 >= box.y1 - 1


def test_similarity_legend_below_the_data_and_traversal_lines():
    s = np.eye(40, 60, dtype=np.float32)
    s[0, 59] = 2.0  # a best match in the top-right corner, where the legend used to sit
    gt = np.eye(40, 60, dtype=bool)
    fig = plots._similarity_figure(s, gt, "t", 800, ref_starts=[30], query_starts=[20])
    try:
        assert _legend_outside_axes(fig)
        texts = _legend_texts(fig)
        assert "best match correct (39/40)" in texts and "best match wrong (1/40)" in texts
        assert "next traversal starts" in texts and "next query traversal starts" in texts
    finally:
        plots.pyplot().close(fig)


def test_loop_events_legend_counts_correct_and_wrong_loops():
    statuses = ["new_place"] * 5 + ["loop"] * 42 + ["low_score"] * 3
    scores = np.r_[np.full(5, np.nan), np.linspace(0.6, 0.9, 42), [0.1, 0.2, 0.3]]
    correct = np.r_[np.zeros(5, bool), np.arange(42) < 8, np.zeros(3, bool)]  # 8 of 42 loops correct
    fig = plots._loop_events_figure(scores, statuses, 0.5, "t", correct, traversal_starts=[25])
    try:
        texts = _legend_texts(fig)
        assert "loop, correct (8)" in texts and "loop, wrong (34)" in texts and "low score (3)" in texts
        assert "next traversal starts" in texts and not any(t.startswith("loop (") for t in texts)
        assert "no candidate (5, no score)" in texts and fig.axes[0].get_xlim() == (-0.5, 49.5)
        assert _legend_outside_axes(fig)
    finally:
        plots.pyplot().close(fig)


def test_empty_figures_say_so(tmp_path):
    fig = plots._loop_events_figure(np.full(4, np.nan), ["new_place"] * 4, 0.5, "t")
    try:
        notes = [t.get_text() for t in fig.axes[0].texts]
        assert notes == ["no frame had a candidate place (4 frames): nothing to score"]
    finally:
        plots.pyplot().close(fig)
    fig = plots._similarity_figure(np.full((3, 5), np.nan, np.float32), None, "t", 800)
    try:
        assert [t.get_text() for t in fig.axes[0].texts] == ["no scores to show (3 queries x 5 references)"]
    finally:
        plots.pyplot().close(fig)
    w, h, n = _png_size(plots.plot_loop_events(np.full(4, np.nan), ["new_place"] * 4, None, tmp_path / "e.png",
                                               title="t"))
    assert w > 300 and n > 1000


def test_traversal_starts_from_folders_and_streams():
    from hbvpr.maps.figures import traversal_starts

    metas = [{"path": "/d/summer/1.jpg"}, {"path": "/d/summer/2.jpg"}, {"path": "/d/winter/1.jpg"},
             {"video": "a.mp4", "frame": 0}, {"video": "a.mp4", "frame": 1}, {"video": "b.bag", "frame": 0}]
    assert traversal_starts(metas) == [2, 3, 5]
    assert traversal_starts([]) == []
