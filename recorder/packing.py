"""Buffering of small images for the packed layout (pure; no h5py, no files).

:class:`PackBuffer` collects payloads (by reference when immutable) together with their index
rows (``layout.PACKED_IMAGE_DTYPE``; strings as codes into a string table that only grows);
:meth:`PackBuffer.take` hands out one :class:`PackedBlock` -- the rows, the bytes and the
strings first used in it -- for the writer to store in one operation
(``layout.packed_blob_name(block)``). :func:`summary_rows` turns index rows into summary image
table rows. See ``recorder.layout`` (packed small images).
"""

from __future__ import annotations

import mmap
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from recorder import layout as L


@dataclass(frozen=True, slots=True)
class PackedBlock:
    block: int  # block number: the payload is stored as layout.packed_blob_name(block)
    rows: np.ndarray  # PACKED_IMAGE_DTYPE, one row per image, offsets inside this block
    parts: tuple[bytes | np.ndarray, ...]  # the payloads, in order (immutable buffers)
    nbytes: int  # their total size
    first_code: int  # code of new_strings[0]
    new_strings: tuple[str, ...]  # strings first used by this block, in code order

    @property
    def payload(self) -> bytes:
        """The payloads back to back (a copy; the writer writes ``parts`` directly)."""
        return b"".join(bytes(view(p)) for p in self.parts)


def view(part: bytes | np.ndarray) -> memoryview:
    """A flat byte view of a payload part (no copy)."""
    mv = part.data if isinstance(part, np.ndarray) else memoryview(part)
    return mv.cast("B") if mv.format != "B" or mv.ndim != 1 else mv


def immutable(data: bytes | np.ndarray) -> bool:
    """Whether ``data`` cannot change under us: bytes, or read-only views of bytes or of a
    read-only ``mmap`` (a bag mapped by ``recorder.rosbag1_raw``: the writer does not change
    its input files)."""
    obj: object = data
    while isinstance(obj, np.ndarray | memoryview):
        if isinstance(obj, memoryview):
            if not obj.readonly:
                return False
            obj = obj.obj
            if isinstance(obj, mmap.mmap):
                return memoryview(obj).readonly  # mapped with ACCESS_READ
            continue
        if obj.flags.writeable:
            return False
        obj = obj.base
    return isinstance(obj, bytes)


def should_pack(nbytes: int, pack_below: int, has_labels: bool) -> bool:
    """Whether an image of ``nbytes`` goes to the packed store (never with labels)."""
    return pack_below > 0 and nbytes < pack_below and not has_labels


class PackBuffer:
    """Pending packed images: payload bytes and index rows, appended in arrival order."""

    def __init__(self) -> None:
        self._block = 0
        # payloads are kept by reference when immutable (no copy until the block is written
        # straight from them), else copied once
        self._parts: list[bytes | np.ndarray] = []
        self._n = 0
        self._rows: list[tuple[Any, ...]] = []
        self._codes: dict[str, int] = {}
        self.strings: list[str] = []  # code -> string, for every block so far
        self._written_strings = 0  # strings already handed out in a block

    @property
    def pending_bytes(self) -> int:
        return self._n

    @property
    def pending_rows(self) -> int:
        return len(self._rows)

    def code(self, text: str) -> int:
        code = self._codes.get(text)
        if code is None:
            code = self._codes[text] = len(self.strings)
            self.strings.append(text)
        return code

    def add(
        self,
        uuid: bytes,
        payload: bytes | memoryview | np.ndarray,
        stamp_seconds: int,
        stamp_nanos: int,
        seq: int,
        height: int,
        width: int,
        step: int,
        is_bigendian: bool,
        frame_id: str,
        encoding: str,
        camera_intrinsics_uuid: str,
        compressed_format: str,
    ) -> None:
        """Buffer one image (``uuid``: the canonical uuid as ASCII bytes)."""
        part: bytes | np.ndarray
        if type(payload) is bytes:  # the common case: no view needed
            part, size = payload, len(payload)
        else:
            if isinstance(payload, np.ndarray):
                part = payload if immutable(payload) else payload.tobytes()
            else:
                part = payload if isinstance(payload, bytes) else bytes(payload)
            size = view(part).nbytes
        start = self._n
        self._parts.append(part)
        self._n = start + size
        codes = self._codes
        self._rows.append(
            (
                uuid,
                self._block,
                start,
                size,
                stamp_seconds,
                stamp_nanos,
                seq & 0xFFFFFFFF,
                height,
                width,
                step,
                is_bigendian,
                codes[frame_id] if frame_id in codes else self.code(frame_id),
                codes[encoding] if encoding in codes else self.code(encoding),
                codes[camera_intrinsics_uuid]
                if camera_intrinsics_uuid in codes
                else self.code(camera_intrinsics_uuid),
                codes[compressed_format]
                if compressed_format in codes
                else self.code(compressed_format),
            )
        )

    def remove(self, uuid: bytes) -> tuple[tuple[Any, ...], bytes | np.ndarray] | None:
        """Take one pending image out again (its index row and payload; None when it is not
        pending): the writer moves an image that gets labels into a SEEREP group. Later
        images of the pending block move up; the string table keeps its codes."""
        for i, row in enumerate(self._rows):
            if row[0] != uuid:
                continue
            part = self._parts.pop(i)
            del self._rows[i]
            size = view(part).nbytes
            for j in range(i, len(self._rows)):
                r = self._rows[j]
                self._rows[j] = (r[0], r[1], r[2] - size, *r[3:])
            self._n -= size
            return row, part
        return None

    def take(self) -> PackedBlock | None:
        """Everything pending as one block (None when empty); the buffer starts over."""
        if not self._rows:
            return None
        rows = np.array(self._rows, dtype=L.PACKED_IMAGE_DTYPE)
        first = self._written_strings
        block = PackedBlock(
            self._block, rows, tuple(self._parts), self._n, first, tuple(self.strings[first:])
        )
        self._written_strings = len(self.strings)
        self._block += 1
        self._parts = []
        self._n = 0
        self._rows = []
        return block


def summary_rows(rows: np.ndarray, strings: Sequence[str]) -> np.ndarray:
    """Summary image table rows (``layout.SUMMARY_IMAGE_DTYPE``) of packed index rows."""
    table = np.zeros(len(rows), dtype=L.SUMMARY_IMAGE_DTYPE)
    if not len(rows):
        return table
    text = np.asarray(list(strings) or [""], dtype=object)
    for col in (L.COL_UUID, L.COL_STAMP_SECONDS, L.COL_STAMP_NANOS, L.COL_HEIGHT, L.COL_WIDTH):
        table[col] = rows[col]
    table[L.COL_FRAME_ID] = text[rows[L.COL_FRAME_ID]]
    table[L.COL_ENCODING] = text[rows[L.COL_ENCODING]]
    intr = [s.encode("ascii", "replace")[:36] for s in text[rows[L.COL_CAMERA_INTRINSICS_UUID]]]
    table[L.COL_INTRINSICS_UUID] = np.asarray(intr, dtype=L.UUID_DTYPE)
    return table
