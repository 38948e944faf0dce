"""``hbvpr map publish`` to the embedded Milvus server, then ``map query``, ``loop`` and ``map calibrate`` with
``--backend milvus`` against ``exact`` on nordland_sample (summer map, winter queries, HB12-FN); the token
(a recognisable password) appears in no output, JSON or map file."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from maps_helpers import run_cli, synthetic_map
from milvus_fixture import SECRET

from hbvpr import cli
from hbvpr.errors import HbvprError
from hbvpr.maps.backends.milvus import MilvusBackend
from hbvpr.maps.backends.remote_view import RemoteMapView
from hbvpr.maps.map import Map


@pytest.fixture(scope="module")
def published(milvus_server, summer_map, tmp_path_factory):
    """The summer map published as collection ``nordland_summer``; (map path, uri, publish process, json)."""
    out = tmp_path_factory.mktemp("publish") / "publish.json"
    proc = run_cli("map", "publish", summer_map, "--milvus-uri", milvus_server.uri, "--collection",
                   "nordland_summer", "--json", out)
    return summer_map, milvus_server.uri, proc, out


class _Run:
    """An in-process ``hbvpr`` run: ``returncode``, ``stdout``, ``stderr`` (one process: the engine loads once)."""

    def __init__(self, capfd, *args, check=True):
        capfd.readouterr()
        self.returncode = cli.main([str(a) for a in args])
        self.stdout, self.stderr = capfd.readouterr()
        if check:
            assert self.returncode == 0, self.stderr


def _milvus(uri):
    return ["--backend", "milvus", "--milvus-uri", uri, "--collection", "nordland_summer"]


def _no_secret(*texts):
    for text in texts:
        assert SECRET not in (text if isinstance(text, str) else text.decode("latin-1"))


def test_publish_then_query_equals_exact(published, sample_dir, tmp_path, capfd):
    summer, uri, proc, info_json = published
    info = json.loads(info_json.read_text())
    assert (info["places"], info["n"], info["index_type"]) == (86, 86, "BIN_FLAT")
    assert info["collection"] == "nordland_summer"
    exact = _Run(capfd, "map", "query", summer, sample_dir / "winter", "--json", tmp_path / "exact.json", "-q")
    remote = _Run(capfd, "map", "query", summer, sample_dir / "winter", *_milvus(uri), "--json",
                  tmp_path / "milvus.json", "-q")
    want = json.loads((tmp_path / "exact.json").read_text())["queries"]
    got = json.loads((tmp_path / "milvus.json").read_text())["queries"]
    assert len(got) == len(want) == 33
    top1 = [q["hits"][0]["id"] for q in got]
    assert top1 == [q["hits"][0]["id"] for q in want]
    for g, w in zip(got, want):  # all 5 hits: same ids, scores and metadata (the metadata from the collection)
        assert [(h["id"], h["score"], h["path"]) for h in g["hits"]] == \
            [(h["id"], h["score"], h["path"]) for h in w["hits"]]
    _no_secret(proc.stdout, proc.stderr, exact.stderr, remote.stdout, remote.stderr, info_json.read_text(),
               (tmp_path / "milvus.json").read_text(), summer.read_bytes())


def _events(path):
    data = json.loads(path.read_text())
    for e in data["events"]:
        e.pop("latency_ms")
    return data["summary"], data["events"]


@pytest.mark.parametrize("extra", [[], ["--sequence", "3"]], ids=["single", "sequence3"])
def test_loop_events_equal_exact(published, sample_dir, tmp_path, capfd, extra):
    summer, uri, _, _ = published
    args = ["loop", sample_dir / "winter", "--map", summer, "--threshold", "0.2", "--exclude-recent", "5", *extra]
    exact = _Run(capfd, *args, "--json", tmp_path / "exact.json", "-q")
    remote = _Run(capfd, *args, *_milvus(uri), "--json", tmp_path / "milvus.json", "-q")
    assert _events(tmp_path / "milvus.json") == _events(tmp_path / "exact.json")
    statuses = {e["status"] for e in _events(tmp_path / "exact.json")[1]}
    assert "loop" in statuses  # the comparison covers real loop closures
    assert remote.stdout == exact.stdout
    _no_secret(remote.stdout, remote.stderr, (tmp_path / "milvus.json").read_text())


def test_calibrate_equals_exact(published, sample_dir, tmp_path, capfd):
    summer, uri, _, _ = published
    for name in ("exact", "milvus"):
        shutil.copy(summer, tmp_path / f"{name}.hbmap")
    args = [sample_dir / "winter", "--tolerance", "5", "--exclude-recent", "0"]
    _Run(capfd, "map", "calibrate", tmp_path / "exact.hbmap", *args, "--json", tmp_path / "exact.json", "-q")
    remote = _Run(capfd, "map", "calibrate", tmp_path / "milvus.hbmap", *args, *_milvus(uri), "--json",
                     tmp_path / "milvus.json", "-q")
    want = json.loads((tmp_path / "exact.json").read_text())
    assert json.loads((tmp_path / "milvus.json").read_text()) == want and want["correct"] > 0
    assert Map.open(tmp_path / "milvus.hbmap").threshold == Map.open(tmp_path / "exact.hbmap").threshold
    _no_secret(remote.stdout, remote.stderr, (tmp_path / "milvus.hbmap").read_bytes())


def test_cli_errors_name_the_uri_not_the_token(published, sample_dir, capfd):
    summer, uri, _, _ = published
    proc = _Run(capfd, "map", "query", summer, sample_dir / "winter", "--backend", "milvus", "--milvus-uri",
                   "http://127.0.0.1:1", "--collection", "nordland_summer", "-q", check=False)
    assert proc.returncode == 2 and "hbvpr: error: " in proc.stderr and "127.0.0.1:1" in proc.stderr
    assert "Traceback" not in proc.stderr
    proc = _Run(capfd, "map", "publish", summer, "--milvus-uri", uri, "--collection", "nordland_summer", check=False)
    assert proc.returncode == 2 and "--replace" in proc.stderr
    proc = _Run(capfd, "map", "query", summer, sample_dir / "winter", "--backend", "milvus", "--milvus-uri",
                   f"http://u:{SECRET}@127.0.0.1:1", "--collection", "c", check=False)
    assert proc.returncode == 2 and "HBVPR_MILVUS_TOKEN" in proc.stderr
    _no_secret(proc.stdout, proc.stderr)


def test_a_map_of_another_network_cannot_use_the_collection(published):
    summer, uri, _, _ = published
    other = synthetic_map(86)
    with pytest.raises(HbvprError, match="was built with model"):
        RemoteMapView(other, MilvusBackend(9216, uri=uri, collection="nordland_summer"))
    view = RemoteMapView(Map.open(summer), MilvusBackend(9216, uri=uri, collection="nordland_summer"), growing=True)
    codes = Map.open(summer).codes(np.arange(86))
    assert len(view) == 86 and view.search_bits(codes[:3], 1)[1][:, 0].tolist() == [0, 1, 2]
