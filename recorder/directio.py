"""Direct I/O (``O_DIRECT``) for the large raw payloads the writer writes behind.

Why: a recorder writes gigabytes it will not read again during the mission. Through the page
cache every new page has to be found first, and on a machine whose free memory is handed back
to its host (this benchmark VM: ~8 ms per MiB to touch it again) or that is short of memory
(a robot running its stack), that, not the disk, bounds the write rate. ``O_DIRECT`` copies
the bytes from one small reused buffer straight to the device (``dd oflag=direct`` here:
~1.1 GB/s beside 0.09-0.5 GB/s for buffered ``dd conv=fsync``) and keeps the page cache for
the rest of the robot.

How: the writer asks libhdf5 to place raw data of :data:`ALIGN_MIN` bytes or more on
:data:`ALIGN` boundaries (``H5Pset_alignment``: file addresses only; the layout, every
object and ``h5dump -H`` are unchanged). A payload then goes out as :func:`plan` splits it:
its first :data:`ALIGN` bytes buffered (libhdf5 wrote its first byte through the page cache
when it allocated the space), the aligned middle with ``O_DIRECT`` from an aligned buffer
(:class:`DirectWriter`), the unaligned tail buffered. Memory file systems (tmpfs) gain
nothing from it and are left buffered (:func:`wanted`).
"""

from __future__ import annotations

import contextlib
import mmap
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any, Final

import numpy as np

from recorder import writebehind

ALIGN: Final = 4096  # file offsets, lengths and buffer addresses of direct writes
ALIGN_MIN: Final = 64 << 10  # raw data from this size on is aligned (when direct I/O is on)
PIECE: Final = 4 << 20  # bytes per direct write at most (a 640x480 rgb8 image in one)
WRITERS: Final = 2  # payloads written at once (each thread copies while the other waits)
# file systems whose pages are memory: O_DIRECT is accepted there but is the buffered path
MEMORY_FILESYSTEMS: Final = frozenset({"tmpfs", "ramfs", "devtmpfs", "shm", "hugetlbfs"})


class DirectIOError(OSError):
    """Direct I/O was asked for but the file system refuses it."""


def plan(offset: int, nbytes: int, align: int = ALIGN, piece: int = PIECE
         ) -> list[tuple[int, int, bool]]:
    """Split a payload of ``nbytes`` at file ``offset`` into ``(start, stop, direct)`` ranges
    (positions within the payload, in order, covering it exactly): the first ``align`` bytes
    buffered, whole ``align`` blocks direct (at most ``piece`` bytes per range), the rest
    buffered. An unaligned ``offset`` or a payload of fewer than three blocks is one buffered
    range."""
    if piece < align or piece % align:
        raise ValueError(f"piece {piece} is not a multiple of the alignment {align}")
    if nbytes <= 0:
        return []
    if offset % align or nbytes < 3 * align:
        return [(0, nbytes, False)]
    stop = nbytes - nbytes % align
    out = [(0, align, False)]
    out.extend((s, min(s + piece, stop), True) for s in range(align, stop, piece))
    if stop < nbytes:
        out.append((stop, nbytes, False))
    return out


def mount_fstype(mountinfo: Iterable[str], path: str) -> str | None:
    """The file system type of the mount holding absolute ``path``, from the lines of
    ``/proc/self/mountinfo`` (the longest mount point that contains it)."""
    best: tuple[int, str] | None = None
    for line in mountinfo:
        left, sep, right = line.partition(" - ")
        fields = left.split()
        if not sep or len(fields) < 5 or not right.split():
            continue
        point = fields[4].replace("\\040", " ")
        inside = path == point or path.startswith(point.rstrip("/") + "/")
        if inside and (best is None or len(point) >= best[0]):
            best = (len(point), right.split()[0])
    return None if best is None else best[1]


def fstype(path: Path) -> str | None:
    """The file system type of the directory holding ``path`` (None when unknown)."""
    try:
        with open("/proc/self/mountinfo", encoding="utf-8", errors="replace") as f:
            return mount_fstype(f, os.path.realpath(path.parent))
    except OSError:
        return None


def wanted(path: Path) -> bool:
    """Whether direct I/O pays off for a file at ``path``: not on a memory file system."""
    return fstype(path) not in MEMORY_FILESYSTEMS


def open_direct(path: Path) -> int:
    """A write-only ``O_DIRECT`` descriptor of the existing file ``path``; DirectIOError when
    the system or file system has no direct I/O."""
    flag = getattr(os, "O_DIRECT", 0)
    if not flag:
        raise DirectIOError(f"{path}: this system has no O_DIRECT")
    try:
        return os.open(path, os.O_WRONLY | flag | getattr(os, "O_CLOEXEC", 0))
    except OSError as err:
        raise DirectIOError(err.errno, f"{path}: no direct I/O here: {err.strerror}") from err


class DirectWriter:
    """Writes payloads as :func:`plan` splits them: buffered ranges with ``pwrite`` on
    ``fd`` (libhdf5's descriptor), direct ranges copied into one reused aligned buffer and
    written on ``direct_fd``. One thread at a time (the write-behind thread)."""

    def __init__(self, fd: int, direct_fd: int, piece: int = PIECE) -> None:
        self.fd = fd
        self.direct_fd = direct_fd
        self._piece = piece
        self._map = mmap.mmap(-1, piece)  # page-aligned, reused: its pages stay resident
        self._buf = np.frombuffer(self._map, dtype=np.uint8)
        self.direct_bytes = 0  # written with O_DIRECT so far

    def write(self, data: Any, offset: int, buffered_piece: int = 1 << 62) -> None:
        src = np.frombuffer(data, dtype=np.uint8) if not isinstance(data, np.ndarray) else data
        src = src.reshape(-1)
        for start, stop, direct in plan(offset, int(src.size), ALIGN, self._piece):
            if not direct:
                writebehind.pwrite_full(self.fd, src[start:stop], offset + start, buffered_piece)
                continue
            n = stop - start
            self._buf[:n] = src[start:stop]  # numpy copies without the GIL
            view = memoryview(self._map)[:n]
            try:
                done = 0
                while done < n:
                    k = os.pwrite(self.direct_fd, view[done:], offset + start + done)
                    done += k
                    if k == 0 or k % ALIGN:  # a short write off a block boundary (a file
                        # size limit, say): the rest buffered, which raises its error
                        writebehind.pwrite_full(self.fd, src[start + done : stop],
                                                offset + start + done, buffered_piece)
                        break
                self.direct_bytes += done
            finally:
                view.release()

    def close(self) -> None:
        """Close the direct descriptor (the caller owns the other one) and drop the buffer."""
        with contextlib.suppress(OSError):
            os.close(self.direct_fd)
        del self._buf
        with contextlib.suppress(BufferError):
            self._map.close()
