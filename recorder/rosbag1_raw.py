"""Raw messages of ROS 1 bags without copies: memoryview slices of each chunk read once.

rosbags' ``Reader.messages()`` parses every record header with its generic (string-keyed)
header class and copies every message out of its chunk. Here rosbags still opens the bag
(bag header, connections, chunk infos, the per-connection indexes -- all its checks), then
each chunk is read (and decompressed) once and its messages are handed on as ``memoryview``
slices of the chunk bytes, the record headers parsed by hand. Messages come in the same
order as rosbags gives them: log time, merged over the selected connections (and over
several bags with :func:`merge_messages`).
"""

from __future__ import annotations

import contextlib
import heapq
import mmap
import os
import struct
from collections.abc import Collection, Iterable, Iterator
from typing import Any

from recorder.errors import SourceError

_U32 = struct.Struct("<I")
_OP_MSGDATA = 2
_OP_CONNECTION = 7

RawMessage = tuple[Any, int, memoryview]  # (rosbags Connection, log time ns, raw bytes)


def _record_fields(buf: memoryview, pos: int) -> tuple[dict[bytes, memoryview], int]:
    """The header fields of the record at ``pos`` and the position after the header."""
    if pos + 4 > len(buf):
        raise SourceError("bag chunk is truncated (record header)")
    (hlen,) = _U32.unpack_from(buf, pos)
    pos += 4
    end = pos + hlen
    if end > len(buf):
        raise SourceError("bag chunk is truncated (record header)")
    fields: dict[bytes, memoryview] = {}
    while pos < end:
        (flen,) = _U32.unpack_from(buf, pos)
        pos += 4
        field = buf[pos : pos + flen]
        pos += flen
        eq = bytes(field[:16]).find(b"=")
        if eq < 0 or pos > end:
            raise SourceError("bag chunk has a malformed record header")
        fields[bytes(field[:eq])] = field[eq + 1 :]
    return fields, end


def _message_at(buf: memoryview, pos: int) -> tuple[int, memoryview]:
    """(connection id, data) of the message record at ``pos`` (skipping connection records,
    as rosbags does)."""
    while True:
        fields, pos = _record_fields(buf, pos)
        op = fields.get(b"op")
        if op is None or len(op) != 1:
            raise SourceError("bag chunk record has no op")
        if pos + 4 > len(buf):
            raise SourceError("bag chunk is truncated (record data)")
        (dlen,) = _U32.unpack_from(buf, pos)
        pos += 4
        if op[0] == _OP_CONNECTION:
            pos += dlen
            continue
        if op[0] != _OP_MSGDATA:
            raise SourceError("expected message data in a bag chunk")
        conn = fields.get(b"conn")
        if conn is None or len(conn) != 4 or pos + dlen > len(buf):
            raise SourceError("bag chunk has a malformed or truncated message record")
        return _U32.unpack_from(conn)[0], buf[pos : pos + dlen]


def _uncompressed(info: Any) -> bool:
    from rosbags.rosbag1.reader import Compression, decompressors

    return info.decompressor is decompressors[Compression.NONE.value]


def messages(reader: Any, connections: Collection[Any]) -> Iterator[RawMessage]:
    """The messages of the selected connections of one open rosbags ``rosbag1.Reader``.

    Uncompressed chunks are sliced straight out of a read-only ``mmap`` of the bag (the
    page cache, no copy at all; the map lives as long as any slice of it); compressed
    ones are read and decompressed once per chunk.
    """
    bio = reader.bio
    if bio is None:
        raise SourceError("bag is not open")
    fd = bio.fileno()
    connmap = {c.id: c for c in reader.connections}
    indexes = [reader.indexes[c.id] for c in connections]
    whole: memoryview | None = None
    chunk_pos = -1
    chunk = memoryview(b"")
    for entry in heapq.merge(*indexes):
        if entry.chunk_pos != chunk_pos:
            info = reader.chunks[entry.chunk_pos]
            end = info.datapos + info.datasize
            if _uncompressed(info):
                if whole is None:
                    whole = _map(fd)
                if end > len(whole):
                    raise SourceError(
                        f"bag chunk at {info.datapos} is truncated: the file ends at "
                        f"{len(whole)}, the chunk at {end}"
                    )
                chunk = whole[info.datapos : end]
            else:
                data = os.pread(fd, info.datasize, info.datapos)
                if len(data) != info.datasize:
                    raise SourceError(
                        f"bag chunk at {info.datapos} is truncated: got {len(data)} of "
                        f"{info.datasize} bytes"
                    )
                chunk = memoryview(info.decompressor(data))
            chunk_pos = entry.chunk_pos
        conn_id, raw = _message_at(chunk, entry.offset)
        conn = connmap.get(conn_id)
        if conn is None:
            raise SourceError(f"bag message of unknown connection {conn_id}")
        yield conn, entry.time, raw


def _map(fd: int) -> memoryview:
    """The whole file read-only in memory (an empty view for an empty file)."""
    size = os.fstat(fd).st_size
    if size == 0:
        return memoryview(b"")
    mm = mmap.mmap(fd, size, access=mmap.ACCESS_READ)
    with contextlib.suppress(AttributeError, OSError):
        mm.madvise(mmap.MADV_SEQUENTIAL)
    return memoryview(mm)


def merge_messages(streams: Iterable[Iterator[RawMessage]]) -> Iterator[RawMessage]:
    """Several bags' messages in log-time order (stable: ties keep the bag order)."""
    streams = list(streams)
    if len(streams) == 1:
        return streams[0]
    return heapq.merge(*streams, key=lambda m: m[1])
