"""Raw bytes written into space already allocated in a file, behind the caller.

The writer creates a message's HDF5 metadata (libhdf5 through ctypes, keeping the GIL) while
the raw bytes of the previous message go out. At most ``depth`` writes are outstanding: the
writer calls :meth:`WriteBehind.make_room` before it submits the next one and :meth:`drain`
before every flush and close, so a write call has done its work by the time the file is
flushed. A failed write is raised, as an OSError, by the first :meth:`make_room` /
:meth:`drain` after it ended (the writer maps it like a failed libhdf5 write). Only
immutable buffers may be submitted (the caller may reuse a mutable one as soon as its write
call returns).

Who writes: buffered payloads go to the C library's POSIX AIO (glibc's ``aio_write``: one
helper thread per file descriptor doing one ``pwrite`` per request, in C). That thread never
needs the GIL, so a payload starts the moment it is submitted and the next one the moment
the previous one ends, however long the caller keeps the GIL in its metadata calls. A Python
thread (the fallback without glibc AIO, and for direct I/O) needs the GIL after every write
to take the next job, and the caller releases it only when it waits: in a traced run on
/dev/shm (600 KiB payloads) that thread sat idle 0.3-0.5 ms in over 10 % of the gaps between
payloads, ~30 % of the elapsed time. Interleaved A/B there (``scripts/bench_fig4.py
--ab-behind``), ours / write() per run with the other core idle: 600 KiB 0.92 (p25-p75
0.81-0.96) with AIO vs 0.81 (0.74-0.85) with the Python thread, 1 MiB 0.97 vs 0.92; with
another process busy on one core 0.45 vs 0.48 and 0.56 vs 0.56 (no overlap either way).
Direct I/O (:mod:`recorder.directio`) keeps the Python threads.
"""

from __future__ import annotations

import collections
import ctypes
import errno
import os
import platform
import queue
import threading
from collections.abc import Sequence
from typing import Any, Final

import numpy as np

from recorder.glibc import open_glibc

# (fd, buffer, offset, piece, its bytes); None ends the thread
_Job = tuple[int, Any, int, int, int] | None


def pwrite_full(fd: int, data: Any, offset: int, piece: int = 1 << 62) -> None:
    """pwrite all of ``data`` (a buffer) at ``offset`` of ``fd``, at most ``piece`` bytes per
    call, resuming short writes."""
    view = memoryview(data).cast("B")
    while view.nbytes:
        n = os.pwrite(fd, view[:piece], offset)
        if n <= 0:
            raise OSError(f"pwrite wrote {n} bytes")
        view = view[n:]
        offset += n


class _Aiocb(ctypes.Structure):
    """glibc's ``struct aiocb`` on 64-bit Linux (168 bytes; checked against <aio.h>)."""

    _fields_ = [
        ("fildes", ctypes.c_int),
        ("lio_opcode", ctypes.c_int),
        ("reqprio", ctypes.c_int),
        ("_pad0", ctypes.c_int),
        ("buf", ctypes.c_void_p),
        ("nbytes", ctypes.c_size_t),
        ("sigev_value", ctypes.c_void_p),  # struct sigevent (64 bytes) from here
        ("sigev_signo", ctypes.c_int),
        ("sigev_notify", ctypes.c_int),
        ("_sigev_rest", ctypes.c_byte * 48),
        ("_next_prio", ctypes.c_void_p),  # glibc's own members from here
        ("_abs_prio", ctypes.c_int),
        ("_policy", ctypes.c_int),
        ("_error_code", ctypes.c_int),
        ("_pad1", ctypes.c_int),
        ("_return_value", ctypes.c_ssize_t),
        ("offset", ctypes.c_int64),
        ("_reserved", ctypes.c_byte * 32),
    ]


_SIGEV_NONE = 1


def _find_aio() -> tuple[Any, Any] | None:
    """(PyDLL, CDLL) handles of glibc's POSIX AIO (glibc >= 2.34: in libc itself, before in
    librt), or None: not glibc on a 64-bit Linux (where :class:`_Aiocb` is its layout)."""
    if platform.machine() not in ("x86_64", "aarch64"):
        return None
    names = tuple(name for name, _, _ in _AIO_FUNCTIONS)
    pydll = open_glibc(ctypes.PyDLL, names, also=("rt",), use_errno=True)
    cdll = open_glibc(ctypes.CDLL, names, also=("rt",), use_errno=True)
    if pydll is None or cdll is None:
        return None
    for lib in (pydll, cdll):
        for fname, res, args in _AIO_FUNCTIONS:
            fn = getattr(lib, fname)
            fn.restype, fn.argtypes = res, args
    return pydll, cdll


_AIO_FUNCTIONS: Final = (
    ("aio_write", ctypes.c_int, [ctypes.c_void_p]),
    ("aio_error", ctypes.c_int, [ctypes.c_void_p]),
    ("aio_return", ctypes.c_ssize_t, [ctypes.c_void_p]),
    ("aio_suspend", ctypes.c_int, [ctypes.c_void_p, ctypes.c_int, ctypes.c_void_p]),
)
_AIO = _find_aio()


_forks = 0  # forks this process came through (counted in the child by the handler below)


def _no_aio_in_child() -> None:
    # glibc's AIO has no fork handler: a child inherits its queues but not its helper thread,
    # so a request made (or inherited) there would never complete. Children use the threads.
    global _AIO, _forks
    _AIO = None
    _forks += 1


os.register_at_fork(after_in_child=_no_aio_in_child)


# requests whose wait failed in __del__: their control blocks and buffers stay alive for
# the C library, which still writes each result into its block
_ABANDONED: list[collections.deque[Any]] = []


class WriteBehind:
    """Positional writes done by daemon threads (one, in order, unless several direct
    writers are given), ``depth`` at most pending."""

    def __init__(self, depth: int = 1, piece: int = 1 << 62, direct: Sequence[Any] = (),
                 aio: bool = True, max_bytes: int | None = None) -> None:
        """``direct``: :class:`recorder.directio.DirectWriter` s, one per thread, that write
        the payloads (their ``write(data, offset, piece)``) instead of a plain ``pwrite`` on
        the job's fd; with more than one, that many payloads are written at once (a direct
        write waits for the device, so one thread alone leaves it idle while it copies).
        ``max_bytes``: the most bytes the pending writes and a new one may hold together
        (None: no bound but ``depth``), unless one alone is pending: two may always be, so
        large payloads still overlap. Writes may end out of order (several direct
        writers): the bounds count the ones not ended yet."""
        self._depth = max(1, depth, len(direct))
        self._max_bytes = max_bytes
        self._held = 0  # bytes of the pending writes
        self._piece = piece
        self._direct = list(direct) or [None]
        self._jobs: queue.SimpleQueue[_Job] = queue.SimpleQueue()
        # ended writes, in the order they ended: (their bytes, their error or None)
        self._done: queue.SimpleQueue[tuple[int, BaseException | None]] = queue.SimpleQueue()
        self._pending = 0
        self._errors: collections.deque[BaseException] = collections.deque()  # not raised yet
        self._threads: list[threading.Thread] = []
        self._aio = _AIO if aio and not direct else None
        self._forks = _forks
        # requests handed to the C library: (control block, the bytes, fd, offset)
        self._inflight: collections.deque[tuple[_Aiocb, memoryview, int, int]] = (
            collections.deque())

    def _in_forked_child(self) -> bool:
        """True (and AIO off for this object) in a child forked after it was made: the
        parent's requests are not this process's to wait for (no thread of the child
        writes them), and new ones go to threads (see _no_aio_in_child)."""
        if self._forks == _forks:
            return False
        self._forks = _forks
        self._held -= sum(view.nbytes for _, view, _, _ in self._inflight)  # the parent's
        self._inflight.clear()
        self._aio = None
        return True

    @property
    def pending(self) -> int:
        """Writes submitted and not yet waited for."""
        return len(self._inflight) + self._pending

    @property
    def uses_aio(self) -> bool:
        """Whether the payloads are written by the C library's AIO thread."""
        return self._aio is not None

    def submit(self, fd: int, data: Any, offset: int) -> None:
        """Queue ``data`` to be written at ``offset`` (call :meth:`make_room` first)."""
        self._in_forked_child()
        if self._aio is not None:
            self._submit_aio(fd, data, offset)
            return
        if not self._threads:
            self._threads = [threading.Thread(target=self._run, args=(d,), daemon=True,
                                              name="sensorvault-rawdata")
                             for d in self._direct]  # fmt: skip
            for t in self._threads:
                t.start()
        n = memoryview(data).nbytes
        self._jobs.put((fd, data, offset, self._piece, n))
        self._pending += 1
        self._held += n

    def make_room(self, nbytes: int = 0) -> None:
        """Wait until there is room for one more write of ``nbytes``: fewer than ``depth``
        pending and, beyond one, their bytes with ``nbytes`` within ``max_bytes``; raise the
        oldest error not raised yet of a write that ended (waited for or not)."""
        self._in_forked_child()
        self._reap()
        cap = self._max_bytes
        while self.pending >= self._depth or (
            cap is not None and self.pending > 1 and self._held + nbytes > cap
        ):
            self._wait_one()
        self._raise_kept()

    def drain(self) -> None:
        """Wait for every pending write; raise the oldest error not raised yet."""
        self._in_forked_child()
        while self.pending:
            self._wait_one()
        self._raise_kept()

    def _wait_one(self) -> None:
        """Wait for one pending write to end (the oldest, with AIO)."""
        if self._inflight:
            self._finish_aio()
        else:
            self._collect(self._done.get())

    def _reap(self) -> None:
        """Take the writes that ended already, waiting for none."""
        if self._aio is not None:
            ref = ctypes.byref
            while self._inflight and self._aio[0].aio_error(
                    ref(self._inflight[0][0])) != errno.EINPROGRESS:
                self._finish_aio()
        while self._pending:
            try:
                ended = self._done.get_nowait()
            except queue.Empty:
                return
            self._collect(ended)

    def _raise_kept(self) -> None:
        if self._errors:  # the oldest; each failed write is raised once
            raise self._errors.popleft()

    def close(self) -> None:
        """Wait for pending writes (errors dropped: the caller is abandoning the file) and
        end the thread."""
        self._in_forked_child()
        while self.pending:
            self._wait_one()
        self._errors.clear()
        for _ in self._threads:
            self._jobs.put(None)
        for t in self._threads:
            t.join()
        self._threads = []

    def __del__(self) -> None:
        # the C library writes each request's result into its control block when it ends:
        # those blocks must outlive the requests, also when a caller never calls close
        if not getattr(self, "_inflight", None) or self._in_forked_child():
            return
        try:
            while self._inflight:
                self._finish_aio()
        except BaseException:  # e.g. at interpreter exit: keep the blocks alive
            _ABANDONED.append(self._inflight)

    def _submit_aio(self, fd: int, data: Any, offset: int) -> None:
        assert self._aio is not None
        view = memoryview(data).cast("B")
        if not view.nbytes:
            return
        cb = _Aiocb()
        cb.fildes = fd
        cb.buf = np.frombuffer(view, np.uint8).ctypes.data
        cb.nbytes = view.nbytes
        cb.offset = offset
        cb.sigev_notify = _SIGEV_NONE
        if self._aio[0].aio_write(ctypes.byref(cb)) == 0:
            self._inflight.append((cb, view, fd, offset))  # both kept until it is done
            self._held += view.nbytes
            return
        try:  # no thread or memory for a request (EAGAIN): written here, now
            pwrite_full(fd, view, offset)
        except OSError as err:
            self._keep(err)

    def _finish_aio(self) -> None:
        """Wait for the oldest request; write what a short write left here; keep its
        error."""
        assert self._aio is not None
        pydll, cdll = self._aio
        cb, view, fd, offset = self._inflight[0]
        ref = ctypes.byref(cb)
        if (err := pydll.aio_error(ref)) == errno.EINPROGRESS:
            wait = (ctypes.c_void_p * 1)(ctypes.addressof(cb))
            while (err := pydll.aio_error(ref)) == errno.EINPROGRESS:
                cdll.aio_suspend(wait, 1, None)  # the GIL released; EINTR: ask again
        done = pydll.aio_return(ref)
        self._inflight.popleft()
        self._held -= view.nbytes
        try:
            if err:
                raise OSError(err, os.strerror(err))
            if done < view.nbytes:
                pwrite_full(fd, view[done:], offset + done)
        except OSError as e:
            self._keep(e)

    def _keep(self, err: BaseException) -> None:
        self._errors.append(err)

    def _collect(self, ended: tuple[int, BaseException | None]) -> None:
        """Account for a write a thread ended (its bytes, its error)."""
        nbytes, err = ended
        self._pending -= 1
        self._held -= nbytes
        if err is not None:
            self._keep(err)

    def _run(self, direct: Any) -> None:
        jobs, done = self._jobs, self._done
        while True:
            job = jobs.get()
            if job is None:
                return
            fd, data, offset, piece, nbytes = job
            try:
                if direct is not None:
                    direct.write(data, offset, piece)
                else:
                    pwrite_full(fd, data, offset, piece)
            except OSError as err:  # handed to the writer's thread
                done.put((nbytes, err))
            except BaseException as err:  # the bytes are not in the file either way
                done.put((nbytes, OSError(errno.EIO, f"raw data write failed: {err!r}")))
            else:
                done.put((nbytes, None))
