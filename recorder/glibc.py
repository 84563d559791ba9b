"""The C library as ctypes handles, when it is glibc (its allocator and POSIX AIO calls).

Used by :mod:`recorder.writebehind` (``aio_write``) and :mod:`server.malloc_tuning`
(``mallopt``, ``malloc_trim``). ``libc.so.6`` is opened by name first:
``ctypes.util.find_library`` runs ``ldconfig`` (two subprocesses per call).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys
from collections.abc import Iterator
from typing import TypeVar

_Lib = TypeVar("_Lib", ctypes.CDLL, ctypes.PyDLL)


def is_glibc() -> bool:
    """Whether this process runs on glibc (Linux with the GNU C library)."""
    try:
        return sys.platform == "linux" and (os.confstr("CS_GNU_LIBC_VERSION") or "").startswith(
            "glibc")
    except (ValueError, OSError):
        return False


def _names(extra: tuple[str, ...]) -> Iterator[str]:
    yield "libc.so.6"
    for lib in ("c", *extra):
        if (found := ctypes.util.find_library(lib)) is not None:
            yield found


def open_glibc(kind: type[_Lib], symbols: tuple[str, ...], also: tuple[str, ...] = (),
               use_errno: bool = False) -> _Lib | None:
    """A ``kind`` (CDLL: calls release the GIL; PyDLL: they keep it) handle of the first of
    glibc, then the libraries ``also`` (such as "rt": glibc < 2.34 keeps AIO there), that has
    every one of ``symbols``; None off glibc or when none has them."""
    if not is_glibc():
        return None
    for name in _names(also):
        try:
            lib = kind(name, use_errno=use_errno)
            for symbol in symbols:
                getattr(lib, symbol)
        except (OSError, AttributeError):
            continue
        return lib
    return None
