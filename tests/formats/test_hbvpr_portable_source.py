"""An exported ``.hbvpr`` stores its source's file name and sha256, not the exporting machine's path."""

from __future__ import annotations

import hashlib
import json

import numpy as np

from hbvpr.formats.hbvpr_file import portable_metadata, read_hbvpr, write_hbvpr
from hbvpr.formats.tflite_read import read_tflite


def test_export_keeps_file_name_and_sha256_only(lce_model_path, tmp_path):
    tfl = lce_model_path("HB12-FN")
    graph = read_tflite(tfl)
    assert graph.metadata["source"] == str(tfl)  # the reader knows where it read from
    out = write_hbvpr(graph, tmp_path / "hb12.hbvpr")
    with np.load(out, allow_pickle=False) as z:
        doc = json.loads(z["graph_json"].tobytes().decode())
    meta = doc["graph"]["metadata"]
    assert meta["source"] == "HB12-FN.tflite" and str(tfl.parent) not in json.dumps(doc)
    assert meta["source_sha256"] == hashlib.sha256(tfl.read_bytes()).hexdigest()
    back = read_hbvpr(out)
    assert back.metadata["source"] == "HB12-FN.tflite" and back.metadata["source_sha256"] == meta["source_sha256"]


def test_portable_metadata_cuts_any_path():
    assert portable_metadata({"source": "C:\\Users\\me\\m.tflite", "sha256": "ab"}) == \
        {"source": "m.tflite", "sha256": "ab", "source_sha256": "ab"}
    assert portable_metadata({"format": "torch"}) == {"format": "torch"}
