"""Write small ROS 1 / ROS 2 recordings with `rosbags` for the bag-source tests (test helper)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

FRAME_PERIOD_NS = 100_000_000  # 10 Hz camera
T0_NS = 1_700_000_000 * 1_000_000_000


def _stores():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE), get_typestore(Stores.ROS1_NOETIC)


def _header(ts, ros1: bool, ns: int, seq: int, frame: str):
    Time = ts.types["builtin_interfaces/msg/Time"]
    Header = ts.types["std_msgs/msg/Header"]
    stamp = Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)
    return Header(seq=seq, stamp=stamp, frame_id=frame) if ros1 else Header(stamp=stamp, frame_id=frame)


def image_msg(ts, ros1, ns, seq, rgb: np.ndarray, encoding: str):
    """A sensor_msgs/Image of ``rgb`` in ``encoding`` (rgb8, bgr8, mono8, bgra8, or any name for tests)."""
    conv = {"rgb8": lambda a: a, "bgr8": lambda a: a[..., ::-1],
            "mono8": lambda a: cv2.cvtColor(a, cv2.COLOR_RGB2GRAY)[..., None],
            "bgra8": lambda a: cv2.cvtColor(a, cv2.COLOR_RGB2BGRA)}
    px = np.ascontiguousarray(conv.get(encoding, lambda a: a)(rgb))
    h, w = px.shape[:2]
    Image = ts.types["sensor_msgs/msg/Image"]
    return Image(header=_header(ts, ros1, ns, seq, "camera"), height=h, width=w, encoding=encoding,
                 is_bigendian=0, step=w * px.shape[2], data=px.reshape(-1))


def compressed_msg(ts, ros1, ns, seq, rgb: np.ndarray, fmt: str = "jpeg"):
    ok, data = cv2.imencode(".jpg" if fmt == "jpeg" else ".png", rgb[..., ::-1],
                            [cv2.IMWRITE_JPEG_QUALITY, 95] if fmt == "jpeg" else [])
    assert ok
    Msg = ts.types["sensor_msgs/msg/CompressedImage"]
    return Msg(header=_header(ts, ros1, ns, seq, "camera"), format=fmt, data=data.reshape(-1))


def odometry_msg(ts, ros1, ns, seq, x: float, y: float):
    t = ts.types
    pose = t["geometry_msgs/msg/Pose"](position=t["geometry_msgs/msg/Point"](x=x, y=y, z=0.0),
                                      orientation=t["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0))
    zero3 = t["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
    cov = np.zeros(36, dtype=np.float64)
    return t["nav_msgs/msg/Odometry"](
        header=_header(ts, ros1, ns, seq, "odom"), child_frame_id="base_link",
        pose=t["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=cov),
        twist=t["geometry_msgs/msg/TwistWithCovariance"](twist=t["geometry_msgs/msg/Twist"](linear=zero3, angular=zero3),
                                                         covariance=cov))


def navsat_msg(ts, ros1, ns, seq, lat: float, lon: float):
    t = ts.types
    status = t["sensor_msgs/msg/NavSatStatus"](status=0, service=1)
    return t["sensor_msgs/msg/NavSatFix"](header=_header(ts, ros1, ns, seq, "gps"), status=status, latitude=lat,
                                          longitude=lon, altitude=0.0, position_covariance=np.zeros(9),
                                          position_covariance_type=0)


def write_bag(path: Path, frames: list[np.ndarray], *, kind: str = "mcap", image: str = "rgb8",
              topic: str = "/camera/image_raw", positions: np.ndarray | None = None,
              positions_topic: str = "/odom", gps: np.ndarray | None = None) -> Path:
    """Write ``frames`` (RGB uint8) at 10 Hz as ``image`` ("rgb8", "bgr8", "mono8", "bgra8", "jpeg", "png",
    or another encoding name) on ``topic``; ``positions`` x, y metres ``[n, 2]`` as nav_msgs/Odometry at
    20 Hz over the same time span (linear between frame positions); ``gps`` lat, lon ``[n, 2]`` per frame
    as NavSatFix on /fix. ``kind``: "mcap" or "db3" (ROS 2 folder ``path``), "bag" (ROS 1 file ``path``).
    Return the path to give to hbvpr.
    """
    ts2, ts1 = _stores()
    ros1 = kind == "bag"
    ts = ts1 if ros1 else ts2
    if ros1:
        from rosbags.rosbag1 import Writer

        writer = Writer(path)
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        plugin = StoragePlugin.MCAP if kind == "mcap" else StoragePlugin.SQLITE3
        writer = Writer(path, version=9, storage_plugin=plugin)
    ser = ts.serialize_ros1 if ros1 else ts.serialize_cdr
    with writer as w:
        compressed = image in ("jpeg", "png")
        img_type = "sensor_msgs/msg/CompressedImage" if compressed else "sensor_msgs/msg/Image"
        cam = w.add_connection(topic, img_type, typestore=ts)
        odo = w.add_connection(positions_topic, "nav_msgs/msg/Odometry", typestore=ts) if positions is not None else None
        fix = w.add_connection("/fix", "sensor_msgs/msg/NavSatFix", typestore=ts) if gps is not None else None
        records = []
        for i, rgb in enumerate(frames):
            ns = T0_NS + i * FRAME_PERIOD_NS
            msg = compressed_msg(ts, ros1, ns, i, rgb, image) if compressed else image_msg(ts, ros1, ns, i, rgb, image)
            records.append((ns, 0, cam, img_type, msg))
            if gps is not None:
                records.append((ns, 2, fix, "sensor_msgs/msg/NavSatFix", navsat_msg(ts, ros1, ns, i, *gps[i])))
        if positions is not None:
            n = len(frames)
            for j in range(2 * n - 1):
                ns = T0_NS + j * FRAME_PERIOD_NS // 2
                x, y = (positions[j // 2] + positions[(j + 1) // 2]) / 2.0
                records.append((ns, 1, odo, "nav_msgs/msg/Odometry", odometry_msg(ts, ros1, ns, j, float(x), float(y))))
        for ns, _, conn, typ, msg in sorted(records, key=lambda r: (r[0], r[1])):
            w.write(conn, ns, ser(msg, typ))
    return path
