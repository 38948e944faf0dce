"""docs/ARCHITECTURE.md's "Add a describer", done once: one describer (here, in this module) plus one row in
``METHODS`` is all it takes for `evaluate`, `benchmark`, the help and the method lists to use it."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from hbvpr.cli import main
from hbvpr.vpr.describers import BaseDescriber, MethodSpec, get_describer, list_methods, method_kind, registry
from hbvpr.vpr.evaluate import evaluate


class ColourHistogram(BaseDescriber):
    """Trainless: an 8-bin histogram per RGB channel of a 64x64 thumbnail, L2-normalised (24-D)."""

    kind = "trainless"
    input_shape = (64, 64, 3)
    descriptor_dim = 24

    def __init__(self, bins: int):
        self.name = "ColourHistogram"
        self.bins = bins

    def cache_key(self) -> dict:
        return {"method": self.name, "bins": self.bins, "thumb": 64}

    def prepare(self, image_rgb: np.ndarray) -> np.ndarray:
        return cv2.resize(image_rgb, (64, 64), interpolation=cv2.INTER_AREA)

    def describe(self, batch: np.ndarray) -> np.ndarray:
        """Return float32 [N, 3 * bins]: per-channel counts of ``pixel * bins // 256``, L2-normalised."""
        idx = (np.asarray(batch, np.int64) * self.bins // 256).reshape(len(batch), -1, 3)
        hist = np.stack([[np.bincount(img[:, c], minlength=self.bins) for c in range(3)] for img in idx])
        hist = hist.reshape(len(batch), -1).astype(np.float32)
        return hist / np.linalg.norm(hist, axis=1, keepdims=True)


def create(arg: str) -> ColourHistogram:
    """The factory a ``METHODS`` row names (``"module:function"``); ``arg`` is the row's argument."""
    return ColourHistogram(int(arg))


@pytest.fixture
def registered(monkeypatch):
    """The one row: name -> kind, factory, argument (no options)."""
    monkeypatch.setitem(registry.METHODS, "ColourHistogram", MethodSpec("trainless", f"{__name__}:create", "8"))


def test_the_row_makes_it_a_method(registered):
    assert "ColourHistogram" in list_methods() and method_kind("colourhistogram") == "trainless"
    assert "ColourHistogram" in registry.methods_help() and "ColourHistogram" in registry.baselines()
    d = get_describer("ColourHistogram")
    assert isinstance(d, ColourHistogram) and d.bins == 8
    image = np.zeros((36, 64, 3), np.uint8)
    image[..., 0] = 255  # all red: one bin per channel holds every pixel
    (desc,) = d.describe(d.prepare(image)[None])
    assert desc.shape == (24,) and np.isclose(desc[7], 3 ** -0.5) and np.isclose(desc[8], 3 ** -0.5)


def test_evaluate_and_benchmark_run_it(registered, small_folders, cache_env, tmp_path, data_dir, monkeypatch):
    monkeypatch.setenv("HBVPR_DATA", str(data_dir))  # the benchmark describes nordland_sample frames
    ref, query = small_folders
    (res,) = evaluate(["ColourHistogram"], ref=ref, query=query, tolerance=1, progress=False)
    assert res["method"] == "ColourHistogram" and res["type"] == "trainless" and res["descriptor_dim"] == 24
    assert 0.0 <= res["tp_pct"] <= 100.0 and res["weights"] is None
    out = tmp_path / "b.json"
    assert main(["benchmark", "--method", "ColourHistogram", "--repeats", "3", "--warmup", "1", "--min-seconds", "0",
                 "--max-seconds", "0.05", "--no-cold-start", "--json", str(out)]) == 0
    (row,) = json.loads(out.read_text())["results"]
    assert (row["model"], row["backend"], row["type"]) == ("ColourHistogram", "describe", "trainless")
    assert row["median_ms"] > 0
