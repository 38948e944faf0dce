"""`hbvpr map ...` with ground truth and metadata end to end: numbering schemes, positions, --meta CSV."""

from __future__ import annotations

import json

import cv2
import pytest
from maps_helpers import run_cli

from hbvpr.maps.map import Map


@pytest.fixture(scope="module")
def summer_video(sample_dir, tmp_path_factory):
    """The first 12 summer frames as a lossless FFV1 video written by OpenCV."""
    files = sorted((sample_dir / "summer").iterdir(), key=lambda p: p.name)[:12]
    first = cv2.imread(str(files[0]))
    video = tmp_path_factory.mktemp("video") / "summer12.mkv"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"FFV1"), 5.0, first.shape[1::-1])
    assert writer.isOpened()
    for f in files:
        writer.write(cv2.imread(str(f)))
    writer.release()
    return video


@pytest.mark.slow
def test_video_map_queried_with_a_folder_says_what_to_use(summer_video, sample_dir, tmp_path):
    vmap = tmp_path / "v.hbmap"
    run_cli("map", "build", summer_video, "-o", vmap, "-q")
    assert len(Map.open(vmap)) == 12
    proc = run_cli("map", "query", vmap, sample_dir / "winter", "--tolerance", "5", "-q", check=False)
    assert proc.returncode == 2, proc.stderr
    err = proc.stderr.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("hbvpr: error: --tolerance compares frame numbers"), proc.stderr
    assert "numbered by file stems" in err[0] and "by frames of summer12.mkv" in err[0]
    assert "--gt FILE" in err[0] and "--gt-meters" in err[0] and "top-1 correct" not in proc.stdout
    # the same video as queries: the same stream, frame numbers compare (every frame is its own place)
    q = tmp_path / "q.json"
    proc = run_cli("map", "query", vmap, summer_video, "--tolerance", "0", "--k", "1", "--json", q, "-q")
    assert "top-1 correct: 12 of 12 queries (100.0%)" in proc.stdout
    assert [x["correct"] for x in json.loads(q.read_text())["queries"]] == [True] * 12


@pytest.mark.slow
def test_gt_meters_without_positions_is_an_error(summer_map, sample_dir, tmp_path):
    proc = run_cli("map", "query", summer_map, sample_dir / "winter", "--gt-meters", "5", "-q", check=False)
    assert proc.returncode == 2 and "top-1 correct" not in proc.stdout
    assert "--gt-meters needs x, y positions" in proc.stderr and "has none" in proc.stderr, proc.stderr


@pytest.mark.slow
def test_query_json_correct_flags_and_warm_search(summer_map, sample_dir, tmp_path):
    q = tmp_path / "q.json"
    proc = run_cli("map", "query", summer_map, sample_dir / "winter", "--tolerance", "5", "--k", "1", "--json", q,
                   "-q")
    queries = json.loads(q.read_text())["queries"]
    flags = [abs(int(x["path"][-9:-4]) - int(x["hits"][0]["path"][-9:-4])) <= 5 for x in queries]
    assert [x["correct"] for x in queries] == flags
    assert f"top-1 correct: {sum(flags)} of 33 queries" in proc.stdout
    # the first search is warm: within 100x the median of the others (3751 ms vs ~1 ms before)
    ms = sorted(x["search_ms"] for x in queries[1:])
    assert queries[0]["search_ms"] < 100 * ms[len(ms) // 2] + 5.0


@pytest.mark.slow
def test_meta_csv_bom_counts_and_nan(sample_dir, tmp_path):
    two = sorted((sample_dir / "summer").iterdir(), key=lambda p: p.name)[:2]
    frames = tmp_path / "two.txt"
    frames.write_text("\n".join(map(str, two)) + "\n")
    bom = tmp_path / "bom.csv"  # rows out of order: a BOM once hid the path column (17901 got x=20)
    bom.write_bytes("path,x,y\n17902.jpg,20,0\n17901.jpg,10,0\n".encode("utf-8-sig"))
    out = tmp_path / "m.hbmap"
    run_cli("map", "build", frames, "-o", out, "--meta", bom, "-q")
    m = Map.open(out)
    assert m.meta(0)["path"].endswith("17901.jpg") and m.meta(0)["x"] == 10 and m.meta(1)["x"] == 20
    for text, needle in [("x,y\n1,2\n3,4\n5,6\n", "has 3 rows for 2 frames"),
                         ("path,x,y\n17901.jpg,nan,0\n17902.jpg,1,0\n", "line 2, column 'x': 'nan' is not a finite"),
                         ("path,x,timestamp_s\n17901.jpg,1,0\n17902.jpg,1,0\n", "'timestamp_s' is reserved")]:
        bad = tmp_path / "bad.csv"
        bad.write_text(text)
        target = tmp_path / "bad.hbmap"
        proc = run_cli("map", "build", frames, "-o", target, "--meta", bad, "-q", check=False)
        assert proc.returncode == 2 and needle in proc.stderr, (text, proc.stderr)
        assert len(proc.stderr.strip().splitlines()) == 1 and not target.exists()


def test_video_start_stop_out_of_range_is_one_line(summer_video, tmp_path):
    from hbvpr.errors import HbvprError
    from hbvpr.vpr.sources import SourceOptions, open_source

    for flag in ("--stop", "--start"):
        target = tmp_path / "x.hbmap"
        proc = run_cli("map", "build", summer_video, "-o", target, flag, "1e308", "-q", check=False)
        lines = proc.stderr.strip().splitlines()
        assert proc.returncode == 2 and len(lines) == 1, proc.stderr
        assert lines[0].startswith(f"hbvpr: error: {flag} 1e+308 s is out of range for video") and not target.exists()
    src = open_source(str(summer_video), SourceOptions(start=1.0, stop=3600.0))  # a stop past the end: to the end
    assert [f.frame_index for f in src] == list(range(5, 12))
    with pytest.raises(HbvprError, match="out of range"):
        open_source(str(summer_video), SourceOptions(stop=float(1 << 60)))
