"""Make a file's or a folder's current state durable: one ``fsync`` by path.

A rename or a new file is durable only once its folder is fsynced too; the writer's journal,
recover's rebuild and the server's handoff all need that.
"""

from __future__ import annotations

import os
from pathlib import Path


def fsync_path(path: str | os.PathLike[str] | Path) -> None:
    """``fsync`` the file or folder at ``path`` (opened read-only, closed again)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
