"""Sub-dataset as ROS 2 MCAP (profile ``ros2``, CDR messages, ``ros2msg`` schemas).

Written with the ``mcap`` package's Writer (zstd chunks, full index), serialized with
:data:`recorder.ros_types.TYPESTORE`; schemas are the typestore's ROS 2 message definitions,
so rosbags, the ``mcap`` reader and Foxglove decode every message. Topics (``F`` = the
datum's frame id, made topic-safe)::

    /F/image_raw              sensor_msgs/msg/Image
    /F/image_raw/compressed   sensor_msgs/msg/CompressedImage
    /F/camera_info            sensor_msgs/msg/CameraInfo (with each image that references one)
    /F/points                 sensor_msgs/msg/PointCloud2
    /F/labels/<category>      vision_msgs/msg/Detection2DArray (images) / Detection3DArray
                              (clouds): one detection per label, hypothesis class_id = label
                              name, score = confidence (0 when unknown), id = instance uuid
    /tf_static                tf2_msgs/msg/TFMessage: the last sample of every static edge
    /tf                       tf2_msgs/msg/TFMessage: one per dynamic sample

Log and publish times are the header stamps. tf samples are interleaved with the data in
time order when the data arrive sorted by time (the exporter asks for that whenever the
result set does not depend on the order). The file is written as ``PATH.part`` and renamed
at the end; a failed export leaves nothing.
"""

from __future__ import annotations

import contextlib
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any, BinaryIO, Final

import numpy as np
from mcap.writer import CompressionType, Writer

from recorder.model import CameraIntrinsics, Header, Image, Label, PointCloud, TransformSeries
from recorder.ros_types import (
    CAMERA_INFO,
    COMPRESSED_IMAGE,
    DETECTION2D_ARRAY,
    DETECTION3D_ARRAY,
    IMAGE,
    POINTCLOUD2,
    TF_MESSAGE,
    TYPESTORE,
)
from server.export.plan import ExportItem, ExportProject, safe_topic_part

PROFILE: Final = "ros2"
SCHEMA_ENCODING: Final = "ros2msg"
MESSAGE_ENCODING: Final = "cdr"
TF_TOPIC: Final = "/tf"
TF_STATIC_TOPIC: Final = "/tf_static"
_T = TYPESTORE.types


def _header(stamp_ns: int, frame_id: str) -> Any:
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    return _T["std_msgs/msg/Header"](
        stamp=_T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), frame_id=frame_id
    )


def _u8(data: np.ndarray | bytes | memoryview) -> np.ndarray:
    if isinstance(data, np.ndarray):
        return np.ascontiguousarray(data.reshape(-1).view(np.uint8))
    return np.frombuffer(data, dtype=np.uint8)


def _f64(values: np.ndarray, size: int, default: np.ndarray) -> np.ndarray:
    arr = np.asarray(values, dtype=np.float64).reshape(-1)
    return arr if arr.size == size else default


def image_msg(img: Image) -> tuple[str, Any]:
    h = _header(img.header.stamp_ns, img.header.frame_id)
    if img.compressed_format:
        return COMPRESSED_IMAGE, _T[COMPRESSED_IMAGE](
            header=h, format=img.compressed_format, data=_u8(img.data)
        )
    return IMAGE, _T[IMAGE](
        header=h,
        height=img.height,
        width=img.width,
        encoding=img.encoding,
        is_bigendian=int(bool(img.is_bigendian)),
        step=img.step,
        data=_u8(img.data),
    )


def camera_info_msg(ci: CameraIntrinsics, stamp_ns: int) -> Any:
    return _T[CAMERA_INFO](
        header=_header(stamp_ns, ci.header.frame_id),
        height=ci.height,
        width=ci.width,
        distortion_model=ci.distortion_model,
        d=np.asarray(ci.distortion, dtype=np.float64).reshape(-1),
        k=_f64(ci.k, 9, np.zeros(9)),
        r=_f64(ci.r, 9, np.eye(3).reshape(-1)),
        p=_f64(ci.p, 12, np.zeros(12)),
        binning_x=ci.binning_x,
        binning_y=ci.binning_y,
        roi=_T["sensor_msgs/msg/RegionOfInterest"](
            x_offset=ci.roi_x_offset,
            y_offset=ci.roi_y_offset,
            height=ci.roi_height,
            width=ci.roi_width,
            do_rectify=bool(ci.roi_do_rectify),
        ),
    )


def pointcloud_msg(pc: PointCloud) -> Any:
    return _T[POINTCLOUD2](
        header=_header(pc.header.stamp_ns, pc.header.frame_id),
        height=pc.height,
        width=pc.width,
        fields=[
            _T["sensor_msgs/msg/PointField"](
                name=f.name, offset=f.offset, datatype=f.datatype, count=f.count
            )
            for f in pc.fields
        ],
        is_bigendian=bool(pc.is_bigendian),
        point_step=pc.point_step,
        row_step=pc.row_step,
        data=_u8(pc.data),
        is_dense=bool(pc.is_dense),
    )


def _hypothesis(lb: Label) -> Any:
    score = 0.0 if math.isnan(lb.confidence) else float(lb.confidence)
    return _T["vision_msgs/msg/ObjectHypothesisWithPose"](
        hypothesis=_T["vision_msgs/msg/ObjectHypothesis"](class_id=lb.name, score=score),
        pose=_T["geometry_msgs/msg/PoseWithCovariance"](
            pose=_pose((0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0)),
            covariance=np.zeros(36, dtype=np.float64),
        ),
    )


def _pose(t: Sequence[float], q: Sequence[float]) -> Any:
    return _T["geometry_msgs/msg/Pose"](
        position=_T["geometry_msgs/msg/Point"](x=float(t[0]), y=float(t[1]), z=float(t[2])),
        orientation=_T["geometry_msgs/msg/Quaternion"](
            x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])
        ),
    )


def detections_msg(kind: str, header: Header, labels: Sequence[Label]) -> tuple[str, Any]:
    h = _header(header.stamp_ns, header.frame_id)
    if kind == "image":
        dets = [
            _T["vision_msgs/msg/Detection2D"](
                header=h,
                results=[_hypothesis(lb)],
                bbox=_T["vision_msgs/msg/BoundingBox2D"](
                    center=_T["vision_msgs/msg/Pose2D"](
                        position=_T["vision_msgs/msg/Point2D"](x=0.0, y=0.0), theta=0.0
                    ),
                    size_x=0.0,
                    size_y=0.0,
                ),
                id=lb.instance_uuid,
            )
            for lb in labels
        ]
        return DETECTION2D_ARRAY, _T[DETECTION2D_ARRAY](header=h, detections=dets)
    dets3 = [
        _T["vision_msgs/msg/Detection3D"](
            header=h,
            results=[_hypothesis(lb)],
            bbox=_T["vision_msgs/msg/BoundingBox3D"](
                center=_pose((0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0)),
                size=_T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
            ),
            id=lb.instance_uuid,
        )
        for lb in labels
    ]
    return DETECTION3D_ARRAY, _T[DETECTION3D_ARRAY](header=h, detections=dets3)


def tf_msg(samples: Sequence[tuple[int, str, str, Sequence[float], Sequence[float]]]) -> Any:
    return _T[TF_MESSAGE](
        transforms=[
            _T["geometry_msgs/msg/TransformStamped"](
                header=_header(stamp, parent),
                child_frame_id=child,
                transform=_T["geometry_msgs/msg/Transform"](
                    translation=_T["geometry_msgs/msg/Vector3"](
                        x=float(t[0]), y=float(t[1]), z=float(t[2])
                    ),
                    rotation=_T["geometry_msgs/msg/Quaternion"](
                        x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])
                    ),
                ),
            )
            for stamp, parent, child, t, q in samples
        ]
    )


class _DynamicTf:
    """Every dynamic sample of the export, in stamp order, handed out up to a stamp."""

    def __init__(self, series: Sequence[TransformSeries]) -> None:
        dyn = [s for s in series if not s.static and len(s.stamps_ns)]
        self._series = dyn
        if dyn:
            stamps = np.concatenate([np.asarray(s.stamps_ns, np.int64) for s in dyn])
            which = np.concatenate([np.full(len(s.stamps_ns), i) for i, s in enumerate(dyn)])
            row = np.concatenate([np.arange(len(s.stamps_ns)) for s in dyn])
            order = np.argsort(stamps, kind="stable")
            self._stamps, self._which, self._row = stamps[order], which[order], row[order]
        else:
            self._stamps = self._which = self._row = np.zeros(0, dtype=np.int64)
        self._next = 0

    @property
    def first_stamp(self) -> int | None:
        return int(self._stamps[0]) if self._stamps.size else None

    def until(self, stamp_ns: int | None) -> list[tuple[int, str, str, Any, Any]]:
        """Samples not handed out yet with stamp <= ``stamp_ns`` (None: all the rest)."""
        end = (
            self._stamps.size
            if stamp_ns is None
            else int(np.searchsorted(self._stamps, stamp_ns, side="right"))
        )
        out = []
        for k in range(self._next, max(self._next, end)):
            s = self._series[int(self._which[k])]
            r = int(self._row[k])
            out.append((int(self._stamps[k]), s.parent, s.child, s.translations[r],
                        s.rotations[r]))
        self._next = max(self._next, end)
        return out


class McapExport:
    """Writes ``path`` (must not exist) through ``path.part``."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._tmp = self.path.with_name(self.path.name + ".part")
        self._fh: BinaryIO | None = None
        self._writer: Writer | None = None
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: dict[int, int] = {}
        self._static: list[tuple[int, str, str, Any, Any]] = []
        self._static_written = False
        self._dynamic = _DynamicTf([])
        self._counts = {"images": 0, "pointclouds": 0, "camera_infos": 0, "label_messages": 0,
                        "tf_messages": 0, "messages": 0}
        self._bytes = 0

    # ------------------------------------------------------------ low level
    def _channel(self, topic: str, msgtype: str) -> int:
        w = self._writer
        assert w is not None
        ch = self._channels.get(topic)
        if ch is None:
            sid = self._schemas.get(msgtype)
            if sid is None:
                text, _ = TYPESTORE.generate_msgdef(msgtype, ros_version=2)
                sid = w.register_schema(name=msgtype, encoding=SCHEMA_ENCODING,
                                        data=text.encode())
                self._schemas[msgtype] = sid
            ch = w.register_channel(topic=topic, message_encoding=MESSAGE_ENCODING,
                                    schema_id=sid)
            self._channels[topic] = ch
        return ch

    def _put(self, topic: str, msgtype: str, msg: Any, stamp_ns: int) -> None:
        w = self._writer
        assert w is not None
        ch = self._channel(topic, msgtype)
        data = TYPESTORE.serialize_cdr(msg, msgtype)
        seq = self._seq.get(ch, 0)
        self._seq[ch] = seq + 1
        t = max(0, int(stamp_ns))
        w.add_message(channel_id=ch, log_time=t, data=bytes(data), publish_time=t, sequence=seq)
        self._counts["messages"] += 1

    def _tf_up_to(self, stamp_ns: int | None) -> None:
        if not self._static_written:
            first = [s for s in (stamp_ns, self._dynamic.first_stamp) if s is not None]
            if self._static:
                self._put(TF_STATIC_TOPIC, TF_MESSAGE, tf_msg(self._static),
                          min(first) if first else 0)
                self._counts["tf_messages"] += 1
            self._static_written = True
        for sample in self._dynamic.until(stamp_ns):
            self._put(TF_TOPIC, TF_MESSAGE, tf_msg([sample]), sample[0])
            self._counts["tf_messages"] += 1

    # ------------------------------------------------------------ ExportWriter
    def begin(self, projects: Sequence[ExportProject]) -> None:
        if len(projects) != 1:
            raise ValueError("an MCAP sub-dataset holds data of exactly one project")
        tf = projects[0].tf
        for s in tf:
            if s.static and len(s.stamps_ns):
                self._static.append((int(s.stamps_ns[-1]), s.parent, s.child,
                                     s.translations[-1], s.rotations[-1]))
        self._dynamic = _DynamicTf(tf)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open(self._tmp, "xb")  # noqa: SIM115 - closed in close()/abort()
        self._writer = Writer(self._fh, compression=CompressionType.ZSTD)
        self._writer.start(profile=PROFILE, library="sensorvault")

    def write(self, item: ExportItem) -> None:
        payload = item.payload
        stamp = item.stamp_ns
        self._tf_up_to(stamp)
        frame = safe_topic_part(item.frame_id)
        if isinstance(payload, Image):
            msgtype, msg = image_msg(payload)
            topic = f"/{frame}/image_raw" + ("/compressed" if payload.compressed_format else "")
            if item.intrinsics is not None:
                self._put(f"/{frame}/camera_info", CAMERA_INFO,
                          camera_info_msg(item.intrinsics, stamp), stamp)
                self._counts["camera_infos"] += 1
            self._put(topic, msgtype, msg, stamp)
            self._counts["images"] += 1
        else:
            self._put(f"/{frame}/points", POINTCLOUD2, pointcloud_msg(payload), stamp)
            self._counts["pointclouds"] += 1
        by_cat: dict[str, list[Label]] = {}
        for lb in item.labels:
            by_cat.setdefault(lb.category, []).append(lb)
        for cat, labels in sorted(by_cat.items()):
            msgtype, msg = detections_msg(item.kind, payload.header, labels)
            self._put(f"/{frame}/labels/{safe_topic_part(cat)}", msgtype, msg, stamp)
            self._counts["label_messages"] += 1
        self._bytes += item.nbytes

    def close(self) -> dict[str, object]:
        if self._writer is not None and self._fh is not None:
            self._tf_up_to(None)
            self._writer.finish()
            self._fh.flush()
            os.fsync(self._fh.fileno())
            self._fh.close()
            os.link(self._tmp, self.path)  # never replaces a file that appeared meanwhile
            self._tmp.unlink()
            self._writer = None
        return {
            "path": str(self.path),
            **self._counts,
            "topics": len(self._channels),
            "payload_bytes": self._bytes,
            "file_bytes": self.path.stat().st_size if self.path.exists() else 0,
        }

    def abort(self) -> None:
        if self._fh is not None:
            with contextlib.suppress(Exception):
                self._fh.close()
            with contextlib.suppress(OSError):
                self._tmp.unlink()
        self._writer = None
