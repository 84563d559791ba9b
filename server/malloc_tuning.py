"""glibc allocator settings for processes that move large buffers (the handoff).

Every handoff chunk (a few MiB) passes through several short-lived buffers on both sides:
the file read, the protobuf message, gRPC's slices. With glibc's defaults such a buffer is
``mmap``-ed and unmapped again, or the heap top is trimmed back to the kernel as soon as a
few of them are freed, so every chunk pays fresh page faults on every copy. Measured on the
2-core benchmark VM with 4 MiB chunks: 0.6 CPU-s in the client and 0.3 in the server per
200 MiB with the defaults, 0.18 and 0.18 with :func:`keep_large_buffers` -- a bare gRPC
stream went from about 200 to about 900 MiB/s.

:func:`keep_large_buffers` fixes the mmap threshold at 32 MiB (glibc's maximum; buffers up
to that size come from the heap and are reused) and lets up to ``TRIM_THRESHOLD`` bytes of
freed memory stay at the heap top. The cost is that much retained memory per malloc arena.
It is a no-op where glibc's ``mallopt`` is not available (other C libraries, other systems).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import threading

M_TRIM_THRESHOLD = -1  # glibc's <malloc.h> parameter numbers
M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD = 32 << 20  # the largest value glibc accepts (HEAP_MAX_SIZE / 2 on 64-bit)
TRIM_THRESHOLD = 128 << 20

_lock = threading.Lock()
_applied: bool | None = None


def keep_large_buffers() -> bool:
    """Applies the settings once per process; True when glibc accepted them."""
    global _applied
    with _lock:
        if _applied is None:
            _applied = _mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD) and _mallopt(
                M_TRIM_THRESHOLD, TRIM_THRESHOLD
            )
        return _applied


def _mallopt(param: int, value: int) -> bool:
    name = ctypes.util.find_library("c")
    if name is None:
        return False
    try:
        libc = ctypes.CDLL(name)
        fn = libc.mallopt
    except (OSError, AttributeError):
        return False
    fn.argtypes = (ctypes.c_int, ctypes.c_int)
    fn.restype = ctypes.c_int
    return bool(fn(param, value))
