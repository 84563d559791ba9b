"""One background thread that writes raw bytes into space already allocated in a file.

The writer creates a message's HDF5 metadata (libhdf5 through ctypes, which releases the GIL)
while the raw bytes of the previous message go out with ``os.pwrite`` (which releases it
too), so on two cores the two overlap. At most ``depth`` writes are outstanding: the writer
calls :meth:`WriteBehind.make_room` before it submits the next one and :meth:`drain` before
every flush and close, so a write call has done its work by the time the file is flushed.
A failed write is raised, as an OSError, by the next :meth:`make_room` / :meth:`drain`
(the writer maps it like a failed libhdf5 write). Only immutable buffers may be submitted
(the caller may reuse a mutable one as soon as its write call returns).
"""

from __future__ import annotations

import errno
import os
import queue
import threading
from collections.abc import Sequence
from typing import Any

_Job = tuple[int, Any, int, int] | None  # (fd, buffer, offset, piece); None ends the thread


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


class WriteBehind:
    """Positional writes done by daemon threads (one, in order, unless several direct
    writers are given), ``depth`` at most pending."""

    def __init__(self, depth: int = 1, piece: int = 1 << 62, direct: Sequence[Any] = ()
                 ) -> None:
        """``direct``: :class:`recorder.directio.DirectWriter` s, one per thread, that write
        the payloads (their ``write(data, offset, piece)``) instead of a plain ``pwrite`` on
        the job's fd; with more than one, that many payloads are written at once (a direct
        write waits for the device, so one thread alone leaves it idle while it copies)."""
        self._depth = max(1, depth, len(direct))
        self._piece = piece
        self._direct = list(direct) or [None]
        self._jobs: queue.SimpleQueue[_Job] = queue.SimpleQueue()
        self._done: queue.SimpleQueue[BaseException | None] = queue.SimpleQueue()
        self._pending = 0
        self._error: BaseException | None = None
        self._threads: list[threading.Thread] = []

    def submit(self, fd: int, data: Any, offset: int) -> None:
        """Queue ``data`` to be written at ``offset`` (call :meth:`make_room` first)."""
        if not self._threads:
            self._threads = [threading.Thread(target=self._run, args=(d,), daemon=True,
                                              name="sensorvault-rawdata")
                             for d in self._direct]  # fmt: skip
            for t in self._threads:
                t.start()
        self._pending += 1
        self._jobs.put((fd, data, offset, self._piece))

    def make_room(self) -> None:
        """Wait until fewer than ``depth`` writes are pending (room for one more); raise the
        first error of a finished write."""
        self._wait_until(self._depth - 1)

    def drain(self) -> None:
        """Wait for every pending write; raise the first error among them."""
        self._wait_until(0)

    def _wait_until(self, most: int) -> None:
        while self._pending > most:
            self._collect()
        if self._error is not None:
            err, self._error = self._error, None
            raise err

    def close(self) -> None:
        """Wait for pending writes (errors dropped: the caller is abandoning the file) and
        end the thread."""
        while self._pending:
            self._collect()
        self._error = None
        for _ in self._threads:
            self._jobs.put(None)
        for t in self._threads:
            t.join()
        self._threads = []

    def _collect(self) -> None:
        err = self._done.get()
        self._pending -= 1
        if err is not None and self._error is None:
            self._error = err

    def _run(self, direct: Any) -> None:
        jobs, done = self._jobs, self._done
        while True:
            job = jobs.get()
            if job is None:
                return
            try:
                if direct is not None:
                    direct.write(job[1], job[2], job[3])
                else:
                    pwrite_full(*job)
            except OSError as err:  # handed to the writer's thread
                done.put(err)
            except BaseException as err:  # the bytes are not in the file either way
                done.put(OSError(errno.EIO, f"raw data write failed: {err!r}"))
            else:
                done.put(None)
