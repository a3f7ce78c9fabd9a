"""ROS 2 recordings for the tests, written with the official ``mcap`` and ``mcap-ros2-support``
packages (real CDR, real ``ros2msg`` schemas), as ``ros2 bag record -s mcap`` would.

A :class:`Drive` is a robot's motion: straight legs and turns in place at fixed speeds, sampled
as odometry at ``pose_hz`` and camera frames at ``camera_hz``. Frames are tiny images whose
colour encodes their index (``frame_color``), so a test can tell which frame a step got.
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass, field

import numpy as np
from mcap.writer import CompressionType
from mcap_ros2.writer import Writer
from PIL import Image

SEPARATOR = "=" * 80 + "\n"
TIME = "int32 sec\nuint32 nanosec\n"
HEADER = "builtin_interfaces/Time stamp\nstring frame_id\n"
POSE = "geometry_msgs/Point position\ngeometry_msgs/Quaternion orientation\n"


def _msgdef(main: str, *deps: tuple[str, str]) -> str:
    return main + "".join(f"{SEPARATOR}MSG: {name}\n{text}" for name, text in deps)


_HEADER_DEPS = (("std_msgs/Header", HEADER), ("builtin_interfaces/Time", TIME))
_POSE_DEPS = (("geometry_msgs/Pose", POSE), ("geometry_msgs/Point", "float64 x\nfloat64 y\nfloat64 z\n"),
              ("geometry_msgs/Quaternion", "float64 x\nfloat64 y\nfloat64 z\nfloat64 w\n"))
MSGDEFS = {
    "sensor_msgs/msg/CompressedImage": _msgdef("std_msgs/Header header\nstring format\nuint8[] data\n",
                                               *_HEADER_DEPS),
    "sensor_msgs/msg/Image": _msgdef("std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\n"
                                     "uint8 is_bigendian\nuint32 step\nuint8[] data\n", *_HEADER_DEPS),
    "nav_msgs/msg/Odometry": _msgdef(
        "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/PoseWithCovariance pose\n"
        "geometry_msgs/TwistWithCovariance twist\n", *_HEADER_DEPS,
        ("geometry_msgs/PoseWithCovariance", "geometry_msgs/Pose pose\nfloat64[36] covariance\n"), *_POSE_DEPS,
        ("geometry_msgs/TwistWithCovariance", "geometry_msgs/Twist twist\nfloat64[36] covariance\n"),
        ("geometry_msgs/Twist", "geometry_msgs/Vector3 linear\ngeometry_msgs/Vector3 angular\n"),
        ("geometry_msgs/Vector3", "float64 x\nfloat64 y\nfloat64 z\n")),
    "geometry_msgs/msg/PoseStamped": _msgdef("std_msgs/Header header\ngeometry_msgs/Pose pose\n", *_HEADER_DEPS,
                                             *_POSE_DEPS),
    "std_msgs/msg/String": "string data\n",
}

#: A route: (metres forward, degrees turned left) legs, one of the two zero in each.
SQUARE_ROUTE = [(1.0, 0), (0, 45), (0.5, 0), (0, -30), (0.25, 0)]
#: Its VLN-CE actions at 0.25 m / 15°.
SQUARE_ACTIONS = [1, 1, 1, 1, 2, 2, 2, 1, 1, 3, 3, 1, 0]


def frame_color(k: int) -> tuple[int, int, int]:
    """A colour per frame index, far apart in every channel from its neighbours'."""
    return ((k * 37) % 200 + 28, (k * 91) % 200 + 28, (k * 53) % 200 + 28)


def frame_index(rgb: np.ndarray) -> int:
    """The frame index whose colour is nearest the image's mean colour."""
    mean = rgb.reshape(-1, 3).mean(axis=0)
    return int(np.argmin([np.abs(mean - frame_color(k)).sum() for k in range(2000)]))


def stamp(ns: int) -> dict:
    return {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}


@dataclass
class Drive:
    route: list = field(default_factory=lambda: list(SQUARE_ROUTE))
    speed: float = 0.5  # m/s
    turn_rate: float = 45.0  # deg/s
    pose_hz: float = 20.0
    camera_hz: float = 10.0
    camera_offset: float = 0.02  # s: frames are not on the pose clock
    start_ns: int = 1_700_000_000_000_000_000
    size: tuple[int, int] = (32, 24)

    def pose_at(self, t: float) -> tuple[float, float, float]:
        """(x, y, yaw in radians) at ``t`` seconds after the start."""
        x = y = yaw = 0.0
        for metres, degrees in self.route:
            duration = metres / self.speed if metres else abs(degrees) / self.turn_rate
            part = min(max(t, 0.0), duration) / duration if duration else 1.0
            if metres:
                x += metres * part * math.cos(yaw)
                y += metres * part * math.sin(yaw)
            else:
                yaw += math.radians(degrees) * part
            t -= duration
        return x, y, yaw

    @property
    def duration(self) -> float:
        return sum(m / self.speed if m else abs(d) / self.turn_rate for m, d in self.route) + 0.5

    def pose_times(self) -> list[float]:
        return [i / self.pose_hz for i in range(int(self.duration * self.pose_hz) + 1)]

    def frame_times(self) -> list[float]:
        return [self.camera_offset + i / self.camera_hz for i in range(int(self.duration * self.camera_hz))]

    def ns(self, t: float) -> int:
        return self.start_ns + round(t * 1e9)


def jpeg(rgb: np.ndarray, fmt: str = "JPEG") -> bytes:
    out = io.BytesIO()
    Image.fromarray(rgb).save(out, format=fmt, quality=95)
    return out.getvalue()


def frame_pixels(k: int, size: tuple[int, int]) -> np.ndarray:
    w, h = size
    return np.broadcast_to(np.array(frame_color(k), dtype=np.uint8), (h, w, 3)).copy()


def odometry(ns: int, x: float, y: float, yaw: float) -> dict:
    pose = {"position": {"x": x, "y": y, "z": 0.0},
            "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2), "w": math.cos(yaw / 2)}}
    zero = {"x": 0.0, "y": 0.0, "z": 0.0}
    return {"header": {"stamp": stamp(ns), "frame_id": "odom"}, "child_frame_id": "base_link",
            "pose": {"pose": pose, "covariance": [0.0] * 36},
            "twist": {"twist": {"linear": zero, "angular": zero}, "covariance": [0.0] * 36}}


def write_bag(path, drive: Drive | None = None, *, instruction: str | None = "walk ahead, turn left, then right",
              compression: str = "zstd", camera: str = "compressed", image_format: str = "jpeg",
              camera_topic: str = "/camera/color/image_raw/compressed", pose_topic: str = "/odom",
              pose_schema: str = "nav_msgs/msg/Odometry", drop_frames=(),
              pose_gap: tuple[float, float] | None = None, shuffle: int | None = None,
              extra_camera: str | None = None, segments: list[tuple[float, str]] | None = None,
              chunk_size: int = 4096, edit_pose=None, unset_stamps: bool = False) -> Drive:
    """Writes a recording of ``drive`` to ``path``; returns the drive.

    ``camera``: ``compressed`` (CompressedImage, ``image_format`` jpeg or png), ``rgb8`` or ``bgr8``
    (Image), or ``none`` (no camera topic). ``drop_frames``: frame indexes left out. ``pose_gap``:
    (from, to) seconds with no odometry. ``shuffle``: a seed; messages are written in a shuffled order,
    so log times and header stamps both arrive out of order. ``segments``: (seconds, text) markers on
    ``/fnav/segment``. ``edit_pose(t, (x, y, yaw))`` gives the pose recorded at ``t`` seconds
    instead (a glitch, a reset). ``unset_stamps``: every header stamp 0 (the log times are right).
    """
    drive = drive or Drive()
    kind = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}[compression]
    messages = []  # (log ns, topic, schema name, message)
    for t in drive.pose_times():
        if pose_gap and pose_gap[0] < t < pose_gap[1]:
            continue
        pose = drive.pose_at(t) if edit_pose is None else edit_pose(t, drive.pose_at(t))
        message = odometry(0 if unset_stamps else drive.ns(t), *pose)
        if pose_schema == "geometry_msgs/msg/PoseStamped":
            message = {"header": message["header"], "pose": message["pose"]["pose"]}
        messages.append((drive.ns(t), pose_topic, pose_schema, message))
    topics = [] if camera == "none" else [camera_topic] + ([extra_camera] if extra_camera else [])
    for k, t in enumerate(drive.frame_times()):
        if k in drop_frames:
            continue
        header = {"stamp": stamp(0 if unset_stamps else drive.ns(t)), "frame_id": "camera"}
        rgb = frame_pixels(k, drive.size)
        if camera == "compressed":
            message = {"header": header, "format": image_format, "data": jpeg(rgb, image_format.upper())}
            schema = "sensor_msgs/msg/CompressedImage"
        elif camera in ("rgb8", "bgr8"):
            pixels = rgb if camera == "rgb8" else rgb[:, :, ::-1]
            h, w, _ = pixels.shape
            message = {"header": header, "height": h, "width": w, "encoding": camera, "is_bigendian": 0,
                       "step": w * 3, "data": np.ascontiguousarray(pixels).tobytes()}
            schema = "sensor_msgs/msg/Image"
        else:
            continue
        for topic in topics:
            messages.append((drive.ns(t), topic, schema, message))
    for seconds, text in segments or ():
        messages.append((drive.ns(seconds), "/fnav/segment", "std_msgs/msg/String", {"data": text}))
    if shuffle is not None:
        order = np.random.default_rng(shuffle).permutation(len(messages))
        messages = [messages[i] for i in order]
    else:
        messages.sort(key=lambda m: m[0])
    with open(path, "wb") as f:
        writer = Writer(f, chunk_size=chunk_size, compression=kind)
        schemas = {}
        for log_ns, topic, schema_name, message in messages:
            if schema_name not in schemas:
                schemas[schema_name] = writer.register_msgdef(schema_name, MSGDEFS[schema_name])
            writer.write_message(topic, schemas[schema_name], message, log_time=log_ns, publish_time=log_ns)
        if instruction is not None:
            writer.add_metadata("fnav", {"instruction": instruction})
        writer.finish()
    return drive
