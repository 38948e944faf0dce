"""The lce backend without LCE installed: a fake ``larq_compute_engine`` package whose ``__init__`` needs
TensorFlow (as the real one does) checks the TensorFlow-free import, the flags, and the skip path."""

import sys
import textwrap

import pytest

from hbvpr.bench import benchmark, runners

FAKE_INTERPRETER = '''
import numpy as np

CALLS = []

class Interpreter:
    def __init__(self, flatbuffer_model, num_threads=1, use_reference_bconv=False,
                 use_indirect_bgemm=False, use_xnnpack=False):
        CALLS.append(dict(size=len(flatbuffer_model), num_threads=num_threads,
                          use_indirect_bgemm=use_indirect_bgemm, use_xnnpack=use_xnnpack))

    def predict(self, x):
        if FAIL:
            raise RuntimeError("Expected 618348 bytes but got 0")
        return np.zeros((len(x), 6, 6, 256), np.float32)

FAIL = False
'''


@pytest.fixture
def fake_lce(tmp_path, monkeypatch):
    pkg = tmp_path / "larq_compute_engine"
    (pkg / "tflite" / "python").mkdir(parents=True)
    (pkg / "__init__.py").write_text("import tensorflow_is_not_installed_here\n")
    (pkg / "tflite" / "__init__.py").write_text("")
    (pkg / "tflite" / "python" / "__init__.py").write_text("")
    (pkg / "tflite" / "python" / "interpreter.py").write_text(textwrap.dedent(FAKE_INTERPRETER))
    monkeypatch.syspath_prepend(str(tmp_path))
    yield pkg
    for name in [m for m in sys.modules if m.startswith("larq_compute_engine")]:
        del sys.modules[name]


def test_interpreter_imports_without_running_the_tensorflow_init(fake_lce):
    cls = runners.import_lce_interpreter()
    assert cls.__name__ == "Interpreter"
    assert "tensorflow_is_not_installed_here" not in sys.modules


def test_lce_runner_uses_fast_flags_and_threads(fake_lce, tmp_path):
    model = tmp_path / "HB12-FN.tflite"
    model.write_bytes(b"12345")
    runner = runners.LceRunner(str(model), model)
    call = runner.prepare(threads=2, batch=3)
    assert call().shape == (3, 6, 6, 256)
    calls = sys.modules["larq_compute_engine.tflite.python.interpreter"].CALLS
    assert calls[-1] == {"size": 5, "num_threads": 2, "use_indirect_bgemm": True, "use_xnnpack": True}
    assert runner.extra_fields(2, 3)["lce_flags"] == {"use_indirect_bgemm": True, "use_xnnpack": True,
                                                       "num_threads": 2}
    assert runner.model == "HB12-FN"


def test_failing_lce_is_skipped_with_a_note(fake_lce, tmp_path, monkeypatch):
    model = tmp_path / "HB1-FN.tflite"
    model.write_bytes(b"x")
    runner = runners.LceRunner(str(model), model)
    sys.modules["larq_compute_engine.tflite.python.interpreter"].FAIL = True
    monkeypatch.setattr(runners, "make_runners", lambda *a, **k: ([runner], []))
    res = benchmark.run_benchmark([str(model)], backends=["lce"], repeats=1, warmup=0, min_seconds=0.0,
                                  cold_start=False)
    assert res.results == []
    assert any("618348" in n and "skipped" in n for n in res.notes)


def test_no_lce_means_a_note(monkeypatch):
    monkeypatch.setattr(runners.importlib.util, "find_spec", lambda name: None)
    monkeypatch.delenv(runners.LCE_PYTHON_ENV, raising=False)
    made, notes = runners.make_runners(["HB1-FN"], ["lce"], map_size=1, batches=[1])
    assert made == [] and any("not importable" in n and "HBVPR_LCE_PYTHON is not set" in n for n in notes)


def test_a_missing_lce_python_means_a_note(monkeypatch, tmp_path):
    monkeypatch.setattr(runners.importlib.util, "find_spec", lambda name: None)
    monkeypatch.setenv(runners.LCE_PYTHON_ENV, str(tmp_path / "no-python"))
    made, notes = runners.make_runners(["HB1-FN"], ["lce"], map_size=1, batches=[1])
    assert made == [] and any("no-python is not a file" in n and "skipped" in n for n in notes)
