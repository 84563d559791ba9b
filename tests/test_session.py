"""RecordingSession against fake writers, routers and sources (no HDF5, no sockets)."""

from __future__ import annotations

import asyncio
import os
import signal
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from recorder.config import RecordConfig
from recorder.envelope import Encoding, Envelope
from recorder.errors import DiskFullError, SourceError
from recorder.model import Transform
from recorder.session import RecordingSession
from recorder.splitter import SplitPolicy, SplitReason


# ---------------------------------------------------------------- fakes
class FakeWriter:
    instances: list[FakeWriter]

    def __init__(
        self,
        path: Path,
        *,
        project_uuid: str,
        name: str,
        frame_id: str,
        mission: str,
        part: int,
        pack_below: int = 0,
        direct_io: bool | None = None,
        fail_after: int | None = None,
        delay_s: float = 0.0,
        gate: threading.Event | None = None,
    ) -> None:
        self.path, self.project_uuid, self.name = path, project_uuid, name
        self.frame_id, self.mission, self.part = frame_id, mission, part
        self.pack_below = pack_below
        self.direct_io = direct_io
        self.records: list[Any] = []
        self.flushes = 0
        self.flushed_with: dict[str, dict[str, int]] | None = None
        self.closed_with: dict[str, dict[str, int]] | None = None
        self._fail_after = fail_after
        self._delay = delay_s
        self._gate = gate
        self.bytes_written = 0
        self.messages_written = 0
        path.write_bytes(b"")

    def _write(self, rec: Any, nbytes: int) -> None:
        if self.closed_with is not None:
            raise AssertionError("write after close")
        if self._gate is not None:
            self._gate.wait()
        if self._delay:
            time.sleep(self._delay)
        if self._fail_after is not None and self.messages_written >= self._fail_after:
            raise DiskFullError(f"{self.path}: disk full")
        self.records.append(rec)
        self.bytes_written += nbytes
        self.messages_written += 1

    def write_image(self, env: Any) -> None:
        self._write(env, env.nbytes)

    def write_transform(self, tf: Transform) -> None:
        self._write(tf, 72)

    def flush(self, stats: dict[str, dict[str, int]] | None = None) -> None:
        self.flushes += 1
        self.flushed_with = stats

    def close(self, stats: dict[str, dict[str, int]]) -> None:
        self.closed_with = stats


class FakeRouter:
    """Writes every envelope as an 'image'. Payload 'bad' is reported bad, 'skip' skipped,
    'hold' is held until close, 'crash' raises; replay_state is one static transform."""

    def __init__(
        self,
        sink: Any,
        config: RecordConfig,
        on_outcome: Callable[[str, str], None],
    ):
        self.sink = sink
        self.on_outcome = on_outcome
        self.held: list[Envelope] = []
        self.closed = False
        self.new_files = 0

    def route(self, env: Envelope) -> str:
        if env.payload == "crash":
            raise ValueError("router bug")
        if env.payload == "bad":
            self.on_outcome(env.topic, "bad")
            return "bad"
        if env.payload == "skip":
            self.on_outcome(env.topic, "skipped")
            return "skipped"
        if env.payload == "hold":
            self.held.append(env)
            return "held"
        self.sink.write_image(env)
        self.on_outcome(env.topic, "written")
        return "written"

    def replay_state(self) -> list[Any]:
        return [Transform(0, "map", "odom", (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), True)]

    def begin_new_file(self) -> None:
        self.new_files += 1

    def close(self) -> None:
        for env in self.held:
            self.sink.write_image(env)
            self.on_outcome(env.topic, "written")
        self.held.clear()
        self.closed = True


def env(topic: str, i: int, nbytes: int = 1000, payload: object = None) -> Envelope:
    return Envelope(
        topic,
        "sensor_msgs/msg/Image",
        payload if payload is not None else i,
        Encoding.OBJECT,
        i * 100_000_000,
        nbytes,
    )


class ListSource:
    """A file-like source: puts every envelope, waiting for room (never drops)."""

    def __init__(self, envs: list[Envelope]) -> None:
        self.envs = envs

    async def run(self, ingest: Any, stop: asyncio.Event) -> None:
        for e in self.envs:
            if stop.is_set():
                return
            await ingest.put(e)


class LiveSource:
    """A live-like source: offers from another thread, never waits, until stopped."""

    def __init__(self, n: int | None, nbytes: int = 1000) -> None:
        self.n, self.nbytes = n, nbytes
        self.offered = 0

    async def run(self, ingest: Any, stop: asyncio.Event) -> None:
        halt = threading.Event()

        def pump() -> None:
            i = 0
            while not halt.is_set() and (self.n is None or i < self.n):
                ingest.offer(env("/live", i, self.nbytes))
                self.offered += 1
                i += 1
                if self.n is None:
                    time.sleep(0.001)

        t = threading.Thread(target=pump)
        t.start()
        try:
            if self.n is None:
                await stop.wait()
            else:
                await asyncio.to_thread(t.join)
        finally:
            halt.set()
            await asyncio.to_thread(t.join)


class FailingSource:
    async def run(self, ingest: Any, stop: asyncio.Event) -> None:
        await ingest.put(env("/a", 0))
        raise SourceError("bag is truncated")


def make_session(
    tmp_path: Path,
    sources: list[Any],
    *,
    writer_kw: dict | None = None,
    **cfg: Any,
) -> tuple[RecordingSession, list[FakeWriter], list[FakeRouter]]:
    writers: list[FakeWriter] = []
    routers: list[FakeRouter] = []

    def wf(path: Path, **kw: Any) -> FakeWriter:
        w = FakeWriter(path, **kw, **(writer_kw or {}))
        writers.append(w)
        return w

    def rf(sink: Any, config: RecordConfig, on_outcome: Callable[[str, str], None]) -> FakeRouter:
        r = FakeRouter(sink, config, on_outcome)
        routers.append(r)
        return r

    config = RecordConfig(out=tmp_path / "out", project_name="p", **cfg)
    s = RecordingSession(
        config,
        sources,
        writer_factory=wf,
        router_factory=rf,
        install_signal_handlers=False,
    )
    return s, writers, routers


# ---------------------------------------------------------------- split policy (pure)
def test_split_policy() -> None:
    p = SplitPolicy(max_size=1000, max_duration=10.0)
    assert p.enabled
    assert p.due(size=0, elapsed_s=99, messages=0, incoming=5000) is None  # never empty
    assert p.due(size=900, elapsed_s=1, messages=3, incoming=100) is None
    assert p.due(size=900, elapsed_s=1, messages=3, incoming=101) is SplitReason.SIZE
    assert p.due(size=10, elapsed_s=10.0, messages=1) is SplitReason.DURATION
    assert p.next_deadline(4.0) == 6.0
    assert not SplitPolicy().enabled
    assert SplitPolicy().due(size=10**12, elapsed_s=10**6, messages=10) is None
    with pytest.raises(ValueError):
        SplitPolicy(max_size=0)
    with pytest.raises(ValueError):
        SplitPolicy(max_duration=-1)


# ---------------------------------------------------------------- sessions
def test_file_source_writes_everything_and_counts(tmp_path: Path) -> None:
    envs = [env("/cam0/image", i) for i in range(50)] + [env("/tf", i, 72) for i in range(20)]
    envs += [
        env("/cam0/image", 99, payload="bad"),
        env("/cam0/image", 98, payload="crash"),
        env("/ci", 1, payload="skip"),
        env("/det", 2, payload="hold"),
    ]
    s, writers, routers = make_session(tmp_path, [ListSource(envs)], queue_size=5000)
    result = s.run_sync()
    assert len(writers) == 1
    w = writers[0]
    assert len(w.records) == 71  # 70 + the held one, released at router close
    assert routers[0].closed
    assert w.closed_with is not None
    assert w.closed_with["/cam0/image"]["written"] == 50
    assert w.closed_with["/cam0/image"]["bad"] == 2
    assert w.flushes >= 0
    topics = result["topics"]
    assert isinstance(topics, dict)
    assert topics["/cam0/image"]["received"] == 52
    assert topics["/ci"]["skipped"] == 1
    assert topics["/det"]["written"] == 1
    assert result["dropped"] == 0
    assert result["stopped_by"] == "sources finished"
    files = result["files"]
    assert isinstance(files, list) and len(files) == 1
    assert files[0]["path"] == str(tmp_path / "out" / f"{w.project_uuid}.h5")
    assert w.mission == result["mission"] and w.part == 0 and w.name == "p"
    assert s.queue.high_water <= 5000


def test_paused_writer_makes_live_source_drop_and_count(tmp_path: Path) -> None:
    gate = threading.Event()
    src = LiveSource(200, nbytes=1000)
    s, writers, _ = make_session(tmp_path, [src], writer_kw={"gate": gate}, queue_size=10_000)

    async def main() -> dict[str, object]:
        task = asyncio.create_task(s.run())
        while src.offered < 200:
            await asyncio.sleep(0.01)
        gate.set()  # the writer resumes only after the burst
        return await task

    result = asyncio.run(main())
    live = result["topics"]["/live"]  # type: ignore[index]
    assert live["received"] == 200
    assert live["dropped"] > 0
    # the writer holds at most one message, the queue at most 10 of 1000 B
    assert live["dropped"] >= 200 - 11
    assert live["written"] + live["dropped"] == 200
    assert len(writers[0].records) == live["written"]


def test_split_by_size_replays_state_into_each_new_file(tmp_path: Path) -> None:
    envs = [env("/cam", i, 1000) for i in range(25)]
    s, writers, routers = make_session(tmp_path, [ListSource(envs)], max_size=5000)
    result = s.run_sync()
    assert routers[0].new_files == len(writers)  # told at every close
    assert len(writers) >= 5
    images = [r for w in writers for r in w.records if isinstance(r, Envelope)]
    assert [e.payload for e in images] == list(range(25))
    for k, w in enumerate(writers):
        assert w.part == k
        assert w.mission == writers[0].mission
        assert w.bytes_written <= 5000 + 72
        assert w.closed_with is not None
        if k > 0:
            assert isinstance(w.records[0], Transform)  # replay first
    assert len({w.project_uuid for w in writers}) == len(writers)
    assert [f["part"] for f in result["files"]] == list(range(len(writers)))  # type: ignore[index]
    # per-file stats are deltas that add up to the mission totals
    assert sum(w.closed_with["/cam"]["written"] for w in writers) == 25  # type: ignore[index]


def test_split_by_duration_of_receive_time(tmp_path: Path) -> None:
    envs = [env("/cam", i, 10) for i in range(35)]  # received at 0.0 .. 3.4 s
    s, writers, _ = make_session(tmp_path, [ListSource(envs)], max_duration=1.0)
    s.run_sync()
    counts = [sum(isinstance(r, Envelope) for r in w.records) for w in writers]
    assert counts == [10, 10, 10, 5]  # [0, 1) s, [1, 2) s, [2, 3) s, [3, 3.4] s


def test_writer_error_stops_with_the_file_closed(tmp_path: Path) -> None:
    envs = [env("/cam", i) for i in range(100)]
    s, writers, _ = make_session(
        tmp_path, [ListSource(envs)], writer_kw={"fail_after": 10}, queue_size=3000
    )
    with pytest.raises(DiskFullError, match="disk full"):
        s.run_sync()
    assert len(writers) == 1
    assert len(writers[0].records) == 10
    assert writers[0].closed_with is not None  # closed with what was written


def test_source_error_is_raised_after_a_clean_close(tmp_path: Path) -> None:
    s, writers, _ = make_session(tmp_path, [FailingSource()])
    with pytest.raises(SourceError, match="truncated"):
        s.run_sync()
    assert len(writers[0].records) == 1
    assert writers[0].closed_with is not None


def test_duration_stops_an_endless_source(tmp_path: Path) -> None:
    s, writers, _ = make_session(tmp_path, [LiveSource(None)], duration=0.3, flush_interval=0.05)
    result = s.run_sync()
    assert result["stopped_by"] == "duration reached"
    assert writers[0].closed_with is not None
    assert writers[0].flushes >= 1
    assert result["topics"]["/live"]["written"] == len(writers[0].records)  # type: ignore[index]
    # each flush hands the writer the file's counters so far (journaled for a crash)
    flushed = writers[0].flushed_with
    assert flushed is not None and set(flushed) <= set(writers[0].closed_with)
    for topic, counts in flushed.items():
        assert all(n <= writers[0].closed_with[topic][k] for k, n in counts.items())


def test_request_stop_from_another_thread(tmp_path: Path) -> None:
    s, writers, _ = make_session(tmp_path, [LiveSource(None)])
    timer = threading.Timer(0.2, s.request_stop, args=("operator",))
    timer.start()
    result = s.run_sync()
    timer.join()
    assert result["stopped_by"] == "operator"
    assert writers[0].closed_with is not None


def test_sigterm_stops_cleanly(tmp_path: Path) -> None:
    s, writers, _ = make_session(tmp_path, [LiveSource(None)])
    s._install_signals = True
    timer = threading.Timer(0.2, os.kill, args=(os.getpid(), signal.SIGTERM))
    timer.start()
    result = s.run_sync()
    timer.join()
    assert result["stopped_by"] == "signal SIGTERM"
    assert writers[0].closed_with is not None
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL


def test_out_dir_that_is_a_file_is_a_usage_error(tmp_path: Path) -> None:
    from recorder.errors import UsageError

    blocker = tmp_path / "out"
    blocker.write_text("x")
    s, writers, _ = make_session(tmp_path, [ListSource([])])
    with pytest.raises(UsageError, match="not a directory"):
        s.run_sync()
    assert writers == []


def test_slow_writer_file_source_waits_and_never_drops(tmp_path: Path) -> None:
    envs = [env("/cam", i, 1000) for i in range(150)]
    gate = threading.Event()
    s, writers, _ = make_session(
        tmp_path, [ListSource(envs)], writer_kw={"delay_s": 0.001, "gate": gate}, queue_size=3000
    )

    def open_when_full() -> None:  # the writer starts only once the source had to wait
        while s.queue.bytes < 3000:
            time.sleep(0.005)
        gate.set()

    opener = threading.Thread(target=open_when_full, daemon=True)
    opener.start()
    result = s.run_sync()
    opener.join(5)
    assert result["dropped"] == 0
    assert [e.payload for e in writers[0].records] == list(range(150))
    assert s.queue.high_water == 3000
