"""Strict engine-graph validation: typed params in sane ranges, bounded tensors, finite constants."""

from __future__ import annotations

import copy
import json
import sys
from pathlib import Path

import numpy as np
import pytest

from hbvpr import limits
from hbvpr.errors import HbvprError
from hbvpr.formats.hbvpr_file import payload_sha256, read_hbvpr, write_hbvpr

sys.path.insert(0, str(Path(__file__).resolve().parent / "fuzz"))
from harness import small_graph  # noqa: E402


def _edited(graph, edit):
    g = copy.deepcopy(graph)
    edit(g)
    return g


@pytest.mark.parametrize("edit, message", [
    (lambda g: g.ops[0].params.update(stride=2), r"stride must be a pair \[h, w\] of integers in 1..16, got 2"),
    (lambda g: g.ops[0].params.update(stride=[1.0, 1]), r"stride must be a pair"),
    (lambda g: g.ops[0].params.update(stride=[40000, 40000]), r"conv1_dw.*stride .* got \[40000, 40000\]"),
    (lambda g: g.ops[0].params.update(depth_multiplier=20000), r"depth_multiplier must be an integer in 1..256"),
    (lambda g: g.ops[0].params.update(depth_multiplier=2.0), r"depth_multiplier must be an integer"),
    (lambda g: g.ops[2].params.update(pad_values=True), r"pad_values must be an integer in 0..1, got True"),
    (lambda g: g.ops[2].params.update(activation=["RELU"]), r"unsupported activation"),
    (lambda g: g.ops[3].params.update(filter=[65, 65]), r"filter must be a pair .* in 1..64"),
    (lambda g: g.ops[3].params.update(padding=None), r"padding must be SAME or VALID"),
    (lambda g: setattr(g.ops[1], "name", 7), r"kind and name must be strings"),
    (lambda g: setattr(g, "input_shape", (9.5, 9, 3)), r"height must be an integer in 1..4096, got 9.5"),
    (lambda g: setattr(g, "input_shape", (5000, 9, 3)), r"height must be an integer in 1..4096, got 5000"),
])
def test_bad_params_are_refused(edit, message):
    with pytest.raises(HbvprError, match=message):
        _edited(small_graph(), edit).validate()


@pytest.mark.parametrize("op_index, key, value", [(2, "post_multiplier", np.inf), (0, "bias", np.nan),
                                                  (4, "constant", -np.inf), (0, "weights", np.nan)])
def test_non_finite_constants_are_refused_at_load(tmp_path, op_index, key, value):
    graph = small_graph()
    graph.ops[op_index].arrays[key].flat[1] = value
    path = tmp_path / "inf.hbvpr"
    spec, arrays = graph.to_spec()  # write_hbvpr validates, so build the file as an attacker would
    _write_raw(path, spec, arrays)
    name = graph.ops[op_index].name
    with pytest.raises(HbvprError, match=rf"inf.hbvpr.*op '{name}'.*array '{key}' holds 1 non-finite value"):
        read_hbvpr(path)


def test_tensor_bytes_are_bounded():
    graph = small_graph()
    graph.validate()
    try:
        limits.set_limits(max_tensor_bytes=4000)  # the 9x9x6 depthwise output needs 1944 B; padded copies more
        with pytest.raises(HbvprError, match=r"above the limit of 3\.9 KiB \(max_tensor_bytes"):
            graph.validate()
    finally:
        limits.reset_limits()


def _write_raw(path: Path, spec: dict, arrays: dict, tamper=None) -> None:
    entries = list(arrays.items())
    document = {"format": "hbvpr", "format_version": 1, "graph": spec,
                "arrays": [{"key": k, "member": f"a{i}", "dtype": a.dtype.str, "shape": list(a.shape)}
                           for i, (k, a) in enumerate(entries)],
                "payload_sha256": payload_sha256(entries)}
    if tamper:
        tamper(document)
    members = {f"a{i}": a for i, (_, a) in enumerate(entries)}
    members["graph_json"] = np.frombuffer(json.dumps(document).encode(), np.uint8)
    with open(path, "wb") as fh:
        np.savez(fh, **members)


@pytest.mark.parametrize("tamper, message", [
    (lambda d: d["graph"].update(input_shape=[227.9, 227, 3]), r"input_shape must be a list of integers"),
    (lambda d: d["graph"].update(input_shape=[float("inf"), 9, 3]), r"non-finite number Infinity"),
    (lambda d: d["graph"]["ops"][0].update(name=["x"]), r"kind and name must be strings"),
    (lambda d: d["graph"]["ops"][0]["params"].update(stride=1), r"stride must be a pair"),
    (lambda d: d["graph"]["ops"][3]["params"].update(filter=2), r"filter must be a pair"),
    (lambda d: d["graph"].update(metadata=json.loads("[" * 200 + "]" * 200)), r"nests deeper than 32 levels"),
    (lambda d: d["graph"].update(ops={}), r"'ops' list"),
    (lambda d: d.update(arrays=[7]), r"malformed 'arrays' entry"),
])
def test_edited_graph_json_with_recomputed_checksum(tmp_path, tamper, message):
    spec, arrays = small_graph().to_spec()
    path = tmp_path / "edited.hbvpr"
    _write_raw(path, spec, arrays, tamper)
    with pytest.raises(HbvprError, match=rf"edited.hbvpr.*{message}"):
        read_hbvpr(path)


def test_deeply_nested_json_is_an_error_not_a_recursion_crash(tmp_path):
    spec, arrays = small_graph().to_spec()
    path = tmp_path / "deep.hbvpr"
    _write_raw(path, spec, arrays)
    with np.load(path) as z:
        members = {k: z[k] for k in z.files}
    text = members["graph_json"].tobytes().decode()
    text = text.replace('"metadata": {', '"metadata": {"deep": ' + "[" * 100000 + "]" * 100000 + ", ", 1)
    members["graph_json"] = np.frombuffer(text.encode(), np.uint8)
    with open(path, "wb") as fh:
        np.savez(fh, **members)
    with pytest.raises(HbvprError, match="deep.hbvpr.*nests deeper than 32 levels"):
        read_hbvpr(path)


def test_valid_graph_still_roundtrips(tmp_path):
    path = write_hbvpr(small_graph(), tmp_path / "ok.hbvpr")
    assert [op.kind for op in read_hbvpr(path).ops] == [op.kind for op in small_graph().ops]
