"""ROS 1 / ROS 2 bags through ``rosbags.highlevel.AnyReader``: image topics and pose topics.

Camera calibrations: ``sensor_msgs/CameraInfo`` (:func:`read_camera_info`, for ``--camera BAG:TOPIC``).
Images: ``sensor_msgs/Image`` (bgr8, rgb8, mono8, bgra8, rgba8, mono16, 8UC1/8UC3/8UC4) and
``sensor_msgs/CompressedImage`` (anything cv2.imdecode reads).  Timestamps come from the
message header stamp, or the bag's receive time when the stamp is zero.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from ..errors import TrocarposeError
from .frames import BitDepth, Frame, FrameSource, to_bgr8

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
POSE_TYPES = (
    "geometry_msgs/msg/PoseStamped",
    "geometry_msgs/msg/PoseWithCovarianceStamped",
    "geometry_msgs/msg/TransformStamped",
    "nav_msgs/msg/Odometry",
)


def _bag_paths(bag: str | Path) -> list[Path]:
    p = Path(bag)
    if not p.exists():
        raise TrocarposeError(f"{p}: bag not found")
    if p.is_file() and p.suffix.lower() in (".db3", ".mcap"):
        p = p.parent  # a ROS 2 bag is the folder around its storage files
    if p.is_dir() and not (p / "metadata.yaml").is_file():
        raise TrocarposeError(f"{p}: not a ROS 2 bag folder (no metadata.yaml)")
    if p.is_file() and p.suffix.lower() != ".bag":
        raise TrocarposeError(f"{p}: not a ROS bag (expected a .bag file or a ROS 2 bag folder)")
    return [p]


def _open_reader(bag: str | Path):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    paths = _bag_paths(bag)
    try:
        reader = AnyReader(paths, default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        reader.open()
    except Exception as exc:  # rosbags raises its own error types for corrupt bags
        raise TrocarposeError(f"{paths[0]}: cannot read bag ({str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__})") from None
    return reader


def _topics(reader) -> dict[str, str]:
    return {c.topic: c.msgtype for c in reader.connections}


def _pick_connections(reader, bag, topic: str | None, types: tuple[str, ...], what: str):
    topics = _topics(reader)
    listing = ", ".join(f"{t} ({m})" for t, m in sorted(topics.items())) or "none"
    if topic is None:
        cands = sorted(t for t, m in topics.items() if m in types)
        if not cands:  # naming a topic cannot help: there is none to name
            raise TrocarposeError(f"{bag}: the bag has no {what} topic ({', '.join(types)}; topics: {listing})")
        if len(cands) != 1:
            raise TrocarposeError(
                f"{bag}: give the {what} topic as BAG:TOPIC ({len(cands)} {what} topics; topics: {listing})"
            )
        topic = cands[0]
    if topic not in topics:
        raise TrocarposeError(f"{bag}: no topic {topic} (topics: {listing})")
    if topics[topic] not in types:
        raise TrocarposeError(f"{bag}: topic {topic} is {topics[topic]}, not {'an' if what[0] in 'aeiou' else 'a'} {what} topic ({', '.join(types)})")
    return topic, [c for c in reader.connections if c.topic == topic]


def _stamp_s(msg, bag_ns: int) -> float:
    header = getattr(msg, "header", None)
    if header is not None:
        st = header.stamp
        t = float(st.sec) + float(st.nanosec) * 1e-9
        if t > 0:
            return t
    return bag_ns * 1e-9


def decode_image_msg(msg, depth: BitDepth | None = None) -> np.ndarray:
    """A deserialised sensor_msgs Image or CompressedImage -> (H, W, 3) BGR uint8 (16-bit pixels
    by the stream's ``depth`` where given, see :class:`~trocarpose.io.frames.BitDepth`).

    Raises ValueError with the reason (unsupported encoding, wrong data size, undecodable).
    """
    import cv2

    if hasattr(msg, "format") and not hasattr(msg, "encoding"):
        from .images import decode_image_bytes

        img, why = decode_image_bytes(bytes(msg.data), cv2.IMREAD_UNCHANGED)  # damaged JPEGs refused too
        if img is None:
            raise ValueError(f"cannot decode compressed image (format '{msg.format}': {why})")
        return to_bgr8(img, depth)
    enc = str(msg.encoding).lower()
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    channels = {"bgr8": 3, "rgb8": 3, "mono8": 1, "8uc1": 1, "8uc3": 3, "bgra8": 4, "rgba8": 4, "8uc4": 4,
                "mono16": 1, "16uc1": 1}
    if enc not in channels:
        raise ValueError(f"unsupported encoding '{msg.encoding}'")
    c = channels[enc]
    bpp = 2 if enc in ("mono16", "16uc1") else 1
    data = np.frombuffer(bytes(msg.data), dtype=np.uint8)
    if h <= 0 or w <= 0 or step < w * c * bpp or data.size < h * step:
        raise ValueError(f"{w}x{h} {msg.encoding} image with step {step} needs {h * step} bytes, got {data.size}")
    rows = data[: h * step].reshape(h, step)[:, : w * c * bpp]
    if bpp == 2:
        dt = ">u2" if msg.is_bigendian else "<u2"
        img = rows.copy().view(dt).reshape(h, w).astype(np.uint16)
    else:
        img = rows.reshape(h, w, c) if c > 1 else rows.reshape(h, w)
    if enc == "rgb8":
        img = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2BGR)
    elif enc == "rgba8":
        img = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGBA2BGR)
    return to_bgr8(np.ascontiguousarray(img), depth)


class BagImageSource(FrameSource):
    """Frames of one image topic of a ROS 1 bag file or ROS 2 bag folder."""

    def __init__(self, bag: str | Path, topic: str | None = None):
        self.bag = Path(bag)
        self.reader = _open_reader(bag)
        try:
            self.topic, self.connections = _pick_connections(self.reader, self.bag, topic, IMAGE_TYPES, "image")
        except TrocarposeError:
            self.reader.close()
            raise
        self.spec = f"{self.bag}:{self.topic}"
        self._length = sum(int(c.msgcount) for c in self.connections)
        if self._length == 0:
            self.reader.close()
            raise TrocarposeError(f"{self.spec}: topic has no messages")

    @property
    def length(self) -> int:
        return self._length

    @property
    def frame_size(self) -> tuple[int, int] | None:
        """(width, height) [px] of the topic's first image, so that a camera of another size is
        refused before the bag is read (as a video's is); None when that message cannot be read
        (its frame says why)."""
        if not hasattr(self, "_first_size"):
            self._first_size = None
            for conn, _, raw in self.reader.messages(connections=self.connections):
                try:
                    img = decode_image_msg(self.reader.deserialize(raw, conn.msgtype))
                    self._first_size = (int(img.shape[1]), int(img.shape[0]))
                except Exception:  # a damaged first frame is reported as every frame is, by __iter__
                    pass
                break
        return self._first_size

    def __iter__(self) -> Iterator[Frame]:
        depth = BitDepth()
        for i, (conn, bag_ns, raw) in enumerate(self.reader.messages(connections=self.connections)):
            name = f"{self.topic}#{i}"
            try:
                msg = self.reader.deserialize(raw, conn.msgtype)
            except Exception as exc:
                yield Frame(i, bag_ns * 1e-9, None, name, f"cannot read message {i} on {self.topic}: {exc}")
                continue
            t = _stamp_s(msg, bag_ns)
            try:
                img = decode_image_msg(msg, depth)
            except ValueError as exc:
                yield Frame(i, t, None, name, f"cannot read message {i} on {self.topic}: {exc}")
                continue
            yield Frame(i, t, img, name, None)

    def close(self) -> None:
        try:
            self.reader.close()
        except Exception:
            pass


def list_topics(bag: str | Path) -> dict[str, str]:
    """{topic: message type} of a bag."""
    reader = _open_reader(bag)
    try:
        return _topics(reader)
    finally:
        reader.close()


def read_pose_topic(bag: str | Path, topic: str | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Poses of one topic: (timestamps_s (N,), positions_mm (N,3), quaternions (N,4) x,y,z,w).

    Accepts geometry_msgs PoseStamped, PoseWithCovarianceStamped, TransformStamped and
    nav_msgs Odometry.  ROS positions are metres (REP 103) and are converted to millimetres.
    """
    reader = _open_reader(bag)
    try:
        topic, conns = _pick_connections(reader, Path(bag), topic, POSE_TYPES, "pose")
        ts, ps, qs = [], [], []
        for conn, bag_ns, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.msgtype.endswith("TransformStamped"):
                pos, rot = msg.transform.translation, msg.transform.rotation
            else:
                pose = msg.pose.pose if conn.msgtype.endswith(("WithCovarianceStamped", "Odometry")) else msg.pose
                pos, rot = pose.position, pose.orientation
            ts.append(_stamp_s(msg, bag_ns))
            ps.append([pos.x, pos.y, pos.z])
            qs.append([rot.x, rot.y, rot.z, rot.w])
    finally:
        reader.close()
    if not ts:
        raise TrocarposeError(f"{bag}:{topic}: topic has no messages")
    return np.asarray(ts, float), np.asarray(ps, float) * 1000.0, np.asarray(qs, float)


CAMERA_INFO_TYPES = ("sensor_msgs/msg/CameraInfo",)


@dataclass
class BagCameraInfo:
    """The first ``sensor_msgs/CameraInfo`` message of a bag topic, as plain values.

    spec: ``BAG:TOPIC`` (for messages); K: 9 floats [px], row-major; D: the distortion
    coefficients; width, height: the full sensor resolution [px] K belongs to; distortion_model:
    as published (``""`` when the driver left it empty); binning: (x, y), 0 or 1 for none; roi:
    (x_offset, y_offset, width, height) [px], all 0 for the full image; stamp_s: the first
    message's time [s]; changed: ``(time [s], field names)`` of the first later message whose
    calibration differs from the first one's, or None.
    """

    spec: str
    K: list[float]
    D: list[float]
    width: int
    height: int
    distortion_model: str
    binning: tuple[int, int]
    roi: tuple[int, int, int, int]
    stamp_s: float
    count: int
    changed: tuple[float, list[str]] | None = None


def _msg_field(msg, name: str):
    """A CameraInfo field by its ROS 2 name: ROS 1's message definition spells the matrices
    upper-case (K, D, R, P), and rosbags keeps the bag's own spelling."""
    if hasattr(msg, name):
        return getattr(msg, name)
    return getattr(msg, name.upper())


def _calibration(msg) -> dict:
    """The fields of a CameraInfo that say how its images map to rays (not its header)."""
    roi = msg.roi
    return {
        "K": [float(v) for v in _msg_field(msg, "k")],
        "D": [float(v) for v in _msg_field(msg, "d")],
        "width": int(msg.width),
        "height": int(msg.height),
        "distortion_model": str(msg.distortion_model),
        "binning": (int(msg.binning_x), int(msg.binning_y)),
        "roi": (int(roi.x_offset), int(roi.y_offset), int(roi.width), int(roi.height)),
    }


def _same(a, b) -> bool:
    # NaN != NaN would call every message of a NaN-holding topic a change; its first message is
    # refused anyway (load_camera checks it)
    return a == b or (isinstance(a, list) and len(a) == len(b)
                      and np.array_equal(np.asarray(a, float), np.asarray(b, float), equal_nan=True))


def read_camera_info(bag: str | Path, topic: str | None = None) -> BagCameraInfo:
    """The camera calibration a bag's ``sensor_msgs/CameraInfo`` topic publishes (ROS 1 or 2).

    topic None: the bag's only CameraInfo topic (several, or none, is an error listing them).
    The first message is the camera; every later one is compared with it, so that a calibration
    changed mid-recording is reported (``changed``) rather than silently applied to every frame.
    Raises TrocarposeError naming the bag and topic (missing, another type, no messages,
    unreadable message).
    """
    reader = _open_reader(bag)
    try:
        topic, conns = _pick_connections(reader, Path(bag), topic, CAMERA_INFO_TYPES, "camera_info")
        spec = f"{bag}:{topic}"
        first, changed, count = None, None, 0
        for conn, bag_ns, raw in reader.messages(connections=conns):
            try:
                msg = reader.deserialize(raw, conn.msgtype)
                cal = _calibration(msg)
            except Exception as exc:  # a truncated message, or a definition without these fields
                raise TrocarposeError(f"{spec}: cannot read message {count} ({str(exc).strip() or type(exc).__name__})") from None
            count += 1
            if first is None:
                first = (cal, _stamp_s(msg, bag_ns))
            elif changed is None:
                diff = [k for k in cal if not _same(cal[k], first[0][k])]
                if diff:
                    changed = (_stamp_s(msg, bag_ns), diff)
    finally:
        reader.close()
    if first is None:
        raise TrocarposeError(f"{spec}: topic has no messages")
    cal, stamp = first
    return BagCameraInfo(spec=spec, stamp_s=stamp, count=count, changed=changed, **cal)
