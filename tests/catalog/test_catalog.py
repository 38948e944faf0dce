"""The one model list and the one resolver (hbvpr.catalog)."""

from __future__ import annotations

import pytest

from hbvpr import catalog
from hbvpr.errors import HbvprError
from hbvpr.fileio import sha256_file


def test_paper_models_and_their_upstream_files():
    assert catalog.paper_model_names() == ["HB1-FN", "HB4-FN", "HB8-FN", "HB12-FN", "HB24-FN", "HB48-FN",
                                           "FloppyNet"]
    hb12 = catalog.catalog_model("HB12-FN")
    assert (hb12.structure, hb12.depth_multiplier, hb12.file_name) == ("HB-DS", 12, "HB12-FN.tflite")
    assert hb12.upstream_path == "HB-DS/pretrained/RPI4/HB12-FN.tflite"
    fn = catalog.catalog_model("FloppyNet")
    assert fn.upstream_repo == "bferrarini/FloppyNet_TRO" and fn.upstream_path.endswith("floppyNet_places365.tflite")
    assert catalog.catalog_model("HB6-FN") is None
    assert catalog.bnn_structure("HB6-FN") == ("HB-DS", 6) and catalog.bnn_structure("VGG16") is None


def test_sha256_matches_the_shared_files(models_dir):
    sums = dict(line.split()[::-1] for line in (models_dir / "lce" / "SHA256SUMS").read_text().splitlines())
    for model in catalog.PAPER_MODELS:
        assert sums[model.file_name] == model.sha256
        assert sha256_file(catalog.resolve_model_file(model.name)) == model.sha256


def test_search_order(tmp_path, monkeypatch):
    monkeypatch.setenv("HBVPR_MODELS", str(tmp_path))
    order = catalog.model_candidates("X")
    assert order == [tmp_path / "lce" / "X.tflite", tmp_path / "X.tflite", tmp_path / "hbvpr" / "X.hbvpr",
                     tmp_path / "X.hbvpr"]
    for path in reversed(order):  # each earlier candidate wins over every later one
        path.parent.mkdir(exist_ok=True)
        path.write_bytes(b"")
        assert catalog.resolve_model_file("X") == path
    assert catalog.resolve_model_file(str(tmp_path / "X.hbvpr")) == tmp_path / "X.hbvpr"


def test_errors_name_what_was_looked_for(tmp_path, monkeypatch):
    monkeypatch.setenv("HBVPR_MODELS", str(tmp_path))
    with pytest.raises(HbvprError, match="hbvpr/HB99-FN.hbvpr"):
        catalog.resolve_model_file("HB99-FN")
    with pytest.raises(HbvprError, match="model file not found"):
        catalog.resolve_model_file(tmp_path / "gone.tflite")
    with pytest.raises(HbvprError, match="path or a model name"):
        catalog.resolve_model_file(3)
    assert catalog.find_model_file("HB99-FN") is None
