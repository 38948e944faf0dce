"""Honest labels: random weights are marked in the table, JSON, plots and benchmark output; exported files
are labelled by file name with extension."""

from __future__ import annotations

import json

import pytest

from hbvpr.cli import main


@pytest.mark.slow
def test_random_weights_are_marked_in_table_json_and_plot(small_folders, cache_env, tmp_path, capsys, monkeypatch):
    import hbvpr.vpr.plots as plots

    drawn = []
    monkeypatch.setattr(plots, "plot_pr_curves", lambda curves, out: drawn.extend(
        label for items in curves.values() for label, _, _ in items))
    ref, query = small_folders
    out_json = tmp_path / "out" / "r.json"
    code = main(["evaluate", "--method", "AlexNet,HOG", "--allow-random-weights", "--ref", str(ref), "--query",
                 str(query), "--tolerance", "1", "--json", str(out_json), "--plot", str(tmp_path / "plots"), "-q",
                 "--per-query", str(tmp_path / "pq.csv")])
    assert code == 0
    table = capsys.readouterr().out
    rows = [line for line in table.splitlines() if line.startswith(("AlexNet", "HOG"))]
    assert rows[0].startswith("AlexNet (random weights) ") and rows[1].startswith("HOG ")
    # no line of the output shows AlexNet's accuracy without the mark
    assert all("(random weights)" in line for line in table.splitlines() if "AlexNet" in line)
    results = json.loads(out_json.read_text())["results"]
    assert [r["weights"] for r in results] == ["random", None]
    assert drawn == ["AlexNet (random weights)", "HOG"]
    methods = {line.split(",")[0] for line in (tmp_path / "pq.csv").read_text().splitlines()[1:]}
    assert methods == {"AlexNet (random weights)", "HOG"}


def test_result_label_marks_random_weights_and_binary():
    from hbvpr.vpr.evaluate import result_label

    assert result_label({"method": "AlexNet", "weights": "random"}) == "AlexNet (random weights)"
    assert result_label({"method": "HB12-FN", "weights": "pretrained", "similarity": "hamming"}) == "HB12-FN (binary)"


def test_benchmark_report_names_the_random_weight_rows():
    from hbvpr.bench.report import format_report
    from hbvpr.bench.result import BenchmarkResult

    row = {"model": "AlexNet", "backend": "torch", "type": "CNN", "threads": 1, "batch": 1, "median_ms": 5.0,
           "p90_ms": 6.0, "per_image_ms": 5.0, "images_per_s": 200.0, "weights": "random (latency does not depend "
           "on weight values)"}
    engine = dict(row, model="HB12-FN", backend="engine", type="BNN", weights="pretrained")
    text = format_report(BenchmarkResult({}, {}, {"note": "n/a"}, [engine, row]))
    assert "Random weights (timing only" in text and "AlexNet (torch)" in text and "HB12-FN (engine)" not in text


def test_exported_files_are_labelled_by_file_name_with_extension(tmp_path, lce_model_path, small_folders,
                                                                 cache_env):
    from hbvpr.formats.hbvpr_file import write_hbvpr
    from hbvpr.formats.tflite_read import read_tflite
    from hbvpr.vpr.evaluate import evaluate

    tfl = tmp_path / "hb12.tflite"
    tfl.write_bytes(lce_model_path("HB1-FN").read_bytes())
    write_hbvpr(read_tflite(tfl), tmp_path / "hb12.hbvpr")
    ref, query = small_folders
    results = evaluate([str(tfl), str(tmp_path / "hb12.hbvpr")], ref=ref, query=query, tolerance=1, progress=False)
    assert [r["method"] for r in results] == ["hb12.tflite", "hb12.hbvpr"]  # two results, never merged
    assert results[0]["tp_pct"] == results[1]["tp_pct"]  # the same network in two files


def test_outputs_are_validated_before_work_and_parent_folders_created(tmp_path, capsys, monkeypatch):
    import hbvpr.vpr.evaluate as ev

    def no_work(*args, **kwargs):
        raise AssertionError("evaluation started before the outputs were checked")

    monkeypatch.setattr(ev, "evaluate", no_work)
    (tmp_path / "taken").mkdir()
    (tmp_path / "file").write_text("x")
    for argv, message in [
        (["--per-query", str(tmp_path / "q.txt")], "--per-query .*must end in .csv or .json"),
        (["--json", str(tmp_path / "taken")], "--json .* is a folder"),
        (["--plot", str(tmp_path / "file")], "--plot .* is a file"),
        (["--json", str(tmp_path / "file" / "x.json")], "cannot create folder"),
    ]:
        assert main(["evaluate", "--method", "HOG", "--dataset", "nordland_sample", *argv]) == 2
        err = capsys.readouterr().err
        assert err.startswith("hbvpr: error: ") and __import__("re").search(message, err), err
    from hbvpr.cli.outputs import prepare_output_dir, prepare_output_file

    assert prepare_output_file(tmp_path / "new" / "deep" / "x.json", "--json") == tmp_path / "new" / "deep" / "x.json"
    assert (tmp_path / "new" / "deep").is_dir()
    assert prepare_output_dir(tmp_path / "plots" / "a", "--plot").is_dir()


def test_per_query_file_csv_and_json(small_folders, tiny, cache_env, tmp_path, monkeypatch, capsys):
    import csv

    import hbvpr.vpr.evaluate as ev

    ref, query = small_folders
    real = ev.evaluate
    monkeypatch.setattr(ev, "evaluate", lambda config: real([tiny], config=config))  # the CLI, a tiny describer
    for name in ("pq/q.csv", "pq/q.json"):
        path = tmp_path / name
        assert main(["evaluate", "--method", "x", "--ref", str(ref), "--query", str(query), "--tolerance", "1",
                     "--per-query", str(path), "--json", str(tmp_path / "pq" / "r.json"), "-q"]) == 0
        capsys.readouterr()
        result = json.loads((tmp_path / "pq" / "r.json").read_text())["results"][0]
        assert "per_query" not in result
        if path.suffix == ".csv":
            rows = list(csv.DictReader(path.open()))
            assert rows[0]["method"] == "tiny" and len(rows) == 6
            correct = [r["correct"] == "True" for r in rows]
            assert all((r["first_correct_rank"] == "1") == c for r, c in zip(rows, correct))
        else:
            (entry,) = json.loads(path.read_text())["per_query"]
            correct = [r["correct"] for r in entry["queries"]]
        assert 100 * sum(correct) / 6 == pytest.approx(result["tp_pct"])


def test_ti_is_timed_on_a_one_thread_engine_by_default(small_folders, cache_env, monkeypatch):
    import hbvpr.vpr.evaluate as ev

    timed = []
    real = ev.measure_describe_ms
    monkeypatch.setattr(ev, "measure_describe_ms", lambda d, files: timed.append(d.model.threads) or real(d, files))
    ref, query = small_folders
    res = ev.evaluate(["HB1-FN"], ref=ref, query=query, tolerance=1, threads=2, progress=False)[0]
    assert timed == [1] and res["ti_threads"] == "1"
    res = ev.evaluate(["HB1-FN"], ref=ref, query=query, tolerance=1, threads=2, ti_threads="threads",
                      progress=False)[0]
    assert timed == [1, 2] and res["ti_threads"] == "threads"
