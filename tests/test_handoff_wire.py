"""The hand-written UploadChunk wire codec against protobuf itself, and the allocator setting.

``encode_chunk`` must give byte for byte what ``UploadChunk.SerializeToString`` gives;
``decode_chunk`` must read every encoding protobuf reads the way protobuf reads it (fields in
any order, last scalar wins, repeated headers merge, unknown fields skipped) and refuse what
protobuf refuses.
"""

from __future__ import annotations

import random

import pytest
from google.protobuf.message import DecodeError
from hypothesis import given, settings
from hypothesis import strategies as st

from server.api.v1 import handoff_pb2
from server.handoff_wire import (
    IncomingChunk,
    OutgoingChunk,
    WireError,
    decode_chunk,
    encode_chunk,
    varint,
)
from server.malloc_tuning import keep_large_buffers

U64 = st.integers(0, 2**64 - 1)
U32 = st.integers(0, 2**32 - 1)
HEADERS = st.one_of(
    st.none(),
    st.builds(
        handoff_pb2.UploadHeader,
        name=st.text(max_size=20),
        sha256=st.sampled_from(["", "a" * 64, "0123456789abcdef" * 4]),
        size=U64,
        digest_algorithm=st.sampled_from(["", "sha256", "blake3"]),
        resume_digest=st.sampled_from(["", "b" * 64]),
    ),
)


def _as_tuple(c: IncomingChunk) -> tuple[object, ...]:
    header = None if c.header is None else c.header.SerializeToString()
    return (c.offset, bytes(c.data), c.crc32, header, c.sha256, c.digest)


def _pb_tuple(m: handoff_pb2.UploadChunk) -> tuple[object, ...]:
    header = m.header.SerializeToString() if m.HasField("header") else None
    return (m.offset, m.data, m.crc32, header, m.sha256, m.digest)


@settings(max_examples=300, deadline=None)
@given(
    header=HEADERS,
    offset=U64,
    data=st.binary(max_size=300),
    crc=U32,
    sha=st.sampled_from(["", "f" * 64]) | st.text(max_size=5),
    digest=st.sampled_from(["", "e" * 64]) | st.text(max_size=5),
)
def test_encode_is_protobufs_encoding_and_decode_reads_it(
    header: handoff_pb2.UploadHeader | None,
    offset: int,
    data: bytes,
    crc: int,
    sha: str,
    digest: str,
) -> None:
    msg = handoff_pb2.UploadChunk(offset=offset, data=data, crc32=crc, sha256=sha, digest=digest)
    if header is not None:
        msg.header.CopyFrom(header)
    hb = None if header is None else header.SerializeToString()
    wire = encode_chunk(OutgoingChunk(offset, data, crc, hb, sha, digest))
    assert wire == msg.SerializeToString()
    assert _as_tuple(decode_chunk(wire)) == _pb_tuple(msg)


def _field(number: int, wire: int, payload: bytes) -> bytes:
    return varint(number << 3 | wire) + payload


def _len(number: int, value: bytes) -> bytes:
    return _field(number, 2, varint(len(value)) + value)


@settings(max_examples=300, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_decode_matches_protobuf_on_reordered_repeated_and_unknown_fields(seed: int) -> None:
    rng = random.Random(seed)
    pieces: list[bytes] = []
    for _ in range(rng.randint(0, 8)):
        kind = rng.randrange(8)
        if kind == 0:
            pieces.append(_field(2, 0, varint(rng.getrandbits(rng.choice([7, 32, 64])))))
        elif kind == 1:
            pieces.append(_len(3, rng.randbytes(rng.randint(0, 40))))
        elif kind == 2:  # crc32 is uint32: protobuf keeps the low 32 bits of a wider varint
            pieces.append(_field(4, 0, varint(rng.getrandbits(rng.choice([8, 32, 40])))))
        elif kind == 3:
            h = handoff_pb2.UploadHeader(name=rng.choice(["", "a.h5", "b"]), size=rng.randint(0, 9))
            pieces.append(_len(1, h.SerializeToString()))
        elif kind == 4:  # unknown fields of every wire type
            number = rng.randint(7, 2000)
            pieces.append(
                rng.choice(
                    [
                        _field(number, 0, varint(rng.getrandbits(60))),
                        _field(number, 1, rng.randbytes(8)),
                        _len(number, rng.randbytes(rng.randint(0, 9))),
                        _field(number, 5, rng.randbytes(4)),
                    ]
                )
            )
        elif kind == 5:  # a known field number with another wire type: an unknown field
            pieces.append(_len(2, rng.randbytes(3)))
        elif kind == 6:
            text = rng.choice(["", "ab", "a" * 64, "\u00e9"]).encode()
            pieces.append(_len(rng.choice([5, 6]), text))  # sha256, digest
        else:
            pieces.append(_field(3, 0, varint(5)))
    wire = b"".join(pieces)
    expected = handoff_pb2.UploadChunk.FromString(wire)
    assert _as_tuple(decode_chunk(wire)) == _pb_tuple(expected)


@pytest.mark.parametrize(
    "wire",
    [
        b"\x80",  # truncated key
        b"\x10",  # varint value missing
        b"\x10\xff\xff",  # truncated varint
        b"\x1a\x05abc",  # data longer than the message
        b"\x0a\x09\x0a\x01",  # header longer than the message
        b"\x29abc",  # fixed64 unknown field cut short
        b"\x2d\x01",  # fixed32 unknown field cut short
        b"\x1b",  # start-group wire type
        b"\x1e",  # wire type 6
        b"\x00\x01",  # field number 0
        b"\x10" + b"\xff" * 10 + b"\x01",  # varint longer than 10 bytes
        b"\x0a\x02\x0a\x80",  # header whose own bytes are malformed
        b"\x2a\x02\xc3\x28",  # sha256 that is not UTF-8
        b"\x32\x02\xc3\x28",  # digest that is not UTF-8
    ],
)
def test_malformed_bytes_raise_like_protobuf(wire: bytes) -> None:
    with pytest.raises(DecodeError):
        handoff_pb2.UploadChunk.FromString(wire)
    with pytest.raises((WireError, DecodeError)):
        decode_chunk(wire)


def _parse_both(wire: bytes) -> tuple[object, object]:
    try:
        theirs: object = _pb_tuple(handoff_pb2.UploadChunk.FromString(wire))
    except DecodeError:
        theirs = "refused"
    try:
        ours: object = _as_tuple(decode_chunk(wire))
    except (WireError, DecodeError):
        ours = "refused"
    return theirs, ours


@settings(max_examples=400, deadline=None)
@given(blob=st.binary(max_size=24))
def test_random_bytes_parse_or_fail_exactly_like_protobuf(blob: bytes) -> None:
    theirs, ours = _parse_both(blob)
    assert ours == theirs


@settings(max_examples=400, deadline=None)
@given(
    fields=st.lists(
        st.tuples(
            st.sampled_from([1, 2, 3, 4, 5, 6, 1000, 2**29 - 1, 2**29, 2**32 + 1]),
            st.integers(0, 7),
            st.binary(max_size=6),
        ),
        min_size=1,
        max_size=5,
    )
)
def test_keys_of_any_field_number_and_wire_type_like_protobuf(
    fields: list[tuple[int, int, bytes]],
) -> None:
    """Groups (wire types 3/4) are skipped as protobuf skips them; field numbers beyond
    2**29-1 and wire types 6/7 are refused."""
    wire = b"".join(varint(number << 3 | kind) + tail for number, kind, tail in fields)
    theirs, ours = _parse_both(wire)
    assert ours == theirs


def test_unknown_groups_are_skipped() -> None:
    wire = _field(7, 3, _field(1, 0, b"\x05") + _field(8, 3, b"") + _field(8, 4, b"")) + _field(
        7, 4, b""
    )
    wire += _field(2, 0, varint(42))
    theirs, ours = _parse_both(wire)
    assert ours == theirs and isinstance(ours, tuple) and ours[0] == 42


def test_decoded_data_is_a_view_into_the_received_bytes() -> None:
    payload = bytes(range(256)) * 64
    wire = encode_chunk(OutgoingChunk(1 << 33, payload, 7, b""))
    chunk = decode_chunk(wire)
    assert isinstance(chunk.data, memoryview) and chunk.data.obj is wire
    assert chunk.data == payload and chunk.offset == 1 << 33 and chunk.crc32 == 7
    assert chunk.header == handoff_pb2.UploadHeader()  # present but empty


def test_allocator_setting_is_accepted_once_per_process() -> None:
    assert keep_large_buffers() is True
    assert keep_large_buffers() is True  # idempotent
