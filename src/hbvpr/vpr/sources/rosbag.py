"""Camera frames and positions from ROS recordings: ROS 1 ``.bag``, ROS 2 ``.db3`` and ``.mcap``.

Read with the pure-Python `rosbags` library (no ROS install; the optional extra ``hbvpr[ros]``).
A ROS 2 recording is a folder (``metadata.yaml`` + storage files); the folder, its ``metadata.yaml``
or one of its ``.db3``/``.mcap`` files may be given. A ROS 1 recording is one ``.bag`` file.

Time: every frame and position carries its message's ``header.stamp`` in nanoseconds (the time the
camera or the odometry measured it), or the recording time when the stamp is zero. ``start_s`` and
``stop_s`` count seconds from the first message of the recording (bag time, as ``rosbag info`` shows).

Image encodings: ``rgb8``, ``bgr8``, ``mono8``, ``bgra8``, ``rgba8`` (``sensor_msgs/Image``) and JPEG or
PNG data (``sensor_msgs/CompressedImage``); anything else is an error naming the encoding.

Positions (``--positions-topic``): ``nav_msgs/Odometry`` and ``geometry_msgs/PoseStamped`` /
``PoseWithCovarianceStamped`` give x, y in metres in their frame; ``sensor_msgs/NavSatFix`` is converted
to local metres east/north of the first fix (equirectangular projection on a sphere of radius
6,371,008.8 m: ``x = R cos(lat0) (lon - lon0)``, ``y = R (lat - lat0)``, radians; the error stays below
0.1% of the distance within 10 km of the first fix). Fixes with status -1 (no fix) or non-finite
coordinates are dropped.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from ...errors import ConfigError, HbvprError
from ...imagefile import BadImageError, decode_image
from .base import SourceOptions

BAG_SUFFIXES = (".bag", ".db3", ".mcap")
IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
POSITION_TYPES = ("nav_msgs/msg/Odometry", "geometry_msgs/msg/PoseStamped",
                  "geometry_msgs/msg/PoseWithCovarianceStamped", "sensor_msgs/msg/NavSatFix")
RAW_ENCODINGS = ("rgb8", "bgr8", "mono8", "bgra8", "rgba8")
EARTH_RADIUS_M = 6_371_008.8
_INSTALL = "reading ROS bags needs the optional extra: pip install 'hbvpr[ros]' (rosbags)"


@dataclass(frozen=True)
class TopicInfo:
    """One topic of a recording: message type, message count and mean rate in Hz (0 if < 2 messages)."""

    topic: str
    msgtype: str
    count: int
    rate_hz: float


@dataclass(frozen=True)
class BagFrame:
    """One decoded camera frame: RGB uint8 ``[H, W, 3]``, its index among the topic's messages, stamp."""

    index: int
    stamp_ns: int
    rgb: np.ndarray


def is_bag(path) -> bool:
    """Return True for a ROS recording path (``.bag``/``.db3``/``.mcap`` file or a rosbag2 folder)."""
    p = Path(path)
    if p.suffix.lower() in BAG_SUFFIXES:
        return True
    return p.is_dir() and (p / "metadata.yaml").is_file()


def _bag_root(path: Path) -> Path:
    """Return what `rosbags` opens: a ``.bag`` file, or the rosbag2 folder holding ``metadata.yaml``."""
    if not path.exists():
        raise HbvprError(f"ROS bag not found: {path}")
    if path.suffix.lower() == ".bag" or path.is_dir():
        return path
    if path.name == "metadata.yaml" or (path.parent / "metadata.yaml").is_file():
        return path.parent
    return path  # a bare .mcap/.db3 without metadata.yaml: rosbags reads the storage file itself


class _Bag:
    """An open recording (context manager) with its typestore and connections; errors name the file."""

    def __init__(self, path):
        try:
            from rosbags.highlevel import AnyReader
            from rosbags.typesys import Stores, get_typestore
        except ImportError:
            raise HbvprError(_INSTALL) from None
        self.path = Path(path)
        root = _bag_root(self.path)
        try:
            self.reader = AnyReader([root], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
            self.reader.open()
        except Exception as exc:  # rosbags raises its own, struct, sqlite and OS errors for bad files
            raise HbvprError(f"cannot read ROS bag {self.path}: {_reason(exc)}") from None

    def __enter__(self) -> "_Bag":
        return self

    def __exit__(self, *exc) -> None:
        try:
            self.reader.close()
        except Exception:  # closing a half-read corrupt file must not hide the first error
            pass

    def connections(self, topic: str, allowed: tuple[str, ...], what: str) -> list:
        conns = [c for c in self.reader.connections if c.topic == topic]
        if not conns:
            known = sorted({c.topic for c in self.reader.connections if c.msgtype in allowed})
            raise HbvprError(f"ROS bag {self.path} has no topic {topic!r}; its {what} topics: "
                             f"{', '.join(known) or 'none'}")
        bad = [c.msgtype for c in conns if c.msgtype not in allowed]
        if bad:
            raise HbvprError(f"topic {topic!r} in {self.path} carries {bad[0]}, not a {what} message "
                             f"({', '.join(allowed)})")
        return conns

    def messages(self, conns) -> Iterator[tuple[int, object]]:
        """Yield ``(stamp_ns, message)`` in recording order; a truncated file is an HbvprError."""
        try:
            for conn, log_ns, raw in self.reader.messages(connections=conns):
                msg = self.reader.deserialize(raw, conn.msgtype)
                yield _stamp_ns(msg, log_ns), msg
        except HbvprError:
            raise
        except Exception as exc:
            raise HbvprError(f"cannot read ROS bag {self.path}: {_reason(exc)}") from None


def _reason(exc: BaseException) -> str:
    text = str(exc).strip() or type(exc).__name__
    return text.splitlines()[0][:300]


def _stamp_ns(msg, log_ns: int) -> int:
    header = getattr(msg, "header", None)
    stamp = getattr(header, "stamp", None)
    if stamp is not None:
        ns = int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)
        if ns > 0:
            return ns
    return int(log_ns)


def bag_topics(path) -> list[TopicInfo]:
    """List every topic of a recording: type, message count and mean rate (Hz) from its recording times."""
    with _Bag(path) as bag:
        first: dict[int, int] = {}
        last: dict[int, int] = {}
        count: dict[int, int] = {}
        try:
            for conn, log_ns, _raw in bag.reader.messages(connections=bag.reader.connections):
                key = id(conn)
                first.setdefault(key, log_ns)
                last[key] = log_ns
                count[key] = count.get(key, 0) + 1
        except Exception as exc:
            raise HbvprError(f"cannot read ROS bag {bag.path}: {_reason(exc)}") from None
        by_topic: dict[str, list] = {}
        for conn in bag.reader.connections:
            by_topic.setdefault(conn.topic, []).append(conn)
        out = []
        for topic in sorted(by_topic):
            conns = by_topic[topic]
            n = sum(count.get(id(c), 0) for c in conns)
            t0 = min((first[id(c)] for c in conns if id(c) in first), default=0)
            t1 = max((last[id(c)] for c in conns if id(c) in last), default=0)
            rate = (n - 1) / ((t1 - t0) / 1e9) if n > 1 and t1 > t0 else 0.0
            out.append(TopicInfo(topic, conns[0].msgtype, n, rate))
        return out


def image_to_rgb(msg, where: str) -> np.ndarray:
    """Convert a ``sensor_msgs/Image`` or ``CompressedImage`` to RGB uint8 ``[H, W, 3]``."""
    import cv2

    if hasattr(msg, "encoding"):  # raw Image
        enc = str(msg.encoding).lower()
        if enc not in RAW_ENCODINGS:
            raise HbvprError(f"{where}: unsupported image encoding {msg.encoding!r} "
                             f"(supported: {', '.join(RAW_ENCODINGS)}, or CompressedImage JPEG/PNG)")
        channels = 1 if enc == "mono8" else (4 if enc in ("bgra8", "rgba8") else 3)
        h, w, step = int(msg.height), int(msg.width), int(msg.step)
        data = np.asarray(msg.data, dtype=np.uint8)
        if h <= 0 or w <= 0 or step < w * channels or data.size < h * step:
            raise HbvprError(f"{where}: image of {h}x{w} {enc} with step {step} holds {data.size} bytes")
        px = data[: h * step].reshape(h, step)[:, : w * channels].reshape(h, w, channels)
        conv = {"rgb8": None, "bgr8": cv2.COLOR_BGR2RGB, "mono8": cv2.COLOR_GRAY2RGB,
                "bgra8": cv2.COLOR_BGRA2RGB, "rgba8": cv2.COLOR_RGBA2RGB}[enc]
        return np.ascontiguousarray(px) if conv is None else cv2.cvtColor(px, conv)
    try:  # the one decoder: header and pixel-limit checks before OpenCV allocates
        return decode_image(np.asarray(msg.data, dtype=np.uint8), where)
    except BadImageError as exc:
        raise HbvprError(f"{where}: CompressedImage with format {msg.format!r} is not decodable JPEG/PNG data "
                         f"({exc.reason})") from None


def read_frames(path, topic: str, *, every: int = SourceOptions.every, start_s: float | None = None,
                stop_s: float | None = None) -> Iterator[BagFrame]:
    """Yield every ``every``-th image of ``topic`` whose bag time lies in ``[start_s, stop_s)``.

    ``index`` counts the topic's messages from 0 (before ``every``/``start``), so it names the message.
    """
    if every < 1:
        raise HbvprError(f"every must be >= 1, got {every}")
    with _Bag(path) as bag:
        conns = bag.connections(topic, IMAGE_TYPES, "image")
        t0 = bag.reader.start_time
        kept = 0
        for index, (stamp, msg) in enumerate(bag.messages(conns)):
            rel_s = (stamp - t0) / 1e9
            if start_s is not None and rel_s < start_s:
                continue
            if stop_s is not None and rel_s >= stop_s:
                break
            if kept % every == 0:
                yield BagFrame(index, stamp, image_to_rgb(msg, f"{path} {topic} message {index}"))
            kept += 1


def _xy(msg, msgtype: str, origin: list) -> tuple[float, float] | None:
    if msgtype == "sensor_msgs/msg/NavSatFix":
        lat, lon = float(msg.latitude), float(msg.longitude)
        if int(msg.status.status) < 0 or not (math.isfinite(lat) and math.isfinite(lon)):
            return None
        if not origin:
            origin.extend((lat, lon))
        lat0, lon0 = origin
        x = EARTH_RADIUS_M * math.cos(math.radians(lat0)) * math.radians(lon - lon0)
        return x, EARTH_RADIUS_M * math.radians(lat - lat0)
    pose = msg.pose.pose if msgtype != "geometry_msgs/msg/PoseStamped" else msg.pose
    x, y = float(pose.position.x), float(pose.position.y)
    return (x, y) if math.isfinite(x) and math.isfinite(y) else None


def read_positions(path, topic: str) -> tuple[np.ndarray, np.ndarray]:
    """Read a position topic: stamps int64 ``[n]`` (ns, increasing) and x, y float64 ``[n, 2]`` metres."""
    with _Bag(path) as bag:
        conns = bag.connections(topic, POSITION_TYPES, "position")
        origin: list = []
        stamps, xy = [], []
        for stamp, msg in bag.messages(conns):
            p = _xy(msg, conns[0].msgtype, origin)
            if p is not None:
                stamps.append(stamp)
                xy.append(p)
    if not stamps:
        raise HbvprError(f"position topic {topic!r} in {path} holds no valid positions")
    t = np.asarray(stamps, dtype=np.int64)
    order = np.argsort(t, kind="stable")
    return t[order], np.asarray(xy, dtype=np.float64)[order]


def interpolate_positions(stamps_ns, pos_stamps_ns, pos_xy, *, max_gap_s: float = 1.0) -> np.ndarray:
    """Linearly interpolate positions to ``stamps_ns``: float64 ``[n, 2]``; NaN where no position is near.

    A frame more than ``max_gap_s`` before the first or after the last position sample gets NaN (no
    ground truth for it: it matches nothing), never an extrapolated guess.
    """
    t = np.asarray(stamps_ns, dtype=np.int64)
    tp = np.asarray(pos_stamps_ns, dtype=np.int64)
    xy = np.asarray(pos_xy, dtype=np.float64)
    rel = (t - tp[0]).astype(np.float64)
    relp = (tp - tp[0]).astype(np.float64)
    out = np.stack([np.interp(rel, relp, xy[:, 0]), np.interp(rel, relp, xy[:, 1])], axis=1)
    gap_ns = max_gap_s * 1e9
    outside = (t < tp[0] - gap_ns) | (t > tp[-1] + gap_ns)
    out[outside] = np.nan
    return out


class BagSource:
    """The frames of one image topic of a recording, as a source (``vpr.sources`` protocol).

    Frame ``index`` counts the selected frames; ``video`` is the bag and ``frame_index`` the message's index
    on its topic; ``timestamp_s`` is bag time (seconds from the recording's first message); ``meta`` holds
    ``topic``, ``stamp_ns`` and, with ``positions_topic``, the interpolated ``x``, ``y`` in metres (left out where
    no position sample lies within 1 s of the frame).
    """

    def __init__(self, path: Path, options):
        if not options.topic:  # a recording with one image topic needs no --topic
            options = dataclasses.replace(options, topic=_only_image_topic(path))
        self.path, self.options, self.label = path, options, f"{path} {options.topic}"
        with _Bag(path) as bag:  # check the topics now, so a bad name fails before any work
            self.start_ns = int(bag.reader.start_time)
            self.count = sum(int(c.msgcount) for c in bag.connections(options.topic, IMAGE_TYPES, "image"))
            if options.positions_topic:
                bag.connections(options.positions_topic, POSITION_TYPES, "position")
        self.positions = read_positions(path, options.positions_topic) if options.positions_topic else None

    def __len__(self) -> int:
        return -(-self.count // self.options.every)  # an upper bound when --start/--stop cut the range

    def __iter__(self) -> Iterator:
        from .base import Frame

        o = self.options
        for index, bf in enumerate(read_frames(self.path, o.topic, every=o.every, start_s=o.start, stop_s=o.stop)):
            meta = {"topic": o.topic, "stamp_ns": bf.stamp_ns}
            if self.positions is not None:
                x, y = interpolate_positions([bf.stamp_ns], *self.positions)[0]
                if math.isfinite(x) and math.isfinite(y):  # no position near the frame: no x, y (no ground truth)
                    meta.update(x=float(x), y=float(y))
            yield Frame(bf.rgb, index, video=str(self.path), frame_index=bf.index,
                        timestamp_s=(bf.stamp_ns - self.start_ns) / 1e9, meta=meta)

    def close(self) -> None:
        """Nothing held between iterations."""


def _only_image_topic(path: Path) -> str:
    """Return the recording's one image topic; ConfigError (field ``topic``) naming them when there are none or
    several."""
    with _Bag(path) as bag:
        topics = sorted({c.topic for c in bag.reader.connections if c.msgtype in IMAGE_TYPES})
    if len(topics) == 1:
        return topics[0]
    found = f"its image topics: {', '.join(topics)}" if topics else "it records no images"
    raise ConfigError(f"{path} is a ROS bag: name its images with topic ({found}; hbvpr bag info {path} lists "
                      "them all)", "topic")


def accepts(spec: str) -> bool:
    """Return True for a ROS recording (source-module protocol)."""
    return is_bag(spec)


def open(spec: str, options) -> BagSource:  # noqa: A001 - the source-module protocol
    """Open a ROS recording's image topic ``options.topic`` as a source."""
    return BagSource(Path(spec), options)
