"""ROS message objects (ROS 1 or ROS 2, as rosbags builds them) -> domain records.

Pure functions, no I/O. Frame ids are normalized (leading '/' stripped). Byte payloads stay
zero-copy uint8 views of the decoded message where rosbags gives numpy arrays. Messages that
cannot become a valid record raise :class:`~recorder.errors.DecodeError`.

ROS 1 and ROS 2 spell some fields differently (CameraInfo ``K`` vs ``k``, vision_msgs
numeric ``id`` vs ``hypothesis.class_id``); every converter accepts both.
"""

from __future__ import annotations

import math
import struct
import uuid as uuid_mod
from dataclasses import dataclass
from typing import Any, Final

import numpy as np

from recorder import imagesize, layout
from recorder.errors import DecodeError
from recorder.model import CameraIntrinsics, Header, Image, Label, PointCloud, PointField, Transform
from recorder.pointcloud import bounding_box

# uuid5 namespace for detection ids that are not UUIDs themselves.
INSTANCE_NAMESPACE: Final = uuid_mod.uuid5(uuid_mod.NAMESPACE_URL, "sensorvault:instance")

# tf2 (BufferCore::setTransform) rejects quaternions whose squared norm is off by more.
QUATERNION_TOLERANCE: Final = 0.01

# Horizontal field of view assumed for placeholder intrinsics (no usable CameraInfo).
PLACEHOLDER_HFOV_DEG: Final = 90.0


_MISSING: Final = object()


def _get(msg: Any, *names: str) -> Any:
    for name in names:
        value = getattr(msg, name, _MISSING)
        if value is not _MISSING:
            return value
    raise DecodeError(f"{type(msg).__name__} has none of the fields {names}")


def _u8(data: Any) -> np.ndarray:
    """A uint8 1-D view of a byte payload (no copy for numpy arrays / bytes)."""
    if isinstance(data, np.ndarray):
        arr = data if data.dtype == np.uint8 else data.view(np.uint8)
        return arr.reshape(-1)
    if isinstance(data, (bytes, bytearray, memoryview)):
        return np.frombuffer(data, dtype=np.uint8)
    return np.asarray(data, dtype=np.uint8).reshape(-1)


def header_from_ros(hdr: Any) -> Header:
    stamp = _get(hdr, "stamp")
    sec = int(_get(stamp, "sec", "secs"))
    nsec = int(_get(stamp, "nanosec", "nsecs"))
    if not 0 <= nsec < 1_000_000_000:
        raise DecodeError(f"header stamp nanoseconds {nsec} out of range")
    return Header(
        stamp_ns=layout.stamp_to_ns(sec, nsec),
        frame_id=layout.normalize_frame(str(_get(hdr, "frame_id"))),
        seq=int(getattr(hdr, "seq", 0)),
    )


# ---------------------------------------------------------------- images
def image_from_ros(msg: Any, uuid: str) -> Image:
    """sensor_msgs/Image -> Image (``camera_intrinsics_uuid`` left for the router)."""
    header = header_from_ros(msg.header)
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    data = _u8(msg.data)
    if data.size != height * step:
        raise DecodeError(
            f"image data is {data.size} bytes, height {height} * step {step} = {height * step}"
        )
    if height and width and step < width:
        raise DecodeError(f"image step {step} smaller than width {width}")
    return Image(
        uuid=uuid,
        header=header,
        height=height,
        width=width,
        encoding=str(msg.encoding),
        is_bigendian=bool(msg.is_bigendian),
        step=step,
        data=data,
    )


# ---------------------------------------------------------------- raw ROS 1 Image
_U32: Final = struct.Struct("<I")
_HEADER_NUMS: Final = struct.Struct("<IiI")  # seq, stamp sec (int32 as rosbags), nsec
_SIZE: Final = struct.Struct("<II")  # height, width
_STEP: Final = struct.Struct("<BII")  # is_bigendian, step, data length


@dataclass(frozen=True, slots=True)
class RawStamp:
    sec: int
    nanosec: int


@dataclass(frozen=True, slots=True)
class RawHeader:
    seq: int
    stamp: RawStamp
    frame_id: str


@dataclass(frozen=True, slots=True)
class RawImageMsg:
    """A sensor_msgs/Image parsed by hand: the fields :func:`image_from_ros` reads, with
    ``data`` a slice of the raw message (no copy)."""

    header: RawHeader
    height: int
    width: int
    encoding: str
    is_bigendian: int
    step: int
    data: memoryview


def _ros1_string(raw: memoryview, pos: int) -> tuple[str, int]:
    (n,) = _U32.unpack_from(raw, pos)
    pos += 4
    if pos + n > len(raw):
        raise DecodeError("ROS 1 string runs past the end of the message")
    return str(raw[pos : pos + n], "utf-8"), pos + n


def image_from_ros1_bytes(raw: bytes | memoryview) -> RawImageMsg:
    """Parse a ROS 1 sensor_msgs/Image (the Noetic definition) without copying its pixels.

    Accepts exactly what rosbags' deserializer accepts (the message must be consumed to
    its last byte, strings UTF-8); anything else is a :class:`DecodeError`.
    """
    mv = raw if isinstance(raw, memoryview) else memoryview(raw)
    try:
        seq, sec, nsec = _HEADER_NUMS.unpack_from(mv, 0)
        frame_id, pos = _ros1_string(mv, 12)
        height, width = _SIZE.unpack_from(mv, pos)
        encoding, pos = _ros1_string(mv, pos + 8)
        bigendian, step, size = _STEP.unpack_from(mv, pos)
    except (struct.error, UnicodeDecodeError) as err:
        raise DecodeError(f"cannot decode a ROS 1 Image: {err}") from err
    pos += 9
    if pos + size != len(mv):
        raise DecodeError(f"ROS 1 Image of {len(mv)} bytes holds {size} data bytes at offset {pos}")
    return RawImageMsg(
        header=RawHeader(seq, RawStamp(sec, nsec), frame_id),
        height=height,
        width=width,
        encoding=encoding,
        is_bigendian=bigendian,
        step=step,
        data=mv[pos:],
    )


def compressed_image_from_ros(msg: Any, uuid: str) -> Image:
    """sensor_msgs/CompressedImage -> Image with size from the PNG / JPEG header.

    An unrecognised format gives width = height = 0; the router then takes the size from
    the camera's CameraInfo. ``encoding`` is the original encoding when the format names it
    (``"bgr8; jpeg compressed bgr8"``), else what a decoder would give.
    """
    header = header_from_ros(msg.header)
    data = _u8(msg.data)
    fmt = str(msg.format).strip()
    info = imagesize.image_info(data)
    encoding = fmt.split(";", 1)[0].strip() if ";" in fmt else ""
    if not encoding and info is not None:
        encoding = info.encoding
    if not fmt:
        fmt = info.format if info is not None else "unknown"
    return Image(
        uuid=uuid,
        header=header,
        height=info.height if info else 0,
        width=info.width if info else 0,
        encoding=encoding,
        is_bigendian=False,
        step=info.step if info else 0,
        data=data,
        compressed_format=fmt,
    )


# ---------------------------------------------------------------- intrinsics
def _floats(values: Any, sizes: tuple[int, ...], name: str) -> np.ndarray:
    arr = np.asarray(values, dtype=np.float64).reshape(-1).copy()
    if arr.size not in sizes:
        raise DecodeError(f"CameraInfo {name} has {arr.size} values, expected {sizes}")
    return arr


def intrinsics_from_ros(msg: Any, uuid: str, max_viewing_distance: float) -> CameraIntrinsics:
    """sensor_msgs/CameraInfo -> CameraIntrinsics (use :func:`intrinsics_usable` to check K)."""
    header = header_from_ros(msg.header)
    roi = _get(msg, "roi")
    if not math.isfinite(max_viewing_distance) or max_viewing_distance <= 0:
        raise DecodeError(f"max viewing distance {max_viewing_distance} must be > 0")
    return CameraIntrinsics(
        uuid=uuid,
        header=header,
        height=int(msg.height),
        width=int(msg.width),
        distortion_model=str(msg.distortion_model),
        distortion=np.asarray(_get(msg, "d", "D"), dtype=np.float64).reshape(-1).copy(),
        k=_floats(_get(msg, "k", "K"), (9,), "K"),
        r=_floats(_get(msg, "r", "R"), (0, 9), "R"),
        p=_floats(_get(msg, "p", "P"), (0, 12), "P"),
        binning_x=int(msg.binning_x),
        binning_y=int(msg.binning_y),
        roi_x_offset=int(roi.x_offset),
        roi_y_offset=int(roi.y_offset),
        roi_height=int(roi.height),
        roi_width=int(roi.width),
        roi_do_rectify=bool(roi.do_rectify),
        max_viewing_distance=float(max_viewing_distance),
    )


def intrinsics_usable(ci: CameraIntrinsics) -> bool:
    """True when SEEREP accepts the intrinsics: finite K with fx, fy non-zero, a size."""
    k = np.asarray(ci.k, dtype=np.float64)
    if k.size != 9 or ci.width <= 0 or ci.height <= 0:
        return False
    values = k.reshape(-1).tolist()  # plain floats: cheaper than numpy on 9 values
    return all(math.isfinite(v) for v in values) and values[0] != 0.0 and values[4] != 0.0


def placeholder_intrinsics(
    uuid: str,
    header: Header,
    width: int,
    height: int,
    max_viewing_distance: float,
    hfov_deg: float = PLACEHOLDER_HFOV_DEG,
) -> CameraIntrinsics:
    """Pinhole intrinsics guessed from the image size (``hfov_deg`` horizontal field of view).

    Marked ``estimated``; used when a camera has no (usable) CameraInfo. A zero size becomes
    640 x 480.
    """
    if width <= 0 or height <= 0:
        width, height = 640, 480
    f = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
    cx, cy = width / 2.0, height / 2.0
    return CameraIntrinsics(
        uuid=uuid,
        header=Header(stamp_ns=header.stamp_ns, frame_id=header.frame_id, seq=header.seq),
        height=int(height),
        width=int(width),
        distortion_model="",
        distortion=np.zeros(0, dtype=np.float64),
        k=np.array([f, 0.0, cx, 0.0, f, cy, 0.0, 0.0, 1.0]),
        r=np.eye(3).reshape(-1),
        p=np.array([f, 0.0, cx, 0.0, 0.0, f, cy, 0.0, 0.0, 0.0, 1.0, 0.0]),
        max_viewing_distance=float(max_viewing_distance),
        estimated=True,
    )


# ---------------------------------------------------------------- point clouds
def pointcloud_from_ros(msg: Any, uuid: str) -> PointCloud:
    """sensor_msgs/PointCloud2 -> PointCloud with the bounding box of its finite points."""
    header = header_from_ros(msg.header)
    fields = [
        PointField(str(f.name), int(f.offset), int(f.datatype), int(f.count)) for f in msg.fields
    ]
    data = _u8(msg.data)
    width, height = int(msg.width), int(msg.height)
    point_step, row_step = int(msg.point_step), int(msg.row_step)
    bbox = bounding_box(
        data,
        fields,
        width=width,
        height=height,
        point_step=point_step,
        row_step=row_step,
        is_bigendian=bool(msg.is_bigendian),
    )
    return PointCloud(
        uuid=uuid,
        header=header,
        height=height,
        width=width,
        fields=fields,
        is_bigendian=bool(msg.is_bigendian),
        point_step=point_step,
        row_step=row_step,
        data=data,
        is_dense=bool(msg.is_dense),
        boundingbox=bbox,
    )


# ---------------------------------------------------------------- transforms
def transforms_from_ros(msg: Any, static: bool) -> list[Transform]:
    """tf2_msgs/TFMessage (or ROS 1 tf/tfMessage) -> Transforms.

    Entries with an empty parent or child frame, parent == child, non-finite numbers or a
    quaternion that is not unit length (tf2's rule: ``|q|^2`` off by more than
    :data:`QUATERNION_TOLERANCE`) are left out; one broken entry does not cost the others.
    """
    out: list[Transform] = []
    for ts in msg.transforms:
        header = header_from_ros(ts.header)
        child = layout.normalize_frame(str(ts.child_frame_id))
        t, q = ts.transform.translation, ts.transform.rotation
        translation = (float(t.x), float(t.y), float(t.z))
        rotation = (float(q.x), float(q.y), float(q.z), float(q.w))
        if not header.frame_id or not child or header.frame_id == child:
            continue
        if not all(math.isfinite(v) for v in (*translation, *rotation)):
            continue
        if abs(sum(v * v for v in rotation) - 1.0) > QUATERNION_TOLERANCE:
            continue  # tf2 rejects these too (TF_DENORMALIZED_QUATERNION)
        out.append(
            Transform(
                stamp_ns=header.stamp_ns,
                parent=header.frame_id,
                child=child,
                translation=translation,
                rotation=rotation,
                static=static,
            )
        )
    return out


# ---------------------------------------------------------------- detections
def instance_uuid(detection_id: str) -> str:
    """The instance UUID of a detection id: itself if a UUID, uuid5 of it otherwise, or ""."""
    text = detection_id.strip()
    if not text:
        return ""
    try:
        return str(uuid_mod.UUID(text))
    except ValueError:
        return str(uuid_mod.uuid5(INSTANCE_NAMESPACE, text))


def _hypothesis(result: Any) -> tuple[str, float]:
    hyp = getattr(result, "hypothesis", None)
    if hyp is not None:  # ROS 2 vision_msgs >= 4
        return str(hyp.class_id), float(hyp.score)
    return str(_get(result, "id", "class_id")), float(_get(result, "score"))


def _detection_id(det: Any) -> str:
    for name in ("id", "tracking_id"):
        value = getattr(det, name, None)
        if isinstance(value, str):
            return value
    return ""


def labels_from_detections(msg: Any, category: str) -> list[tuple[Header, list[Label]]]:
    """vision_msgs Detection2DArray / Detection3DArray -> labels grouped by target header.

    A detection's own header is used when it is set, else the array's. Each result (object
    hypothesis) gives one label: its class id as the name, its score as the confidence and
    the detection id as the instance.
    """
    cat = layout.label_category_name(category)
    array_header = header_from_ros(msg.header)
    groups: dict[Header, list[Label]] = {}
    for det in msg.detections:
        header = array_header
        det_header = getattr(det, "header", None)
        if det_header is not None:
            own = header_from_ros(det_header)
            if own.frame_id or own.stamp_ns:
                header = Header(own.stamp_ns, own.frame_id or array_header.frame_id, own.seq)
        instance = instance_uuid(_detection_id(det))
        labels = groups.setdefault(Header(header.stamp_ns, header.frame_id), [])
        for result in det.results:
            name, score = _hypothesis(result)
            labels.append(Label(category=cat, name=name, instance_uuid=instance, confidence=score))
    return [(h, labels) for h, labels in groups.items() if labels]
