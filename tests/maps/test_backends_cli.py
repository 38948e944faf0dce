"""`--backend` on `hbvpr map query`, `map calibrate` and `loop` on nordland_sample: exact backends agree."""

from __future__ import annotations

import json
import shutil

import pytest
from maps_helpers import run_cli


def _events(path):
    return [(e["status"], e.get("id"), e.get("candidate"), e["score"]) for e in json.loads(path.read_text())["events"]]


@pytest.mark.slow
def test_query_loop_and_calibrate_agree_across_exact_backends(summer_map, sample_dir, tmp_path):
    """twostage with R = all 86 places is exact: the same top-1s, loop events and calibrated threshold."""
    tops = {}
    for backend in ("exact", "twostage"):
        q = tmp_path / f"q_{backend}.json"
        run_cli("map", "query", summer_map, sample_dir / "winter", "--k", "3", "--json", q, "-q",
                "--backend", backend, "--rerank", "86")
        tops[backend] = [[h["id"] for h in r["hits"]] for r in json.loads(q.read_text())["queries"]]
    assert len(tops["exact"]) == 33 and tops["twostage"] == tops["exact"]
    events, thresholds = {}, {}
    for backend in ("exact", "twostage"):
        copy = tmp_path / f"m_{backend}.hbmap"
        shutil.copy(summer_map, copy)
        cal = tmp_path / f"cal_{backend}.json"
        run_cli("map", "calibrate", copy, sample_dir / "winter", "--tolerance", "5", "--exclude-recent", "0",
                "--json", cal, "-q", "--backend", backend, "--rerank", "200")
        thresholds[backend] = json.loads(cal.read_text())["threshold"]
        ev = tmp_path / f"ev_{backend}.json"
        run_cli("loop", sample_dir / "winter", "--map", copy, "--exclude-recent", "0", "--json", ev, "-q",
                "--backend", backend, "--rerank", "200")
        events[backend] = _events(ev)
    assert thresholds["twostage"] == thresholds["exact"]
    assert events["twostage"] == events["exact"] and len(events["exact"]) == 33
    assert any(status == "loop" for status, *_ in events["exact"])


def test_backend_flag_rejects_a_sequence_and_unknown_names(summer_map, sample_dir, tmp_path):
    bad = run_cli("map", "query", summer_map, sample_dir / "winter", "--sequence", "3", "--backend", "twostage",
                  "-q", check=False)
    assert bad.returncode == 2 and "whole similarity rows" in bad.stderr and "Traceback" not in bad.stderr
    unknown = run_cli("loop", sample_dir / "winter", "--threshold", "0.5", "--backend", "nope", check=False)
    assert unknown.returncode == 2 and "nope" in unknown.stderr
    neg = run_cli("map", "query", summer_map, sample_dir / "winter", "--rerank", "0", "-q", check=False)
    assert neg.returncode == 2 and "--rerank must be >= 1" in neg.stderr
