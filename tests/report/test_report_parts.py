"""The report's parts without a browser: top-k, ground truth, thumbnails, escaping, figures (hand-worked values)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from hbvpr.errors import HbvprError
from hbvpr.vpr.groundtruth import GroundTruth
from hbvpr.vpr.report import ThumbWriter, capture
from hbvpr.vpr.report import page, svg
from hbvpr.vpr.report.matrix import gt_blocks, matrix_png, matrix_preview
from hbvpr.vpr.report.queries import QueryRun, gt_middle, topk_of_rows, write_query_report
from hbvpr.vpr.sources.base import Frame


def test_topk_of_rows_descending_ties_to_lower_index():
    s = np.array([[0.1, 0.5, 0.5, 0.2], [3.0, 2.0, 1.0, 0.0]], np.float32)
    idx, val = topk_of_rows(s, 3)
    assert idx.tolist() == [[1, 2, 3], [0, 1, 2]]
    np.testing.assert_allclose(val, [[0.5, 0.5, 0.2], [3.0, 2.0, 1.0]], rtol=1e-6)
    idx, _ = topk_of_rows(s, 10)  # k > n_ref: every reference, sorted
    assert idx.tolist() == [[1, 2, 3, 0], [0, 1, 2, 3]]


def test_gt_middle_and_blocks():
    mid, count = gt_middle([0, 3, 3, 4], [4, 5, 6, 9])
    assert mid.tolist() == [5, -1, 9] and count.tolist() == [3, 0, 1]
    blocks = gt_blocks([0, 2, 2, 3], [0, 5, 3], 3, 6, 2, 3)  # queries in pairs, references in threes
    assert blocks.tolist() == [[True, True], [False, True]]


def _png(path: Path, rgb: np.ndarray) -> Path:
    assert cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    return path


def test_thumbnails_written_once_small_and_in_rgb(tmp_path):
    red = np.zeros((200, 300, 3), np.uint8)
    red[..., 0] = 255  # RGB red
    src = _png(tmp_path / "a.png", red)
    t = ThumbWriter(tmp_path / "out")
    href = t.href(src)
    assert href == "thumbs/000001.jpg" and t.href(str(src)) == href and t.written == 1
    img = cv2.imread(str(tmp_path / "out" / href))[..., ::-1]  # back to RGB
    assert img.shape == (80, 120, 3)  # longest side 120, aspect kept
    assert img[..., 0].min() > 200 and img[..., 1:].max() < 60  # red stays red (one reader, one colour order)
    bad = tmp_path / "bad.png"
    bad.write_bytes(src.read_bytes()[:-20])  # truncated PNG: imagefile's rule says unreadable
    assert t.href(bad) is None and t.unreadable == [str(bad)]
    assert t.href(tmp_path / "missing.png") is None and t.href(None) is None
    assert len(list((tmp_path / "out" / "thumbs").iterdir())) == 1


def test_capture_holds_frames_without_files(tmp_path):
    t = ThumbWriter(tmp_path)
    frames = [Frame(np.full((40, 60, 3), 128, np.uint8), 0, video="v.mp4", frame_index=7),
              Frame(np.zeros((4, 4, 3), np.uint8), 1, path=str(tmp_path / "f.png"))]
    assert list(capture(iter(frames), t)) == frames
    assert t.written == 0  # held in memory, written only when a row asks
    href = t.href("v.mp4#7")
    assert href and cv2.imread(str(tmp_path / href)).shape == (40, 60, 3)


def test_data_script_and_tables_escape_user_strings():
    name = '</script><img src=x onerror="alert(1)">&amp;'
    text = page.data_script({"rows": [[name]]})
    assert "<" not in text and text.startswith("window.HBVPR_REPORT = ")
    assert json.loads(text.split("=", 1)[1].rstrip(";\n"))["rows"][0][0] == name
    table = page.summary_table(["a<b"], [[name]])
    assert "<img" not in table and "&lt;/script&gt;&lt;img src=x onerror=&quot;alert(1)&quot;&gt;&amp;amp;" in table
    assert "<option" in page.controls_html(["x", name], True) and '<img' not in page.controls_html(["x", name], True)


def test_timeline_svg_marks_every_frame_and_each_wrong_loop():
    statuses = ["new_place", "new_place", "low_score", "loop", "loop", "inconsistent"]
    scores = [np.nan, np.nan, 0.2, 0.95, 0.99, 0.5]
    wrong = np.array([False, False, False, False, True, False])
    out = svg.timeline_svg(scores, statuses, 0.9, wrong)
    dots = {c: len(re.findall(r"h0", m)) for c, m in re.findall(r'class="status-(\w+)" d="([^"]*)"', out)}
    assert dots == {"loop": 2, "low_score": 1, "inconsistent": 1}  # scored frames as dots
    assert out.count("v8") == 6  # the status strip: one mark per frame, scored or not
    assert re.search(r'class="wrong-loops" d="([^"]*)"', out).group(1).count("l8,8") == 1
    assert 'class="threshold"' in out and "threshold 0.9<" in out


def test_trajectory_svg_gaps_and_loop_lines():
    xy = np.array([[0, 0], [10, 0], [np.nan, np.nan], [10, 10], [0, 10]], np.float64)
    out = svg.trajectory_svg(xy, [((0, 10), (0, 0), True), ((10, 10), (10, 0), False)])
    route = re.search(r'<path d="([^"]*)" fill="none"', out).group(1)
    assert route.count("M") == 2 and route.count("L") == 2  # the NaN frame splits the route
    assert out.count(f'stroke="{svg.WRONG}"') == 1 and out.count(f'stroke="{svg.STATUS_COLOURS["loop"]}"') == 1


def test_matrix_png_outlines_truth_and_colours_best_matches():
    s = np.zeros((2, 3), np.float32)
    s[0, 1], s[1, 2] = 1.0, 0.8  # best: q0 -> r1 (correct), q1 -> r2 (wrong)
    gt = GroundTruth.from_lists([[1], [0]], 3)
    p = matrix_preview(s, gt, np.array([True, False]))
    assert (p.fy, p.fx) == (1, 1) and p.best.tolist() == [1, 2] and p.gt.tolist() == [[0, 1, 0], [1, 0, 0]]
    img = cv2.imdecode(np.frombuffer(matrix_png(p), np.uint8), cv2.IMREAD_COLOR)
    z = 120  # 360 px / 3 references
    assert img.shape == (2 * z, 3 * z, 3)
    assert tuple(img[z // 2, z + z // 2]) == (60, 205, 50)  # green dot (BGR) at q0's correct best match
    assert tuple(img[z + z // 2, 2 * z + z // 2]) == (40, 40, 230)  # red dot at q1's wrong one
    assert tuple(img[0, z + 5]) == (255, 255, 255) and tuple(img[z + 5, 0]) == (255, 255, 255)  # outlines
    assert tuple(img[z // 2 + 10, z + z // 2 + 10]) != (255, 255, 255)  # inside the outline: the colour map


def test_query_report_page_without_ground_truth(tmp_path):
    src = _png(tmp_path / "q<1>.png", np.full((30, 40, 3), 90, np.uint8))
    run = QueryRun(label="m&m", dataset="d", query_names=[src.name], query_images=[str(src)], ref_names=["r"],
                   ref_images=[None], topk_index=np.array([[0]]), topk_score=np.array([[0.5]]))
    index = write_query_report(tmp_path / "rep", [run], "t<i>", (["a"], [[1]]))
    html = index.read_text()
    assert "<title>t&lt;i&gt;</title>" in html and 'id="wrong-only" disabled' in html
    data = json.loads((index.parent / "data.js").read_text().split("=", 1)[1].rstrip(";\n"))
    assert data["rows"] == [[0, 0, "q<1>.png", "thumbs/000001.jpg", None, [[0, 0.5, None]], None]]
    assert data["runs"][0]["refs"] == {"0": ["r", None]} and data["pageSize"] == page.PAGE_SIZE
    assert {p.name for p in index.parent.iterdir()} == {"index.html", "data.js", "report.css", "report.js", "thumbs"}


def test_report_folder_that_is_a_file_is_an_error(tmp_path):
    (tmp_path / "f").write_text("x")
    with pytest.raises(HbvprError, match="--report .* not a folder"):
        page.prepare_dir(tmp_path / "f")
