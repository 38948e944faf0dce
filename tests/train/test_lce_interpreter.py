"""LCE's own interpreter (0.16, in a separate venv: its wheels need numpy < 2) runs exported models bit-exactly.

``make test`` builds ``.venv-lce`` (``make lce-venv``) and points ``HBVPR_LCE_PYTHON`` at its Python; without
it the test is skipped, except under CI, where a missing LCE is a failure.
"""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

from hbvpr.cli import main
from hbvpr.formats import load_model

LCE_PYTHON = os.environ.get("HBVPR_LCE_PYTHON")


@pytest.mark.slow
def test_lce_runs_the_authors_and_an_exported_trained_model_bit_exactly(trained_run, golden_dir, lce_model_path,
                                                                        tmp_path):
    if not LCE_PYTHON:
        if os.environ.get("CI"):
            pytest.fail("HBVPR_LCE_PYTHON is not set under CI (make test sets it)")
        pytest.skip("HBVPR_LCE_PYTHON not set: run make test (it builds .venv-lce)")
    golden = np.load(golden_dir / "lce_outputs.npz")
    x = golden["inputs_uint8"].astype(np.float32) / np.float32(255)
    np.save(tmp_path / "x.npy", x)
    trained = tmp_path / "trained.tflite"
    assert main(["export", str(trained_run / "last.pt"), "--format", "tflite", "-o", str(trained)]) == 0
    authors = lce_model_path("HB1-FN")
    subprocess.run([LCE_PYTHON, str(Path(__file__).with_name("lce_predict.py")), str(tmp_path / "x.npy"),
                    str(tmp_path / "out.npz"), str(authors), str(trained)], check=True, timeout=600,
                   capture_output=True)
    out = np.load(tmp_path / "out.npz")
    ours = np.stack([load_model(trained).forward(x[i : i + 1])[0] for i in range(len(x))])
    for t in (1, 2):
        np.testing.assert_array_equal(out[f"HB1-FN_t{t}"], golden["HB1-FN"])   # the interpreter is LCE's
        np.testing.assert_array_equal(out[f"trained_t{t}"], ours)               # our export, the new head
