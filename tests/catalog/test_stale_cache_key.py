"""Regression (issue 13): a model found by name must carry its file's sha256 in every cache key.

With the only copy of a model at ``$HBVPR_MODELS/hbvpr/HB1-FN.hbvpr`` the engine found it but ``vpr``
did not, so ``get_describer("HB1-FN").cache_key()`` had ``weights_sha256: None`` and a re-exported
model saved under the same name was served the old model's cached descriptors.
"""

from __future__ import annotations

import numpy as np

from hbvpr.fileio import sha256_file
from hbvpr.formats import load_model
from hbvpr.formats.hbvpr_file import write_hbvpr
from hbvpr.formats.tflite_read import read_tflite
from hbvpr.vpr.describers import get_describer


def _export(graph, path, scale: float):
    """Write ``graph`` to ``path`` with its last ``mul`` constant scaled (a "re-trained" model)."""
    mul = [op for op in graph.ops if op.kind == "mul"][-1]
    mul.arrays["constant"] = (mul.arrays["constant"] * np.float32(scale)).astype(np.float32)
    return write_hbvpr(graph, path)


def test_cache_key_has_sha256_of_model_under_models_hbvpr(models_dir, tmp_path, monkeypatch):
    graph = read_tflite(models_dir / "lce" / "HB1-FN.tflite")
    (tmp_path / "hbvpr").mkdir()
    path = _export(graph, tmp_path / "hbvpr" / "HB1-FN.hbvpr", 1.0)
    monkeypatch.setenv("HBVPR_MODELS", str(tmp_path))

    first = get_describer("HB1-FN", threads=1).cache_key()
    assert first["weights_sha256"] == sha256_file(path)

    _export(graph, path, 0.5)  # re-exported under the same name
    second = get_describer("HB1-FN", threads=1).cache_key()
    assert second["weights_sha256"] == sha256_file(path)
    assert second != first


def test_engine_model_cache_key_is_the_loaded_files_sha256(models_dir, tmp_path, monkeypatch):
    # a .hbvpr exported from a .tflite stores the source's sha256 in its metadata; the loader replaces it
    graph = read_tflite(models_dir / "lce" / "HB1-FN.tflite")
    path = _export(graph, tmp_path / "HB1-FN.hbvpr", 0.5)
    monkeypatch.setenv("HBVPR_MODELS", str(tmp_path))
    assert load_model("HB1-FN").cache_key()["weights_sha256"] == sha256_file(path) != graph.metadata["sha256"]
