"""Build realistic ROS messages and bags for tests (rosbags writers, no binaries committed).

Messages are rosbags objects of :data:`recorder.ros_types.TYPESTORE` (ROS 2) or
:data:`recorder.ros_types.ROS1_TYPESTORE` (``ros1=True``). :func:`camera_scene` gives a
small robot recording (a camera with Image + CameraInfo + CompressedImage, a lidar cloud,
/tf, /tf_static, 2D and 3D detections and one unsupported topic); :func:`write_ros2_bag` and
:func:`write_ros1_bag` store any list of :class:`Rec` as .mcap / .db3 / .bag.
"""

from __future__ import annotations

import math
import struct
import zlib
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys.store import Typestore

from recorder import ros_types as rt
from recorder.model import CameraIntrinsics, Image, Label, PointCloud, Transform
from recorder.sink import KIND_IMAGE


@dataclass(frozen=True)
class Rec:
    topic: str
    msgtype: str
    t_ns: int  # log / receive time
    msg: Any


def _ts(ros1: bool) -> Typestore:
    return rt.ROS1_TYPESTORE if ros1 else rt.TYPESTORE


def _t(name: str, ros1: bool) -> Any:
    return _ts(ros1).types[name]


def time_msg(stamp_ns: int, ros1: bool = False) -> Any:
    sec, nsec = divmod(stamp_ns, 1_000_000_000)
    return _t("builtin_interfaces/msg/Time", ros1)(sec=sec, nanosec=nsec)


def header(stamp_ns: int, frame_id: str, ros1: bool = False, seq: int = 0) -> Any:
    cls = _t("std_msgs/msg/Header", ros1)
    if ros1:
        return cls(seq=seq, stamp=time_msg(stamp_ns, ros1), frame_id=frame_id)
    return cls(stamp=time_msg(stamp_ns, ros1), frame_id=frame_id)


# ---------------------------------------------------------------- images
def pixels(width: int, height: int, channels: int, seed: int) -> np.ndarray:
    """A deterministic (height, width, channels) uint8 test pattern."""
    y, x = np.mgrid[0:height, 0:width]
    planes = [(x * (c + 1) + y * 3 + seed * 7) % 256 for c in range(channels)]
    return np.stack(planes, axis=-1).astype(np.uint8)


def image_msg(
    stamp_ns: int,
    frame_id: str,
    *,
    width: int = 32,
    height: int = 24,
    encoding: str = "rgb8",
    seed: int = 0,
    ros1: bool = False,
) -> Any:
    channels = {"rgb8": 3, "bgr8": 3, "mono8": 1, "rgba8": 4}[encoding]
    data = pixels(width, height, channels, seed).reshape(-1)
    return _t("sensor_msgs/msg/Image", ros1)(
        header=header(stamp_ns, frame_id, ros1),
        height=height,
        width=width,
        encoding=encoding,
        is_bigendian=0,
        step=width * channels,
        data=data,
    )


def png_bytes(img: np.ndarray) -> bytes:
    """A real (zlib-compressed, CRC-checked) PNG of a (h, w, c) uint8 array, c in 1, 3, 4."""
    height, width, channels = img.shape
    colour = {1: 0, 3: 2, 4: 6}[channels]
    raw = b"".join(b"\x00" + img[row].tobytes() for row in range(height))

    def chunk(tag: bytes, body: bytes) -> bytes:
        crc = zlib.crc32(tag + body) & 0xFFFFFFFF
        return struct.pack(">I", len(body)) + tag + body + struct.pack(">I", crc)

    ihdr = struct.pack(">IIBBBBB", width, height, 8, colour, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", ihdr)
        + chunk(b"IDAT", zlib.compress(raw))
        + chunk(b"IEND", b"")
    )


def jpeg_header_bytes(width: int, height: int, channels: int = 3) -> bytes:
    """The marker segments of a baseline JFIF up to its SOF0 (what a size parser reads)."""
    app0 = b"JFIF\x00\x01\x01\x00\x00\x01\x00\x01\x00\x00"
    dqt = b"\x00" + bytes(range(1, 65))
    comps = b"".join(bytes([i + 1, 0x11, 0]) for i in range(channels))
    sof = struct.pack(">BHHB", 8, height, width, channels) + comps

    def seg(marker: int, body: bytes) -> bytes:
        return bytes([0xFF, marker]) + struct.pack(">H", len(body) + 2) + body

    return b"\xff\xd8" + seg(0xE0, app0) + seg(0xDB, dqt) + seg(0xC0, sof) + b"\xff\xd9"


def compressed_image_msg(
    stamp_ns: int, frame_id: str, data: bytes, fmt: str = "png", ros1: bool = False
) -> Any:
    return _t("sensor_msgs/msg/CompressedImage", ros1)(
        header=header(stamp_ns, frame_id, ros1),
        format=fmt,
        data=np.frombuffer(data, dtype=np.uint8),
    )


def camera_info_msg(
    stamp_ns: int,
    frame_id: str,
    *,
    width: int = 32,
    height: int = 24,
    fx: float = 30.0,
    fy: float = 30.0,
    ros1: bool = False,
) -> Any:
    cx, cy = width / 2.0, height / 2.0
    k = np.array([fx, 0, cx, 0, fy, cy, 0, 0, 1], dtype=np.float64)
    r = np.eye(3).reshape(-1)
    p = np.array([fx, 0, cx, 0, 0, fy, cy, 0, 0, 0, 1, 0], dtype=np.float64)
    d = np.array([0.01, -0.02, 0.0, 0.0, 0.001])
    roi = _t("sensor_msgs/msg/RegionOfInterest", ros1)(
        x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
    )
    fields: dict[str, Any] = (
        {"D": d, "K": k, "R": r, "P": p} if ros1 else {"d": d, "k": k, "r": r, "p": p}
    )
    return _t("sensor_msgs/msg/CameraInfo", ros1)(
        header=header(stamp_ns, frame_id, ros1),
        height=height,
        width=width,
        distortion_model="plumb_bob",
        binning_x=0,
        binning_y=0,
        roi=roi,
        **fields,
    )


# ---------------------------------------------------------------- point clouds
def pointcloud_msg(
    stamp_ns: int,
    frame_id: str,
    xyz: np.ndarray,
    *,
    ros1: bool = False,
    bigendian: bool = False,
    float64: bool = False,
    height: int = 1,
    row_pad: int = 0,
) -> Any:
    """PointCloud2 with fields x, y, z, intensity (float32 or float64 coordinates) and
    ``row_pad`` unused bytes at the end of every row."""
    n = xyz.shape[0]
    width = n // height
    order = ">" if bigendian else "<"
    ctype = "f8" if float64 else "f4"
    dtype = np.dtype(
        {
            "names": ["x", "y", "z", "intensity"],
            "formats": [order + ctype] * 3 + [order + "f4"],
            "offsets": [0, 8, 16, 24] if float64 else [0, 4, 8, 12],
            "itemsize": 32 if float64 else 16,
        }
    )
    pts = np.zeros(n, dtype=dtype)
    pts["x"], pts["y"], pts["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    pts["intensity"] = np.arange(n, dtype=np.float32)
    rows = pts.view(np.uint8).reshape(height, width * dtype.itemsize)
    pad = np.full((height, row_pad), 0xAB, dtype=np.uint8)
    data = np.ascontiguousarray(np.concatenate([rows, pad], axis=1)).reshape(-1)
    pf = _t("sensor_msgs/msg/PointField", ros1)
    code = 8 if float64 else 7
    fields = [
        pf(name=name, offset=int(dtype.fields[name][1]), datatype=c, count=1)
        for name, c in (("x", code), ("y", code), ("z", code), ("intensity", 7))
    ]
    return _t("sensor_msgs/msg/PointCloud2", ros1)(
        header=header(stamp_ns, frame_id, ros1),
        height=height,
        width=width,
        fields=fields,
        is_bigendian=bigendian,
        point_step=dtype.itemsize,
        row_step=width * dtype.itemsize + row_pad,
        data=data,
        is_dense=bool(np.isfinite(xyz).all()),
    )


# ---------------------------------------------------------------- transforms
def transform_stamped(
    stamp_ns: int,
    parent: str,
    child: str,
    translation: Sequence[float],
    rotation: Sequence[float] = (0.0, 0.0, 0.0, 1.0),
    ros1: bool = False,
) -> Any:
    g = "geometry_msgs/msg/"
    tr = _t(g + "Transform", ros1)(
        translation=_t(g + "Vector3", ros1)(x=translation[0], y=translation[1], z=translation[2]),
        rotation=_t(g + "Quaternion", ros1)(
            x=rotation[0], y=rotation[1], z=rotation[2], w=rotation[3]
        ),
    )
    return _t(g + "TransformStamped", ros1)(
        header=header(stamp_ns, parent, ros1), child_frame_id=child, transform=tr
    )


def tf_msg(transforms: Iterable[Any], ros1: bool = False) -> Any:
    return _t(rt.TF_MESSAGE, ros1)(transforms=list(transforms))


# ---------------------------------------------------------------- detections
def _pose_cov() -> Any:
    g = "geometry_msgs/msg/"
    ts = rt.TYPESTORE
    pose = ts.types[g + "Pose"](
        position=ts.types[g + "Point"](x=0.0, y=0.0, z=0.0),
        orientation=ts.types[g + "Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
    )
    return ts.types[g + "PoseWithCovariance"](pose=pose, covariance=np.zeros(36))


def detection2d_array_msg(
    stamp_ns: int,
    frame_id: str,
    detections: Sequence[tuple[Sequence[tuple[str, float]], str]],
    *,
    per_detection_header: bool = True,
) -> Any:
    """ROS 2 Detection2DArray; ``detections`` = [([(class_id, score), ...], id), ...]."""
    ts = rt.TYPESTORE.types
    out = []
    for i, (hyps, det_id) in enumerate(detections):
        results = [
            ts["vision_msgs/msg/ObjectHypothesisWithPose"](
                hypothesis=ts["vision_msgs/msg/ObjectHypothesis"](class_id=c, score=s),
                pose=_pose_cov(),
            )
            for c, s in hyps
        ]
        bbox = ts["vision_msgs/msg/BoundingBox2D"](
            center=ts["vision_msgs/msg/Pose2D"](
                position=ts["vision_msgs/msg/Point2D"](x=10.0 + i, y=8.0), theta=0.0
            ),
            size_x=6.0,
            size_y=4.0,
        )
        det_header = header(stamp_ns, frame_id) if per_detection_header else header(0, "")
        out.append(
            ts["vision_msgs/msg/Detection2D"](
                header=det_header, results=results, bbox=bbox, id=det_id
            )
        )
    return ts["vision_msgs/msg/Detection2DArray"](header=header(stamp_ns, frame_id), detections=out)


def detection3d_array_msg(
    stamp_ns: int,
    frame_id: str,
    detections: Sequence[tuple[Sequence[tuple[str, float]], str]],
) -> Any:
    ts = rt.TYPESTORE.types
    g = "geometry_msgs/msg/"
    out = []
    for hyps, det_id in detections:
        results = [
            ts["vision_msgs/msg/ObjectHypothesisWithPose"](
                hypothesis=ts["vision_msgs/msg/ObjectHypothesis"](class_id=c, score=s),
                pose=_pose_cov(),
            )
            for c, s in hyps
        ]
        bbox = ts["vision_msgs/msg/BoundingBox3D"](
            center=_pose_cov().pose, size=ts[g + "Vector3"](x=1.0, y=2.0, z=1.5)
        )
        out.append(
            ts["vision_msgs/msg/Detection3D"](
                header=header(stamp_ns, frame_id), results=results, bbox=bbox, id=det_id
            )
        )
    return ts["vision_msgs/msg/Detection3DArray"](header=header(stamp_ns, frame_id), detections=out)


def string_msg(text: str, ros1: bool = False) -> Any:
    return _t("std_msgs/msg/String", ros1)(data=text)


# ---------------------------------------------------------------- a scene
T0 = 1_700_000_000_000_000_000
CAMERA_FRAME = "camera_color_optical_frame"
LIDAR_FRAME = "lidar"


def lidar_points(i: int, n: int = 200) -> np.ndarray:
    rng = np.random.default_rng(i)
    pts = rng.uniform(-5.0, 5.0, size=(n, 3)).astype(np.float32)
    pts[:3] = np.nan  # some invalid returns, as real lidars have
    return pts


def camera_scene(
    frames: int = 5, *, ros1: bool = False, detections: bool = True, unsupported: bool = True
) -> list[Rec]:
    """A 10 Hz camera (+ compressed PNG), lidar, tf, tf_static, detections, in log order."""
    recs: list[Rec] = []
    static = [
        transform_stamped(T0, "base_link", CAMERA_FRAME, (0.1, 0.0, 0.5), ros1=ros1),
        transform_stamped(T0, "base_link", LIDAR_FRAME, (0.0, 0.0, 0.8), ros1=ros1),
    ]
    recs.append(Rec("/tf_static", rt.TF_MESSAGE, T0, tf_msg(static, ros1)))
    for i in range(frames):
        stamp = T0 + i * 100_000_000
        log = stamp + 5_000_000
        yaw = 0.1 * i
        recs.append(
            Rec(
                "/tf",
                rt.TF_MESSAGE,
                log,
                tf_msg(
                    [
                        transform_stamped(
                            stamp,
                            "odom",
                            "base_link",
                            (0.5 * i, 0.0, 0.0),
                            (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)),
                            ros1=ros1,
                        )
                    ],
                    ros1,
                ),
            )
        )
        recs.append(
            Rec(
                "/camera/color/camera_info",
                rt.CAMERA_INFO,
                log,
                camera_info_msg(stamp, CAMERA_FRAME, ros1=ros1),
            )
        )
        recs.append(
            Rec(
                "/camera/color/image_raw",
                rt.IMAGE,
                log + 1,
                image_msg(stamp, CAMERA_FRAME, seed=i, ros1=ros1),
            )
        )
        recs.append(
            Rec(
                "/camera/color/image_raw/compressed",
                rt.COMPRESSED_IMAGE,
                log + 2,
                compressed_image_msg(
                    stamp, CAMERA_FRAME, png_bytes(pixels(32, 24, 3, i)), "png", ros1
                ),
            )
        )
        recs.append(
            Rec(
                "/lidar/points",
                rt.POINTCLOUD2,
                log + 3,
                pointcloud_msg(stamp, LIDAR_FRAME, lidar_points(i), ros1=ros1),
            )
        )
        if detections and not ros1:
            recs.append(
                Rec(
                    "/camera/detections",
                    rt.DETECTION2D_ARRAY,
                    log + 4,
                    detection2d_array_msg(
                        stamp, CAMERA_FRAME, [([("person", 0.9)], f"track-{i % 2}")]
                    ),
                )
            )
            recs.append(
                Rec(
                    "/lidar/detections",
                    rt.DETECTION3D_ARRAY,
                    log + 5,
                    detection3d_array_msg(stamp, LIDAR_FRAME, [([("car", 0.7)], "")]),
                )
            )
        if unsupported:
            recs.append(Rec("/chatter", "std_msgs/msg/String", log + 6, string_msg("hi", ros1)))
    recs.sort(key=lambda r: r.t_ns)
    return recs


# ---------------------------------------------------------------- writers
def serialize(rec: Rec, ros1: bool = False) -> bytes:
    ts = _ts(ros1)
    if ros1:
        return bytes(ts.serialize_ros1(rec.msg, rec.msgtype))
    return bytes(ts.serialize_cdr(rec.msg, rec.msgtype))


def write_ros2_bag(
    path: Path, recs: Sequence[Rec], storage: str = "mcap", typestore: Typestore | None = None
) -> Path:
    """A rosbag2 folder at ``path`` (storage "mcap" or "sqlite3"); returns the folder.

    ``typestore`` (default :data:`recorder.ros_types.TYPESTORE`) defines and serializes the
    messages: a test can write a bag whose types differ from the recorder's own.
    """
    ts = typestore or rt.TYPESTORE
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    with Writer2(path, version=9, storage_plugin=plugin) as writer:
        conns: dict[str, Any] = {}
        for rec in recs:
            conn = conns.get(rec.topic)
            if conn is None:
                conn = conns[rec.topic] = writer.add_connection(
                    rec.topic, rec.msgtype, typestore=ts
                )
            writer.write(conn, rec.t_ns, bytes(ts.serialize_cdr(rec.msg, rec.msgtype)))
    return path


def write_ros1_bag(path: Path, recs: Sequence[Rec]) -> Path:
    with Writer1(path) as writer:
        conns: dict[str, Any] = {}
        for rec in recs:
            conn = conns.get(rec.topic)
            if conn is None:
                conn = conns[rec.topic] = writer.add_connection(
                    rec.topic, rec.msgtype, typestore=rt.ROS1_TYPESTORE
                )
            writer.write(conn, rec.t_ns, serialize(rec, ros1=True))
    return path


# ---------------------------------------------------------------- a recording sink
class FakeSink:
    def __init__(self) -> None:
        self.calls: list[tuple[str, Any]] = []
        self.intrinsics: dict[str, CameraIntrinsics] = {}
        self.images: dict[str, Image] = {}
        self.clouds: dict[str, PointCloud] = {}
        self.transforms: list[Transform] = []
        self.added: list[tuple[str, str, list[Label]]] = []

    def write_intrinsics(self, ci: CameraIntrinsics) -> None:
        assert ci.uuid not in self.intrinsics, "intrinsics written twice"
        self.intrinsics[ci.uuid] = ci
        self.calls.append(("intrinsics", ci.uuid))

    def write_image(self, img: Image) -> None:
        assert img.camera_intrinsics_uuid in self.intrinsics, "image before its intrinsics"
        self.images[img.uuid] = img
        self.calls.append(("image", img.uuid))

    def write_pointcloud(self, pc: PointCloud) -> None:
        self.clouds[pc.uuid] = pc
        self.calls.append(("cloud", pc.uuid))

    def write_transform(self, tf: Transform) -> None:
        self.transforms.append(tf)
        self.calls.append(("tf", (tf.parent, tf.child)))

    def add_labels(self, data_uuid: str, kind: str, labels: Sequence[Label]) -> None:
        store = self.images if kind == KIND_IMAGE else self.clouds
        assert data_uuid in store, "labels for a datum that was not written"
        self.added.append((data_uuid, kind, list(labels)))
        self.calls.append(("labels", data_uuid))

    def labels_of(self, data_uuid: str) -> list[str]:
        datum = self.images.get(data_uuid) or self.clouds[data_uuid]
        names = [lb.name for lb in datum.labels]
        names += [lb.name for u, _, ls in self.added if u == data_uuid for lb in ls]
        return names
