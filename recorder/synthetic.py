"""A synthetic robot with exactly known geometry: cameras, a lidar, a moving base, a tf tree.

Pure and deterministic: no I/O, no clocks, no randomness. Message objects are rosbags
messages of :data:`recorder.ros_types.TYPESTORE`. The same :class:`RobotConfig` always
yields the same messages, so a test can compare what a recorder stored with what
:meth:`SyntheticRobot.messages` generates, and compute expected query results from
:meth:`SyntheticRobot.pose_of` and :attr:`SyntheticRobot.world_objects`.

Frames (ROS conventions)::

    map -> odom            static, known offset (config.map_to_odom)
    odom -> base_link      dynamic, from the path, on /tf at config.tf_rate_hz
    base_link -> camera_i  static; camera i yawed by i*360/N degrees, optical convention
                           (z forward, x right, y down)
    base_link -> lidar     static

Topics: ``/camera_i/image_raw``, ``/camera_i/camera_info``, ``/camera_i/detections``,
``/lidar/points``, ``/lidar/detections``, ``/tf``, ``/tf_static``.

Image pixels are a fixed per-camera pattern with the image's index (uint64 little endian)
stamped into the first 8 bytes, see :meth:`SyntheticRobot.image_data`.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any, Final, NamedTuple

import numpy as np

from recorder.ros_types import (
    CAMERA_INFO,
    DETECTION2D_ARRAY,
    DETECTION3D_ARRAY,
    IMAGE,
    POINTCLOUD2,
    TF_MESSAGE,
    TYPESTORE,
)

NS: Final = 1_000_000_000
DEFAULT_START_NS: Final = 1_700_000_000 * NS

MAP_FRAME: Final = "map"
ODOM_FRAME: Final = "odom"
BASE_FRAME: Final = "base_link"
LIDAR_FRAME: Final = "lidar"
TF_TOPIC: Final = "/tf"
TF_STATIC_TOPIC: Final = "/tf_static"
LIDAR_POINTS_TOPIC: Final = "/lidar/points"
LIDAR_DETECTIONS_TOPIC: Final = "/lidar/detections"

CHANNELS: Final[dict[str, int]] = {
    "mono8": 1,
    "rgb8": 3,
    "bgr8": 3,
    "rgba8": 4,
    "bgra8": 4,
}
PATHS: Final = ("circle", "line")

# Rotation of an optical frame (z forward, x right, y down) in a body frame (x forward,
# y left, z up): columns are the optical axes in body coordinates.
_R_BODY_OPTICAL: Final = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])

_FLOAT32 = 7  # sensor_msgs/PointField FLOAT32


def camera_frame(i: int) -> str:
    return f"camera_{i}"


def image_topic(i: int) -> str:
    return f"/camera_{i}/image_raw"


def camera_info_topic(i: int) -> str:
    return f"/camera_{i}/camera_info"


def camera_detections_topic(i: int) -> str:
    return f"/camera_{i}/detections"


@dataclass(frozen=True, slots=True)
class WorldObject:
    """A named object at a fixed position of the map frame."""

    name: str  # instance name, used as the detection id
    label: str  # class label
    position: tuple[float, float, float]  # map frame, metres
    size: tuple[float, float, float] = (0.5, 0.5, 1.0)
    score: float = 0.9


def _default_objects() -> tuple[WorldObject, ...]:
    # Around the default circle (radius 5 about the odom origin, which is (2, 1) in map).
    return (
        WorldObject("chair_1", "chair", (10.0, 1.0, 0.5), (0.6, 0.6, 1.0), 0.9),
        WorldObject("person_1", "person", (2.0, 9.0, 0.9), (0.5, 0.4, 1.8), 0.8),
        WorldObject("tree_1", "tree", (-6.0, 0.0, 1.5), (1.0, 1.0, 3.0), 0.7),
        WorldObject("car_1", "car", (3.0, -7.0, 0.8), (4.0, 1.8, 1.5), 0.95),
        WorldObject("box_1", "box", (2.0, 1.0, 0.3), (0.6, 0.6, 0.6), 0.6),
    )


@dataclass(frozen=True, slots=True)
class RobotConfig:
    cameras: int = 3
    rate_hz: float = 15.0
    width: int = 640
    height: int = 480
    encoding: str = "rgb8"
    hfov_deg: float = 90.0
    max_range: float = 10.0  # view pyramid depth of cameras, detection range of the lidar
    lidar: bool = True
    lidar_rate_hz: float = 10.0
    lidar_points: int = 2048
    lidar_radius: float = 4.0  # points lie on a cylinder of this radius about the lidar
    detections: bool = True
    tf_rate_hz: float = 50.0
    tf_static_period_s: float = 0.0  # 0: /tf_static once at start; > 0: repeated
    path: str = "circle"  # "circle" about the odom origin, or "line" along odom +x
    speed: float = 1.0  # m/s along the path
    radius: float = 5.0  # circle radius, metres
    start_ns: int = DEFAULT_START_NS
    map_to_odom: tuple[float, float, float, float] = (2.0, 1.0, 0.0, 0.0)  # x, y, z, yaw
    camera_mount_radius: float = 0.2
    camera_height: float = 0.3
    lidar_offset: tuple[float, float, float] = (0.0, 0.0, 0.5)
    world_objects: tuple[WorldObject, ...] = field(default_factory=_default_objects)

    def validate(self) -> RobotConfig:
        """Self when every value is usable; ValueError naming the bad one otherwise."""
        if not 0 <= self.cameras <= 64:
            raise ValueError(f"cameras must be 0..64, got {self.cameras}")
        for name in ("rate_hz", "lidar_rate_hz", "tf_rate_hz", "hfov_deg", "max_range"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if not 0 < self.hfov_deg < 180:
            raise ValueError(f"hfov_deg must be in (0, 180), got {self.hfov_deg}")
        if self.width < 8 or self.height < 1:
            raise ValueError(f"image size {self.width}x{self.height} too small (min 8x1)")
        if self.encoding not in CHANNELS:
            raise ValueError(
                f"encoding {self.encoding!r} not supported (one of {', '.join(CHANNELS)})"
            )
        if self.path not in PATHS:
            raise ValueError(f"path {self.path!r} not supported (one of {', '.join(PATHS)})")
        if self.lidar and self.lidar_points < 1:
            raise ValueError(f"lidar_points must be >= 1, got {self.lidar_points}")
        if self.path == "circle" and self.radius <= 0:
            raise ValueError(f"radius must be > 0, got {self.radius}")
        if self.tf_static_period_s < 0:
            raise ValueError("tf_static_period_s must be >= 0")
        return self


class SyntheticMessage(NamedTuple):
    stamp_ns: int
    topic: str
    msgtype: str
    msg: Any


# ---------------------------------------------------------------- small rigid-body math
def yaw_matrix(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def make_pose(rotation: np.ndarray, translation: tuple[float, float, float]) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = rotation
    out[:3, 3] = translation
    return out


def quaternion_of(rotation: np.ndarray) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation matrix, w >= 0."""
    m = rotation
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        w, x, y, z = (
            0.25 * s,
            (m[2, 1] - m[1, 2]) / s,
            (m[0, 2] - m[2, 0]) / s,
            (m[1, 0] - m[0, 1]) / s,
        )
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        w, x, y, z = (
            (m[2, 1] - m[1, 2]) / s,
            0.25 * s,
            (m[0, 1] + m[1, 0]) / s,
            (m[0, 2] + m[2, 0]) / s,
        )
    elif m[1, 1] > m[2, 2]:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        w, x, y, z = (
            (m[0, 2] - m[2, 0]) / s,
            (m[0, 1] + m[1, 0]) / s,
            0.25 * s,
            (m[1, 2] + m[2, 1]) / s,
        )
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        w, x, y, z = (
            (m[1, 0] - m[0, 1]) / s,
            (m[0, 2] + m[2, 0]) / s,
            (m[1, 2] + m[2, 1]) / s,
            (0.25 * s),
        )
    if w < 0:
        x, y, z, w = -x, -y, -z, -w
    return (float(x), float(y), float(z), float(w))


def matrix_of(q: tuple[float, float, float, float]) -> np.ndarray:
    """Rotation matrix of a unit quaternion (x, y, z, w)."""
    x, y, z, w = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


# ---------------------------------------------------------------- the robot
class SyntheticRobot:
    """Generates the robot's messages and answers ground-truth questions about it."""

    def __init__(self, config: RobotConfig | None = None) -> None:
        self.config = (config or RobotConfig()).validate()
        c = self.config
        self.types = TYPESTORE.types
        self.camera_ids: tuple[int, ...] = tuple(range(c.cameras))
        self.world_objects: tuple[WorldObject, ...] = c.world_objects
        self.channels = CHANNELS[c.encoding]
        self.step = c.width * self.channels
        self.fx = (c.width / 2.0) / math.tan(math.radians(c.hfov_deg) / 2.0)
        self.fy = self.fx
        self.cx = c.width / 2.0
        self.cy = c.height / 2.0
        self._tan_h = (c.width / 2.0) / self.fx
        self._tan_v = (c.height / 2.0) / self.fy
        x, y, z, yaw = c.map_to_odom
        self._map_odom = make_pose(yaw_matrix(yaw), (x, y, z))
        self._base_sensor: dict[str, np.ndarray] = {}
        for i in self.camera_ids:
            yaw_i = 2.0 * math.pi * i / c.cameras
            r = c.camera_mount_radius
            self._base_sensor[camera_frame(i)] = make_pose(
                yaw_matrix(yaw_i) @ _R_BODY_OPTICAL,
                (r * math.cos(yaw_i), r * math.sin(yaw_i), c.camera_height),
            )
        if c.lidar:
            self._base_sensor[LIDAR_FRAME] = make_pose(np.eye(3), c.lidar_offset)
        self._patterns: dict[int, np.ndarray] = {}
        self._cloud_data: np.ndarray | None = None
        self._objects_map = np.array([o.position for o in self.world_objects], dtype=np.float64)

    # ------------------------------------------------------------ frames and poses
    @property
    def frames(self) -> tuple[str, ...]:
        return (MAP_FRAME, ODOM_FRAME, BASE_FRAME, *self._base_sensor)

    def odom_to_base(self, stamp_ns: int) -> np.ndarray:
        """Pose of base_link in odom at a time (exact, continuous)."""
        c = self.config
        t = (stamp_ns - c.start_ns) / NS
        s = c.speed * t
        if c.path == "line":
            return make_pose(np.eye(3), (s, 0.0, 0.0))
        angle = s / c.radius
        return make_pose(
            yaw_matrix(angle + math.pi / 2.0),
            (c.radius * math.cos(angle), c.radius * math.sin(angle), 0.0),
        )

    def static_transform(self, child: str) -> np.ndarray:
        """The fixed pose of a sensor frame in base_link (or of odom in map)."""
        if child == ODOM_FRAME:
            return self._map_odom.copy()
        try:
            return self._base_sensor[child].copy()
        except KeyError:
            raise KeyError(f"no static frame {child!r}") from None

    def pose_of(self, frame: str, stamp_ns: int) -> np.ndarray:
        """4x4 pose of ``frame`` in the map frame at ``stamp_ns``."""
        if frame == MAP_FRAME:
            return np.eye(4)
        if frame == ODOM_FRAME:
            return self._map_odom.copy()
        map_base = self._map_odom @ self.odom_to_base(stamp_ns)
        if frame == BASE_FRAME:
            return map_base
        if frame in self._base_sensor:
            return map_base @ self._base_sensor[frame]
        raise KeyError(f"unknown frame {frame!r}")

    # ------------------------------------------------------------ timing
    def _stamps(self, rate_hz: float, duration_s: float) -> Iterator[tuple[int, int]]:
        end = math.inf if math.isinf(duration_s) else round(duration_s * NS)
        k = 0
        while True:
            offset = round(k * NS / rate_hz)
            if offset >= end:
                return
            yield k, self.config.start_ns + offset
            k += 1

    def _count(self, rate_hz: float, duration_s: float) -> int:
        end = round(duration_s * NS)
        n = max(0, math.ceil(end * rate_hz / NS) - 1)
        while round(n * NS / rate_hz) < end:
            n += 1
        while n > 0 and round((n - 1) * NS / rate_hz) >= end:
            n -= 1
        return n

    def expected_image_count(self, duration_s: float) -> int:
        """Images per camera that :meth:`messages` yields for ``duration_s``."""
        return self._count(self.config.rate_hz, duration_s)

    def expected_counts(self, duration_s: float) -> dict[str, int]:
        """Messages per topic that :meth:`messages` yields for ``duration_s``."""
        c = self.config
        out: dict[str, int] = {}
        if duration_s <= 0:
            return out
        static = (
            1 if c.tf_static_period_s == 0 else self._count(1.0 / c.tf_static_period_s, duration_s)
        )
        out[TF_STATIC_TOPIC] = static
        out[TF_TOPIC] = self._count(c.tf_rate_hz, duration_s)
        n_img = self.expected_image_count(duration_s)
        for i in self.camera_ids:
            out[camera_info_topic(i)] = n_img
            out[image_topic(i)] = n_img
            if c.detections:
                out[camera_detections_topic(i)] = n_img
        if c.lidar:
            n_lidar = self._count(c.lidar_rate_hz, duration_s)
            out[LIDAR_POINTS_TOPIC] = n_lidar
            if c.detections:
                out[LIDAR_DETECTIONS_TOPIC] = n_lidar
        return {k: v for k, v in out.items() if v > 0}

    def topics(self) -> dict[str, str]:
        """Every topic this robot publishes: ``{topic: msgtype}``."""
        c = self.config
        out = {TF_STATIC_TOPIC: TF_MESSAGE, TF_TOPIC: TF_MESSAGE}
        for i in self.camera_ids:
            out[camera_info_topic(i)] = CAMERA_INFO
            out[image_topic(i)] = IMAGE
            if c.detections:
                out[camera_detections_topic(i)] = DETECTION2D_ARRAY
        if c.lidar:
            out[LIDAR_POINTS_TOPIC] = POINTCLOUD2
            if c.detections:
                out[LIDAR_DETECTIONS_TOPIC] = DETECTION3D_ARRAY
        return out

    # ------------------------------------------------------------ ground truth
    def object_in_frame(self, obj: WorldObject, frame: str, stamp_ns: int) -> np.ndarray:
        """Position of a world object in a sensor frame at a time."""
        inv = np.linalg.inv(self.pose_of(frame, stamp_ns))
        return inv[:3, :3] @ np.asarray(obj.position) + inv[:3, 3]

    def in_view(self, camera: int, point_map: tuple[float, float, float], stamp_ns: int) -> bool:
        """Whether a map point lies inside camera ``camera``'s view pyramid at a time."""
        inv = np.linalg.inv(self.pose_of(camera_frame(camera), stamp_ns))
        x, y, z = inv[:3, :3] @ np.asarray(point_map, dtype=np.float64) + inv[:3, 3]
        return bool(
            0 < z <= self.config.max_range
            and abs(x) <= z * self._tan_h
            and abs(y) <= z * self._tan_v
        )

    def objects_in_view(self, camera: int, stamp_ns: int) -> list[WorldObject]:
        return [o for o in self.world_objects if self.in_view(camera, o.position, stamp_ns)]

    def objects_near_lidar(self, stamp_ns: int) -> list[WorldObject]:
        """World objects within ``max_range`` of the lidar (its field of view is 360 deg)."""
        centre = self.pose_of(LIDAR_FRAME, stamp_ns)[:3, 3]
        return [
            o
            for o in self.world_objects
            if float(np.linalg.norm(np.asarray(o.position) - centre)) <= self.config.max_range
        ]

    def intrinsic_matrix(self) -> np.ndarray:
        return np.array(
            [self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0], dtype=np.float64
        )

    # ------------------------------------------------------------ payload data
    def _pattern(self, camera: int) -> np.ndarray:
        pat = self._patterns.get(camera)
        if pat is None:
            c = self.config
            rows = np.arange(c.height, dtype=np.uint32)[:, None, None]
            cols = np.arange(c.width, dtype=np.uint32)[None, :, None]
            chans = np.arange(self.channels, dtype=np.uint32)[None, None, :]
            pat = ((rows + 2 * cols + 85 * chans + 40 * camera) % 256).astype(np.uint8)
            pat = pat.reshape(-1)
            pat.flags.writeable = False
            self._patterns[camera] = pat
        return pat

    def image_data(self, camera: int, index: int) -> np.ndarray:
        """The pixel bytes (uint8, height*step) of image ``index`` of camera ``camera``."""
        data = self._pattern(camera).copy()
        data[:8] = np.frombuffer(int(index).to_bytes(8, "little"), dtype=np.uint8)
        return data

    def cloud_points(self) -> np.ndarray:
        """The lidar's points (float32 [N, 4]: x, y, z, intensity) in the lidar frame."""
        c = self.config
        n = c.lidar_points
        rings = 16
        per_ring = math.ceil(n / rings)
        k = np.arange(n)
        ring = (k // per_ring).astype(np.float64)
        angle = 2.0 * math.pi * (k % per_ring) / per_ring
        z = -1.0 + 2.0 * ring / (rings - 1)
        pts = np.stack(
            [c.lidar_radius * np.cos(angle), c.lidar_radius * np.sin(angle), z, ring],
            axis=1,
        )
        return pts.astype(np.float32)

    def _cloud_bytes(self) -> np.ndarray:
        if self._cloud_data is None:
            data = self.cloud_points().reshape(-1).view(np.uint8)
            data.flags.writeable = False
            self._cloud_data = data
        return self._cloud_data

    # ------------------------------------------------------------ message builders
    def _header(self, stamp_ns: int, frame: str) -> Any:
        t = self.types
        sec, nsec = divmod(stamp_ns, NS)
        return t["std_msgs/msg/Header"](
            stamp=t["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), frame_id=frame
        )

    def _transform_stamped(self, stamp_ns: int, parent: str, child: str, pose: np.ndarray) -> Any:
        t = self.types
        x, y, z = (float(v) for v in pose[:3, 3])
        qx, qy, qz, qw = quaternion_of(pose[:3, :3])
        return t["geometry_msgs/msg/TransformStamped"](
            header=self._header(stamp_ns, parent),
            child_frame_id=child,
            transform=t["geometry_msgs/msg/Transform"](
                translation=t["geometry_msgs/msg/Vector3"](x=x, y=y, z=z),
                rotation=t["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw),
            ),
        )

    def tf_static_message(self, stamp_ns: int) -> Any:
        transforms = [self._transform_stamped(stamp_ns, MAP_FRAME, ODOM_FRAME, self._map_odom)]
        for child, pose in self._base_sensor.items():
            transforms.append(self._transform_stamped(stamp_ns, BASE_FRAME, child, pose))
        return self.types[TF_MESSAGE](transforms=transforms)

    def tf_message(self, stamp_ns: int) -> Any:
        pose = self.odom_to_base(stamp_ns)
        return self.types[TF_MESSAGE](
            transforms=[self._transform_stamped(stamp_ns, ODOM_FRAME, BASE_FRAME, pose)]
        )

    def camera_info_message(self, camera: int, stamp_ns: int) -> Any:
        c = self.config
        t = self.types
        p = np.array([self.fx, 0.0, self.cx, 0.0, 0.0, self.fy, self.cy, 0.0, 0.0, 0.0, 1.0, 0.0])
        return t[CAMERA_INFO](
            header=self._header(stamp_ns, camera_frame(camera)),
            height=c.height,
            width=c.width,
            distortion_model="plumb_bob",
            d=np.zeros(5, dtype=np.float64),
            k=self.intrinsic_matrix(),
            r=np.eye(3, dtype=np.float64).reshape(-1),
            p=p,
            binning_x=0,
            binning_y=0,
            roi=t["sensor_msgs/msg/RegionOfInterest"](
                x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
            ),
        )

    def image_message(self, camera: int, index: int, stamp_ns: int) -> Any:
        c = self.config
        return self.types[IMAGE](
            header=self._header(stamp_ns, camera_frame(camera)),
            height=c.height,
            width=c.width,
            encoding=c.encoding,
            is_bigendian=0,
            step=self.step,
            data=self.image_data(camera, index),
        )

    def pointcloud_message(self, stamp_ns: int) -> Any:
        t = self.types
        n = self.config.lidar_points
        fields = [
            t["sensor_msgs/msg/PointField"](name=name, offset=4 * j, datatype=_FLOAT32, count=1)
            for j, name in enumerate(("x", "y", "z", "intensity"))
        ]
        return t[POINTCLOUD2](
            header=self._header(stamp_ns, LIDAR_FRAME),
            height=1,
            width=n,
            fields=fields,
            is_bigendian=False,
            point_step=16,
            row_step=16 * n,
            data=self._cloud_bytes().copy(),
            is_dense=True,
        )

    def _hypothesis(self, obj: WorldObject, position: np.ndarray) -> Any:
        t = self.types
        return t["vision_msgs/msg/ObjectHypothesisWithPose"](
            hypothesis=t["vision_msgs/msg/ObjectHypothesis"](class_id=obj.label, score=obj.score),
            pose=t["geometry_msgs/msg/PoseWithCovariance"](
                pose=self._pose_msg(position), covariance=np.zeros(36, dtype=np.float64)
            ),
        )

    def _pose_msg(self, position: np.ndarray) -> Any:
        t = self.types
        x, y, z = (float(v) for v in position)
        return t["geometry_msgs/msg/Pose"](
            position=t["geometry_msgs/msg/Point"](x=x, y=y, z=z),
            orientation=t["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
        )

    def detection2d_message(self, camera: int, stamp_ns: int) -> Any:
        t = self.types
        frame = camera_frame(camera)
        header = self._header(stamp_ns, frame)
        detections = []
        for obj in self.objects_in_view(camera, stamp_ns):
            p = self.object_in_frame(obj, frame, stamp_ns)
            u = self.fx * p[0] / p[2] + self.cx
            v = self.fy * p[1] / p[2] + self.cy
            size_x = self.fx * max(obj.size[0], obj.size[1]) / p[2]
            size_y = self.fy * obj.size[2] / p[2]
            detections.append(
                t["vision_msgs/msg/Detection2D"](
                    header=header,
                    results=[self._hypothesis(obj, p)],
                    bbox=t["vision_msgs/msg/BoundingBox2D"](
                        center=t["vision_msgs/msg/Pose2D"](
                            position=t["vision_msgs/msg/Point2D"](x=float(u), y=float(v)),
                            theta=0.0,
                        ),
                        size_x=float(size_x),
                        size_y=float(size_y),
                    ),
                    id=obj.name,
                )
            )
        return t[DETECTION2D_ARRAY](header=header, detections=detections)

    def detection3d_message(self, stamp_ns: int) -> Any:
        t = self.types
        header = self._header(stamp_ns, LIDAR_FRAME)
        inv = np.linalg.inv(self.pose_of(LIDAR_FRAME, stamp_ns))
        detections = []
        for obj in self.objects_near_lidar(stamp_ns):
            p = inv[:3, :3] @ np.asarray(obj.position) + inv[:3, 3]
            sx, sy, sz = obj.size
            detections.append(
                t["vision_msgs/msg/Detection3D"](
                    header=header,
                    results=[self._hypothesis(obj, p)],
                    bbox=t["vision_msgs/msg/BoundingBox3D"](
                        center=self._pose_msg(p),
                        size=t["geometry_msgs/msg/Vector3"](x=sx, y=sy, z=sz),
                    ),
                    id=obj.name,
                )
            )
        return t[DETECTION3D_ARRAY](header=header, detections=detections)

    # ------------------------------------------------------------ streams
    def _stream_tf_static(self, duration_s: float) -> Iterator[SyntheticMessage]:
        c = self.config
        if c.tf_static_period_s == 0:
            if duration_s > 0:
                yield SyntheticMessage(
                    c.start_ns, TF_STATIC_TOPIC, TF_MESSAGE, self.tf_static_message(c.start_ns)
                )
            return
        for _, stamp in self._stamps(1.0 / c.tf_static_period_s, duration_s):
            yield SyntheticMessage(
                stamp, TF_STATIC_TOPIC, TF_MESSAGE, self.tf_static_message(stamp)
            )

    def _stream_tf(self, duration_s: float) -> Iterator[SyntheticMessage]:
        for _, stamp in self._stamps(self.config.tf_rate_hz, duration_s):
            yield SyntheticMessage(stamp, TF_TOPIC, TF_MESSAGE, self.tf_message(stamp))

    def _stream_camera(self, camera: int, duration_s: float) -> Iterator[SyntheticMessage]:
        detections = self.config.detections
        for k, stamp in self._stamps(self.config.rate_hz, duration_s):
            yield SyntheticMessage(
                stamp,
                camera_info_topic(camera),
                CAMERA_INFO,
                self.camera_info_message(camera, stamp),
            )
            yield SyntheticMessage(
                stamp, image_topic(camera), IMAGE, self.image_message(camera, k, stamp)
            )
            if detections:
                yield SyntheticMessage(
                    stamp,
                    camera_detections_topic(camera),
                    DETECTION2D_ARRAY,
                    self.detection2d_message(camera, stamp),
                )

    def _stream_lidar(self, duration_s: float) -> Iterator[SyntheticMessage]:
        detections = self.config.detections
        for _, stamp in self._stamps(self.config.lidar_rate_hz, duration_s):
            yield SyntheticMessage(
                stamp, LIDAR_POINTS_TOPIC, POINTCLOUD2, self.pointcloud_message(stamp)
            )
            if detections:
                yield SyntheticMessage(
                    stamp,
                    LIDAR_DETECTIONS_TOPIC,
                    DETECTION3D_ARRAY,
                    self.detection3d_message(stamp),
                )

    def messages(self, duration_s: float) -> Iterator[SyntheticMessage]:
        """Every message with a stamp in ``[start_ns, start_ns + duration_s)``, in stamp order.

        ``duration_s`` may be ``math.inf`` (an endless, lazily generated stream).

        Ties are broken by a fixed stream order (tf_static, tf, cameras by index, lidar), so
        the sequence is fully deterministic.
        """
        streams: list[Iterator[SyntheticMessage]] = [
            self._stream_tf_static(duration_s),
            self._stream_tf(duration_s),
        ]
        streams += [self._stream_camera(i, duration_s) for i in self.camera_ids]
        if self.config.lidar:
            streams.append(self._stream_lidar(duration_s))
        keyed = [_ranked(rank, stream) for rank, stream in enumerate(streams)]
        for _, _, _, msg in heapq.merge(*keyed, key=lambda item: item[:3]):
            yield msg


def _ranked(
    rank: int, stream: Iterator[SyntheticMessage]
) -> Iterator[tuple[int, int, int, SyntheticMessage]]:
    for seq, m in enumerate(stream):
        yield (m.stamp_ns, rank, seq, m)
