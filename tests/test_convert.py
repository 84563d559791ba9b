"""ROS message -> domain record conversion, on built messages and on the real ROS 1 bags."""

from __future__ import annotations

import math
import uuid
from pathlib import Path

import bagmaker as bm
import numpy as np
import pytest
from rosbags.highlevel import AnyReader

from recorder import convert, imagesize, layout
from recorder import ros_types as rt
from recorder.envelope import Encoding, Envelope
from recorder.errors import DecodeError
from tests.testdata import LUMINAR, TILT


def roundtrip(msg: object, msgtype: str, ros1: bool = False) -> object:
    """Serialize and decode again the way the router does (through an Envelope)."""
    rec = bm.Rec("/t", msgtype, 0, msg)
    raw = bm.serialize(rec, ros1=ros1)
    enc = Encoding.ROS1 if ros1 else Encoding.CDR
    return rt.deserialize(Envelope("/t", msgtype, raw, enc, 0, len(raw)))


def raw_messages(path: Path, topic: str) -> list[tuple[int, bytes, str]]:
    with AnyReader([path]) as reader:
        conns = [c for c in reader.connections if c.topic == topic]
        return [(t, raw, c.msgtype) for c, t, raw in reader.messages(connections=conns)]


# ---------------------------------------------------------------- names and types
def test_msgtype_normalization() -> None:
    assert rt.normalize_msgtype("sensor_msgs/Image") == rt.IMAGE
    assert rt.normalize_msgtype("tf/tfMessage") == rt.TF_MESSAGE
    assert rt.normalize_msgtype("tf/msg/tfMessage") == rt.TF_MESSAGE
    assert rt.normalize_msgtype("tf2_msgs/TFMessage") == rt.TF_MESSAGE
    assert rt.normalize_msgtype("sensor_msgs::msg::dds_::PointCloud2_") == rt.POINTCLOUD2
    assert rt.normalize_msgtype("vision_msgs/msg/Detection2DArray") == rt.DETECTION2D_ARRAY
    assert not rt.is_supported(rt.normalize_msgtype("sensor_msgs/LaserScan"))
    assert all(rt.is_supported(t) for t in rt.SUPPORTED_TYPES)


def test_every_supported_type_known_to_both_typestores() -> None:
    for msgtype in rt.SUPPORTED_TYPES:
        assert msgtype in rt.TYPESTORE.types
        assert msgtype in rt.ROS1_TYPESTORE.types
        assert rt.rihs01(msgtype).startswith("RIHS01_")
        assert len(rt.rihs01(msgtype)) == len("RIHS01_") + 64
    # ROS 1 tf/tfMessage and tf2_msgs/TFMessage share their MD5, so both decode alike.
    assert rt.ros1_md5(rt.TF_MESSAGE) == raw_digest(TILT, "/tf")


def raw_digest(path: Path, topic: str) -> str:
    with AnyReader([path]) as reader:
        return next(c.digest for c in reader.connections if c.topic == topic)


def test_rihs01_unknown_type_is_decode_error() -> None:
    with pytest.raises(DecodeError):
        rt.rihs01("nope_msgs/msg/Nothing")


def test_vision_msgs_cdr_roundtrip() -> None:
    msg = bm.detection2d_array_msg(bm.T0, "cam", [([("person", 0.8), ("child", 0.1)], "7")])
    back = roundtrip(msg, rt.DETECTION2D_ARRAY)
    det = back.detections[0]  # type: ignore[attr-defined]
    assert det.id == "7"
    assert [r.hypothesis.class_id for r in det.results] == ["person", "child"]
    assert det.bbox.center.position.x == 10.0


def test_deserialize_rejects_non_bytes_payload() -> None:
    with pytest.raises(DecodeError):
        rt.deserialize(Envelope("/t", rt.IMAGE, 42, Encoding.CDR, 0, 0))
    with pytest.raises(DecodeError):
        rt.deserialize(Envelope("/t", rt.IMAGE, b"\x00\x01\x00\x00\x01", Encoding.CDR, 0, 5))
    with pytest.raises(DecodeError):
        rt.deserialize(Envelope("/t", rt.IMAGE, b"", Encoding.ROS1, 0, 0))


# ---------------------------------------------------------------- images
def test_image_from_ros_zero_copy_and_normalized_frame() -> None:
    msg = roundtrip(bm.image_msg(bm.T0 + 5, "/camera", width=8, height=4, seed=3), rt.IMAGE)
    img = convert.image_from_ros(msg, "u1")
    assert img.uuid == "u1"
    assert img.header.frame_id == "camera"
    assert img.header.stamp_ns == bm.T0 + 5
    assert (img.width, img.height, img.step, img.encoding) == (8, 4, 24, "rgb8")
    assert isinstance(img.data, np.ndarray) and img.data.dtype == np.uint8
    assert np.shares_memory(img.data, msg.data)  # type: ignore[attr-defined]
    assert bytes(img.data) == bm.pixels(8, 4, 3, 3).tobytes()
    assert img.compressed_format == ""


def test_image_with_wrong_data_size_is_decode_error() -> None:
    msg = bm.image_msg(bm.T0, "cam", width=8, height=4)
    msg.data = msg.data[:-1]
    with pytest.raises(DecodeError, match="height"):
        convert.image_from_ros(msg, "u")


def test_ros1_image_keeps_seq() -> None:
    msg = bm.image_msg(bm.T0, "/cam", ros1=True)
    msg.header.seq = 41
    img = convert.image_from_ros(roundtrip(msg, rt.IMAGE, ros1=True), "u")
    assert img.header.seq == 41
    assert img.header.frame_id == "cam"


def test_compressed_png_size_from_header() -> None:
    png = bm.png_bytes(bm.pixels(37, 21, 3, 1))
    msg = roundtrip(bm.compressed_image_msg(bm.T0, "cam", png, "png"), rt.COMPRESSED_IMAGE)
    img = convert.compressed_image_from_ros(msg, "u")
    assert (img.width, img.height) == (37, 21)
    assert img.encoding == "rgb8"
    assert img.compressed_format == "png"
    assert bytes(img.data) == png


def test_compressed_jpeg_size_and_encoding_from_format() -> None:
    jpg = bm.jpeg_header_bytes(640, 480)
    msg = bm.compressed_image_msg(bm.T0, "cam", jpg, "bgr8; jpeg compressed bgr8")
    img = convert.compressed_image_from_ros(msg, "u")
    assert (img.width, img.height) == (640, 480)
    assert img.encoding == "bgr8"
    assert img.compressed_format == "bgr8; jpeg compressed bgr8"


def test_compressed_depth_png_after_config_header() -> None:
    depth = np.arange(12 * 10, dtype=np.uint16).reshape(10, 12, 1)
    # 16-bit PNG: build with bit depth 16 by patching the IHDR of an 8-bit PNG of twice width
    png = bm.png_bytes(depth.view(np.uint8).reshape(10, 24, 1))
    png16 = _as_16bit(png, width=12)
    data = b"\x00" * 12 + png16
    info = imagesize.image_info(data)
    assert info is not None
    assert (info.width, info.height, info.bit_depth, info.encoding) == (12, 10, 16, "mono16")
    msg = bm.compressed_image_msg(bm.T0, "cam", data, "16UC1; compressedDepth png")
    img = convert.compressed_image_from_ros(msg, "u")
    assert (img.width, img.height, img.encoding) == (12, 10, "16UC1")


def _as_16bit(png: bytes, width: int) -> bytes:
    import struct
    import zlib

    ihdr = struct.pack(">IIBBBBB", width, struct.unpack(">I", png[20:24])[0], 16, 0, 0, 0, 0)
    crc = struct.pack(">I", zlib.crc32(b"IHDR" + ihdr) & 0xFFFFFFFF)
    return png[:16] + ihdr + crc + png[33:]


def test_compressed_unknown_format_has_zero_size() -> None:
    msg = bm.compressed_image_msg(bm.T0, "cam", b"GIF89a" + b"\x00" * 20, "")
    img = convert.compressed_image_from_ros(msg, "u")
    assert (img.width, img.height) == (0, 0)
    assert img.compressed_format == "unknown"
    assert imagesize.image_size(b"\xff\xd8\xff") is None
    assert imagesize.image_size(b"") is None


# ---------------------------------------------------------------- intrinsics
def test_intrinsics_ros2_and_ros1_agree() -> None:
    m2 = roundtrip(bm.camera_info_msg(bm.T0, "/cam", fx=500, fy=510), rt.CAMERA_INFO)
    m1 = roundtrip(
        bm.camera_info_msg(bm.T0, "/cam", fx=500, fy=510, ros1=True), rt.CAMERA_INFO, ros1=True
    )
    c2 = convert.intrinsics_from_ros(m2, "a", 12.5)
    c1 = convert.intrinsics_from_ros(m1, "b", 12.5)
    assert c2.content_key() == c1.content_key()
    assert c2.header.frame_id == "cam"
    assert c2.k.tolist() == [500, 0, 16, 0, 510, 12, 0, 0, 1]
    assert c2.p.size == 12 and c2.r.size == 9
    assert c2.distortion_model == "plumb_bob"
    assert c2.max_viewing_distance == 12.5
    assert convert.intrinsics_usable(c2)
    assert not c2.estimated


def test_intrinsics_zero_k_is_not_usable() -> None:
    ci = convert.intrinsics_from_ros(bm.camera_info_msg(bm.T0, "c", fx=0.0), "a", 10.0)
    assert not convert.intrinsics_usable(ci)


def test_intrinsics_bad_viewing_distance() -> None:
    with pytest.raises(DecodeError):
        convert.intrinsics_from_ros(bm.camera_info_msg(bm.T0, "c"), "a", 0.0)


def test_placeholder_has_90_degree_horizontal_fov() -> None:
    hdr = convert.Header(bm.T0, "cam")
    ci = convert.placeholder_intrinsics("p", hdr, 640, 360, 7.0)
    assert ci.estimated and convert.intrinsics_usable(ci)
    fx, cx = ci.k[0], ci.k[2]
    half = math.degrees(math.atan((ci.width - cx) / fx))
    assert half == pytest.approx(45.0)
    assert (ci.width, ci.height, ci.max_viewing_distance) == (640, 360, 7.0)
    assert ci.k[5] == 180.0
    assert convert.placeholder_intrinsics("q", hdr, 0, 0, 7.0).width == 640


# ---------------------------------------------------------------- point clouds
def test_real_luminar_clouds_bbox_matches_numpy() -> None:
    msgs = raw_messages(LUMINAR, "/luminar_pointcloud")
    assert len(msgs) == 5
    for t_ns, raw, msgtype in msgs:
        env = Envelope(
            "/luminar_pointcloud", rt.normalize_msgtype(msgtype), raw, Encoding.ROS1, t_ns, len(raw)
        )
        msg = rt.deserialize(env)
        pc = convert.pointcloud_from_ros(msg, "u")
        assert pc.header.frame_id == "luminar_lidar"
        assert pc.point_step == 32 and pc.height == 1
        assert [f.name for f in pc.fields][:3] == ["x", "y", "z"]
        # independent: parse the raw ROS 1 message by hand: ... uint8[] data, bool is_dense
        size = pc.row_step * pc.height
        assert int.from_bytes(raw[-size - 5 : -size - 1], "little") == size
        blob = np.frombuffer(raw[-size - 1 : -1], dtype="<f4")
        pts = blob.reshape(-1, 8)[:, :3].astype(np.float64)
        good = pts[np.isfinite(pts).all(axis=1)]
        expect = np.concatenate([good.min(axis=0), good.max(axis=0)]).astype(np.float32)
        assert pc.boundingbox.dtype == np.float32
        np.testing.assert_array_equal(pc.boundingbox, expect)
        assert np.shares_memory(pc.data, msg.data)  # type: ignore[attr-defined]


def _cloud(xyz: np.ndarray, **kw: object) -> object:
    return bm.pointcloud_msg(bm.T0, "/lidar", xyz, **kw)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    "kw",
    [
        {},
        {"bigendian": True},
        {"float64": True},
        {"height": 4, "row_pad": 7},
        {"bigendian": True, "float64": True, "height": 2, "row_pad": 3},
    ],
)
def test_cloud_bbox_layouts(kw: dict[str, object]) -> None:
    rng = np.random.default_rng(5)
    xyz = rng.normal(0, 3, size=(40, 3))
    xyz[5] = [np.nan, 1.0, 1.0]
    xyz[6] = [1e6, np.inf, 0.0]  # finite x but infinite y: the whole point is ignored
    pc = convert.pointcloud_from_ros(roundtrip(_cloud(xyz, **kw), rt.POINTCLOUD2), "u")
    assert pc.header.frame_id == "lidar"
    good = np.delete(xyz, [5, 6], axis=0)
    if not kw.get("float64"):
        good = good.astype(np.float32).astype(np.float64)
    lo, hi = good.min(axis=0), good.max(axis=0)
    box = pc.boundingbox.astype(np.float64)
    assert (box[:3] <= lo).all() and (box[3:] >= hi).all()
    np.testing.assert_allclose(box, np.concatenate([lo, hi]), rtol=1e-6)


def test_cloud_all_nan_gives_zero_box() -> None:
    xyz = np.full((10, 3), np.nan)
    pc = convert.pointcloud_from_ros(_cloud(xyz), "u")
    assert pc.boundingbox.tolist() == [0.0] * 6


def test_cloud_without_z_gives_zero_box_and_short_data_is_error() -> None:
    msg = _cloud(np.ones((4, 3)))
    msg.fields = [f for f in msg.fields if f.name != "z"]  # type: ignore[attr-defined]
    assert convert.pointcloud_from_ros(msg, "u").boundingbox.tolist() == [0.0] * 6
    short = _cloud(np.ones((4, 3)))
    short.data = short.data[:-1]  # type: ignore[attr-defined]
    with pytest.raises(DecodeError):
        convert.pointcloud_from_ros(short, "u")


# ---------------------------------------------------------------- transforms
def test_real_tilt_laser_tf_frames_lose_leading_slash() -> None:
    msgs = raw_messages(TILT, "/tf")
    assert len(msgs) == 711
    frames: set[str] = set()
    count = 0
    for t_ns, raw, msgtype in msgs[:200]:
        env = Envelope("/tf", rt.normalize_msgtype(msgtype), raw, Encoding.ROS1, t_ns, len(raw))
        msg = rt.deserialize(env)
        tfs = convert.transforms_from_ros(msg, static=False)
        assert len(tfs) == len(msg.transforms)  # type: ignore[attr-defined]
        for tf, src in zip(tfs, msg.transforms, strict=True):  # type: ignore[attr-defined]
            assert src.header.frame_id.startswith("/")
            assert tf.parent == src.header.frame_id[1:]
            assert tf.child == src.child_frame_id[1:]
            assert tf.translation == (
                src.transform.translation.x,
                src.transform.translation.y,
                src.transform.translation.z,
            )
            assert not tf.static
            frames.update((tf.parent, tf.child))
            count += 1
    assert count > 0
    assert {"tilt_base", "tilt_axis", "camera", "laser"} <= frames
    assert not any(f.startswith("/") for f in frames)


def test_tf_invalid_entries_left_out() -> None:
    good = bm.transform_stamped(bm.T0, "odom", "base", (1.0, 2.0, 3.0), (0, 0, 0, 1))
    same = bm.transform_stamped(bm.T0, "a", "/a", (1.0, 2.0, 3.0))
    empty = bm.transform_stamped(bm.T0, "", "b", (1.0, 2.0, 3.0))
    nan = bm.transform_stamped(bm.T0, "a", "b", (float("nan"), 0.0, 0.0))
    zero_q = bm.transform_stamped(bm.T0, "a", "b", (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 0.0))
    long_q = bm.transform_stamped(bm.T0, "a", "b", (0.0, 0.0, 0.0), (0.0, 0.0, 0.2, 1.0))
    msg = bm.tf_msg([same, good, empty, nan, zero_q, long_q])
    tfs = convert.transforms_from_ros(msg, static=True)
    assert [(t.parent, t.child, t.static, t.translation) for t in tfs] == [
        ("odom", "base", True, (1.0, 2.0, 3.0))
    ]


# ---------------------------------------------------------------- detections
def test_labels_from_detection2d() -> None:
    track = "6F9619FF-8B86-D011-B42D-00CF4FC964FF"
    msg = roundtrip(
        bm.detection2d_array_msg(
            bm.T0,
            "/cam",
            [
                ([("person", 0.9), ("child", 0.3)], track),
                ([("dog", 0.5)], "12"),
                ([("cat", 0.25)], ""),
            ],
        ),
        rt.DETECTION2D_ARRAY,
    )
    groups = convert.labels_from_detections(msg, "/camera/detections")
    assert len(groups) == 1
    hdr, labels = groups[0]
    assert (hdr.stamp_ns, hdr.frame_id) == (bm.T0, "cam")
    assert [(lb.name, lb.confidence) for lb in labels] == [
        ("person", 0.9),
        ("child", 0.3),
        ("dog", 0.5),
        ("cat", 0.25),
    ]
    assert {lb.category for lb in labels} == {"camera_detections"}
    assert labels[0].instance_uuid == track.lower() == labels[1].instance_uuid
    assert labels[2].instance_uuid == str(uuid.uuid5(convert.INSTANCE_NAMESPACE, "12"))
    assert uuid.UUID(labels[2].instance_uuid).version == 5
    assert labels[3].instance_uuid == ""


def test_detections_without_own_header_use_array_header() -> None:
    msg = bm.detection2d_array_msg(
        bm.T0 + 9, "cam", [([("a", 1.0)], "")], per_detection_header=False
    )
    [(hdr, labels)] = convert.labels_from_detections(msg, "det")
    assert (hdr.stamp_ns, hdr.frame_id) == (bm.T0 + 9, "cam")
    assert labels[0].category == "det"


def test_detection3d_groups_by_header() -> None:
    msg = bm.detection3d_array_msg(bm.T0, "lidar", [([("car", 0.7)], "x")])
    other = bm.detection3d_array_msg(bm.T0 + 1, "lidar2", [([("bus", 0.6)], "y")])
    msg.detections.append(other.detections[0])  # type: ignore[attr-defined]
    groups = convert.labels_from_detections(roundtrip(msg, rt.DETECTION3D_ARRAY), "/l")
    assert [(h.stamp_ns - bm.T0, h.frame_id, [lb.name for lb in ls]) for h, ls in groups] == [
        (0, "lidar", ["car"]),
        (1, "lidar2", ["bus"]),
    ]


def test_ros1_vision_msgs_numeric_ids() -> None:
    t = rt.ROS1_TYPESTORE.types
    g = "geometry_msgs/msg/"
    pose = t[g + "PoseWithCovariance"](
        pose=t[g + "Pose"](
            position=t[g + "Point"](x=0.0, y=0.0, z=0.0),
            orientation=t[g + "Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
        ),
        covariance=np.zeros(36),
    )
    hyp = t["vision_msgs/msg/ObjectHypothesisWithPose"](id=3, score=0.75, pose=pose)
    det = t["vision_msgs/msg/Detection2D"](
        header=bm.header(bm.T0, "/cam", ros1=True),
        results=[hyp],
        bbox=t["vision_msgs/msg/BoundingBox2D"](
            center=t[g + "Pose2D"](x=1.0, y=2.0, theta=0.0), size_x=1.0, size_y=1.0
        ),
        source_img=bm.image_msg(0, "", width=0, height=0, ros1=True),
        is_tracking=True,
        tracking_id="t1",
    )
    arr = t[rt.DETECTION2D_ARRAY](header=bm.header(bm.T0, "/cam", ros1=True), detections=[det])
    [(hdr, labels)] = convert.labels_from_detections(
        roundtrip(arr, rt.DETECTION2D_ARRAY, ros1=True), "d"
    )
    assert hdr.frame_id == "cam"
    assert [(lb.name, lb.confidence) for lb in labels] == [("3", 0.75)]
    assert labels[0].instance_uuid == convert.instance_uuid("t1")


def test_bad_category_is_value_error() -> None:
    msg = bm.detection2d_array_msg(bm.T0, "cam", [([("a", 1.0)], "")])
    with pytest.raises(ValueError):
        convert.labels_from_detections(msg, "///")
    assert layout.label_category_name("/a/b") == "a_b"


def test_ros1_image_parsed_by_hand_matches_rosbags() -> None:
    from recorder.envelope import Encoding, Envelope

    msg = rt.ROS1_TYPESTORE.types[rt.IMAGE](
        header=bm.header(1_700_000_000_123_456_789, "/cam", True, 7),
        height=3,
        width=5,
        encoding="rgb8",
        is_bigendian=0,
        step=16,  # a padded row
        data=np.arange(48, dtype=np.uint8),
    )
    raw = bytes(rt.ROS1_TYPESTORE.serialize_ros1(msg, rt.IMAGE))
    ref = rt.deserialize(Envelope("/i", rt.IMAGE, raw, Encoding.ROS1, 0, len(raw)))
    got = convert.image_from_ros1_bytes(memoryview(raw))
    a, b = convert.image_from_ros(got, "u"), convert.image_from_ros(ref, "u")
    assert a.header == b.header and a.header.seq == b.header.seq == 7
    assert (a.width, a.height, a.step, a.encoding, a.is_bigendian) == (
        b.width, b.height, b.step, b.encoding, b.is_bigendian
    )  # fmt: skip
    assert bytes(a.data) == bytes(b.data) and a.data.size == 3 * b.step
    assert np.shares_memory(a.data, np.frombuffer(raw, np.uint8))  # pixels not copied
    for bad in (raw[:-1], raw + b"\0", raw[:10], raw[:12] + b"\xff\xff\xff\xff" + raw[16:]):
        with pytest.raises(DecodeError):
            convert.image_from_ros1_bytes(bad)
