"""ROS bag reading: frames, encodings, positions, NavSatFix to metres, bad bags (rosbags-written files)."""

from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("rosbags")

from hbvpr.errors import HbvprError  # noqa: E402
from hbvpr.vpr.sources import rosbag as rb  # noqa: E402

from .bags import FRAME_PERIOD_NS, T0_NS, write_bag  # noqa: E402


def _frames(n=6):
    rng = np.random.default_rng(0)
    return [rng.integers(0, 256, size=(24, 40, 3), dtype=np.uint8) for _ in range(n)]


def _path(tmp_path, kind):
    return tmp_path / ("rec.bag" if kind == "bag" else f"rec_{kind}")


@pytest.mark.parametrize("kind", ["mcap", "db3", "bag"])
@pytest.mark.parametrize("encoding", ["rgb8", "bgr8", "bgra8"])
def test_raw_frames_round_trip_exactly(tmp_path, kind, encoding):
    frames = _frames()
    path = write_bag(_path(tmp_path, kind), frames, kind=kind, image=encoding)
    got = list(rb.read_frames(path, "/camera/image_raw"))
    assert [f.index for f in got] == list(range(len(frames)))
    assert [f.stamp_ns for f in got] == [T0_NS + i * FRAME_PERIOD_NS for i in range(len(frames))]
    for f, want in zip(got, frames):
        np.testing.assert_array_equal(f.rgb, want)


def test_mono8_png_and_jpeg(tmp_path):
    frames = _frames(3)
    mono = list(rb.read_frames(write_bag(tmp_path / "m", frames, image="mono8"), "/camera/image_raw"))
    import cv2

    for f, want in zip(mono, frames):
        gray = cv2.cvtColor(want, cv2.COLOR_RGB2GRAY)
        np.testing.assert_array_equal(f.rgb, np.repeat(gray[..., None], 3, axis=2))
    png = list(rb.read_frames(write_bag(tmp_path / "p", frames, image="png"), "/camera/image_raw"))
    for f, want in zip(png, frames):
        np.testing.assert_array_equal(f.rgb, want)
    smooth = [np.full((24, 40, 3), v, np.uint8) for v in (10, 120, 240)]
    jpg = list(rb.read_frames(write_bag(tmp_path / "j", smooth, image="jpeg"), "/camera/image_raw"))
    for f, want in zip(jpg, smooth):
        assert np.abs(f.rgb.astype(int) - want).max() <= 2


def test_every_start_stop_select_by_bag_time(tmp_path):
    path = write_bag(tmp_path / "r", _frames(10))
    idx = [f.index for f in rb.read_frames(path, "/camera/image_raw", every=3)]
    assert idx == [0, 3, 6, 9]
    # bag time: frame i at i * 0.1 s; [0.25, 0.75) holds frames 3..7
    idx = [f.index for f in rb.read_frames(path, "/camera/image_raw", start_s=0.25, stop_s=0.75, every=2)]
    assert idx == [3, 5, 7]


def test_bag_topics_counts_and_rates(tmp_path):
    pos = np.stack([np.arange(6.0), np.zeros(6)], axis=1)
    path = write_bag(tmp_path / "r", _frames(6), positions=pos)
    info = {t.topic: t for t in rb.bag_topics(path)}
    assert info["/camera/image_raw"].count == 6 and info["/camera/image_raw"].msgtype == "sensor_msgs/msg/Image"
    assert info["/camera/image_raw"].rate_hz == pytest.approx(10.0)
    assert info["/odom"].count == 11 and info["/odom"].rate_hz == pytest.approx(20.0)


def test_odometry_interpolated_to_frame_stamps(tmp_path):
    pos = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 4.0], [0.0, 4.0]])
    path = write_bag(tmp_path / "r", _frames(4), positions=pos)
    t, xy = rb.read_positions(path, "/odom")
    assert len(t) == 7
    stamps = [T0_NS + 50_000_000, T0_NS + 250_000_000, T0_NS + 10 * FRAME_PERIOD_NS * 100]
    got = rb.interpolate_positions(stamps, t, xy)
    np.testing.assert_allclose(got[0], [1.0, 0.0])       # halfway between frame 0 and 1
    np.testing.assert_allclose(got[1], [1.0, 4.0])       # halfway between frame 2 (2, 4) and frame 3 (0, 4)
    assert np.isnan(got[2]).all()                        # 100 s after the last position: no ground truth


def test_navsatfix_to_local_metres(tmp_path):
    lat0, lon0 = 60.0, 10.0
    # 0.001 deg north = 111.195 m; 0.002 deg east at 60 deg = 111.195 m
    gps = np.array([[lat0, lon0], [lat0 + 0.001, lon0], [lat0, lon0 + 0.002]])
    path = write_bag(tmp_path / "g", _frames(3), gps=gps)
    _, xy = rb.read_positions(path, "/fix")
    m = rb.EARTH_RADIUS_M * math.radians(0.001)
    np.testing.assert_allclose(xy, [[0, 0], [0, m], [m, 0]], atol=1e-6)


def test_errors_name_the_problem(tmp_path):
    path = write_bag(tmp_path / "r", _frames(2))
    with pytest.raises(HbvprError, match=r"no topic '/cam'.*image topics: /camera/image_raw"):
        list(rb.read_frames(path, "/cam"))
    odo = write_bag(tmp_path / "o", _frames(2), positions=np.zeros((2, 2)))
    with pytest.raises(HbvprError, match="not a image message"):
        list(rb.read_frames(odo, "/odom"))
    weird = write_bag(tmp_path / "w", _frames(2), image="16UC1")
    with pytest.raises(HbvprError, match="unsupported image encoding '16UC1'"):
        list(rb.read_frames(weird, "/camera/image_raw"))
    with pytest.raises(HbvprError, match="ROS bag not found"):
        rb.bag_topics(tmp_path / "missing.mcap")


@pytest.mark.parametrize("kind", ["mcap", "db3", "bag"])
def test_truncated_bag_is_a_clear_error(tmp_path, kind):
    path = write_bag(_path(tmp_path, kind), _frames(6), kind=kind)
    store = path if kind == "bag" else next(p for p in path.iterdir() if p.suffix in (".mcap", ".db3"))
    data = store.read_bytes()
    store.write_bytes(data[: len(data) // 2])
    with pytest.raises(HbvprError, match="cannot read ROS bag"):
        list(rb.read_frames(path, "/camera/image_raw"))


def test_one_image_topic_needs_no_topic_option(tmp_path):
    from hbvpr.vpr.sources import SourceOptions, open_source

    path = write_bag(tmp_path / "one", _frames(3), positions=np.zeros((3, 2)))  # images + /odom
    src = open_source(str(path), SourceOptions())
    assert src.options.topic == "/camera/image_raw" and len(list(src)) == 3
    two = _two_image_topics(tmp_path / "two")
    with pytest.raises(HbvprError, match=r"name its images with topic \(its image topics: /left, /right;") as err:
        open_source(str(two), SourceOptions())
    assert "name its images with --topic (its image topics: /left, /right;" in err.value.render({"topic": "--topic"})
    assert len(list(open_source(str(two), SourceOptions(topic="/right")))) == 2


def _two_image_topics(path):
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    from .bags import image_msg

    ts = get_typestore(Stores.ROS2_HUMBLE)
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns = [w.add_connection(t, "sensor_msgs/msg/Image", typestore=ts) for t in ("/left", "/right")]
        for i, rgb in enumerate(_frames(2)):
            ns = T0_NS + i * FRAME_PERIOD_NS
            for conn in conns:
                w.write(conn, ns, ts.serialize_cdr(image_msg(ts, False, ns, i, rgb, "rgb8"), "sensor_msgs/msg/Image"))
    return path
