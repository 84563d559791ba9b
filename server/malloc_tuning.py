"""glibc allocator settings for processes that move large buffers (the handoff) and for
index builds (:func:`reused_heap`).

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

:func:`reused_heap` wraps an index build: a build of 1e6 data allocates and frees many arrays
of 8-48 MB, which glibc serves from fresh mmapped pages and unmaps again when freed, so every
one is first-touched again (on a VM whose idle memory went back to the host that costs
~8 ms/MiB). While a build runs the thresholds are raised so they come from the heap and reuse
each other's pages; after it the free heap is given back (``malloc_trim``) and the
thresholds are set to :func:`keep_large_buffers`' values in a process that applied them, else
to where glibc's adaptive ones settle (32 MiB / 64 MiB). That is a deliberate trade: once set,
glibc's adaptive threshold stays off for the life of the process (mallopt cannot turn it back
on), so a server keeps up to 64 MiB of freed heap untrimmed and serves allocations below
32 MiB from the heap. Overlapping builds share one raised period, which lasts until the last
of them ends.
"""

from __future__ import annotations

import ctypes
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

from recorder.glibc import open_glibc

M_TRIM_THRESHOLD = -1  # glibc's <malloc.h> parameter numbers
M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD = 32 << 20  # the top of glibc's adaptive range (DEFAULT_MMAP_THRESHOLD_MAX)
TRIM_THRESHOLD = 128 << 20

# what glibc's adaptive thresholds settle at once big blocks were freed (its
# DEFAULT_MMAP_THRESHOLD_MAX on 64 bit, trim at twice that): the settings after a build in a
# process that did not call keep_large_buffers
_ADAPTED_MMAP_THRESHOLD, _ADAPTED_TRIM_THRESHOLD = 32 << 20, 64 << 20
LOAD_THRESHOLD = 1 << 30  # both thresholds while a build runs: its temporaries reuse the heap
TRIM_AFTER_S = 0.2  # malloc_trim takes ~1 ms: only after builds long enough to free much

_lock = threading.Lock()
_applied: bool | None = None
_building = 0  # builds running (reused_heap)
_building_since = 0.0


def keep_large_buffers() -> bool:
    """Applies the settings once per process; True when glibc accepted them."""
    global _applied
    with _lock:
        if _applied is None:
            _applied = _mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD) and _mallopt(
                M_TRIM_THRESHOLD, TRIM_THRESHOLD
            )
        return _applied


def _glibc() -> ctypes.CDLL | None:
    """glibc itself (its mallopt and malloc_trim), or None on other C libraries."""
    libc = open_glibc(ctypes.CDLL, ("mallopt", "malloc_trim"))
    if libc is not None:
        libc.mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
        libc.mallopt.restype = ctypes.c_int
        libc.malloc_trim.argtypes = (ctypes.c_size_t,)
        libc.malloc_trim.restype = ctypes.c_int
    return libc


_LIBC = _glibc()


def _mallopt(param: int, value: int) -> bool:
    return _LIBC is not None and bool(_LIBC.mallopt(param, value))


@contextmanager
def reused_heap() -> Iterator[None]:
    """Lets the big temporaries of what runs inside reuse freed heap memory (see the module
    docstring); nested and concurrent uses share one raised period. No-op off glibc."""
    global _building, _building_since
    libc = _LIBC
    if libc is None:
        yield
        return
    with _lock:
        _building += 1
        if _building == 1:
            _building_since = time.perf_counter()
            libc.mallopt(M_MMAP_THRESHOLD, LOAD_THRESHOLD)
            libc.mallopt(M_TRIM_THRESHOLD, LOAD_THRESHOLD)
    try:
        yield
    finally:
        with _lock:
            _building -= 1
            if _building == 0:
                if time.perf_counter() - _building_since > TRIM_AFTER_S:
                    libc.malloc_trim(0)
                mmap_at, trim_at = ((MMAP_THRESHOLD, TRIM_THRESHOLD) if _applied else
                                    (_ADAPTED_MMAP_THRESHOLD, _ADAPTED_TRIM_THRESHOLD))
                libc.mallopt(M_MMAP_THRESHOLD, mmap_at)
                libc.mallopt(M_TRIM_THRESHOLD, trim_at)
