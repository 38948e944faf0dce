"""The lce backend in a worker process (``lce_process``/``lce_worker``): the protocol and the timing path
with a fake LCE under this Python, a worker that fails, and real LCE under ``$HBVPR_LCE_PYTHON`` when set."""

import os
import sys
import textwrap

import pytest

from hbvpr.bench import benchmark, runners
from hbvpr.bench.runners.lce_process import LceWorker, WorkerError

FAKE_INTERPRETER = '''
import time

import numpy as np


class Interpreter:
    def __init__(self, flatbuffer_model, num_threads=1, use_indirect_bgemm=False, use_xnnpack=False):
        if flatbuffer_model == b"bad":
            raise ValueError("Model provided has model identifier 'bad'")
        self.threads = num_threads

    def predict(self, x):
        time.sleep(0.002 * len(x))  # the worker's timed call: 2 ms per image
        print("LCE chatter on stdout")  # must not reach the protocol
        return np.zeros((len(x), 6, 6, 256), np.float32)
'''


@pytest.fixture
def fake_lce_path(tmp_path, monkeypatch):
    """A fake larq_compute_engine (its __init__ needs TensorFlow) on the worker's PYTHONPATH."""
    pkg = tmp_path / "site" / "larq_compute_engine"
    (pkg / "tflite" / "python").mkdir(parents=True)
    (pkg / "__init__.py").write_text("import tensorflow_is_not_installed_here\n")
    (pkg / "tflite" / "__init__.py").write_text("")
    (pkg / "tflite" / "python" / "__init__.py").write_text("")
    (pkg / "tflite" / "python" / "interpreter.py").write_text(textwrap.dedent(FAKE_INTERPRETER))
    monkeypatch.setenv("PYTHONPATH", str(tmp_path / "site"))
    monkeypatch.setenv(runners.LCE_PYTHON_ENV, sys.executable)
    monkeypatch.setattr(runners.importlib.util, "find_spec", lambda name: None)  # not importable in-process
    return tmp_path


def _model(tmp_path, name="HB1-FN", data=b"12345"):
    path = tmp_path / f"{name}.tflite"
    path.write_bytes(data)
    return str(path)


def test_worker_times_each_call_and_the_rows_say_subprocess(fake_lce_path):
    model = _model(fake_lce_path)
    res = benchmark.run_benchmark([model], backends=["lce"], batches=[1, 3], repeats=4, warmup=1,
                                  min_seconds=0.0, cold_start=False)
    rows = {r["batch"]: r for r in res.results}
    assert sorted(rows) == [1, 3]
    for batch, row in rows.items():
        assert row["backend"] == "lce" and row["lce_process"] == "subprocess"
        assert row["lce_python"] == sys.executable and row["repeats"] == 4
        assert row["lce_flags"] == {"use_indirect_bgemm": True, "use_xnnpack": True, "num_threads": 1}
        # the worker's bracket around predict: the sleep, not the pipe round trip or the print
        assert 2.0 * batch <= row["min_ms"] < 2.0 * batch + 20.0
    assert any("in a worker process" in n for n in res.notes)


def test_worker_errors_skip_the_setting_with_the_message(fake_lce_path):
    model = _model(fake_lce_path, data=b"bad")
    res = benchmark.run_benchmark([model], backends=["lce"], repeats=1, warmup=0, min_seconds=0.0,
                                  cold_start=False)
    assert res.results == []
    assert any("model identifier 'bad'" in n and "skipped" in n for n in res.notes)


def test_a_python_without_lce_means_a_note(tmp_path, monkeypatch):
    monkeypatch.setenv("PYTHONPATH", str(tmp_path))  # no larq_compute_engine there
    monkeypatch.setenv(runners.LCE_PYTHON_ENV, sys.executable)
    monkeypatch.setattr(runners.importlib.util, "find_spec", lambda name: None)
    made, notes = runners.make_runners([_model(tmp_path)], ["lce"], map_size=1, batches=[1])
    assert made == []
    assert any("did not run it" in n and "larq_compute_engine" in n for n in notes)


def test_a_worker_that_exits_is_an_error_naming_it(tmp_path):
    worker = LceWorker(sys.executable)
    worker._proc.kill()
    worker._proc.wait()
    with pytest.raises(WorkerError, match="exited"):
        worker.request({"op": "hello"}, 10.0)
    worker.close()


LCE_PYTHON = os.environ.get("HBVPR_LCE_PYTHON")


@pytest.mark.skipif(not LCE_PYTHON, reason="HBVPR_LCE_PYTHON not set: make test builds .venv-lce")
def test_real_lce_in_its_own_python_times_hb1(monkeypatch):
    from hbvpr.bench.runners.lce import resolve_tflite

    if resolve_tflite("HB1-FN") is None:
        pytest.skip("HB1-FN.tflite not found under HBVPR_MODELS")
    monkeypatch.setattr(runners.importlib.util, "find_spec", lambda name: None)
    res = benchmark.run_benchmark(["HB1-FN"], backends=["lce"], repeats=3, warmup=1, min_seconds=0.0,
                                  cold_start=False)
    assert len(res.results) == 1, res.notes
    row = res.results[0]
    assert row["lce_process"] == "subprocess" and row["repeats"] == 3
    assert row["lce_numpy"].startswith("1.") and row["lce_flags"]["use_xnnpack"] is True
    assert 0.0 < row["min_ms"] <= row["median_ms"]
