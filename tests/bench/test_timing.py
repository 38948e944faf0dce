"""The benchmark: timing loop, statistics, per-layer medians, ratios, and a tiny real run (no speed asserts)."""

import json

import pytest

from hbvpr.bench import benchmark, report, result, timing
from hbvpr.bench.runners import Runner
from hbvpr.cli import main
from hbvpr.errors import HbvprError


class FakeRunner(Runner):
    backend = "engine"

    def __init__(self, model="M", type_="BNN"):
        super().__init__(model)
        self.type = type_


def test_time_calls_counts_warmup_and_repeats():
    calls = []
    layers = iter(range(1000))
    t = timing.time_calls(lambda: calls.append(1), warmup=2, repeats=5, max_seconds=60,
                          layer_times=lambda: [{"name": "a", "stage": "first", "ms": float(next(layers))}])
    assert len(calls) == 7
    assert len(t.samples_ms) == 5 and all(s >= 0 for s in t.samples_ms)
    assert [lt[0]["ms"] for lt in t.layer_samples] == [0.0, 1.0, 2.0, 3.0, 4.0]
    assert t.power_w is None


def test_time_calls_stops_at_budget_but_keeps_min_repeats():
    import time

    calls = []

    def slow():
        calls.append(1)
        time.sleep(0.02)

    t = timing.time_calls(slow, warmup=0, repeats=100, max_seconds=0.001)
    assert len(t.samples_ms) == timing.MIN_REPEATS
    with pytest.raises(HbvprError, match="repeats must be >= 1"):
        timing.time_calls(slow, warmup=0, repeats=0, max_seconds=1)


def test_interleaved_rounds_and_separate_budgets():
    import time

    order = []
    fast = timing.Series(lambda: order.append("a"))
    slow = timing.Series(lambda: (order.append("b"), time.sleep(0.012)))
    out = timing.time_interleaved([fast, slow], warmup=1, repeats=6, max_seconds=0.03)
    assert order[:2] == ["a", "b"]  # warm-ups
    timed = order[2:]
    block = timing.BLOCK_CALLS
    assert block == 5
    # round-robin in blocks: one untimed cache-refill call, then up to BLOCK_CALLS timed calls
    assert timed == ["a"] * (1 + block) + ["b"] * (1 + timing.MIN_REPEATS) + ["a"] * (1 + 6 - block)
    assert len(out[0].samples_ms) == 6  # fast: all repeats
    assert len(out[1].samples_ms) == timing.MIN_REPEATS  # slow: budget spent after 3 calls (36 ms > 30 ms)


def test_min_seconds_keeps_sampling_a_fast_call_until_its_time_is_spent():
    import time

    def call():
        time.sleep(0.002)

    (t,) = timing.time_interleaved([timing.Series(call)], warmup=0, repeats=3, max_seconds=10, min_seconds=0.03)
    assert len(t.samples_ms) >= 10 and sum(t.samples_ms) >= 30  # repeats reached early, then 30 ms of calls
    assert sum(t.samples_ms) < 30 + 3 * 10  # stops within a block once the time is spent
    (t,) = timing.time_interleaved([timing.Series(call)], warmup=0, repeats=3, max_seconds=0.01, min_seconds=5)
    assert sum(t.samples_ms) < 40  # max_seconds still caps it
    (t,) = timing.time_interleaved([timing.Series(call)], warmup=0, repeats=4, max_seconds=10)
    assert len(t.samples_ms) == 4  # min_seconds defaults to 0: exactly the repeats


def test_interleaved_energy_uses_only_timed_calls():
    from hbvpr.bench.energy import choose_energy_source

    source = choose_energy_source(power_watts=2.5)
    (t,) = timing.time_interleaved([timing.Series(lambda: sum(range(1000)))], 0, 4, 10, source)
    assert t.power_w == pytest.approx(2.5)


def test_median_layers_by_hand():
    samples = [
        [{"name": "dw", "kind": "k", "stage": "first", "ms": 1.0},
         {"name": "b", "kind": "k", "stage": "rest", "variant": "avx2-nibble", "ms": 5.0}],
        [{"name": "dw", "kind": "k", "stage": "first", "ms": 3.0},
         {"name": "b", "kind": "k", "stage": "rest", "variant": "avx2-nibble", "ms": 1.0}],
        [{"name": "dw", "kind": "k", "stage": "first", "ms": 2.0},
         {"name": "b", "kind": "k", "stage": "rest", "variant": "avx2-nibble", "ms": 9.0}],
    ]
    per_layer, stages = result.median_layers(samples)
    assert [(p["name"], p["stage"], p["ms"]) for p in per_layer] == [("dw", "first", 2.0), ("b", "rest", 5.0)]
    assert "variant" not in per_layer[0] and per_layer[1]["variant"] == "avx2-nibble"
    # per call: first 1, 3, 2; rest 5, 1, 9; all 6, 4, 11; share 1/6, 3/4, 2/11
    assert stages == {"first_stage_ms": 2.0, "rest_ms": 5.0, "layers_ms": 6.0,
                      "first_stage_share": pytest.approx(2 / 11)}
    samples[1] = samples[1][::-1]
    with pytest.raises(HbvprError, match="op list"):
        result.median_layers(samples)


def test_summarize_statistics_by_hand():
    layer = lambda ms: [{"name": "c1", "kind": "conv2d", "stage": "first", "ms": ms},
                        {"name": "r", "kind": "x", "stage": "rest", "ms": 0.5}]
    t = timing.Timing([5.0, 1.0, 4.0, 2.0, 3.0], [layer(v) for v in (1.0, 0.5, 1.5, 1.0, 2.0)], power_w=10.0)
    row = result.summarize(FakeRunner(), threads=1, batch=2, timing=t)
    assert row["median_ms"] == 3.0
    assert row["p90_ms"] == pytest.approx(4.6)  # linear interpolation between 4 and 5
    assert row["p99_ms"] == pytest.approx(4.96)
    assert row["per_image_ms"] == 1.5
    assert row["images_per_s"] == pytest.approx(2000 / 3)
    # per call: first 1, .5, 1.5, 1, 2; rest .5 each; all 1.5, 1, 2, 1.5, 2.5
    assert row["first_stage_ms"] == 1.0 and row["rest_ms"] == 0.5 and row["layers_ms"] == 1.5
    assert row["first_stage_share"] == pytest.approx(2 / 3)  # shares 2/3, 1/2, 3/4, 2/3, 4/5
    assert row["energy_mj_per_image"] == pytest.approx(15.0)  # 10 W x 1.5 ms
    assert row["repeats"] == 5


def _row(model, backend, threads, batch, median_ms, type_="BNN"):
    return {"model": model, "backend": backend, "threads": threads, "batch": batch, "median_ms": median_ms,
            "type": type_}


def test_ratios_come_from_rows_of_the_run():
    res = result.BenchmarkResult(machine={}, settings={}, energy={})
    res.results = [_row("HB12-FN", "engine", 1, 1, 2.0), _row("FloppyNet", "engine", 1, 1, 4.0),
                   _row("HB12-FN", "torch_fp32", 1, 1, 12.0), _row("HB12-FN", "engine", 2, 1, 1.25),
                   _row("HOG", "describe", 1, 1, 1.0, "trainless")]
    got = {(r["description"], r["numerator"]["threads"]): r["ratio"] for r in result.compute_ratios(res)}
    assert got == {
        ("HB12-FN / FloppyNet time (engine)", 1): 0.5,
        ("torch_fp32 / engine time (HB12-FN)", 1): 6.0,
        ("1 / 2 threads time (HB12-FN, engine)", 1): 1.6,
    }


def test_bad_options_are_clear_errors():
    with pytest.raises(HbvprError, match="^models is empty"):
        benchmark.run_benchmark([])
    with pytest.raises(HbvprError, match="^unknown backends tensorrt"):
        benchmark.run_benchmark(["HB1-FN"], backends=["tensorrt"])
    with pytest.raises(HbvprError, match="^threads needs positive integers"):
        benchmark.run_benchmark(["HB1-FN"], threads=[0])
    with pytest.raises(HbvprError, match="^repeats must be >= 1"):
        benchmark.run_benchmark(["HB1-FN"], repeats=0)
    with pytest.raises(HbvprError, match="distinct"):
        benchmark.run_benchmark(["HB1-FN", "/models/HB1-FN.tflite"])


@pytest.fixture(scope="module")
def tiny_run(shared_env):
    return benchmark.run_benchmark(["HB1-FN", "FloppyNet"], threads=[1], batches=[1, 2],
                                   backends=["engine", "torch_fp32", "lce"], repeats=3, warmup=1,
                                   max_seconds=0.5, min_seconds=0.0, cold_start=False)


def test_tiny_run_rows_are_consistent(tiny_run):
    data = tiny_run.to_json()
    assert set(data) >= {"machine", "results", "cold_start", "ratios", "notes", "energy", "settings"}
    combos = {(r["model"], r["backend"], r["batch"]) for r in data["results"]}
    lce = {(m, "lce", n) for m in ("HB1-FN", "FloppyNet") for n in (1, 2)}
    assert combos - lce == {(m, b, n) for m in ("HB1-FN", "FloppyNet") for b in ("engine", "torch_fp32") for n in (1, 2)}
    # lce: timed (in-process or in $HBVPR_LCE_PYTHON's worker) or skipped with a note, not failed
    assert combos & lce == lce or (not combos & lce and any("larq_compute_engine" in n for n in data["notes"]))
    for r in data["results"]:
        if r["backend"] == "lce":
            assert r["lce_process"] in ("in-process", "subprocess") and 0 < r["min_ms"] <= r["median_ms"]
            continue
        assert set(r) >= {"model", "backend", "threads", "batch", "median_ms", "p90_ms", "images_per_s",
                          "first_stage_ms", "per_layer_ms"}
        assert 0 < r["min_ms"] <= r["median_ms"] <= r["p90_ms"] <= r["p99_ms"]
        if r["backend"] == "engine":  # the roofline: per step MACs from the graph, achieved vs ceiling
            conv = [s for s in r["roofline"] if s["name"] == "conv1"]
            assert [s["macs"] for s in conv] == ([105415200 * r["batch"]] if r["model"] == "FloppyNet" else [])
            assert all(s["fraction"] is None or s["fraction"] > 0 for s in r["roofline"])
        assert r["images_per_s"] == pytest.approx(1000 * r["batch"] / r["median_ms"])
        assert 0 < r["first_stage_ms"] <= r["median_ms"]
        assert 0 < r["first_stage_share"] < 1 and 0 < r["rest_ms"] <= r["median_ms"]
        assert r["per_layer_ms"] and all(p["ms"] >= 0 for p in r["per_layer_ms"])
        assert {p["stage"] for p in r["per_layer_ms"]} == {"first", "rest"}
        if r["backend"] == "engine":  # every engine step names its kernel variant (engine/kernels/variants.py)
            assert all(p["variant"] for p in r["per_layer_ms"])
        assert r["energy_mj_per_image"] is None or r["energy_mj_per_image"] > 0
    torch_rows = [r for r in data["results"] if r["backend"] == "torch_fp32"]
    assert all("random" in r["weights"] for r in torch_rows)
    assert set(data["machine"]["ceilings_gmacs"]) == {"float_mul_add", "float_fma", "binary_popcount", "binary_amx",
                                                      "binary_popcount_lanes", "binary_popcount_bytes",
                                                      "binary_popcount_hs", "binary_popcount_table"}
    runs = data["machine"]["ceilings_gmacs_runs"]  # calibrated before and after the timing; the higher kept
    for key, best in data["machine"]["ceilings_gmacs"].items():
        vals = [runs[w][key] for w in ("start", "end") if runs[w][key] is not None]
        assert best == (max(vals) if vals else None), key
    for r in data["results"]:  # the fractions are against the kept ceilings
        for s in r.get("roofline") or []:
            if s["fraction"] is not None:
                assert s["ceiling_gmacs"] == data["machine"]["ceilings_gmacs"][s["ceiling"]]
                assert s["fraction"] == pytest.approx(s["gmacs"] / s["ceiling_gmacs"])
    json.dumps(data, allow_nan=False)


def test_tiny_run_ratios_match_its_rows(tiny_run):
    ratios = [r for r in tiny_run.ratios if r["description"] == "HB1-FN / FloppyNet time (engine)"]
    assert len(ratios) == 2
    for r in ratios:
        a = tiny_run.find("HB1-FN", "engine", 1, r["numerator"]["batch"])
        b = tiny_run.find("FloppyNet", "engine", 1, r["denominator"]["batch"])
        assert r["ratio"] == a["median_ms"] / b["median_ms"]
    speedups = [r for r in tiny_run.ratios if r["description"].startswith("torch_fp32 / engine")]
    assert len(speedups) == 4
    text = report.format_report(tiny_run)
    assert "HB1-FN / FloppyNet time (engine), threads 1, batch 1" in text


def test_torch_fp32_twin_has_no_binary_layer():
    import torch

    from hbvpr.bench.runners import float_twin
    from hbvpr.models import create_model
    from hbvpr.nn import BinaryConv2d

    original = create_model("HB12-FN", num_classes=None).eval()
    n_binary = sum(isinstance(m, BinaryConv2d) for m in original.modules())
    twin = float_twin(create_model("HB12-FN", num_classes=None)).eval()
    assert not any(isinstance(m, BinaryConv2d) for m in twin.modules())
    convs = [m for m in twin.modules() if type(m) is torch.nn.Conv2d]
    assert len(convs) == n_binary + 1  # + the depthwise conv
    x = torch.rand(2, 3, 227, 227)
    with torch.inference_mode():
        y = twin(x)
    assert tuple(y.shape) == (2, 256, 6, 6)
    # float weights, float activations: the output is not made of small integers as a BNN's would be
    assert not torch.equal(y, y.round())


def test_cli_benchmark_writes_json(tmp_path, shared_env, capsys):
    out = tmp_path / "b.json"
    rc = main(["benchmark", "--model", "HB1-FN", "--backend", "engine", "--repeats", "2", "--warmup", "1",
               "--no-cold-start", "--json", str(out)])
    assert rc == 0
    data = json.loads(out.read_text())
    assert [r["model"] for r in data["results"]] == ["HB1-FN"]
    assert data["machine"]["cpu_model"]
    assert "median ms" in capsys.readouterr().out


def test_cli_benchmark_bad_model_is_a_clear_error(capsys, shared_env):
    assert main(["benchmark", "--model", "NoSuchNet", "--no-cold-start"]) == 2
    assert "hbvpr: error:" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["benchmark", "--model", "HB1-FN", "--threads", "0"])


def test_baselines_tiny_run(shared_env):
    res = benchmark.run_benchmark(["HOG", "CoHOG"], threads=[1], batches=[1, 2], repeats=2, warmup=1,
                                  max_seconds=0.5, min_seconds=0.0, cold_start=False, map_size=3)
    rows = {(r["model"], r["batch"]): r for r in res.results}
    assert set(rows) == {("HOG", 1), ("HOG", 2), ("CoHOG", 1), ("CoHOG", 2)}
    assert all(r["backend"] == "describe" and r["type"] == "trainless" for r in rows.values())
    cohog = rows[("CoHOG", 1)]
    assert cohog["map_size"] == 3 and cohog["match_ms_per_query"] > 0
    assert cohog["match_ms_per_pair"] == pytest.approx(cohog["match_ms_per_query"] / 3)
    assert "match_ms_per_query" not in rows[("HOG", 1)]


class RecordingRunner(Runner):
    backend = "engine"

    def __init__(self, model, runtime, log):
        super().__init__(model)
        self._runtime, self._log = runtime, log

    @property
    def runtime(self):
        return self._runtime

    def prepare(self, threads, batch):
        return lambda: self._log.append(self.model)


def test_runtimes_are_timed_one_after_another(monkeypatch):
    log = []
    made = [RecordingRunner("HB1-FN", "numba", log), RecordingRunner("FloppyNet", "numba", log),
            RecordingRunner("X", "torch", log)]
    monkeypatch.setattr(benchmark, "make_runners", lambda *a, **k: (made, []))
    monkeypatch.setattr(benchmark, "RUNTIME_SWITCH_PAUSE_S", 0.0)
    res = benchmark.run_benchmark(["HB1-FN", "FloppyNet", "X"], repeats=3, warmup=0, min_seconds=0.0,
                                  cold_start=False)
    # numba runtime: both models in blocks (1 refill + 3 timed each); then the torch runtime alone
    assert log == ["HB1-FN"] * 4 + ["FloppyNet"] * 4 + ["X"] * 3
    assert [r["model"] for r in res.results] == ["HB1-FN", "FloppyNet", "X"]
    assert res.ratios[0]["description"] == "HB1-FN / FloppyNet time (engine)"


class SettingRunner(RecordingRunner):
    """Logs (model, threads, batch); engine-like rounds: OpenMP settings (batch < threads) apart."""

    def prepare(self, threads, batch):
        return lambda: self._log.append((self.model, threads, batch))

    def setting_round(self, threads, batch):
        return "openmp" if threads > 1 and batch < threads else "plain"


def test_engine_settings_share_rounds_except_openmp_ones(monkeypatch):
    log = []
    made = [SettingRunner("HB1-FN", "numba", log), RecordingRunner("X", "torch", log)]
    monkeypatch.setattr(benchmark, "make_runners", lambda *a, **k: (made, []))
    monkeypatch.setattr(benchmark, "RUNTIME_SWITCH_PAUSE_S", 0.0)
    res = benchmark.run_benchmark(["HB1-FN", "X"], threads=[1, 2], batches=[1, 4], repeats=2, warmup=0,
                                  min_seconds=0.0, cold_start=False)
    numba = [e for e in log if isinstance(e, tuple)]
    # round 1: (1,1), (1,4), (2,4) round-robin (1 refill + 2 timed each); round 2: (2,1) alone (2 timed)
    first = [("HB1-FN", 1, 1)] * 3 + [("HB1-FN", 1, 4)] * 3 + [("HB1-FN", 2, 4)] * 3
    assert numba == first + [("HB1-FN", 2, 1)] * 2
    assert log.index(("HB1-FN", 2, 1)) > log.index("X")  # the torch runner's first setting ran in between
    assert sorted((r["model"], r["threads"], r["batch"]) for r in res.results if r["model"] == "HB1-FN") == [
        ("HB1-FN", 1, 1), ("HB1-FN", 1, 4), ("HB1-FN", 2, 1), ("HB1-FN", 2, 4)]
    assert RecordingRunner("Y", "torch", []).setting_round(1, 1) is None  # the default: on its own


def test_ceiling_warnings_are_printed_apart_from_the_notes():
    # roofline.ceiling_warnings' lines go into notes (JSON) and stand on their own in the report
    r = result.BenchmarkResult(machine={}, settings={}, energy={"note": "n/a"})
    r.notes += ["WARNING: FloppyNet step conv1 at 182.9% of its ceiling float_fma", "a note"]
    text = report.format_report(r)
    assert "\nWARNING: FloppyNet step conv1 at 182.9%" in text and "  - a note" in text and "  - WARNING" not in text
