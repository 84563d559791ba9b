"""The rmw_zenoh wire format helpers (pure: no session is opened)."""

from __future__ import annotations

import struct

import pytest
import zenoh
from hypothesis import given
from hypothesis import strategies as st
from zenoh.ext import z_serialize

from recorder import rmw_zenoh as rz
from recorder.ros_types import TYPESTORE, rihs01

IMAGE_HASH = "RIHS01_" + "ab" * 32


# ---------------------------------------------------------------- type names
@pytest.mark.parametrize(
    ("ros", "dds"),
    [
        ("sensor_msgs/msg/Image", "sensor_msgs::msg::dds_::Image_"),
        ("tf2_msgs/msg/TFMessage", "tf2_msgs::msg::dds_::TFMessage_"),
        ("vision_msgs/msg/Detection2DArray", "vision_msgs::msg::dds_::Detection2DArray_"),
        ("example_interfaces/srv/AddTwoInts", "example_interfaces::srv::dds_::AddTwoInts_"),
    ],
)
def test_mangle_round_trip(ros: str, dds: str) -> None:
    assert rz.mangle_type(ros) == dds
    assert rz.unmangle_type(dds) == ros


@pytest.mark.parametrize("bad", ["sensor_msgs/Image", "Image", "a/b/c/d", "a//c", "a/msg/b c", ""])
def test_mangle_rejects_malformed(bad: str) -> None:
    with pytest.raises(ValueError):
        rz.mangle_type(bad)


@pytest.mark.parametrize(
    "bad",
    [
        "sensor_msgs::msg::Image_",
        "sensor_msgs::msg::dds_::Image",
        "sensor_msgs::msg::dds::Image_",
        "sensor_msgs/msg/Image",
        "::msg::dds_::Image_",
        "a::b::dds_::_",
    ],
)
def test_unmangle_rejects_malformed(bad: str) -> None:
    with pytest.raises(ValueError):
        rz.unmangle_type(bad)


# ---------------------------------------------------------------- data keys
@pytest.mark.parametrize(
    ("topic", "middle"),
    [
        ("/chatter", "chatter"),
        ("/camera/color/image_raw", "camera/color/image_raw"),
        ("camera/image_raw/", "camera/image_raw"),
        ("/a/b/c/d/e", "a/b/c/d/e"),
    ],
)
def test_topic_key_round_trip_nested(topic: str, middle: str) -> None:
    key = rz.topic_key(3, topic, "sensor_msgs/msg/Image", IMAGE_HASH)
    assert key == f"3/{middle}/sensor_msgs::msg::dds_::Image_/{IMAGE_HASH}"
    parsed = rz.parse_topic_key(key)
    assert parsed == rz.TopicKey(3, "/" + middle, "sensor_msgs/msg/Image", IMAGE_HASH)
    assert parsed.hash_supported


def test_humble_key_without_type_hash() -> None:
    key = rz.topic_key(0, "/chatter", "std_msgs/msg/String", None)
    assert key == "0/chatter/std_msgs::msg::dds_::String_/TypeHashNotSupported"
    parsed = rz.parse_topic_key(key)
    assert parsed is not None
    assert parsed.topic == "/chatter"
    assert parsed.msgtype == "std_msgs/msg/String"
    assert not parsed.hash_supported


def test_real_type_hash_in_key() -> None:
    # The Jazzy hash of sensor_msgs/msg/Image as published by rmw_zenoh.
    expected = "RIHS01_d31d41a9a4c4bc8eae9be757b0beed306564f7526c88ea6a4588fb9582527d47"
    assert rihs01("sensor_msgs/msg/Image") == expected
    key = rz.topic_key(0, "/camera/image_raw", "sensor_msgs/msg/Image", expected)
    assert key.endswith("/sensor_msgs::msg::dds_::Image_/" + expected)


@pytest.mark.parametrize(
    "key",
    [
        "0/**",
        "0/chatter",
        "0/chatter/std_msgs::msg::dds_::String_",
        "x/chatter/std_msgs::msg::dds_::String_/RIHS01_00",
        "-1/chatter/std_msgs::msg::dds_::String_/RIHS01_00",
        "0/chatter/String/RIHS01_00",
        "0/chatter/std_msgs::msg::dds_::String_/*",
        "0//std_msgs::msg::dds_::String_/RIHS01_00",
        "@ros2_lv/0/abc/0/0/NN/%/%/talker",
        "",
    ],
)
def test_parse_topic_key_rejects_other_keys(key: str) -> None:
    assert rz.parse_topic_key(key) is None


def test_subscription_keys_match_only_their_topic() -> None:
    sub = zenoh.KeyExpr(rz.subscription_key(0, "/camera/image_raw"))
    assert str(sub) == "0/camera/image_raw/*/*"
    image = rz.topic_key(0, "/camera/image_raw", "sensor_msgs/msg/Image", IMAGE_HASH)
    humble = rz.topic_key(0, "/camera/image_raw", "sensor_msgs/msg/Image", None)
    compressed = rz.topic_key(
        0, "/camera/image_raw/compressed", "sensor_msgs/msg/CompressedImage", IMAGE_HASH
    )
    other_domain = rz.topic_key(1, "/camera/image_raw", "sensor_msgs/msg/Image", IMAGE_HASH)
    assert sub.intersects(zenoh.KeyExpr(image))
    assert sub.intersects(zenoh.KeyExpr(humble))
    assert not sub.intersects(zenoh.KeyExpr(compressed))
    assert not sub.intersects(zenoh.KeyExpr(other_domain))
    everything = zenoh.KeyExpr(rz.all_topics_key(0))
    assert str(everything) == "0/**"
    assert everything.intersects(zenoh.KeyExpr(compressed))
    assert not everything.intersects(zenoh.KeyExpr(other_domain))


@pytest.mark.parametrize("bad", ["", "/", "//", "/a//b", "/a/*", "/a/$*"])
def test_bad_topics_rejected(bad: str) -> None:
    with pytest.raises(ValueError):
        rz.subscription_key(0, bad)


# ---------------------------------------------------------------- attachments
GID = bytes(range(100, 116))


def test_attachment_current_format_round_trip() -> None:
    raw = rz.encode_attachment(42, 1_700_000_000_123_456_789, GID)
    assert rz.decode_attachment(raw) == rz.Attachment(42, 1_700_000_000_123_456_789, GID)
    assert rz.decode_attachment(zenoh.ZBytes(raw)) == rz.Attachment(
        42, 1_700_000_000_123_456_789, GID
    )


def test_attachment_bytes_are_the_rmw_zenoh_layout() -> None:
    # ze_serializer: varint-length strings, int64 little endian, varint-length buffer.
    raw = rz.encode_attachment(1, 2, GID)
    expected = (
        b"\x0fsequence_number"
        + struct.pack("<q", 1)
        + b"\x10source_timestamp"
        + struct.pack("<q", 2)
        + b"\x0asource_gid"
        + b"\x10"
        + GID
    )
    assert raw == expected


def test_attachment_negative_values() -> None:
    raw = rz.encode_attachment(-1, -(2**63), GID)
    assert rz.decode_attachment(raw) == rz.Attachment(-1, -(2**63), GID)


def test_attachment_rejects_bad_gid_length() -> None:
    with pytest.raises(ValueError):
        rz.encode_attachment(1, 2, b"short")


def test_attachment_legacy_map() -> None:
    raw = rz.encode_legacy_attachment(7, 123, GID)
    assert rz.decode_attachment(raw) == rz.Attachment(7, 123, GID)


def test_attachment_zenoh_ext_dict() -> None:
    raw = z_serialize(
        {"sequence_number": struct.pack("<q", 9), "source_timestamp": struct.pack("<q", 10)}
    ).to_bytes()
    assert rz.decode_attachment(raw) == rz.Attachment(9, 10, None)


@pytest.mark.parametrize("empty", [None, b"", bytearray(), memoryview(b""), 12, "text"])
def test_attachment_none_or_odd_objects(empty: object) -> None:
    assert rz.decode_attachment(empty) == rz.Attachment()


def test_attachment_truncated_current_format_is_not_misread() -> None:
    raw = rz.encode_attachment(5, 6, GID)
    for cut in range(len(raw)):
        got = rz.decode_attachment(raw[:cut])
        assert got.sequence_number in (None, 5)
        assert got.source_gid in (None, GID)


def test_attachment_with_other_keys_is_ignored() -> None:
    raw = z_serialize(("foo", 1, "bar", 2, "baz", b"x" * 16)).to_bytes()
    assert rz.decode_attachment(raw) == rz.Attachment()


@given(st.binary(max_size=200))
def test_attachment_garbage_never_raises(data: bytes) -> None:
    got = rz.decode_attachment(data)
    assert isinstance(got, rz.Attachment)


# ---------------------------------------------------------------- liveliness tokens
# A publisher token in the shape rmw_zenoh (Jazzy) declares for the demo talker.
TALKER = (
    "@ros2_lv/0/aac3178e146ba6f1fc6e6a4085e77f21/0/11/MP/%/%/talker/%chatter/"
    "std_msgs::msg::dds_::String_/"
    "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18/::,7:,:,:,,"
)


def test_parse_real_publisher_token() -> None:
    tok = rz.parse_liveliness_key(TALKER)
    assert tok is not None
    assert tok.domain == 0
    assert tok.zid == "aac3178e146ba6f1fc6e6a4085e77f21"
    assert tok.kind == rz.KIND_PUBLISHER and tok.is_publisher
    assert tok.namespace == "/" and tok.enclave == "/" and tok.node == "talker"
    assert tok.topic == "/chatter"
    assert tok.msgtype == "std_msgs/msg/String"
    assert tok.type_hash is not None and tok.type_hash.startswith("RIHS01_")
    assert tok.qos == "::,7:,:,:,,"


def test_publisher_token_round_trip_nested_topic_and_namespace() -> None:
    h = rihs01("sensor_msgs/msg/PointCloud2")
    key = rz.publisher_token_key(
        5,
        "ff00",
        2,
        9,
        "lidar_node",
        "/robot/lidar/points",
        "sensor_msgs/msg/PointCloud2",
        h,
        namespace="/robot",
    )
    assert "/%robot/lidar_node/%robot%lidar%points/" in key
    tok = rz.parse_liveliness_key(key)
    assert tok is not None
    assert (tok.domain, tok.zid, tok.nid, tok.entity_id) == (5, "ff00", "2", "9")
    assert tok.namespace == "/robot"
    assert tok.topic == "/robot/lidar/points"
    assert tok.msgtype == "sensor_msgs/msg/PointCloud2"
    assert tok.type_hash == h
    assert zenoh.KeyExpr(rz.liveliness_query_key(5)).intersects(zenoh.KeyExpr(key))
    assert not zenoh.KeyExpr(rz.liveliness_query_key(0)).intersects(zenoh.KeyExpr(key))


def test_node_token() -> None:
    key = rz.node_token_key(0, "abcd", 3, "sim")
    assert key == "@ros2_lv/0/abcd/3/3/NN/%/%/sim"
    tok = rz.parse_liveliness_key(key)
    assert tok is not None and tok.kind == rz.KIND_NODE and tok.topic is None


@pytest.mark.parametrize(
    "bad",
    [
        "@ros2_lv/0/abcd/3/3/XX/%/%/sim",
        "@ros2_xx/0/abcd/3/3/NN/%/%/sim",
        "@ros2_lv/zero/abcd/3/3/NN/%/%/sim",
        "@ros2_lv/0/abcd/3/3/NN/%/%",
        TALKER.replace("std_msgs::msg::dds_::String_", "String"),
        TALKER.replace("/%chatter/", "/%/"),
        "0/chatter/std_msgs::msg::dds_::String_/RIHS01_00",
    ],
)
def test_parse_liveliness_rejects(bad: str) -> None:
    assert rz.parse_liveliness_key(bad) is None


def test_every_supported_type_has_a_key() -> None:
    for msgtype in ("sensor_msgs/msg/Image", "vision_msgs/msg/Detection3DArray"):
        assert msgtype in TYPESTORE.types
        key = rz.topic_key(0, "/t", msgtype, rihs01(msgtype))
        assert rz.parse_topic_key(key).msgtype == msgtype  # type: ignore[union-attr]
