"""Cold start in a fresh process: timings present and positive, torch never imported, failures reported."""

import pytest

from hbvpr.bench.coldstart import measure_cold_start


def test_cold_start_of_a_real_model(shared_env):
    cs = measure_cold_start("HB1-FN", timeout_s=300)
    assert cs.get("error") is None, cs
    for key in ("import_s", "load_s", "first_call_s"):
        assert cs[key] > 0
    assert cs["cold_start_s"] == pytest.approx(cs["import_s"] + cs["load_s"] + cs["first_call_s"])
    assert cs["process_s"] > cs["cold_start_s"]
    assert cs["torch_imported"] is False
    assert "warm" in cs["numba_cache"]


def test_cold_start_failure_is_reported_not_raised(tmp_path):
    cs = measure_cold_start(str(tmp_path / "missing.tflite"), timeout_s=120)
    assert cs["cold_start_s"] is None
    assert "missing.tflite" in cs["error"]
