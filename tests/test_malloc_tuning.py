"""server.malloc_tuning: which glibc allocator settings a build and the handoff leave behind.

The settings' effect is memory and speed (scripts/bench_load.py --ab); here a recording
stand-in for glibc checks the calls: one raised period for nested or concurrent builds, then
the process's own settings back.
"""

from __future__ import annotations

import threading

import pytest

from server import malloc_tuning as mt


class FakeLibc:
    def __init__(self) -> None:
        self.calls: list[tuple[str, int, int]] = []

    def mallopt(self, param: int, value: int) -> int:
        self.calls.append(("mallopt", param, value))
        return 1

    def malloc_trim(self, pad: int) -> int:
        self.calls.append(("trim", pad, 0))
        return 1


@pytest.fixture
def libc(monkeypatch: pytest.MonkeyPatch) -> FakeLibc:
    fake = FakeLibc()
    monkeypatch.setattr(mt, "_LIBC", fake)
    monkeypatch.setattr(mt, "_applied", None)
    monkeypatch.setattr(mt, "_building", 0)
    return fake


RAISED = [("mallopt", mt.M_MMAP_THRESHOLD, mt.LOAD_THRESHOLD),
          ("mallopt", mt.M_TRIM_THRESHOLD, mt.LOAD_THRESHOLD)]


def test_nested_builds_raise_once_and_restore_glibcs_adapted_values(
    libc: FakeLibc, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(mt, "TRIM_AFTER_S", 0.0)  # every build counts as long: trims
    with mt.reused_heap():
        assert libc.calls == RAISED
        with mt.reused_heap():
            pass
        assert libc.calls == RAISED  # the inner one ended: still raised
    assert libc.calls == [
        *RAISED,
        ("trim", 0, 0),
        ("mallopt", mt.M_MMAP_THRESHOLD, 32 << 20),
        ("mallopt", mt.M_TRIM_THRESHOLD, 64 << 20),
    ]


def test_a_build_in_a_handoff_process_returns_to_keep_large_buffers(
    libc: FakeLibc, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(mt, "TRIM_AFTER_S", 3600.0)  # a short build: no trim
    assert mt.keep_large_buffers()
    libc.calls.clear()
    with mt.reused_heap():
        pass
    assert libc.calls == [
        *RAISED,
        ("mallopt", mt.M_MMAP_THRESHOLD, mt.MMAP_THRESHOLD),
        ("mallopt", mt.M_TRIM_THRESHOLD, mt.TRIM_THRESHOLD),
    ]


def test_concurrent_builds_share_one_raised_period(libc: FakeLibc) -> None:
    inside = threading.Barrier(3)
    leave = threading.Event()

    def build() -> None:
        with mt.reused_heap():
            inside.wait()
            leave.wait()

    threads = [threading.Thread(target=build) for _ in range(2)]
    for t in threads:
        t.start()
    inside.wait()
    assert libc.calls == RAISED
    leave.set()
    for t in threads:
        t.join()
    assert libc.calls[:2] == RAISED and len(
        [c for c in libc.calls if c[0] == "mallopt"]) == 4


def test_without_glibc_nothing_is_called(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(mt, "_LIBC", None)
    monkeypatch.setattr(mt, "_applied", None)
    with mt.reused_heap():
        pass
    assert mt.keep_large_buffers() is False
