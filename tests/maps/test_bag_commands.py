"""ROS bags wherever a SOURCE is taken: map build/query/loop on .mcap, .db3 and .bag equal the folders' results."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
from maps_helpers import run_cli

pytest.importorskip("rosbags")

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "vpr" / "sources"))
from bags import write_bag  # noqa: E402

from hbvpr.maps.map import Map  # noqa: E402
from hbvpr.vpr.images import list_images, read_rgb  # noqa: E402

TOPIC = "/camera/image_raw"


def _route(files):
    """Hand-made route: the frame numbered f (file stem) is at x = f metres, y = 0."""
    return np.array([[float(int(p.stem)), 0.0] for p in files])


@pytest.fixture(scope="module")
def bags(sample_dir, tmp_path_factory):
    root = tmp_path_factory.mktemp("bags")
    summer, winter = list_images(sample_dir / "summer"), list_images(sample_dir / "winter")
    s_rgb, w_rgb = [read_rgb(p) for p in summer], [read_rgb(p) for p in winter]
    out = {
        "summer_mcap": write_bag(root / "summer_mcap", s_rgb, kind="mcap", image="rgb8", positions=_route(summer)),
        "winter_db3_jpeg": write_bag(root / "winter_db3", w_rgb, kind="db3", image="jpeg", positions=_route(winter)),
        "winter_bag": write_bag(root / "winter.bag", w_rgb, kind="bag", image="bgr8", positions=_route(winter)),
        "stream_mcap": write_bag(root / "stream_mcap", s_rgb + w_rgb, kind="mcap", image="rgb8",
                                 positions=_route(summer + winter)),
    }
    stream = root / "stream.txt"
    stream.write_text("\n".join(str(p) for p in summer + winter) + "\n")
    out["stream_list"] = stream
    return out


@pytest.fixture(scope="module")
def bag_map(bags, tmp_path_factory):
    """The summer map built from the .mcap, positions from /odom stored as each place's x, y."""
    out = tmp_path_factory.mktemp("bagmap") / "bag.hbmap"
    run_cli("map", "build", bags["summer_mcap"], "--topic", TOPIC, "--positions-topic", "/odom", "-o", out, "-q")
    return out


def _top1_ids(path: Path) -> list[int]:
    return [q["hits"][0]["id"] for q in json.loads(path.read_text())["queries"]]


@pytest.mark.slow
def test_map_build_from_a_bag_equals_the_folder_build(bag_map, summer_map):
    a, b = Map.open(summer_map), Map.open(bag_map)
    assert len(a) == len(b) == 86
    np.testing.assert_array_equal(a.codes(np.arange(86)), b.codes(np.arange(86)))
    m0 = b.meta(0)
    assert m0["topic"] == TOPIC and m0["frame"] == 0 and m0["x"] == pytest.approx(int(Path(a.meta(0)["path"]).stem))


@pytest.mark.slow
def test_map_query_with_bags_gives_the_folder_top1(bags, summer_map, sample_dir, tmp_path):
    ref = tmp_path / "folder.json"
    run_cli("map", "query", summer_map, sample_dir / "winter", "--k", "1", "--json", ref, "-q")
    want = _top1_ids(ref)
    raw = tmp_path / "raw.json"
    run_cli("map", "query", summer_map, bags["winter_bag"], "--topic", TOPIC, "--k", "1", "--json", raw, "-q")
    assert _top1_ids(raw) == want                           # ROS 1, bgr8: the same pixels
    # ROS 2 sqlite, JPEG quality 95. The sample's summer frames are consecutive and nearly identical: a
    # winter frame's best and second-best places differ by 5-20 of 9216 bits, so JPEG noise moves some top-1s
    # to a neighbour. Measured: 26 of 33 identical, 32 of 33 within 5 frames (the ground truth's tolerance) of
    # the lossless top-1, and the same number correct (30).
    jpg = tmp_path / "jpg.json"
    run_cli("map", "query", summer_map, bags["winter_db3_jpeg"], "--topic", TOPIC, "--k", "1", "--json", jpg, "-q")
    m = Map.open(summer_map)
    frame = [int(Path(m.meta(i)["path"]).stem) for i in range(len(m))]
    got = _top1_ids(jpg)
    same = sum(x == y for x, y in zip(got, want))
    near = sum(abs(frame[x] - frame[y]) <= 5 for x, y in zip(got, want))
    winter = [int(p.stem) for p in list_images(sample_dir / "winter")]
    correct = [sum(abs(frame[t] - w) <= 5 for t, w in zip(ids, winter)) for ids in (got, want)]
    assert same >= 0.75 * len(want) and near >= 0.9 * len(want), (same, near)
    assert abs(correct[0] - correct[1]) <= 1, correct


@pytest.mark.slow
def test_loop_on_a_bag_equals_the_list_and_gt_meters_equals_tolerance(bags, tmp_path):
    common = ["--sequence", "1", "--threshold", "0.62", "--exclude-recent", "20", "-q"]
    a, b = tmp_path / "list.json", tmp_path / "bag.json"
    pa = run_cli("loop", bags["stream_list"], "--tolerance", "5", "--json", a, *common)
    pb = run_cli("loop", bags["stream_mcap"], "--topic", TOPIC, "--positions-topic", "/odom", "--gt-meters", "5",
                 "--json", b, "--plot", tmp_path / "plots", *common)
    ea, eb = json.loads(a.read_text()), json.loads(b.read_text())
    assert [(e["status"], e.get("id")) for e in ea["events"]] == [(e["status"], e.get("id")) for e in eb["events"]]
    assert sum(e["status"] == "loop" for e in ea["events"]) > 0
    # positions x = frame number (m), so "within 5 m" is "frame numbers within 5": the same scores
    assert ea["summary"]["accuracy"] == eb["summary"]["accuracy"]
    assert pa.stdout.splitlines()[-1] == pb.stdout.splitlines()[-1]
    for name in ("loop_events_stream_mcap.png", "loop_trajectory_stream_mcap.png"):
        data = (tmp_path / "plots" / name).read_bytes()
        assert data[:4] == b"\x89PNG" and len(data) > 10_000


@pytest.mark.slow
def test_map_query_plot_and_gt_meters(bags, bag_map, summer_map, sample_dir, tmp_path):
    meters = run_cli("map", "query", bag_map, bags["winter_bag"], "--topic", TOPIC, "--positions-topic", "/odom",
                     "--gt-meters", "5", "--plot", tmp_path, "-q").stdout
    frames = run_cli("map", "query", summer_map, sample_dir / "winter", "--tolerance", "5", "-q").stdout
    line = [ln for ln in meters.splitlines() if ln.startswith("top-1 correct")]
    assert line and line == [ln for ln in frames.splitlines() if ln.startswith("top-1 correct")]
    png = next(tmp_path.glob("similarity_*.png"))
    assert png.stat().st_size > 10_000


def test_bag_info_lists_topics(bags, tmp_path):
    for key, count in (("summer_mcap", 86), ("winter_db3_jpeg", 33), ("winter_bag", 33)):
        out = tmp_path / f"{key}.json"
        text = run_cli("bag", "info", bags[key], "--json", out).stdout
        topics = {t["topic"]: t for t in json.loads(out.read_text())["topics"]}
        assert topics[TOPIC]["count"] == count and topics[TOPIC]["rate_hz"] == pytest.approx(10.0)
        assert topics["/odom"]["count"] == 2 * count - 1 and topics["/odom"]["use"].startswith("positions")
        assert "images (--topic)" in text


def test_bag_errors_are_one_line(bags, tmp_path):
    proc = run_cli("bag", "info", tmp_path / "missing.mcap", check=False)
    assert proc.returncode == 2 and "ROS bag not found" in proc.stderr
    proc = run_cli("loop", bags["winter_bag"], "--threshold", "0.5", "--stop", "0.25", "-q")  # its one image topic
    assert proc.stdout.startswith("3 frames: ") and proc.stderr == "", (proc.stdout, proc.stderr)
    proc = run_cli("loop", bags["winter_bag"], "--topic", "/nope", "--threshold", "0.5", check=False)
    assert proc.returncode == 2 and "no topic '/nope'" in proc.stderr and "Traceback" not in proc.stderr
    weird = write_bag(tmp_path / "weird", [np.zeros((8, 8, 3), np.uint8)] * 2, image="16UC1")
    proc = run_cli("loop", weird, "--topic", TOPIC, "--threshold", "0.5", check=False)
    assert proc.returncode == 2 and "unsupported image encoding '16UC1'" in proc.stderr
    bad = tmp_path / "trunc.bag"
    data = Path(bags["winter_bag"]).read_bytes()
    bad.write_bytes(data[: len(data) // 3])
    proc = run_cli("bag", "info", bad, check=False)
    assert proc.returncode == 2 and "cannot read ROS bag" in proc.stderr and "Traceback" not in proc.stderr
    proc = run_cli("loop", bags["stream_list"], "--topic", TOPIC, "--threshold", "0.5", check=False)
    assert proc.returncode == 2 and "apply to ROS bags only" in proc.stderr


@pytest.mark.slow
def test_evaluate_takes_bags_and_their_positions(bags, tmp_path):
    """evaluate --ref BAG --query BAG --gt-meters 5 (positions x = frame number) equals nordland_sample's +-5."""
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    run_cli("evaluate", "--method", "HB12-FN", "--dataset", "nordland_sample", "--no-cache", "-q", "--json", a)
    run_cli("evaluate", "--method", "HB12-FN", "--ref", bags["summer_mcap"], "--query", bags["winter_bag"],
            "--topic", TOPIC, "--positions-topic", "/odom", "--gt-meters", "5", "--no-cache", "-q", "--json", b,
            "--plot", tmp_path / "plots")
    ra, rb = (json.loads(p.read_text())["results"][0] for p in (a, b))
    for key in ("tp_pct", "ep", "auc", "recall_at"):
        assert ra[key] == rb[key], key
    assert rb["dataset"] == "winter.bag->summer_mcap" and "m (positions" in rb["gt_rule"]
    figure = [p for p in (tmp_path / "plots").iterdir() if p.name.startswith("similarity_")]
    assert len(figure) == 1 and figure[0].stat().st_size > 10_000
