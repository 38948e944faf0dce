"""The .hbvpr file: lossless round trip, documented layout, and clear errors for bad files."""

import json

import numpy as np
import pytest

from hbvpr.ir import EngineGraph, Op
from hbvpr.engine.packing import pack_signs
from hbvpr.errors import HbvprError
from hbvpr.formats.hbvpr_file import FORMAT_VERSION, payload_sha256, read_hbvpr, write_hbvpr


def _small_graph() -> EngineGraph:
    rng = np.random.default_rng(0)
    ops = [
        Op("depthwise_conv2d", "conv1_dw", "first", {"stride": [1, 1], "padding": "VALID",
                                                      "depth_multiplier": 2},
           {"weights": rng.standard_normal((3, 3, 6)).astype(np.float32),
            "bias": rng.standard_normal(6).astype(np.float32)}),
        Op("quantize", "conv1_sign", "first"),
        Op("bconv2d", "conv1", "first", {"channels_in": 6, "stride": [1, 1], "padding": "VALID",
                                         "pad_values": 0, "activation": "NONE"},
           {"filter_bits": pack_signs(rng.standard_normal((40, 1, 1, 6))),
            "post_multiplier": np.ones(40, np.float32), "post_bias": np.zeros(40, np.float32)}),
        Op("max_pool2d", "pool1", "rest", {"filter": [2, 2], "stride": [2, 2], "padding": "VALID"}),
        Op("mul", "bn2_mul", "rest", {}, {"constant": rng.random(40).astype(np.float32)}),
        Op("add", "bn2_add", "rest", {}, {"constant": rng.standard_normal(40).astype(np.float32)}),
    ]
    return EngineGraph("tiny", (8, 8, 3), ops, {"format": "test", "note": "ünïcode ok"})


def _assert_same(a: EngineGraph, b: EngineGraph) -> None:
    """b was written from a: equal, except that the file keeps only the source's name (portable_metadata)."""
    from hbvpr.formats.hbvpr_file import portable_metadata

    assert (a.name, tuple(a.input_shape), portable_metadata(a.metadata)) == (b.name, tuple(b.input_shape), b.metadata)
    assert len(a.ops) == len(b.ops)
    for x, y in zip(a.ops, b.ops):
        assert (x.kind, x.name, x.stage, x.params) == (y.kind, y.name, y.stage, y.params)
        assert sorted(x.arrays) == sorted(y.arrays)
        for key in x.arrays:
            assert x.arrays[key].dtype == y.arrays[key].dtype
            np.testing.assert_array_equal(x.arrays[key], y.arrays[key])


@pytest.fixture()
def written(tmp_path):
    path = tmp_path / "tiny.hbvpr"
    write_hbvpr(_small_graph(), path)
    return path


def _members(path) -> dict:
    with np.load(path, allow_pickle=False) as npz:
        return {key: npz[key] for key in npz.files}


def _write_members(path, members: dict) -> None:
    with open(path, "wb") as fh:
        np.savez(fh, **members)


def _document(members: dict) -> dict:
    return json.loads(members["graph_json"].tobytes().decode("utf-8"))


def _with_document(members: dict, document: dict) -> dict:
    out = dict(members)
    out["graph_json"] = np.frombuffer(json.dumps(document).encode("utf-8"), np.uint8)
    return out


def test_round_trip_is_lossless(written):
    _assert_same(_small_graph(), read_hbvpr(written))


def test_round_trip_of_authors_model(tmp_path, lce_model_path):
    from hbvpr.formats.tflite_read import read_tflite

    graph = read_tflite(lce_model_path("HB12-FN"))
    path = write_hbvpr(graph, tmp_path / "hb12.hbvpr")
    back = read_hbvpr(path)
    _assert_same(graph, back)
    assert back.metadata["source"] == "HB12-FN.tflite" and back.metadata["source_sha256"] == graph.metadata["sha256"]


def test_layout_is_plain_npz_with_versioned_checksummed_json(written):
    members = _members(written)
    document = _document(members)
    assert document["format"] == "hbvpr" and document["format_version"] == FORMAT_VERSION == 1
    entries = [(item["key"], members[item["member"]]) for item in document["arrays"]]
    assert sorted(key for key, _ in entries) == ["0/bias", "0/weights", "2/filter_bits",
                                           "2/post_bias", "2/post_multiplier", "4/constant",
                                           "5/constant"]
    assert document["payload_sha256"] == payload_sha256(entries)
    assert [op["kind"] for op in document["graph"]["ops"]][:3] == [
        "depthwise_conv2d", "quantize", "bconv2d"]


@pytest.mark.parametrize("keep", [0, 10, 100, 0.5, -22, -1])
def test_truncated_file_is_rejected(written, keep):
    data = written.read_bytes()
    cut = int(len(data) * keep) if isinstance(keep, float) else keep % len(data)
    written.write_bytes(data[:cut])
    with pytest.raises(HbvprError, match=r"not a valid \.hbvpr file|cannot read model file"):
        read_hbvpr(written)


def test_random_bytes_are_rejected(tmp_path):
    path = tmp_path / "noise.hbvpr"
    path.write_bytes(np.random.default_rng(1).integers(0, 256, 5000, dtype=np.uint8).tobytes())
    with pytest.raises(HbvprError, match="noise.hbvpr"):
        read_hbvpr(path)


@pytest.mark.parametrize("position", [0.2, 0.35, 0.5, 0.65, 0.8])
def test_flipped_byte_is_rejected(written, position):
    data = bytearray(written.read_bytes())
    data[int(len(data) * position)] ^= 0x5A
    written.write_bytes(bytes(data))
    with pytest.raises(HbvprError, match="tiny.hbvpr"):
        read_hbvpr(written)


def test_tampered_array_fails_the_checksum(written):
    members = _members(written)
    document = _document(members)
    member = next(i["member"] for i in document["arrays"] if i["key"] == "4/constant")
    members[member] = members[member] + np.float32(1.0)  # a valid zip, a different payload
    _write_members(written, members)
    with pytest.raises(HbvprError, match="sha256 mismatch"):
        read_hbvpr(written)


def test_other_version_is_rejected(written):
    members = _members(written)
    document = _document(members)
    document["format_version"] = 2
    _write_members(written, _with_document(members, document))
    with pytest.raises(HbvprError, match="format version 2; this hbvpr reads version 1"):
        read_hbvpr(written)


def test_missing_graph_or_tag_or_array(written):
    members = _members(written)
    document = _document(members)
    _write_members(written, {k: v for k, v in members.items() if k != "graph_json"})
    with pytest.raises(HbvprError, match="no 'graph_json' entry"):
        read_hbvpr(written)
    _write_members(written, _with_document(members, dict(document, format="other")))
    with pytest.raises(HbvprError, match="format tag"):
        read_hbvpr(written)
    missing = document["arrays"][0]["member"]
    _write_members(written, {k: v for k, v in members.items() if k != missing})
    with pytest.raises(HbvprError, match="is missing"):
        read_hbvpr(written)


def test_dtype_mismatch_and_pickled_objects_are_rejected(written):
    members = _members(written)
    document = _document(members)
    member = document["arrays"][0]["member"]
    _write_members(written, dict(members, **{member: members[member].astype(np.float64)}))
    with pytest.raises(HbvprError, match="the graph says <f4"):
        read_hbvpr(written)
    objects = np.empty(2, dtype=object)
    objects[:] = [{"a": 1}, None]
    _write_members(written, dict(members, **{member: objects}))
    with pytest.raises(HbvprError, match=r"not a valid \.hbvpr file|cannot read model file"):
        read_hbvpr(written)


def test_invalid_graph_with_valid_checksum_is_rejected(written):
    members = _members(written)
    document = _document(members)
    document["graph"]["ops"][0]["kind"] = "softmax"
    _write_members(written, _with_document(members, document))
    with pytest.raises(HbvprError, match="unsupported op kind"):
        read_hbvpr(written)


def test_missing_file_and_unwritable_path(tmp_path):
    with pytest.raises(HbvprError, match="does not exist"):
        read_hbvpr(tmp_path / "none.hbvpr")
    with pytest.raises(HbvprError, match="cannot write model file"):
        write_hbvpr(_small_graph(), tmp_path / "no" / "dir" / "x.hbvpr")
    bad = _small_graph()
    bad.metadata["when"] = object()
    with pytest.raises(HbvprError, match="JSON"):
        write_hbvpr(bad, tmp_path / "x.hbvpr")
    assert not (tmp_path / "x.hbvpr").exists()
