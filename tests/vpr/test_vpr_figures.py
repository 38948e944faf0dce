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
