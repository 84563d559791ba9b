"""The rmw_zenoh wire format: key expressions, type names, attachments, liveliness tokens.

Pure functions only (no sessions, no sockets), so every rule here is tested without Zenoh
running. Spec: ``shared/docs/ros2-inputs.md`` section 1.

- Data key: ``<domain>/<topic without leading/trailing '/'>/<dds type>/<type hash>``, e.g.
  ``0/camera/image_raw/sensor_msgs::msg::dds_::Image_/RIHS01_<64 hex>``; ROS 2 Humble builds
  put ``TypeHashNotSupported`` in the last chunk.
- Attachment: the zenoh-ext serialization of ``("sequence_number", int64, "source_timestamp",
  int64, "source_gid", 16 bytes)``; older builds sent a key/value map; some send nothing.
- Liveliness token: ``@ros2_lv/<domain>/<zid>/<nid>/<id>/<kind>/<enclave>/<ns>/<node>
  [/<topic>/<type>/<hash>/<qos>]`` with '%' standing for '/' inside a chunk.
"""

from __future__ import annotations

import re
import struct
from dataclasses import dataclass
from typing import Final

TYPE_HASH_NOT_SUPPORTED: Final = "TypeHashNotSupported"
LIVELINESS_ADMIN_SPACE: Final = "@ros2_lv"
SLASH_REPLACEMENT: Final = "%"
GID_SIZE: Final = 16

# Liveliness entity kinds.
KIND_NODE: Final = "NN"
KIND_PUBLISHER: Final = "MP"
KIND_SUBSCRIPTION: Final = "MS"
KIND_SERVICE: Final = "SS"
KIND_CLIENT: Final = "SC"
ENTITY_KINDS: Final = (KIND_NODE, KIND_PUBLISHER, KIND_SUBSCRIPTION, KIND_SERVICE, KIND_CLIENT)

# QoS chunk of a liveliness token: reliability:durability:history,depth:deadline:lifespan:
# liveliness,lease_s,lease_ns; empty fields mean "the rmw default". 1 = reliable, 2 = volatile,
# 1 = keep last.
DEFAULT_QOS_KEYEXPR: Final = "1:2:1,10:,:,:,,"

_NAME_CHUNK = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_DOMAIN = re.compile(r"^[0-9]{1,9}$")

ATTR_SEQUENCE_NUMBER: Final = "sequence_number"
ATTR_SOURCE_TIMESTAMP: Final = "source_timestamp"
ATTR_SOURCE_GID: Final = "source_gid"


# ---------------------------------------------------------------- type names
def mangle_type(msgtype: str) -> str:
    """``sensor_msgs/msg/Image`` -> ``sensor_msgs::msg::dds_::Image_``; ValueError if malformed."""
    parts = msgtype.split("/")
    if len(parts) != 3 or not all(_NAME_CHUNK.match(p) for p in parts):
        raise ValueError(f"not a ROS 2 type name: {msgtype!r}")
    pkg, kind, name = parts
    return f"{pkg}::{kind}::dds_::{name}_"


def unmangle_type(dds_name: str) -> str:
    """``sensor_msgs::msg::dds_::Image_`` -> ``sensor_msgs/msg/Image``; ValueError if malformed."""
    parts = dds_name.split("::")
    if len(parts) != 4 or parts[2] != "dds_" or not parts[3].endswith("_"):
        raise ValueError(f"not a DDS-mangled ROS 2 type name: {dds_name!r}")
    pkg, kind, name = parts[0], parts[1], parts[3][:-1]
    if not all(_NAME_CHUNK.match(p) for p in (pkg, kind, name)):
        raise ValueError(f"not a DDS-mangled ROS 2 type name: {dds_name!r}")
    return f"{pkg}/{kind}/{name}"


# ---------------------------------------------------------------- topic names
def strip_topic(topic: str) -> str:
    """The topic as a key expression part: no leading or trailing '/'; ValueError if empty."""
    stripped = topic.strip("/")
    if not stripped or "//" in stripped or any(c in stripped for c in "*$?#"):
        raise ValueError(f"not a usable ROS topic name: {topic!r}")
    return stripped


def normalize_topic(topic: str) -> str:
    """The ROS form of a topic: exactly one leading '/', no trailing '/'."""
    return "/" + strip_topic(topic)


# ---------------------------------------------------------------- data keys
@dataclass(frozen=True, slots=True)
class TopicKey:
    """A parsed data key expression."""

    domain: int
    topic: str  # ROS form, leading '/'
    msgtype: str  # ROS 2 form, e.g. sensor_msgs/msg/Image
    type_hash: str  # RIHS01_<hex> or TypeHashNotSupported

    @property
    def hash_supported(self) -> bool:
        return self.type_hash != TYPE_HASH_NOT_SUPPORTED


def topic_key(domain: int, topic: str, msgtype: str, type_hash: str | None) -> str:
    """The key expression a publisher of ``topic`` uses (``None`` hash: Humble style)."""
    if domain < 0:
        raise ValueError(f"domain id must be >= 0, got {domain}")
    hash_chunk = type_hash or TYPE_HASH_NOT_SUPPORTED
    if "/" in hash_chunk or not hash_chunk:
        raise ValueError(f"bad type hash {type_hash!r}")
    return f"{domain}/{strip_topic(topic)}/{mangle_type(msgtype)}/{hash_chunk}"


def parse_topic_key(key: str) -> TopicKey | None:
    """The parts of a data key expression, or None when it is not one (never raises)."""
    try:
        parts = str(key).split("/")
        if len(parts) < 4 or not _DOMAIN.match(parts[0]):
            return None
        topic_parts = parts[1:-2]
        if not all(topic_parts):
            return None
        msgtype = unmangle_type(parts[-2])
        type_hash = parts[-1]
        if not type_hash or "*" in type_hash:
            return None
        return TopicKey(int(parts[0]), "/" + "/".join(topic_parts), msgtype, type_hash)
    except (ValueError, TypeError):
        return None


def subscription_key(domain: int, topic: str) -> str:
    """Subscribe to one topic whatever its type and hash: ``0/camera/image_raw/*/*``."""
    return f"{domain}/{strip_topic(topic)}/*/*"


def all_topics_key(domain: int) -> str:
    """Subscribe to every topic of a domain: ``0/**``."""
    return f"{domain}/**"


# ---------------------------------------------------------------- attachments
@dataclass(frozen=True, slots=True)
class Attachment:
    """What a publisher attached to a sample; fields are None when absent or unreadable."""

    sequence_number: int | None = None
    source_timestamp: int | None = None  # ns since the epoch at the publisher
    source_gid: bytes | None = None


def encode_attachment(sequence_number: int, source_timestamp: int, source_gid: bytes) -> bytes:
    """The current rmw_zenoh attachment bytes (zenoh-ext serialized tuple)."""
    from zenoh.ext import Int64, z_serialize

    if len(source_gid) != GID_SIZE:
        raise ValueError(f"source_gid must be {GID_SIZE} bytes, got {len(source_gid)}")
    zb = z_serialize(
        (
            ATTR_SEQUENCE_NUMBER,
            Int64(sequence_number),
            ATTR_SOURCE_TIMESTAMP,
            Int64(source_timestamp),
            ATTR_SOURCE_GID,
            bytes(source_gid),
        )
    )
    return zb.to_bytes()


def encode_legacy_attachment(
    sequence_number: int, source_timestamp: int, source_gid: bytes
) -> bytes:
    """The older key/value map form: length-prefixed (key, value) pairs, int64 little-endian.

    Used by tests to check that :func:`decode_attachment` tolerates it.
    """
    out = bytearray()
    for key, value in (
        (ATTR_SEQUENCE_NUMBER, struct.pack("<q", sequence_number)),
        (ATTR_SOURCE_TIMESTAMP, struct.pack("<q", source_timestamp)),
        (ATTR_SOURCE_GID, bytes(source_gid)),
    ):
        kb = key.encode()
        out += _leb128(len(kb)) + kb + _leb128(len(value)) + value
    return bytes(out)


def decode_attachment(data: object) -> Attachment:
    """Read an attachment in the current format, the legacy map, or none. Never raises."""
    try:
        raw = _as_bytes(data)
    except Exception:
        return Attachment()
    if not raw:
        return Attachment()
    try:
        current = _decode_current(raw)
        if current is not None:
            return current
    except Exception:
        pass
    try:
        pairs = _decode_pairs(raw)
        if pairs is None:
            pairs = _decode_counted_pairs(raw)
        if pairs is not None:
            return _attachment_from_map(pairs)
    except Exception:
        pass
    return Attachment()


def _as_bytes(data: object) -> bytes:
    if data is None:
        return b""
    if isinstance(data, bytes | bytearray | memoryview):
        return bytes(data)
    to_bytes = getattr(data, "to_bytes", None)
    if callable(to_bytes):
        return bytes(to_bytes())
    return b""


def _decode_current(raw: bytes) -> Attachment | None:
    """The zenoh-ext tuple layout, parsed here rather than by ``z_deserialize``.

    zenoh's deserializer aborts the whole process on some malformed inputs (a huge length
    prefix makes it allocate), so network bytes never reach it. Layout: varint-length UTF-8
    key, int64 little endian, key, int64, key, varint-length gid bytes.
    """
    pos = 0
    values: list[object] = []
    for key, kind in (
        (ATTR_SEQUENCE_NUMBER, "i"),
        (ATTR_SOURCE_TIMESTAMP, "i"),
        (ATTR_SOURCE_GID, "b"),
    ):
        size, pos = _read_leb128(raw, pos)
        if raw[pos : pos + size] != key.encode():
            return None
        pos += size
        if kind == "i":
            if pos + 8 > len(raw):
                return None
            values.append(struct.unpack_from("<q", raw, pos)[0])
            pos += 8
        else:
            size, pos = _read_leb128(raw, pos)
            if pos + size > len(raw):
                return None
            values.append(raw[pos : pos + size])
            pos += size
    if pos != len(raw):
        return None
    seq, stamp, gid = values
    return Attachment(int(seq), int(stamp), bytes(gid))  # type: ignore[call-overload]


def _leb128(value: int) -> bytes:
    out = bytearray()
    while True:
        byte = value & 0x7F
        value >>= 7
        if value:
            out.append(byte | 0x80)
        else:
            out.append(byte)
            return bytes(out)


def _read_leb128(raw: bytes, pos: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        if pos >= len(raw) or shift > 63:
            raise ValueError("truncated varint")
        byte = raw[pos]
        pos += 1
        value |= (byte & 0x7F) << shift
        shift += 7
        if not byte & 0x80:
            return value, pos


def _read_slices(raw: bytes, pos: int, count: int | None) -> tuple[list[bytes], int]:
    slices: list[bytes] = []
    while (count is None and pos < len(raw)) or (count is not None and len(slices) < count):
        size, pos = _read_leb128(raw, pos)
        if pos + size > len(raw):
            raise ValueError("truncated slice")
        slices.append(raw[pos : pos + size])
        pos += size
    return slices, pos


def _decode_pairs(raw: bytes) -> dict[str, bytes] | None:
    """Legacy map without a count: key, value, key, value ... each varint length-prefixed."""
    try:
        slices, _ = _read_slices(raw, 0, None)
    except ValueError:
        return None
    if len(slices) % 2:
        return None
    return _to_map(slices)


def _decode_counted_pairs(raw: bytes) -> dict[str, bytes] | None:
    """zenoh-ext serialized dict[str, bytes]: varint count, then the pairs."""
    try:
        count, pos = _read_leb128(raw, 0)
        slices, pos = _read_slices(raw, pos, 2 * count)
    except ValueError:
        return None
    if pos != len(raw):
        return None
    return _to_map(slices)


def _to_map(slices: list[bytes]) -> dict[str, bytes] | None:
    out: dict[str, bytes] = {}
    for i in range(0, len(slices), 2):
        try:
            out[slices[i].decode("utf-8")] = slices[i + 1]
        except UnicodeDecodeError:
            return None
    return out if any(k in out for k in (ATTR_SEQUENCE_NUMBER, ATTR_SOURCE_TIMESTAMP)) else None


def _attachment_from_map(pairs: dict[str, bytes]) -> Attachment:
    def as_int(value: bytes | None) -> int | None:
        if value is None or len(value) != 8:
            return None
        return int(struct.unpack("<q", value)[0])

    gid = pairs.get(ATTR_SOURCE_GID)
    return Attachment(
        as_int(pairs.get(ATTR_SEQUENCE_NUMBER)),
        as_int(pairs.get(ATTR_SOURCE_TIMESTAMP)),
        bytes(gid) if gid is not None else None,
    )


# ---------------------------------------------------------------- liveliness tokens
def mangle_name(name: str) -> str:
    """'/' -> '%' so a name fits in one key chunk ('/' alone becomes '%')."""
    return name.replace("/", SLASH_REPLACEMENT)


def unmangle_name(chunk: str) -> str:
    return chunk.replace(SLASH_REPLACEMENT, "/")


@dataclass(frozen=True, slots=True)
class LivelinessToken:
    """A parsed ``@ros2_lv`` token; topic fields are None for node tokens."""

    domain: int
    zid: str
    nid: str
    entity_id: str
    kind: str  # one of ENTITY_KINDS
    enclave: str
    namespace: str
    node: str
    topic: str | None = None  # ROS form, leading '/'
    msgtype: str | None = None  # ROS 2 form
    type_hash: str | None = None
    qos: str | None = None

    @property
    def is_publisher(self) -> bool:
        return self.kind == KIND_PUBLISHER


def liveliness_query_key(domain: int) -> str:
    """Query (or subscribe to) every token of a domain."""
    return f"{LIVELINESS_ADMIN_SPACE}/{domain}/**"


def node_token_key(
    domain: int, zid: str, nid: int, node: str, namespace: str = "/", enclave: str = "/"
) -> str:
    """The token rmw_zenoh declares for a node."""
    return "/".join(
        [
            LIVELINESS_ADMIN_SPACE,
            str(domain),
            zid,
            str(nid),
            str(nid),
            KIND_NODE,
            mangle_name(enclave),
            mangle_name(namespace),
            mangle_name(node),
        ]
    )


def publisher_token_key(
    domain: int,
    zid: str,
    nid: int,
    entity_id: int,
    node: str,
    topic: str,
    msgtype: str,
    type_hash: str | None,
    qos: str = DEFAULT_QOS_KEYEXPR,
    namespace: str = "/",
    enclave: str = "/",
    kind: str = KIND_PUBLISHER,
) -> str:
    """The token rmw_zenoh declares for a publisher (or, with ``kind``, a subscription)."""
    return "/".join(
        [
            LIVELINESS_ADMIN_SPACE,
            str(domain),
            zid,
            str(nid),
            str(entity_id),
            kind,
            mangle_name(enclave),
            mangle_name(namespace),
            mangle_name(node),
            mangle_name(normalize_topic(topic)),
            mangle_type(msgtype),
            type_hash or TYPE_HASH_NOT_SUPPORTED,
            qos,
        ]
    )


def parse_liveliness_key(key: str) -> LivelinessToken | None:
    """The parts of a liveliness token key, or None when it is not one (never raises)."""
    try:
        parts = str(key).split("/")
        if len(parts) not in (9, 13) or parts[0] != LIVELINESS_ADMIN_SPACE:
            return None
        if not _DOMAIN.match(parts[1]) or parts[5] not in ENTITY_KINDS:
            return None
        base = {
            "domain": int(parts[1]),
            "zid": parts[2],
            "nid": parts[3],
            "entity_id": parts[4],
            "kind": parts[5],
            "enclave": unmangle_name(parts[6]),
            "namespace": unmangle_name(parts[7]),
            "node": unmangle_name(parts[8]),
        }
        if len(parts) == 9:
            return LivelinessToken(**base)  # type: ignore[arg-type]
        topic = unmangle_name(parts[9])
        if not topic.strip("/"):
            return None
        return LivelinessToken(
            **base,  # type: ignore[arg-type]
            topic=normalize_topic(topic),
            msgtype=unmangle_type(unmangle_name(parts[10])),
            type_hash=parts[11],
            qos=parts[12],
        )
    except (ValueError, TypeError):
        return None
