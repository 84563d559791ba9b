"""Reading and repairing the HDF5 superblock by hand (no libhdf5), for crash recovery.

A writer that dies leaves two kinds of marks libhdf5 refuses to open:

* superblock version 2/3 "file status flags" (byte 11 after the signature) still saying
  "open for writing" (libhdf5 >= 1.10 sets them for files it writes with SWMR-capable
  superblocks); clearing them needs the superblock's Jenkins lookup3 checksum recomputed;
* an end-of-file address (EOA) in the superblock beyond the real file size (the file was
  truncated).

The superblock may start at 0, 512, 1024, 2048, ... (after a user block). Pure byte logic
except :func:`read_superblock` / :func:`clear_status_flags`, which read and patch a file.
"""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass
from typing import Final

SIGNATURE: Final = b"\x89HDF\r\n\x1a\n"
_MASK: Final = 0xFFFFFFFF
_FLAGS_OFFSET: Final = 11  # from the signature, superblock v2/v3


@dataclass(frozen=True, slots=True)
class SuperblockInfo:
    offset: int  # where the signature starts
    version: int  # 0..3
    size_of_offsets: int
    status_flags: int  # v2/v3: byte 11; v0/v1: the 4-byte file consistency flags
    base_address: int
    eof_address: int  # end-of-allocated-space address stored in the superblock (relative)

    @property
    def stored_eof(self) -> int:
        """The absolute file size the superblock expects."""
        return self.base_address + self.eof_address


def _rot(x: int, k: int) -> int:
    return ((x << k) | (x >> (32 - k))) & _MASK


def lookup3(data: bytes, initval: int = 0) -> int:
    """Bob Jenkins' lookup3 ``hashlittle`` (byte-wise), the checksum HDF5 uses for metadata."""
    length = len(data)
    a = b = c = (0xDEADBEEF + length + initval) & _MASK
    i = 0

    def word(j: int) -> int:
        return int.from_bytes(data[j : j + 4].ljust(4, b"\0"), "little")

    while length > 12:
        a = (a + word(i)) & _MASK
        b = (b + word(i + 4)) & _MASK
        c = (c + word(i + 8)) & _MASK
        a = (a - c) & _MASK
        a ^= _rot(c, 4)
        c = (c + b) & _MASK
        b = (b - a) & _MASK
        b ^= _rot(a, 6)
        a = (a + c) & _MASK
        c = (c - b) & _MASK
        c ^= _rot(b, 8)
        b = (b + a) & _MASK
        a = (a - c) & _MASK
        a ^= _rot(c, 16)
        c = (c + b) & _MASK
        b = (b - a) & _MASK
        b ^= _rot(a, 19)
        a = (a + c) & _MASK
        c = (c - b) & _MASK
        c ^= _rot(b, 4)
        b = (b + a) & _MASK
        length -= 12
        i += 12
    if length == 0:
        return c
    tail = data[i : i + length].ljust(12, b"\0")
    a = (a + int.from_bytes(tail[0:4], "little")) & _MASK
    b = (b + int.from_bytes(tail[4:8], "little")) & _MASK
    c = (c + int.from_bytes(tail[8:12], "little")) & _MASK
    c ^= b
    c = (c - _rot(b, 14)) & _MASK
    a ^= c
    a = (a - _rot(c, 11)) & _MASK
    b ^= a
    b = (b - _rot(a, 25)) & _MASK
    c ^= b
    c = (c - _rot(b, 16)) & _MASK
    a ^= c
    a = (a - _rot(c, 4)) & _MASK
    b ^= a
    b = (b - _rot(a, 14)) & _MASK
    c ^= b
    c = (c - _rot(b, 24)) & _MASK
    return c


def find_signature(head: bytes) -> int | None:
    """Offset of the HDF5 signature in ``head`` (0, 512, 1024, ...), or None."""
    offset = 0
    while offset + len(SIGNATURE) <= len(head):
        if head[offset : offset + len(SIGNATURE)] == SIGNATURE:
            return offset
        offset = 512 if offset == 0 else offset * 2
    return None


def v2_length(size_of_offsets: int) -> int:
    """Bytes of a v2/v3 superblock before its checksum."""
    return 12 + 4 * size_of_offsets


def parse_superblock(head: bytes) -> SuperblockInfo | None:
    """Parse the superblock found in the first bytes of a file; None when there is none."""
    off = find_signature(head)
    if off is None:
        return None
    sb = head[off:]
    if len(sb) < 12:
        return None
    version = sb[8]
    if version in (2, 3):
        so = sb[9]
        if so not in (2, 4, 8) or len(sb) < v2_length(so) + 4:
            return None
        flags = sb[_FLAGS_OFFSET]
        base = int.from_bytes(sb[12 : 12 + so], "little")
        eof = int.from_bytes(sb[12 + 2 * so : 12 + 3 * so], "little")
        return SuperblockInfo(off, version, so, flags, base, eof)
    if version in (0, 1):
        so = sb[13]
        if so not in (2, 4, 8):
            return None
        flags = struct.unpack_from("<I", sb, 20)[0] if len(sb) >= 24 else 0
        start = 24 if version == 0 else 28
        if len(sb) < start + 4 * so:
            return None
        base = int.from_bytes(sb[start : start + so], "little")
        eof = int.from_bytes(sb[start + 2 * so : start + 3 * so], "little")
        return SuperblockInfo(off, version, so, flags, base, eof)
    return None


def checksum_ok(head: bytes, info: SuperblockInfo) -> bool:
    """Whether a v2/v3 superblock's stored checksum matches its bytes (True for v0/v1)."""
    if info.version not in (2, 3):
        return True
    n = v2_length(info.size_of_offsets)
    body = head[info.offset : info.offset + n]
    stored = int.from_bytes(head[info.offset + n : info.offset + n + 4], "little")
    return lookup3(body) == stored


def with_flags_cleared(head: bytes, info: SuperblockInfo) -> bytes:
    """The v2/v3 superblock bytes (incl. checksum) with the status flags set to 0."""
    n = v2_length(info.size_of_offsets)
    body = bytearray(head[info.offset : info.offset + n])
    body[_FLAGS_OFFSET] = 0
    return bytes(body) + lookup3(bytes(body)).to_bytes(4, "little")


_HEAD_BYTES: Final = 64 * 1024


def read_superblock(path: str | os.PathLike[str]) -> SuperblockInfo | None:
    with open(path, "rb") as fh:
        head = fh.read(_HEAD_BYTES)
    return parse_superblock(head)


def clear_status_flags(path: str | os.PathLike[str]) -> bool:
    """Clear "open for write" flags of a v2/v3 superblock in place; True if it changed."""
    with open(path, "r+b") as fh:
        head = fh.read(_HEAD_BYTES)
        info = parse_superblock(head)
        if info is None or info.version not in (2, 3) or info.status_flags == 0:
            return False
        patched = with_flags_cleared(head, info)
        fh.seek(info.offset)
        fh.write(patched)
        fh.flush()
        os.fsync(fh.fileno())
    return True
