"""End to end with the authors' networks on the engine: the issue's Done-when values on nordland_sample."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from hbvpr.vpr.evaluate import evaluate
from hbvpr.vpr.extract import extract
from hbvpr.vpr.groundtruth import GroundTruth
from hbvpr.vpr.datasets import load_dataset
from hbvpr.vpr.matching import matches_from_similarity
from hbvpr.vpr.describers import get_describer
from hbvpr.vpr.cache import DescriptorCache
from hbvpr.vpr.metrics import compute_metrics

# values the authors' models give on the sample by an independent computation (issue 4, "Done when")
EXPECTED = {"HB12-FN": (90.9, 0.633, 0.917), "FloppyNet": (90.9, 0.667, 0.928)}


@pytest.fixture
def env(models_dir, data_dir, cache_env, monkeypatch):
    monkeypatch.setenv("HBVPR_MODELS", str(models_dir))
    monkeypatch.setenv("HBVPR_DATA", str(data_dir))


@pytest.mark.slow
def test_nordland_sample_done_when_values_and_binary(env, lce_model_path):
    for name in EXPECTED:
        lce_model_path(name)
    results = evaluate(list(EXPECTED), "nordland_sample", progress=False)
    for res in results:
        tp, ep, auc = EXPECTED[res["method"]]
        assert (res["n_ref"], res["n_query"], res["type"]) == (86, 33, "BNN")
        assert abs(res["tp_pct"] - tp) <= 0.05 and abs(res["ep"] - ep) <= 1e-3 and abs(res["auc"] - auc) <= 1e-3
        assert res["describe_ms"] > 0 and res["bytes_per_image"] == 9216 * 4
    # binary matching from the (now cached) descriptors == a naive Hamming computation
    (binary,) = evaluate(["HB12-FN"], "nordland_sample", binary=True, progress=False)
    assert binary["cache_hit"] and binary["bytes_per_image"] == 1152
    ds = load_dataset("nordland_sample")
    d = get_describer("HB12-FN")
    q = extract(d, ds.query_paths, cache=DescriptorCache(), progress=False).descriptors
    r = extract(d, ds.ref_paths, cache=DescriptorCache(), progress=False).descriptors
    hamming = np.array([[np.count_nonzero((a < 0) != (b < 0)) for b in r] for a in q])
    s = -hamming.astype(float)
    m = matches_from_similarity(s)
    naive = compute_metrics(m.best_index, m.best_score, ds.gt, similarity=s)
    assert binary["tp_pct"] == pytest.approx(naive.tp_pct)
    assert binary["ep"] == pytest.approx(naive.ep) and binary["auc"] == pytest.approx(naive.auc)
    assert isinstance(ds.gt, GroundTruth)


def test_vpr_and_engine_run_without_torch(small_folders, models_dir, tmp_path, lce_model_path):
    lce_model_path("HB12-FN")
    ref, query = small_folders
    code = (
        "import sys, json\n"
        "import hbvpr.vpr, hbvpr.vpr.evaluate, hbvpr.vpr.describers, hbvpr.engine, hbvpr.engine.model\n"
        "from hbvpr.cli import main\n"
        f"rc = main(['evaluate', '-m', 'HB12-FN', '--ref', {str(ref)!r}, '--query', {str(query)!r},"
        f" '--tolerance', '1', '--no-cache', '--quiet', '--json', {str(tmp_path / 'o.json')!r}])\n"
        "assert rc == 0, rc\n"
        "assert 'torch' not in sys.modules, 'torch was imported'\n"
        "print('NO_TORCH_OK')\n"
    )
    env = dict(os.environ, HBVPR_MODELS=str(models_dir), HBVPR_CACHE=str(tmp_path / "cache"))
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=600)
    assert "NO_TORCH_OK" in proc.stdout, proc.stderr[-2000:]
    (res,) = json.loads((tmp_path / "o.json").read_text())["results"]
    assert (res["n_ref"], res["n_query"], res["method"]) == (12, 6, "HB12-FN")
