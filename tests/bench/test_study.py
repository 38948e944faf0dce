"""The study: its numbers are the complexity / benchmark / evaluate results for the same inputs."""

import json

import pytest

from hbvpr.bench.published import PUBLISHED
from hbvpr.bench.study import build_rows, run_study, summarize_study
from hbvpr.bench.study_report import fmt, fmt_pct, millions
from hbvpr.bench.result import BenchmarkResult
from hbvpr.cli import main
from hbvpr.cli.complexity import complexity_report
from hbvpr.vpr.evaluate import evaluate

MODELS = ["HB1-FN", "HB12-FN", "FloppyNet"]
METRICS = ("tp_pct", "ep", "auc", "p_r0", "r_p100", "recall_at", "n_ref", "n_query", "pr_curve")


@pytest.fixture(scope="module")
def study(tmp_path_factory, shared_env):
    out = tmp_path_factory.mktemp("study")
    result = run_study("nordland_sample", out / "report", models=MODELS, threads=[1], power_watts=5.0,
                       repeats=3, warmup=1, max_seconds=0.3)
    direct = evaluate(methods=MODELS, dataset="nordland_sample", progress=False, use_cache=False)
    return result, out / "report", direct


def test_study_writes_every_file(study):
    _, out, _ = study
    for name in ("report.md", "study.json", "ep_vs_time.png", "layer_time.png", "pr_curves.png", "roofline.png"):
        assert (out / name).stat().st_size > 0, name
    for png in out.glob("*.png"):
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_complexity_equals_the_complexity_command(study):
    result, out, _ = study
    _, command_json = complexity_report(MODELS)
    saved = json.loads((out / "study.json").read_text())
    for model in MODELS:
        entry = dict(saved["complexity"][model])
        assert entry.pop("model") == model
        assert entry == command_json[model]
        row = next(r for r in saved["rows"] if r["model"] == model)
        for key in ("params_32", "params_1", "macs_32", "macs_1"):
            assert row[key] == command_json[model]["first_stage"][key]


def test_metrics_equal_a_direct_evaluate_call(study):
    result, out, direct = study
    saved = json.loads((out / "study.json").read_text())
    for model in MODELS:
        want = next(r for r in direct if r["method"] == model)
        got = next(r for r in saved["evaluation"] if r["method"] == model)
        assert {k: got[k] for k in METRICS} == {k: want[k] for k in METRICS}
        row = next(r for r in saved["rows"] if r["model"] == model)
        assert (row["ep"], row["auc"], row["tp_pct"]) == (want["ep"], want["auc"], want["tp_pct"])


def test_times_are_those_of_the_benchmark_result(study):
    result, out, _ = study
    saved = json.loads((out / "study.json").read_text())
    assert saved["benchmark"]["results"] == json.loads(json.dumps(result.benchmark.to_json()["results"]))
    for row in saved["rows"]:
        b = result.benchmark.find(row["model"], "engine", 1, 1)
        assert row["total_ms_1t"] == b["median_ms"]
        assert row["first_ms_1t"] == b["first_stage_ms"]
        assert row["first_share_1t"] == b["first_stage_share"]
        assert row["rest_ms_1t"] == b["rest_ms"]
        # --power-watts 5: E_i = 5 W x T_i
        assert row["energy_mj_1t"] == pytest.approx(5.0 * b["median_ms"])
    assert saved["energy"]["source"] == "power_watts"
    ratio = saved["summary"]["time_ratio"]["1t"]["HB12-FN"]
    assert ratio == result.benchmark.find("HB12-FN", "engine", 1, 1)["median_ms"] / \
        result.benchmark.find("FloppyNet", "engine", 1, 1)["median_ms"]


def test_report_prints_the_same_numbers(study):
    result, out, _ = study
    report = (out / "report.md").read_text()
    for row in result.rows:
        line = next(l for l in report.splitlines() if l.startswith("| ") and f"| {row['model']} |" in l)
        for cell in (fmt(row["params_32"], "d"), millions(row["macs_32"]),
                         fmt(row["total_ms_1t"], ".3f") + (" (UNSTABLE)" if row["unstable_1t"] else ""),
                     fmt(row["first_ms_1t"], ".3f"), fmt_pct(row["first_share_1t"]),
                     fmt(row["energy_mj_1t"], ".3f"), fmt(row["ep"], ".3f"), fmt(row["auc"], ".3f"),
                     fmt(row["tp_pct"], ".1f")):
            assert f"| {cell} |" in line, (cell, line)
    ratio = result.summary["time_ratio"]["1t"]["HB12-FN"]
    if "HB12-FN" in result.summary["time_ratio_unstable"]["1t"]:  # this busy run: flagged, not headlined
        assert f"HB12-FN / FloppyNet time, 1 thread(s), batch 1: {ratio:.3f}, **FLAGGED" in report
    else:
        assert f"Measured HB12-FN / FloppyNet time, 1 thread(s), batch 1: **{ratio:.3f}**" in report
    assert "published values" in report and "9.1 ms / FloppyNet 18.2 ms = 50%" in report
    assert "power_watts" in report
    for model in MODELS:
        assert f"- {model}: first stage takes" in report


def test_rows_and_summary_by_hand():
    bench = BenchmarkResult(machine={}, settings={}, energy={})
    bench.results = [
        {"model": "HB12-FN", "backend": "engine", "threads": 1, "batch": 1, "median_ms": 2.0,
         "first_stage_ms": 0.5, "rest_ms": 1.5, "first_stage_share": 0.25, "energy_mj_per_image": None,
         "power_w": None},
        {"model": "FloppyNet", "backend": "engine", "threads": 1, "batch": 1, "median_ms": 4.0,
         "first_stage_ms": 3.0, "rest_ms": 1.0, "first_stage_share": 0.75, "energy_mj_per_image": None,
         "power_w": None},
    ]
    evaluation = [{"method": "HB12-FN", "ep": 0.6, "auc": 0.9, "tp_pct": 90.0, "p_r0": 0.2, "r_p100": 0.1,
                   "describe_ms": 1.0}]
    rows = build_rows(["HB12-FN", "FloppyNet"], [1], {"HB12-FN": None, "FloppyNet": None}, bench, evaluation)
    assert rows[0]["structure"] == "HB-DS" and rows[0]["d"] == 12 and rows[1]["d"] is None
    assert rows[0]["ep"] == 0.6 and rows[1]["ep"] is None
    assert (rows[0]["first_ms_1t"], rows[0]["rest_ms_1t"], rows[0]["total_ms_1t"]) == (0.5, 1.5, 2.0)
    assert rows[0]["published"] == PUBLISHED["HB12-FN"]
    summary = summarize_study(rows, [1])
    assert summary["time_ratio"]["1t"] == {"HB12-FN": 0.5}
    assert summary["share_below_reference_1t"] == {"HB12-FN": True}


def test_study_bad_dataset_fails_fast(tmp_path, capsys, shared_env):
    assert main(["study", "--dataset", "no_such_set", "--out", str(tmp_path / "r")]) == 2
    assert "no_such_set" in capsys.readouterr().err
    assert not (tmp_path / "r" / "report.md").exists()


def test_unstable_samples_are_flagged_in_table_json_and_report_and_never_headlined(study, tmp_path):
    import copy

    from hbvpr.bench.report import format_report
    from hbvpr.bench.result import compute_ratios, summarize
    from hbvpr.bench.study_report import write_report
    from hbvpr.bench.timing import Timing

    result, _, _ = study
    bench = copy.deepcopy(result.benchmark)
    for r in bench.results:  # start from a steady run (this shared test machine may be busy)
        r["unstable"] = False

    from hbvpr.bench.runners import Runner as BaseRunner

    class Runner(BaseRunner):
        backend = "engine"

        def __init__(self):
            super().__init__("HB12-FN")

    # injected samples: median 1 ms, but a tail of 3 ms calls (p90/median = 3)
    unstable = summarize(Runner(), 1, 1, Timing([1.0] * 8 + [3.0] * 4, [], None))
    steady = summarize(Runner(), 1, 1, Timing([1.0] * 10 + [1.1] * 2, [], None))
    assert unstable["unstable"] and unstable["p90_over_median"] == pytest.approx(3.0)
    assert not steady["unstable"]
    bench.results = [unstable if (r["model"], r["backend"], r["threads"], r["batch"]) == ("HB12-FN", "engine", 1, 1)
                     else r for r in bench.results]
    bench.ratios = compute_ratios(bench)
    text = format_report(bench)
    assert any(line.startswith("HB12-FN ") and line.endswith("UNSTABLE") for line in text.splitlines())
    assert "UNSTABLE: 1 setting(s)" in text
    assert any("HB12-FN / FloppyNet" in r["description"] and r["unstable"] for r in bench.ratios)

    def study_with(benchmark):
        out = copy.deepcopy(result)
        out.benchmark = benchmark
        out.rows = build_rows(out.models, out.threads, out.complexity, benchmark, out.evaluation)
        out.summary = summarize_study(out.rows, out.threads)
        return out

    steady_bench = copy.deepcopy(bench)
    steady_bench.results = [dict(r, unstable=False) for r in bench.results]
    flagged = study_with(bench)
    assert flagged.summary["time_ratio_unstable"]["1t"] == ["HB12-FN"]
    report = write_report(flagged, tmp_path).read_text()
    row = next(line for line in report.splitlines() if line.startswith("| HB-DS | 12 |"))
    assert "(UNSTABLE)" in row
    ratio_line = next(line for line in report.splitlines() if "HB12-FN / FloppyNet time, 1 thread(s)" in line)
    assert "FLAGGED: unstable samples" in ratio_line and "**0." not in ratio_line
    # the unflagged study headlines its ratio in bold
    (tmp_path / "plain").mkdir()
    plain = write_report(study_with(steady_bench), tmp_path / "plain").read_text()
    assert not any(line.startswith("| ") and "(UNSTABLE)" in line for line in plain.splitlines())
    assert "Measured HB12-FN / FloppyNet time, 1 thread(s), batch 1: **" in plain
