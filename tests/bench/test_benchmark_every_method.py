"""Every registered method is timed by `hbvpr benchmark --method NAME` on the runner its kind calls for.

The method list is ``METHODS`` alone: the benchmark's baselines are derived from it, so a method added to the
registry (SeqSLAM was missing once and went to the engine runner) is timed through its own ``describe``.
"""

from __future__ import annotations

import json

import pytest

from hbvpr.bench.runners import BASELINES
from hbvpr.cli import main
from hbvpr.vpr.describers.registry import METHODS, demo_methods, methods_help

FAST = ["--threads", "1", "--batch", "1", "--backend", "engine", "--repeats", "3", "--warmup", "1",
        "--min-seconds", "0", "--max-seconds", "0.05", "--no-cold-start"]


def test_lists_are_derived_from_the_method_table():
    assert set(BASELINES) == {name for name, spec in METHODS.items() if spec.kind != "BNN"}
    assert "SeqSLAM" in BASELINES and "HB12-FN" not in BASELINES
    shown, needs_weights = demo_methods()
    assert shown == ["HB12-FN", "FloppyNet", "HOG", "HOG-vprbench", "CoHOG", "CoHOG-vprbench"]
    assert needs_weights == ["VGG16", "AlexNet", "CALC"]
    assert all(name in methods_help() for name in METHODS)


@pytest.mark.slow
def test_every_registered_method_is_timed_by_benchmark(tmp_path, capsys, shared_env):
    out = tmp_path / "bench.json"
    argv = ["benchmark", *[a for name in METHODS for a in ("--method", name)], *FAST, "--json", str(out)]
    assert main(argv) == 0
    text = capsys.readouterr().out
    rows = {r["model"]: r for r in json.loads(out.read_text())["results"]}
    assert list(rows) == list(METHODS)
    for name, spec in METHODS.items():
        row = rows[name]
        assert row["backend"] == ("engine" if spec.kind == "BNN" else "describe"), name
        assert row["type"] == spec.kind and row["median_ms"] > 0 and row["repeats"] >= 3, name
        # CNN references have no weights at hand: timed with random weights, and marked so
        assert row["weights"].startswith("random") == (spec.kind == "CNN"), (name, row["weights"])
    assert "Random weights (timing only" in text and "VGG16 (describe)" in text
