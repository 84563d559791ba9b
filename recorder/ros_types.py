"""ROS message types the recorder understands, and decoding of raw payloads.

Two rosbags typestores: :data:`TYPESTORE` (ROS 2 Jazzy plus vision_msgs, used for CDR from
Zenoh and rosbag2) and :data:`ROS1_TYPESTORE` (ROS 1 Noetic plus tf2_msgs and vision_msgs,
used for ``.bag`` files). Type names are always ROS 2 style (``pkg/msg/Name``);
:func:`normalize_msgtype` maps ROS 1 and DDS spellings onto them.

:func:`deserialize` turns an :class:`~recorder.envelope.Envelope` into a message object and
raises :class:`~recorder.errors.DecodeError` -- nothing else -- when the bytes are bad.
"""

from __future__ import annotations

import threading
from typing import TYPE_CHECKING, Final

from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

from recorder.envelope import Encoding, Envelope
from recorder.errors import DecodeError

# ---------------------------------------------------------------- supported types
IMAGE: Final = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE: Final = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO: Final = "sensor_msgs/msg/CameraInfo"
POINTCLOUD2: Final = "sensor_msgs/msg/PointCloud2"
TF_MESSAGE: Final = "tf2_msgs/msg/TFMessage"
DETECTION2D_ARRAY: Final = "vision_msgs/msg/Detection2DArray"
DETECTION3D_ARRAY: Final = "vision_msgs/msg/Detection3DArray"

SUPPORTED_TYPES: Final = frozenset(
    {
        IMAGE,
        COMPRESSED_IMAGE,
        CAMERA_INFO,
        POINTCLOUD2,
        TF_MESSAGE,
        DETECTION2D_ARRAY,
        DETECTION3D_ARRAY,
    }
)
DETECTION_TYPES: Final = frozenset({DETECTION2D_ARRAY, DETECTION3D_ARRAY})

# ---------------------------------------------------------------- vision_msgs definitions
# vision_msgs for ROS 2 Humble and later (4.x): string class ids, a Detection id, Point2D.
_VISION_MSGS_ROS2: Final[dict[str, str]] = {
    "vision_msgs/msg/Point2D": "float64 x\nfloat64 y\n",
    "vision_msgs/msg/Pose2D": "vision_msgs/Point2D position\nfloat64 theta\n",
    "vision_msgs/msg/BoundingBox2D": (
        "vision_msgs/Pose2D center\nfloat64 size_x\nfloat64 size_y\n"
    ),
    "vision_msgs/msg/BoundingBox3D": "geometry_msgs/Pose center\ngeometry_msgs/Vector3 size\n",
    "vision_msgs/msg/ObjectHypothesis": "string class_id\nfloat64 score\n",
    "vision_msgs/msg/ObjectHypothesisWithPose": (
        "vision_msgs/ObjectHypothesis hypothesis\ngeometry_msgs/PoseWithCovariance pose\n"
    ),
    "vision_msgs/msg/Detection2D": (
        "std_msgs/Header header\nvision_msgs/ObjectHypothesisWithPose[] results\n"
        "vision_msgs/BoundingBox2D bbox\nstring id\n"
    ),
    "vision_msgs/msg/Detection2DArray": (
        "std_msgs/Header header\nvision_msgs/Detection2D[] detections\n"
    ),
    "vision_msgs/msg/Detection3D": (
        "std_msgs/Header header\nvision_msgs/ObjectHypothesisWithPose[] results\n"
        "vision_msgs/BoundingBox3D bbox\nstring id\n"
    ),
    "vision_msgs/msg/Detection3DArray": (
        "std_msgs/Header header\nvision_msgs/Detection3D[] detections\n"
    ),
}

# vision_msgs for ROS 1 Noetic: numeric hypothesis ids, a tracking id. A bag recorded with
# another revision is detected by its MD5 and decoded with the bag's own definitions
# (recorder.bag_source), so a guess that is off here costs nothing but speed.
_VISION_MSGS_ROS1: Final[dict[str, str]] = {
    "vision_msgs/msg/BoundingBox2D": (
        "geometry_msgs/Pose2D center\nfloat64 size_x\nfloat64 size_y\n"
    ),
    "vision_msgs/msg/BoundingBox3D": "geometry_msgs/Pose center\ngeometry_msgs/Vector3 size\n",
    "vision_msgs/msg/ObjectHypothesisWithPose": (
        "int64 id\nfloat64 score\ngeometry_msgs/PoseWithCovariance pose\n"
    ),
    "vision_msgs/msg/Detection2D": (
        "std_msgs/Header header\nvision_msgs/ObjectHypothesisWithPose[] results\n"
        "vision_msgs/BoundingBox2D bbox\nsensor_msgs/Image source_img\n"
        "bool is_tracking\nstring tracking_id\n"
    ),
    "vision_msgs/msg/Detection2DArray": (
        "std_msgs/Header header\nvision_msgs/Detection2D[] detections\n"
    ),
    "vision_msgs/msg/Detection3D": (
        "std_msgs/Header header\nvision_msgs/ObjectHypothesisWithPose[] results\n"
        "vision_msgs/BoundingBox3D bbox\nsensor_msgs/PointCloud2 source_cloud\n"
        "bool is_tracking\nstring tracking_id\n"
    ),
    "vision_msgs/msg/Detection3DArray": (
        "std_msgs/Header header\nvision_msgs/Detection3D[] detections\n"
    ),
}

_TF2_MSGS_ROS1: Final[dict[str, str]] = {
    TF_MESSAGE: "geometry_msgs/TransformStamped[] transforms\n",
}


def _make_store(store: Stores, extra: dict[str, str]) -> Typestore:
    ts = get_typestore(store)
    types = {}
    for name, text in extra.items():
        types.update(get_types_from_msg(text, name))
    ts.register(types)
    return ts


# Built on first use (each costs ~0.1 s of start-up; a ROS 1 import never needs the ROS 2
# one): ``ros_types.TYPESTORE`` / ``ROS1_TYPESTORE`` resolve through the module __getattr__.
_STORES: dict[str, Typestore] = {}
_STORES_LOCK = threading.Lock()
_STORE_RECIPES: Final = {
    "TYPESTORE": (Stores.ROS2_JAZZY, _VISION_MSGS_ROS2),
    "ROS1_TYPESTORE": (Stores.ROS1_NOETIC, {**_TF2_MSGS_ROS1, **_VISION_MSGS_ROS1}),
}

if TYPE_CHECKING:
    TYPESTORE: Typestore
    ROS1_TYPESTORE: Typestore


def _store(name: str) -> Typestore:
    ts = _STORES.get(name)
    if ts is None:
        with _STORES_LOCK:
            ts = _STORES.get(name)
            if ts is None:
                ts = _STORES[name] = _make_store(*_STORE_RECIPES[name])
    return ts


def __getattr__(name: str) -> Typestore:
    if name in _STORE_RECIPES:
        return _store(name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

# ---------------------------------------------------------------- names
# ROS 1 type names (after adding "/msg/") that became another name in ROS 2.
_RENAMES: Final[dict[str, str]] = {
    "tf/msg/tfMessage": TF_MESSAGE,
}


def normalize_msgtype(name: str) -> str:
    """The ROS 2 style name of a message type.

    Accepts ``sensor_msgs/Image`` (ROS 1), ``sensor_msgs/msg/Image``,
    ``sensor_msgs::msg::dds_::Image_`` (DDS / rmw_zenoh) and renames ROS 1 types whose
    ROS 2 counterpart has another name (``tf/tfMessage`` -> ``tf2_msgs/msg/TFMessage``).
    """
    text = name.strip()
    if "::" in text:
        parts = text.split("::")
        parts = [p for p in parts if p != "dds_"]
        if parts and parts[-1].endswith("_"):
            parts[-1] = parts[-1][:-1]
        text = "/".join(parts)
    parts = [p for p in text.split("/") if p]
    if len(parts) == 2:
        parts = [parts[0], "msg", parts[1]]
    text = "/".join(parts)
    return _RENAMES.get(text, text)


def is_supported(msgtype: str) -> bool:
    """True for a (normalized) type the recorder stores."""
    return msgtype in SUPPORTED_TYPES


def rihs01(msgtype: str) -> str:
    """The ROS 2 type hash ``RIHS01_<64 hex>`` of a type in :data:`TYPESTORE`."""
    try:
        return _store("TYPESTORE").hash_rihs01(normalize_msgtype(msgtype))
    except Exception as err:  # rosbags raises KeyError / TypesysError for unknown types
        raise DecodeError(f"no type hash for unknown message type {msgtype!r}") from err


def ros1_md5(msgtype: str) -> str:
    """The ROS 1 MD5 sum of a type in :data:`ROS1_TYPESTORE` ("" when unknown)."""
    try:
        return _store("ROS1_TYPESTORE").generate_msgdef(normalize_msgtype(msgtype))[1]
    except Exception:
        return ""


# ---------------------------------------------------------------- decoding
def deserialize(env: Envelope, msgtype: str | None = None) -> object:
    """The message object of an envelope; :class:`DecodeError` for anything undecodable.

    ``msgtype`` overrides ``env.msgtype`` (callers pass the normalized name they already
    computed; by default the envelope's name is normalized here).
    """
    typename = msgtype if msgtype is not None else normalize_msgtype(env.msgtype)
    if env.encoding is Encoding.OBJECT:
        if env.payload is None:
            raise DecodeError(f"{env.topic}: empty message object")
        return env.payload
    payload = env.payload
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise DecodeError(
            f"{env.topic}: payload of a {env.encoding.value} envelope is "
            f"{type(payload).__name__}, not bytes"
        )
    if isinstance(payload, bytearray):
        payload = bytes(payload)
    try:
        if env.encoding is Encoding.CDR:
            return _store("TYPESTORE").deserialize_cdr(payload, typename)
        if env.encoding is Encoding.ROS1:
            return _store("ROS1_TYPESTORE").deserialize_ros1(payload, typename)
    except Exception as err:  # SerdeError, KeyError (unknown type), IndexError, ...
        raise DecodeError(f"{env.topic}: cannot decode {typename}: {err}") from err
    raise DecodeError(f"{env.topic}: unknown encoding {env.encoding!r}")
