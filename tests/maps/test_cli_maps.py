"""`hbvpr map ...` and `hbvpr loop` end to end on nordland_sample, an MP4 of it, and bad input."""

from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest
from maps_helpers import run_cli

from hbvpr.maps.map import Map


def _stem(path) -> int:
    return int(Path(path).stem)


def _top1(q_json: Path) -> list[tuple[str, str]]:
    return [(q.get("path") or q.get("frame"), q["hits"][0]) for q in json.loads(q_json.read_text())["queries"]]


@pytest.mark.slow
def test_build_query_matches_evaluate_binary(summer_map, sample_dir, tmp_path):
    q = tmp_path / "q.json"
    run_cli("map", "query", summer_map, sample_dir / "winter", "--k", "1", "--json", q, "-q")
    top = _top1(q)
    assert len(top) == 33
    correct = [abs(_stem(p) - _stem(h["path"])) <= 5 for p, h in top]
    ev = tmp_path / "ev.json"
    run_cli("evaluate", "--method", "HB12-FN", "--dataset", "nordland_sample",  # frame numbers, +-5
            "--binary", "--no-cache", "--quiet", "--json", ev)
    result = json.loads(ev.read_text())["results"][0]
    assert result["tp_pct"] == pytest.approx(100.0 * sum(correct) / 33)
    info = run_cli("map", "info", summer_map).stdout
    assert "places             86" in info and "HB12-FN" in info and "code_bytes         1152" in info


@pytest.mark.slow
def test_mp4_of_the_frames_gives_the_same_top1(summer_map, sample_dir, tmp_path):
    """The winter frames as MP4 files written by OpenCV: lossless FFV1 and lossy MPEG-4 (mp4v).

    Lossless: the video path decodes the same pixels, so every top-1 is the same. mp4v (OpenCV's fixed
    quality, about 37 dB PSNR here): neighbouring summer frames score within 0.01 of each other, so the
    codec's noise moves some top-1s to a neighbour; measured 26 of 33 the same, correctness 28 vs 30.
    """
    files = sorted((sample_dir / "winter").iterdir(), key=lambda p: p.name)
    first = cv2.imread(str(files[0]))
    h, w = first.shape[:2]
    q_img = tmp_path / "qi.json"
    run_cli("map", "query", summer_map, sample_dir / "winter", "--k", "1", "--json", q_img, "-q")
    a = _top1(q_img)
    same = {}
    for fourcc in ("FFV1", "mp4v"):
        video = tmp_path / f"winter_{fourcc}.mp4"
        writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*fourcc), 5.0, (w, h))
        assert writer.isOpened(), fourcc
        for f in files:
            writer.write(cv2.imread(str(f)))
        writer.release()
        q_vid = tmp_path / f"qv_{fourcc}.json"
        run_cli("map", "query", summer_map, video, "--k", "1", "--json", q_vid, "-q")
        b = _top1(q_vid)
        assert [p for p, _ in b] == list(range(33))  # video frames are named by their index
        same[fourcc] = sum(x[1]["id"] == y[1]["id"] for x, y in zip(a, b))
        ok_img = sum(abs(_stem(p) - _stem(hit["path"])) <= 5 for p, hit in a)
        ok_vid = sum(abs(_stem(files[i]) - _stem(hit["path"])) <= 5 for i, hit in b)
        assert abs(ok_img - ok_vid) <= 3, (fourcc, ok_img, ok_vid)
    assert same["FFV1"] == 33
    assert same["mp4v"] >= 0.75 * 33, same


@pytest.mark.slow
def test_loop_on_the_sample_stream(summer_map, sample_dir, tmp_path):
    """Summer then winter as one list: calibrate on the first 10 winter frames, loop over the stream.

    --sequence 5 (contrast 10): the winter sample is 33 scattered frames, too few for longer windows.
    Every place of the prior summer map is a candidate (``--exclude-recent`` counts only the traversal's own
    places), so on 10 frames no threshold reaches precision 1.0 once the replayed false loops count: the
    best is 0.6 (3 correct of 4 loops + 1 replayed false loop, recall 0.3, threshold 1.169). Measured
    (HB12-FN) with that threshold: no loop in the summer pass; 7 loops on the other 23 winter frames, all
    correct (+-5). The sample is too short for the 64x32 criteria (precision 0.99, recall 0.7; README).
    """
    summer = sorted((sample_dir / "summer").iterdir(), key=lambda p: p.name)
    winter = sorted((sample_dir / "winter").iterdir(), key=lambda p: p.name)
    stream = tmp_path / "stream.txt"
    stream.write_text("\n".join(map(str, summer + winter)) + "\n")
    calib = tmp_path / "calib.txt"
    calib.write_text("\n".join(map(str, winter[:10])) + "\n")
    cal_map = tmp_path / "cal.hbmap"
    cal_map.write_bytes(summer_map.read_bytes())
    cal = tmp_path / "cal.json"
    proc = run_cli("map", "calibrate", cal_map, calib, "--tolerance", "5", "--sequence", "5", "--precision", "0.6",
                   "--json", cal, "-q")
    result = json.loads(cal.read_text())
    assert result["precision"] >= 0.6 and result["recall"] > 0 and result["with_match"] == 10
    assert f"+ {result['replay_false_loops']} replayed false loops" in proc.stdout
    assert f"wrote threshold {result['threshold']:.6f} and its calibration into {cal_map}" in proc.stdout
    assert (result["sequence"], result["contrast"], result["exclude_recent"]) == (5, 10, 50)
    assert Map.open(cal_map).threshold == result["threshold"]  # stored in the map
    proc = run_cli("loop", stream, "--map", cal_map, check=False)  # calibrated for --sequence 5, asked for 1
    assert proc.returncode == 2 and "calibrated with --sequence 5" in proc.stderr, proc.stderr
    events_json = tmp_path / "events.json"
    run_cli("loop", stream, "--threshold", result["threshold"], "--sequence", "5", "--json", events_json, "-q")
    events = json.loads(events_json.read_text())["events"]
    assert len(events) == len(summer) + len(winter)
    assert [e["path"] for e in events] == [str(p) for p in summer + winter]
    assert {e["status"] for e in events} <= {"loop", "new_place", "too_recent", "low_score", "inconsistent"}
    assert not any(e["status"] == "loop" for e in events[: len(summer)])
    rest = events[len(summer) + 10 :]
    loops = [e for e in rest if e["status"] == "loop"]
    correct = [abs(_stem(e["path"]) - _stem(e["match_path"])) <= 5 for e in loops]
    assert sum(correct) >= 5 and sum(correct) / len(loops) >= 0.7, (sum(correct), len(loops))


def test_cli_errors_are_clear(tmp_path, sample_dir, models_dir):
    bad = tmp_path / "bad.hbmap"
    bad.write_bytes(b"GIF89a" + bytes(100))
    for args, needle in [
        (["map", "info", bad], "not an hbvpr map"),
        (["map", "info", tmp_path / "none.hbmap"], "map not found"),
        (["map", "build", tmp_path / "nothing", "-o", tmp_path / "x.hbmap"], "source not found"),
        (["loop", sample_dir / "winter", "--sequence", "0", "--threshold", "0.5"], "--sequence"),
        (["loop", sample_dir / "winter"], "no threshold"),
    ]:
        proc = run_cli(*args, check=False)
        assert proc.returncode == 2, (args, proc.stderr)
        assert proc.stderr.startswith("hbvpr: error:") and needle in proc.stderr, proc.stderr
        assert "Traceback" not in proc.stderr
    broken = tmp_path / "broken.mp4"
    broken.write_bytes(os.urandom(2000))
    empty = tmp_path / "empty"
    empty.mkdir()
    m = tmp_path / "m.hbmap"
    for source, needle in [(broken, "cannot open video"), (empty, "holds no images")]:
        proc = run_cli("map", "build", source, "-o", m, check=False)
        assert proc.returncode == 2 and needle in proc.stderr, proc.stderr
    assert not m.exists()


@pytest.mark.slow
def test_map_of_another_model_is_refused(summer_map, sample_dir, tmp_path):
    proc = run_cli("map", "query", summer_map, sample_dir / "winter", "--model", "HB1-FN", check=False)
    assert proc.returncode == 2 and "was built with model HB12-FN" in proc.stderr, proc.stderr
    # a map whose stored weights hash does not match the model file found now
    from hbvpr.maps import persist

    m = Map.open(summer_map)
    m.identity = dict(m.identity, weights_sha256="f" * 64)
    other = tmp_path / "other.hbmap"
    persist.save_map(m, other)
    proc = run_cli("map", "query", other, sample_dir / "winter", check=False)
    assert proc.returncode == 2 and "weights_sha256" in proc.stderr, proc.stderr


@pytest.mark.slow
def test_map_add_appends_and_keeps_ids(summer_map, sample_dir, tmp_path):
    m = tmp_path / "m.hbmap"
    m.write_bytes(summer_map.read_bytes())
    csv = tmp_path / "poses.csv"
    names = sorted(p.name for p in (sample_dir / "winter").iterdir())
    csv.write_text("file,x,y\n" + "".join(f"{n},{i}.5,{-i}\n" for i, n in enumerate(names)))
    run_cli("map", "add", m, sample_dir / "winter", "--meta", csv, "--every", "2", "-q")
    o = Map.open(m)
    assert len(o) == 86 + 17
    assert o.meta(86)["x"] == 0.5 and o.meta(87)["y"] == -2 and o.meta(87)["path"].endswith(names[2])
    np.testing.assert_array_equal(o.codes(np.arange(86)), Map.open(summer_map).codes(np.arange(86)))
