"""The HTML reports in a real browser (headless Chromium from file://): rows against the results, images, filters.

Screenshots go to ``$HBVPR_REPORT_SHOTS`` (default: the test's tmp folder).
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from report_browser import Page, dump_dom, run_cli, screenshot

from hbvpr.vpr.evaluate import evaluate
from hbvpr.vpr.report import write_evaluate_report

def _shots(tmp_path: Path) -> Path:
    out = Path(os.environ.get("HBVPR_REPORT_SHOTS") or tmp_path)
    out.mkdir(parents=True, exist_ok=True)
    return out


def _offline(folder: Path) -> None:
    """Assert the page loads nothing from the network (no http(s) src/href, no @import, no fetch)."""
    for name in ("index.html", "report.js", "report.css", "data.js"):
        text = (folder / name).read_text()
        for bad in ('src="http', "src='http", 'href="http', "@import", "fetch(", "XMLHttpRequest", "url(http"):
            assert bad not in text, (name, bad)


@pytest.mark.slow
def test_evaluate_report_rows_match_results(data_dir, models_dir, tmp_path):
    ev, pq, out = tmp_path / "ev.json", tmp_path / "pq.json", tmp_path / "out"
    proc = run_cli("evaluate", "--method", "HB12-FN", "--dataset", "nordland_sample", "--report", out, "--json", ev,
                   "--per-query", pq, "-q")
    index = out / "index.html"
    assert f"wrote {index}" in proc.stdout
    (res,) = json.loads(ev.read_text())["results"]
    assert "report" not in res
    per_query = json.loads(pq.read_text())["per_query"][0]["queries"]
    _offline(index.parent)
    page = Page(dump_dom(index))
    rows = page.of_class("query")
    assert len(rows) == res["n_query"] == len(per_query) == 33
    assert {int(r["data-query-index"]): r["data-correct"] == "true" for r in rows} == \
        {q["query_index"]: q["correct"] for q in per_query}
    assert sum(r["data-correct"] == "true" for r in rows) == sum(q["correct"] for q in per_query) == 30
    assert sum(r["data-correct"] == "false" for r in rows) == 3 and round(res["tp_pct"] * 33 / 100) == 30
    n_img = int(page.body["data-images"])
    assert page.body["data-images-broken"] == "0" and n_img == int(page.body["data-images-total"]) == len(page.images)
    assert n_img == 1 + 33 * 7  # the matrix + per query: itself, top-5, its ground-truth reference
    thumbs = sorted((index.parent / "thumbs").iterdir())
    assert len(thumbs) == len(set(page.images) - {"matrix_1.png"})  # each image written once, each one shown
    for t in thumbs[:5]:
        img = cv2.imread(str(t))
        assert img is not None and max(img.shape[:2]) <= 120
    wrong = Page(dump_dom(index, "all,wrong")).of_class("query")
    wrong_queries = [q["query_index"] for q in per_query if not q["correct"]]
    assert sorted(int(r["data-query-index"]) for r in wrong) == wrong_queries and len(wrong_queries) == 3
    shot = screenshot(index, _shots(tmp_path) / "evaluate_report.png")
    assert cv2.imread(str(shot)).shape[:2] == (1400, 1280)


def _hostile_dataset(root: Path, sample: Path) -> tuple[Path, Path, list[str]]:
    """Copy 6 summer / 6 winter images under names full of HTML: ``<b id="inj...">`` and quotes."""
    ref, query = root / 'ref<i id="injdir">&', root / "query'\"<s>"
    ref.mkdir(parents=True)
    query.mkdir(parents=True)
    names = []
    for i in range(6):
        for folder, season in ((ref, "summer"), (query, "winter")):
            name = f'{i:02d}<b id="inj{i}">&amp;"\'.png'
            src = sorted((sample / season).iterdir())[i * 5]
            shutil.copyfile(src, folder / name)
        names.append(name)
    return ref, query, names


def test_report_escapes_file_names_and_filters_by_method(data_dir, tmp_path):
    ref, query, names = _hostile_dataset(tmp_path / "data", data_dir / "nordland_sample")
    results = evaluate(["HOG", "HOG-vprbench"], ref=ref, query=query, tolerance=1, report=True, use_cache=False,
                       progress=False)
    index = write_evaluate_report(tmp_path / "out", results)
    dom = dump_dom(index)
    page = Page(dom)
    assert not [a for t, a in page.tags if str(a.get("id", "")).startswith("inj")]  # no element was injected
    assert "&lt;b id=\"inj0\"&gt;&amp;amp;" in dom  # the name shown as text, & of &amp; escaped too
    labels = {r["method"] for r in results}
    rows = page.of_class("query")
    assert len(rows) == 12 and {r["data-method"] for r in rows} == labels
    hog = Page(dump_dom(index, "all,method=HOG")).of_class("query")
    assert len(hog) == 6 and {r["data-method"] for r in hog} == {"HOG"}
    assert page.body["data-images-broken"] == "0" and int(page.body["data-images"]) == len(page.images)


def _nordland_lists(data_dir: Path, tmp_path: Path, n: int) -> Path:
    d = data_dir / "nordland_64x32"
    summer, winter = sorted((d / "summer").glob("*.png"))[:n], sorted((d / "winter").glob("*.png"))[:n]
    stream = tmp_path / "stream.txt"
    stream.write_text("".join(f"{p}\n" for p in summer + winter))
    return stream


@pytest.mark.slow
def test_loop_report_events_match_json(data_dir, models_dir, tmp_path):
    stream = _nordland_lists(data_dir, tmp_path, 150)
    out, events_json = tmp_path / "loop", tmp_path / "events.json"
    run_cli("loop", stream, "--threshold", "0.45", "--sequence", "20", "--exclude-recent", "50", "--tolerance",
            "10", "--report", out, "--json", events_json, "-q")
    data = json.loads(events_json.read_text())
    loops = [i for i, e in enumerate(data["events"]) if e["status"] == "loop"]
    acc = data["summary"]["accuracy"]
    assert acc["loops"] == len(loops) and 0 < acc["correct"] < len(loops)  # a low threshold: some loops wrong
    page = Page(dump_dom(out / "index.html"))
    rows = page.of_class("event")
    assert [int(r["data-frame-index"]) for r in rows] == loops
    assert sum(r["data-correct"] == "true" for r in rows) == acc["correct"]
    assert sum(r["data-correct"] == "false" for r in rows) == len(loops) - acc["correct"]
    assert page.body["data-images-broken"] == "0"
    index = (out / "index.html").read_text()
    assert 'class="threshold"' in index and "status-loop" in index  # the timeline's threshold and loop dots
    assert index.count("l8,8") == len(loops) - acc["correct"]  # one red cross per wrong loop
    assert np.isclose(float(json.loads((out / "data.js").read_text().split("=", 1)[1].rstrip(";\n"))
                            ["rows"][0][3]), data["events"][loops[0]]["score"], atol=1e-6)
    screenshot(out / "index.html", _shots(tmp_path) / "loop_report.png")


@pytest.mark.slow
def test_map_query_report_of_a_video(data_dir, models_dir, tmp_path):
    """map query --report with a video SOURCE: its frames' thumbnails are held as they stream by."""
    sample = data_dir / "nordland_sample"
    files = sorted((sample / "winter").iterdir())[:12]
    first = cv2.imread(str(files[0]))
    video = tmp_path / "winter.mp4"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"FFV1"), 5.0, first.shape[1::-1])
    assert writer.isOpened()
    for f in files:
        writer.write(cv2.imread(str(f)))
    writer.release()
    m, q_json, out = tmp_path / "s.hbmap", tmp_path / "q.json", tmp_path / "rep"
    run_cli("map", "build", sample / "summer", "-o", m, "-q")
    run_cli("map", "query", m, video, "--k", "3", "--json", q_json, "--report", out, "-q")
    queries = json.loads(q_json.read_text())["queries"]
    page = Page(dump_dom(out / "index.html"))
    rows = page.of_class("query")
    assert [int(r["data-query-index"]) for r in rows] == list(range(len(queries))) == list(range(12))
    assert not any("data-correct" in r for r in rows)  # no ground truth given: no marks
    dom = dump_dom(out / "index.html")
    assert "no image" not in dom and 'id="wrong-only" disabled' in dom  # video frames held, places from files
    top1 = {q["frame"]: q["hits"][0]["id"] for q in queries}
    data = json.loads((out / "data.js").read_text().split("=", 1)[1].rstrip(";\n"))
    assert {r[1]: r[5][0][0] for r in data["rows"]} == top1  # the rows' first hit is the JSON's
    assert page.body["data-images-broken"] == "0" and int(page.body["data-images"]) == 1 + 12 * 4
