"""The protobuf wire format of ``UploadChunk``, by hand, with fewer copies of the payload.

An ``UploadChunk`` carries megabytes of file data. protobuf's Python API copies them twice on
each side (into the message and out of it); these helpers build and read exactly the same
bytes with the data copied once when sending and not at all when receiving (the received
chunk's ``data`` is a memoryview into the bytes gRPC handed over).

:func:`encode_chunk` gives the bytes ``UploadChunk.SerializeToString`` gives (fields in
number order, proto3 defaults omitted). :func:`decode_chunk` accepts every valid encoding
the way protobuf parses it: fields in any order, the last value of a repeated scalar wins,
repeated ``header`` occurrences merge, unknown fields are skipped; malformed bytes raise
:class:`WireError` (a ``ValueError``). Pure functions: no I/O, no gRPC.
"""

from __future__ import annotations

from dataclasses import dataclass

from server.api.v1 import handoff_pb2

# UploadChunk field numbers (proto/server/api/v1/handoff.proto)
FIELD_HEADER, FIELD_OFFSET, FIELD_DATA, FIELD_CRC32, FIELD_SHA256 = 1, 2, 3, 4, 5
FIELD_DIGEST = 6
WIRE_VARINT, WIRE_I64, WIRE_LEN, WIRE_I32 = 0, 1, 2, 5
_TAG_HEADER = bytes([FIELD_HEADER << 3 | WIRE_LEN])
_TAG_OFFSET = bytes([FIELD_OFFSET << 3 | WIRE_VARINT])
_TAG_DATA = bytes([FIELD_DATA << 3 | WIRE_LEN])
_TAG_CRC32 = bytes([FIELD_CRC32 << 3 | WIRE_VARINT])
_TAG_SHA256 = bytes([FIELD_SHA256 << 3 | WIRE_LEN])
_TAG_DIGEST = bytes([FIELD_DIGEST << 3 | WIRE_LEN])
_U64 = (1 << 64) - 1


class WireError(ValueError):
    """Bytes that are not a valid UploadChunk encoding."""


@dataclass(frozen=True, slots=True)
class OutgoingChunk:
    """One UploadChunk as the client sends it; ``header`` is the serialized UploadHeader of
    the first message (None in the others); ``sha256`` the file's digest in the last message
    of an upload whose header had none; ``digest`` the file's digest in the header's
    ``digest_algorithm`` (blake3) in the last message."""

    offset: int
    data: bytes
    crc32: int
    header: bytes | None = None
    sha256: str = ""
    digest: str = ""


@dataclass(frozen=True, slots=True)
class IncomingChunk:
    """One received UploadChunk; ``data`` is a view into the received bytes."""

    offset: int
    data: memoryview
    crc32: int
    header: handoff_pb2.UploadHeader | None = None
    sha256: str = ""
    digest: str = ""


def varint(value: int) -> bytes:
    if value < 0:
        value &= _U64  # protobuf encodes negative int64 as ten bytes; not used here
    out = bytearray()
    while value > 0x7F:
        out.append((value & 0x7F) | 0x80)
        value >>= 7
    out.append(value)
    return bytes(out)


def encode_chunk(chunk: OutgoingChunk) -> bytes:
    parts: list[bytes] = []
    if chunk.header is not None:
        parts += (_TAG_HEADER, varint(len(chunk.header)), chunk.header)
    if chunk.offset:
        parts += (_TAG_OFFSET, varint(chunk.offset))
    if chunk.data:
        parts += (_TAG_DATA, varint(len(chunk.data)), chunk.data)
    if chunk.crc32:
        parts += (_TAG_CRC32, varint(chunk.crc32))
    if chunk.sha256:
        text = chunk.sha256.encode()
        parts += (_TAG_SHA256, varint(len(text)), text)
    if chunk.digest:
        text = chunk.digest.encode()
        parts += (_TAG_DIGEST, varint(len(text)), text)
    return b"".join(parts)


def _read_varint(buf: memoryview, pos: int) -> tuple[int, int]:
    result = shift = 0
    end = len(buf)
    while True:
        if pos >= end:
            raise WireError("truncated varint")
        byte = buf[pos]
        pos += 1
        result |= (byte & 0x7F) << shift
        if not byte & 0x80:
            return result & _U64, pos
        shift += 7
        if shift >= 70:
            raise WireError("varint longer than 10 bytes")


_MAX_FIELD = (1 << 29) - 1  # protobuf's largest field number
_MAX_GROUP_DEPTH = 100


def _read_key(buf: memoryview, pos: int) -> tuple[int, int, int]:
    key, pos = _read_varint(buf, pos)
    field, wire = key >> 3, key & 7
    if field == 0 or field > _MAX_FIELD:
        raise WireError(f"field number {field} out of range")
    return field, wire, pos


def _skip(buf: memoryview, pos: int, field: int, wire: int, depth: int = 0) -> int:
    """The position after an (unknown) field's value whose key was just read."""
    if wire == WIRE_VARINT:
        return _read_varint(buf, pos)[1]
    if wire == WIRE_I64:
        pos += 8
    elif wire == WIRE_I32:
        pos += 4
    elif wire == WIRE_LEN:
        length, pos = _read_varint(buf, pos)
        pos += length
    elif wire == 3:  # start of a (deprecated) group: fields up to its end-group key
        if depth >= _MAX_GROUP_DEPTH:
            raise WireError("groups nested too deeply")
        while True:
            inner, inner_wire, pos = _read_key(buf, pos)
            if inner_wire == 4:
                if inner != field:
                    raise WireError("end of a group that was not started")
                return pos
            pos = _skip(buf, pos, inner, inner_wire, depth + 1)
    else:  # an end-group key outside its group, or wire types 6, 7 (do not exist)
        raise WireError(f"unexpected wire type {wire}")
    if pos > len(buf):
        raise WireError("field runs past the end")
    return pos


def decode_chunk(raw: bytes) -> IncomingChunk:
    buf = memoryview(raw)
    pos, end = 0, len(buf)
    offset = crc32 = 0
    data = buf[0:0]
    headers: list[memoryview] = []
    sha256 = digest = ""
    while pos < end:
        field, wire, pos = _read_key(buf, pos)
        if wire == WIRE_VARINT and field in (FIELD_OFFSET, FIELD_CRC32):
            value, pos = _read_varint(buf, pos)
            if field == FIELD_OFFSET:
                offset = value
            else:
                crc32 = value & 0xFFFFFFFF  # uint32: protobuf keeps the low 32 bits
        elif wire == WIRE_LEN and field in (
            FIELD_DATA,
            FIELD_HEADER,
            FIELD_SHA256,
            FIELD_DIGEST,
        ):
            length, pos = _read_varint(buf, pos)
            if length > end - pos:
                raise WireError("length-delimited field runs past the end")
            value_view = buf[pos : pos + length]
            pos += length
            if field == FIELD_DATA:
                data = value_view
            elif field == FIELD_HEADER:
                headers.append(value_view)
            else:
                try:
                    text = str(value_view, "utf-8")
                except UnicodeDecodeError as err:  # protobuf refuses invalid UTF-8 strings
                    raise WireError("a digest is not valid UTF-8") from err
                if field == FIELD_SHA256:
                    sha256 = text
                else:
                    digest = text
        else:  # unknown field, or a known number with another wire type: skipped
            pos = _skip(buf, pos, field, wire)
    header = None
    if headers:
        header = handoff_pb2.UploadHeader()
        for part in headers:  # repeated occurrences of a message field merge
            header.MergeFromString(bytes(part))
    return IncomingChunk(offset, data, crc32, header, sha256, digest)
