"""Make a file's or a folder's current state durable: one ``fsync`` by path.

A rename or a new file is durable only once its folder is fsynced too; the writer's journal,
recover's rebuild and the server's handoff all need that.
"""

from __future__ import annotations

import ctypes
import os
from pathlib import Path
from typing import Any

_SYNC_FILE_RANGE_WRITE = 2  # <fcntl.h>: start writeback of the range's dirty pages


def _sync_file_range() -> Any:
    try:
        fn = ctypes.CDLL(None, use_errno=True).sync_file_range
    except (AttributeError, OSError):  # not Linux / glibc
        return None
    fn.argtypes = (ctypes.c_int, ctypes.c_int64, ctypes.c_int64, ctypes.c_uint)
    fn.restype = ctypes.c_int
    return fn


_SFR = _sync_file_range()


def fsync_path(path: str | os.PathLike[str] | Path) -> None:
    """``fsync`` the file or folder at ``path`` (opened read-only, closed again)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def start_writeback(fd: int, offset: int, nbytes: int) -> bool:
    """Ask the kernel to start writing the dirty pages of ``nbytes`` at ``offset`` of ``fd``
    to the disk now, without waiting (Linux ``sync_file_range(SYNC_FILE_RANGE_WRITE)``), so
    a later ``fsync`` has little left to do. Not a durability guarantee. False where the
    call does not exist or failed (harmless: the fsync does all of it then)."""
    if _SFR is None or nbytes <= 0:
        return False
    return int(_SFR(fd, offset, nbytes, _SYNC_FILE_RANGE_WRITE)) == 0
