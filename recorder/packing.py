"""Buffering of small images for the packed layout (pure; no h5py, no files).

:class:`PackBuffer` collects payloads back to back in one growing bytearray together with
their index rows (``layout.PACKED_IMAGE_DTYPE``); :meth:`PackBuffer.take` hands out one block
-- the rows as a table and the bytes -- for the writer to store as one dataset
(``layout.packed_blob_name(block)``) in one operation. See ``recorder.layout`` (packed small
images).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from recorder import layout as L


@dataclass(frozen=True, slots=True)
class PackedBlock:
    block: int  # block number: the payload is stored as layout.packed_blob_name(block)
    rows: np.ndarray  # PACKED_IMAGE_DTYPE, one row per image, offsets inside this block
    payload: np.ndarray  # uint8, the payloads back to back


def should_pack(nbytes: int, pack_below: int, has_labels: bool) -> bool:
    """Whether an image of ``nbytes`` goes to the packed store (never with labels)."""
    return pack_below > 0 and nbytes < pack_below and not has_labels


class PackBuffer:
    """Pending packed images: payload bytes and index rows, appended in arrival order."""

    def __init__(self, next_block: int = 0, capacity: int = L.PACKED_BLOCK_BYTES) -> None:
        self._block = int(next_block)
        self._capacity = max(1, int(capacity))
        self._buf = np.empty(self._capacity, dtype=np.uint8)  # filled up to self._n
        self._n = 0
        self._rows: list[tuple[Any, ...]] = []

    @property
    def pending_bytes(self) -> int:
        return self._n

    @property
    def pending_rows(self) -> int:
        return len(self._rows)

    @property
    def next_block(self) -> int:
        return self._block

    def add(
        self,
        uuid: str,
        payload: bytes | memoryview | np.ndarray,
        *,
        stamp_seconds: int,
        stamp_nanos: int,
        frame_id: str,
        seq: int,
        height: int,
        width: int,
        step: int,
        encoding: str,
        is_bigendian: bool,
        camera_intrinsics_uuid: str,
        compressed_format: str,
    ) -> None:
        data = payload if isinstance(payload, np.ndarray) else np.frombuffer(payload, np.uint8)
        start, size = self._n, int(data.size)
        if start + size > self._buf.size:  # grow by doubling (one copy of what is pending)
            grown = np.empty(max(2 * self._buf.size, start + size), dtype=np.uint8)
            grown[:start] = self._buf[:start]
            self._buf = grown
        self._buf[start : start + size] = data.reshape(-1)
        self._n = start + size
        self._rows.append(
            (
                uuid.encode(),
                self._block,
                start,
                size,
                int(stamp_seconds),
                int(stamp_nanos),
                frame_id,
                int(seq) & 0xFFFFFFFF,
                int(height),
                int(width),
                int(step),
                encoding,
                bool(is_bigendian),
                camera_intrinsics_uuid,
                compressed_format,
            )
        )

    def take(self) -> PackedBlock | None:
        """Everything pending as one block (None when empty); the buffer starts over."""
        if not self._rows:
            return None
        rows = np.array(self._rows, dtype=L.PACKED_IMAGE_DTYPE)
        block = PackedBlock(self._block, rows, self._buf[: self._n])
        self._block += 1
        self._buf = np.empty(self._capacity, dtype=np.uint8)  # the block keeps the old one
        self._n = 0
        self._rows = []
        return block
