"""recorder.writebehind on its own: payloads land at their offsets, make_room / drain wait for
them, and a failed write is raised by the next wait; both with the C library's AIO thread
(buffered payloads, the default) and with the Python thread (``aio=False``)."""

from __future__ import annotations

import errno
import os
import threading
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from recorder import writebehind
from recorder.writebehind import WriteBehind

MODES = [True, False]  # aio


@pytest.fixture
def fd(tmp_path: Path) -> Iterator[int]:
    f = os.open(tmp_path / "out.bin", os.O_RDWR | os.O_CREAT | os.O_TRUNC)
    yield f
    os.close(f)


def test_glibc_aio_is_found_here() -> None:
    # the benchmark machine and CI run glibc >= 2.34 (aio_* in libc.so.6)
    assert writebehind._AIO is not None
    assert WriteBehind().uses_aio and not WriteBehind(aio=False).uses_aio


@pytest.mark.parametrize("aio", MODES)
def test_payloads_land_at_their_offsets(fd: int, aio: bool) -> None:
    rng = np.random.default_rng(5)
    wb = WriteBehind(2, aio=aio)
    payloads: list[tuple[int, bytes | np.ndarray]] = []
    offset = 0
    for n in (1, 4096, 100_001, 0, 5 << 20, 3):
        data = rng.integers(0, 256, n, dtype=np.uint8)
        payloads.append((offset, data.tobytes() if n % 2 else data))  # bytes and arrays
        offset += n + 17  # gaps between them, as the metadata leaves
    for off, data in reversed(payloads):  # not in file order
        wb.make_room()
        wb.submit(fd, data, off)
    wb.drain()
    for off, written in payloads:
        want = bytes(written)
        assert os.pread(fd, len(want), off) == want
    assert os.fstat(fd).st_size == payloads[-1][0] + 3
    wb.close()


@pytest.mark.parametrize("aio", MODES)
def test_make_room_returns_once_the_older_payload_is_written(fd: int, aio: bool) -> None:
    wb = WriteBehind(1, aio=aio)
    for i in range(20):
        data = bytes([i]) * (1 << 20)
        wb.make_room()
        if i:  # depth 1: the one before is in the file now
            assert os.pread(fd, 1 << 20, (i - 1) << 20) == bytes([i - 1]) * (1 << 20)
        wb.submit(fd, data, i << 20)
    wb.close()  # waits for the last one
    assert os.pread(fd, 1 << 20, 19 << 20) == bytes([19]) * (1 << 20)


@pytest.mark.parametrize("aio", MODES)
def test_a_failed_write_is_raised_once_by_the_next_wait(aio: bool) -> None:
    full = os.open("/dev/full", os.O_WRONLY)  # every write: ENOSPC
    try:
        wb = WriteBehind(2, aio=aio)
        wb.submit(full, b"x" * 70_000, 0)  # accepted: the error comes later
        wb.submit(full, b"y" * 10, 0)
        for wait in (wb.make_room, wb.drain):  # the first failure, then the second
            with pytest.raises(OSError) as info:
                wait()
            assert info.value.errno == errno.ENOSPC
        wb.drain()  # nothing pending, nothing raised again
        wb.close()
    finally:
        os.close(full)


@pytest.mark.parametrize("aio", MODES)
def test_a_write_to_a_read_only_descriptor_is_raised_by_drain(tmp_path: Path, aio: bool
                                                              ) -> None:
    path = tmp_path / "ro.bin"
    path.write_bytes(b"")
    ro = os.open(path, os.O_RDONLY)
    try:
        wb = WriteBehind(2, aio=aio)
        wb.submit(ro, b"z" * 100, 0)
        with pytest.raises(OSError) as info:
            wb.drain()
        assert info.value.errno == errno.EBADF
        wb.close()
    finally:
        os.close(ro)
    assert path.read_bytes() == b""


@pytest.mark.parametrize("aio", MODES)
def test_close_waits_and_drops_errors(fd: int, aio: bool) -> None:
    full = os.open("/dev/full", os.O_WRONLY)
    try:
        wb = WriteBehind(2, aio=aio)
        wb.submit(full, b"x" * 10, 0)
        wb.submit(fd, b"k" * 3_000_000, 5)
        wb.close()  # no error raised: the caller is abandoning the file
    finally:
        os.close(full)
    assert os.pread(fd, 3_000_000, 5) == b"k" * 3_000_000


class _Refusing:
    """Stands in for the C library: every aio_write refused (as EAGAIN would be)."""

    def __init__(self) -> None:
        self.calls = 0

    def aio_write(self, _cb: object) -> int:
        self.calls += 1
        return -1


def test_a_request_the_c_library_refuses_is_written_by_the_caller(fd: int) -> None:
    wb = WriteBehind(2)
    assert writebehind._AIO is not None
    refusing = _Refusing()
    wb._aio = (refusing, writebehind._AIO[1])
    wb.submit(fd, b"r" * 200_000, 10)
    assert refusing.calls == 1
    assert os.pread(fd, 200_000, 10) == b"r" * 200_000  # before any wait
    full = os.open("/dev/full", os.O_WRONLY)
    try:
        wb.submit(full, b"f", 0)  # written here too: its error is raised by the next wait
    finally:
        os.close(full)
    with pytest.raises(OSError) as info:
        wb.make_room()
    assert info.value.errno == errno.ENOSPC
    wb.close()


def test_a_dropped_write_behind_waits_for_its_requests(fd: int) -> None:
    # the C library writes each request's result into its control block when it is done,
    # so a WriteBehind dropped without close waits for them first
    wb = WriteBehind(2)
    wb.submit(fd, b"d" * (8 << 20), 0)
    wb.submit(fd, b"e" * (8 << 20), 8 << 20)
    del wb
    assert os.pread(fd, 16 << 20, 0) == b"d" * (8 << 20) + b"e" * (8 << 20)


FORK_SCRIPT = r"""
import os, sys
from recorder.writebehind import WriteBehind
path = sys.argv[1]
fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_TRUNC)
parent = WriteBehind(2)
assert parent.uses_aio
parent.submit(fd, b"p" * 4096, 0)
parent.drain()  # glibc's AIO helper thread now exists (idle) in the parent
parent.submit(fd, b"q" * (1 << 20), 4096)  # maybe still in flight at the fork
pid = os.fork()
if pid == 0:
    inherited_left = parent._in_forked_child() and not parent._inflight and not parent.uses_aio
    child = WriteBehind(2)
    child.make_room()
    child.submit(fd, b"c" * 8192, 8 << 20)
    child.drain()  # with glibc AIO in the child this would wait forever
    os._exit(0 if inherited_left and not child.uses_aio else 3)
_, status = os.waitpid(pid, 0)
parent.drain()
print(os.waitstatus_to_exitcode(status), parent.uses_aio)
"""


def test_a_forked_child_writes_with_threads_not_the_parents_aio(tmp_path: Path) -> None:
    import subprocess
    import sys

    out = tmp_path / "fork.bin"
    res = subprocess.run([sys.executable, "-c", FORK_SCRIPT, str(out)], capture_output=True,
                         text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    assert res.stdout.split() == ["0", "True"]  # the child's checks held; the parent keeps AIO
    data = out.read_bytes()
    assert data[:4096] == b"p" * 4096 and data[4096:4096 + (1 << 20)] == b"q" * (1 << 20)
    assert data[8 << 20:] == b"c" * 8192


def test_glibc_handles_need_every_symbol() -> None:
    import ctypes

    from recorder import glibc

    assert glibc.is_glibc()  # this machine and CI
    assert glibc.open_glibc(ctypes.CDLL, ("mallopt", "aio_write")) is not None
    assert glibc.open_glibc(ctypes.CDLL, ("mallopt", "no_such_symbol_in_libc")) is None


class _HeldWriter:
    """A stand-in for a direct writer whose writes end only when the test lets them."""

    def __init__(self) -> None:
        self.go = threading.Semaphore(0)
        self.written: list[tuple[int, int]] = []
        self.ended = threading.Condition()

    def write(self, data: object, offset: int, piece: int) -> None:
        self.go.acquire()
        with self.ended:
            self.written.append((offset, memoryview(data).nbytes))  # type: ignore[arg-type]
            self.ended.notify_all()

    def let_one_end(self) -> None:
        with self.ended:
            n = len(self.written)
            self.go.release()
            self.ended.wait_for(lambda: len(self.written) > n)


def _ended_for_room(wb: WriteBehind, nbytes: int, held: _HeldWriter) -> int:
    """How many pending writes make_room(nbytes) waited for (each one let end in turn)."""
    t = threading.Thread(target=wb.make_room, args=(nbytes,))
    t.start()
    ended = 0
    t.join(0.3)
    while t.is_alive():
        held.let_one_end()
        ended += 1
        t.join(0.3)
    return ended


def test_depth_and_bytes_bound_what_is_pending() -> None:
    held = _HeldWriter()
    mib = 1 << 20
    wb = WriteBehind(4, direct=[held], max_bytes=3 * mib)
    for i in range(3):  # three of 1 MiB fit the 3 MiB
        assert _ended_for_room(wb, mib, held) == 0
        wb.submit(-1, b"a" * mib, i * mib)
    assert wb.pending == 3 and not held.written
    assert _ended_for_room(wb, mib, held) == 1  # a fourth would make 4 MiB
    assert wb.pending == 2 and held.written == [(0, mib)]
    wb.submit(-1, b"b" * mib, 3 * mib)
    # one of 4 MiB is beyond the bound beside anything, but two may always be pending
    assert _ended_for_room(wb, 4 * mib, held) == 2
    assert wb.pending == 1
    wb.submit(-1, b"c" * (4 * mib), 4 * mib)
    assert wb.pending == 2
    for _ in range(2):
        held.go.release()
    wb.drain()
    assert wb.pending == 0
    assert [n for _, n in held.written] == [mib, mib, mib, mib, 4 * mib]
    wb.close()


def test_without_a_byte_bound_depth_alone_limits() -> None:
    held = _HeldWriter()
    wb = WriteBehind(4, direct=[held])
    for i in range(4):
        assert _ended_for_room(wb, 8 << 20, held) == 0
        wb.submit(-1, b"x" * 10, i * 10)
    assert wb.pending == 4
    assert _ended_for_room(wb, 8 << 20, held) == 1  # a fifth: the oldest ends first
    assert wb.pending == 3
    for _ in range(3):
        held.go.release()
    wb.close()


class _GatedWriter:
    """A stand-in for direct writers (one per thread) whose writes each end when the test
    opens the gate of their offset, in any order."""

    def __init__(self) -> None:
        self.gates: dict[int, threading.Event] = {}
        self.ended: list[int] = []
        self.cond = threading.Condition()

    def gate(self, offset: int) -> threading.Event:
        with self.cond:
            return self.gates.setdefault(offset, threading.Event())

    def write(self, data: object, offset: int, piece: int) -> None:
        self.gate(offset).wait()
        with self.cond:
            self.ended.append(offset)
            self.cond.notify_all()

    def end(self, offset: int) -> None:
        self.gate(offset).set()
        with self.cond:
            self.cond.wait_for(lambda: offset in self.ended)


def test_bytes_are_counted_per_write_when_writes_end_out_of_order() -> None:
    gated = _GatedWriter()
    mib = 1 << 20
    wb = WriteBehind(4, direct=[gated, gated], max_bytes=16 * mib)  # two writer threads
    for offset, n in ((0, 10), (1, 1), (2, 1)):  # 12 MiB pending with room for more
        wb.make_room(n * mib)
        wb.submit(-1, b"p" * (n * mib), offset)
    gated.end(1)  # the second ends first: 10 + 1 MiB still pending
    t = threading.Thread(target=wb.make_room, args=(8 * mib,))  # 19 MiB with them: waits
    t.start()
    t.join(0.3)
    assert t.is_alive()
    gated.end(2)  # the 10 MiB one alone is pending: room for the next
    t.join()
    assert wb.pending == 1
    gated.end(0)
    wb.drain()
    assert wb.pending == 0 and sorted(gated.ended) == [0, 1, 2]
    wb.close()


@pytest.mark.parametrize("aio", MODES)
def test_an_ended_failure_is_raised_by_the_next_make_room(aio: bool) -> None:
    full = os.open("/dev/full", os.O_WRONLY)  # every write: ENOSPC
    try:
        wb = WriteBehind(4, aio=aio)
        wb.submit(full, b"x" * 70_000, 0)
        while True:  # it ends soon; make_room need not wait for it (depth 4) to raise it
            try:
                wb.make_room()
            except OSError as err:
                assert err.errno == errno.ENOSPC
                break
        assert wb.pending == 0
        wb.close()
    finally:
        os.close(full)
