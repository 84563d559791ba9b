"""A recording session: sources -> byte-bounded queue -> one writer thread -> HDF5 files.

::

    sources (asyncio tasks)  --offer/put-->  ByteQueue  --get-->  writer thread
      Zenoh callbacks, bags, synthetic        (bytes-bounded)      MessageRouter -> ProjectWriter

The event loop runs the sources, the duration timer, the status display and the signal
handlers. ONE writer thread owns the open :class:`~recorder.h5writer.ProjectWriter`: it drains
the queue through the :class:`~recorder.router.MessageRouter` into the writer, flushes every
``flush_interval`` seconds and splits the mission into several complete files by size and/or
duration (:mod:`recorder.splitter`). Each file is ``<out>/<project-uuid>.h5`` with its own
project uuid and the shared mission name (root attributes ``mission`` and ``part``); the
router's replay state (camera intrinsics, static transforms, ...) is written first into every
new file, so each part loads on its own.

Stopping (duration reached, every source finished, SIGINT/SIGTERM, a source or writer error):
the sources are told to stop, the queue is closed and drained, the router's held records are
flushed, and the writer closes the file with the stats. A writer error (disk full, ...) stops
the session; the file is closed with what was written and :class:`WriterError` is raised.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import functools
import math
import os
import signal
import threading
import time
import uuid as uuid_mod
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from recorder import layout
from recorder.byte_queue import ByteQueue
from recorder.config import RecordConfig
from recorder.envelope import Envelope
from recorder.errors import (
    DecodeError,
    RecorderError,
    SensorvaultError,
    SourceError,
    UsageError,
    WriterError,
)
from recorder.ingest import Ingest
from recorder.splitter import SplitPolicy
from recorder.stats import COUNTERS, RecorderStats, TopicCounts

MIB = 1024 * 1024
SOURCE_STOP_GRACE_S = 5.0  # how long sources get to return after stop is set


# ---------------------------------------------------------------- collaborators (duck types)
class Source(Protocol):
    async def run(self, ingest: Any, stop: asyncio.Event) -> object: ...


class Writer(Protocol):
    """What the session needs of :class:`recorder.h5writer.ProjectWriter`."""

    @property
    def bytes_written(self) -> int: ...

    @property
    def messages_written(self) -> int: ...

    def flush(self, stats: dict[str, dict[str, int]] | None = None) -> None: ...

    def close(self, stats: dict[str, dict[str, int]]) -> None: ...


class Router(Protocol):
    """What the session needs of :class:`recorder.router.MessageRouter`.

    The router reports each message's final outcome through the ``on_outcome(topic,
    counter)`` callback it was built with (``written`` / ``skipped`` / ``unsupported`` (a
    skipped message of a type not recorded) / ``bad``), also for
    messages it held and wrote later. Optional: ``begin_new_file()`` and ``tick()``.
    """

    def route(self, env: Envelope) -> Any: ...

    def close(self) -> Any: ...

    def replay_state(self) -> Any: ...


WriterFactory = Callable[..., Any]
OutcomeCallback = Callable[[str, str], None]
RouterFactory = Callable[[Any, RecordConfig, OutcomeCallback], Any]


class Display(Protocol):
    def start(self) -> None: ...

    def stop(self) -> None: ...

    async def run(self, stop: asyncio.Event) -> None: ...


def default_writer_factory(path: Path, **kwargs: Any) -> Any:
    from recorder.h5writer import ProjectWriter

    return ProjectWriter(path, **kwargs)


class Uuid4Pool:
    """Random (version 4) UUID strings from one ``os.urandom`` call per 1024 of them: the
    router needs one per image / CameraInfo, and ``uuid.uuid4()`` costs a system call and a
    UUID object each. Not thread-safe (one per router)."""

    _BATCH = 1024

    def __init__(self) -> None:
        self._buf = b""
        self._pos = 0

    def __call__(self) -> str:
        if self._pos >= len(self._buf):
            self._buf, self._pos = os.urandom(16 * self._BATCH), 0
        b = bytearray(self._buf[self._pos : self._pos + 16])
        self._pos += 16
        b[6] = (b[6] & 0x0F) | 0x40  # version 4
        b[8] = (b[8] & 0x3F) | 0x80  # RFC 4122 variant
        h = b.hex()
        return f"{h[:8]}-{h[8:12]}-{h[12:16]}-{h[16:20]}-{h[20:]}"


def default_router_factory(sink: Any, config: RecordConfig, on_outcome: OutcomeCallback) -> Any:
    from recorder.router import MessageRouter

    return MessageRouter(
        sink,
        camera_max_viewing_distance=dict(config.cameras),
        default_max_viewing_distance=config.default_max_viewing_distance,
        detection_categories=dict(config.detections),
        on_outcome=on_outcome,
        uuid_factory=Uuid4Pool(),
    )


def replay_records(state: Any) -> list[Any]:
    """The records of a router replay state, in write order (intrinsics, then transforms)."""
    if state is None:
        return []
    if hasattr(state, "intrinsics"):
        return [
            *state.intrinsics,
            *getattr(state, "static_transforms", ()),
            *getattr(state, "dynamic_transforms", ()),
        ]
    return list(state)


def write_record(writer: Any, record: Any) -> None:
    """Write one domain record (from the router's replay state) with the matching method."""
    from recorder import model

    if isinstance(record, model.CameraIntrinsics):
        writer.write_intrinsics(record)
    elif isinstance(record, model.Image):
        writer.write_image(record)
    elif isinstance(record, model.PointCloud):
        writer.write_pointcloud(record)
    elif isinstance(record, model.Transform):
        writer.write_transform(record)
    else:
        raise TypeError(f"cannot write a {type(record).__name__} record")


# ---------------------------------------------------------------- results
@dataclass(slots=True)
class FilePart:
    path: Path
    project_uuid: str
    part: int
    start_counts: dict[str, TopicCounts]
    first_recv_ns: int | None = None
    messages: int = 0
    bytes: int = 0
    size: int = 0
    closed: bool = False

    def to_dict(self) -> dict[str, object]:
        return {
            "path": str(self.path),
            "project_uuid": self.project_uuid,
            "part": self.part,
            "records": self.messages,  # images, clouds, intrinsics, transform rows
            "bytes": self.bytes,
            "file_size": self.size,
        }


@dataclass(slots=True)
class _Failure:
    error: BaseException
    where: str


def _delta(now: dict[str, TopicCounts], before: dict[str, TopicCounts]) -> dict[str, dict]:
    out: dict[str, dict[str, int]] = {}
    for topic, c in now.items():
        b = before.get(topic, TopicCounts())
        out[topic] = {name: getattr(c, name) - getattr(b, name) for name in COUNTERS}
    return out


def _outcome_counter(stats: RecorderStats) -> OutcomeCallback:
    """The router's ``on_outcome`` callback: count final outcomes in the recorder stats."""
    counters: dict[str, Callable[[str], None]] = {
        "written": stats.count_written,
        "skipped": stats.count_skipped,
        "unsupported": functools.partial(stats.count_skipped, unsupported=True),
        "bad": stats.count_bad,
    }

    def on_outcome(topic: str, counter: str) -> None:
        count = counters.get(counter)
        if count is not None:
            count(topic)

    return on_outcome


# ---------------------------------------------------------------- the session
class RecordingSession:
    """One recording: run it with ``await session.run()`` (or :meth:`run_sync`)."""

    def __init__(
        self,
        config: RecordConfig,
        sources: Sequence[Source] | None = None,
        *,
        writer_factory: WriterFactory | None = None,
        router_factory: RouterFactory | None = None,
        display_factory: Callable[[RecordingSession], Display] | None = None,
        install_signal_handlers: bool = True,
        clock: Callable[[], float] = time.monotonic,
        on_flush: Callable[[dict[str, object]], None] | None = None,
    ) -> None:
        if config.out is None:
            raise UsageError("no output directory given (--out)")
        self.config = config
        self._sources = list(sources) if sources is not None else None
        self._writer_factory = writer_factory or default_writer_factory
        self._router_factory = router_factory or default_router_factory
        self._display_factory = display_factory
        self._install_signals = install_signal_handlers
        self._clock = clock
        self._on_flush = on_flush
        self.stats = RecorderStats()
        self.queue: ByteQueue[Envelope] = ByteQueue(config.queue_size)
        # Zenoh and bag sources subscribe to / read only the selected topics themselves.
        own_filter = config.topics if config.source == "synthetic" else None
        self.ingest = Ingest(self.queue, self.stats, own_filter)
        self.policy = SplitPolicy(config.max_size, config.max_duration)
        self.mission = config.mission or str(uuid_mod.uuid4())
        self.project_name = config.project_name or time.strftime(
            "sensorvault %Y-%m-%d %H:%M:%S UTC", time.gmtime()
        )
        self.files: list[FilePart] = []
        self.stop_reason = ""
        self._failure: _Failure | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._writer: Any = None
        self._router: Any = None
        self._current: FilePart | None = None
        self._writer_thread: threading.Thread | None = None
        self._t_start = 0.0
        self._t_end = 0.0
        self._running_sources: list[Source] = []

    # ------------------------------------------------------------ stopping
    def request_stop(self, reason: str = "stopped") -> None:
        """Ask the session to stop; safe from any thread and from signal handlers."""
        loop, stop = self._loop, self._stop
        if loop is None or stop is None:
            return
        if not self.stop_reason:
            self.stop_reason = reason

        def _set() -> None:
            stop.set()

        try:
            if threading.current_thread() is threading.main_thread() and _running_in(loop):
                _set()
            else:
                loop.call_soon_threadsafe(_set)
        except RuntimeError:  # loop already closed
            pass

    def _fail(self, error: BaseException, where: str) -> None:
        if self._failure is None:
            self._failure = _Failure(error, where)
        self.request_stop(f"{where} error")

    # ------------------------------------------------------------ sources
    def _build_sources(self) -> list[Source]:
        if self._sources is not None:
            return self._sources
        return build_sources(self.config)

    # ------------------------------------------------------------ writer thread
    class _Sink:
        """What the router writes to: forwards to the current file, opening one on demand."""

        def __init__(self, session: RecordingSession) -> None:
            self._session = session

        def __getattr__(self, name: str) -> Any:
            return getattr(self._session._current_writer(), name)

    def _open_part(self) -> Any:
        part = len(self.files)
        project_uuid = str(uuid_mod.uuid4())
        assert self.config.out is not None
        path = self.config.out / layout.file_name(project_uuid)
        writer = self._writer_factory(
            path,
            project_uuid=project_uuid,
            name=self.project_name,
            frame_id=self.config.project_frame,
            mission=self.mission,
            part=part,
            pack_below=self.config.pack_below,
            direct_io=self.config.direct_io,
        )
        fp = FilePart(path, project_uuid, part, self.stats.snapshot())
        self.files.append(fp)
        self._writer, self._current = writer, fp
        if part > 0 and self._router is not None:
            for record in replay_records(self._router.replay_state()):
                write_record(writer, record)
        return writer

    def _current_writer(self) -> Any:
        if self._writer is None:
            return self._open_part()
        return self._writer

    def _close_part(self) -> None:
        writer, fp = self._writer, self._current
        self._writer = None
        if writer is None or fp is None:
            return
        begin = getattr(self._router, "begin_new_file", None)
        if begin is not None:
            begin()  # labels can no longer be added to data of the closed file
        fp.messages = int(getattr(writer, "messages_written", 0))
        fp.bytes = int(getattr(writer, "bytes_written", 0))
        try:
            writer.close(_delta(self.stats.snapshot(), fp.start_counts))
        finally:
            fp.closed = True
            with contextlib.suppress(Exception):
                fp.size = fp.path.stat().st_size

    def _split_due(self, env: Envelope) -> bool:
        """Close the current file before ``env``? Duration counts in message receive time
        (a bag's log time, a live message's arrival), from the file's first message."""
        fp = self._current
        if self._writer is None or fp is None or not self.policy.enabled:
            return False
        if fp.first_recv_ns is None:
            return False
        reason = self.policy.due(
            size=int(self._writer.bytes_written),
            elapsed_s=(env.recv_ns - fp.first_recv_ns) / 1e9,
            messages=int(self._writer.messages_written),
            incoming=env.nbytes,
        )
        return reason is not None

    def _route(self, env: Envelope) -> None:
        """Route one message; outcomes are counted by the router's on_outcome callback.

        Writer failures propagate (they end the session); anything else the router raises
        for one message counts that message as bad.
        """
        try:
            self._router.route(env)
        except (WriterError, OSError, MemoryError):
            self.stats.count_dropped(env.topic)  # the message the writer refused
            raise
        except (DecodeError, SensorvaultError, ValueError, TypeError, KeyError, AttributeError):
            self.stats.count_bad(env.topic)

    def _writer_main(self, ready: concurrent.futures.Future[None]) -> None:
        try:
            self._router = self._router_factory(
                self._Sink(self), self.config, _outcome_counter(self.stats)
            )
            self._open_part()
        except BaseException as err:
            ready.set_exception(err)
            with contextlib.suppress(Exception):
                self._close_part()
            return
        ready.set_result(None)
        flush_every = self.config.flush_interval
        tick = getattr(self._router, "tick", None)
        next_flush = self._clock() + flush_every
        try:
            while True:
                now = self._clock()
                timeout = max(0.0, next_flush - now)
                env = self.queue.get(timeout=timeout)
                if env is not None:
                    if self._split_due(env):
                        self._close_part()
                    self._route(env)
                    fp = self._current
                    if fp is not None and fp.first_recv_ns is None and self._writer is not None:
                        fp.first_recv_ns = env.recv_ns
                elif self.queue.drained():
                    break
                now = self._clock()
                if now >= next_flush:
                    if tick is not None:
                        tick()  # write images held too long (a camera that went quiet)
                    if self._writer is not None:
                        self._writer.flush(self._counts_so_far())
                        self._report_flush()
                    next_flush = now + flush_every
            self._router.close()  # releases held records into the current file
        except BaseException as err:
            self._fail(_as_writer_error(err), "writer")
            self._abandon_queue()
        finally:
            try:
                self._close_part()
            except BaseException as err:
                self._fail(_as_writer_error(err), "writer")

    def _counts_so_far(self) -> dict[str, dict[str, int]] | None:
        """The current file's counters so far (journaled at each flush)."""
        fp = self._current
        return None if fp is None else _delta(self.stats.snapshot(), fp.start_counts)

    def _report_flush(self) -> None:
        """Tell ``on_flush`` what the current file durably holds (evidence for crash tests:
        after a kill, ``sensorvault recover`` keeps at least ``messages`` of ``path``)."""
        writer, fp = self._writer, self._current
        if self._on_flush is None or writer is None or fp is None:
            return
        with contextlib.suppress(Exception):  # a status line must never stop the writer
            self._on_flush(
                {
                    "path": str(fp.path),
                    "part": fp.part,
                    "messages": int(getattr(writer, "messages_written", 0)),
                    "bytes": int(getattr(writer, "bytes_written", 0)),
                }
            )

    def _abandon_queue(self) -> None:
        """After a writer failure: refuse new messages, count what was queued as dropped."""
        self.queue.close()
        for env in self.queue.discard():
            self.stats.count_dropped(env.topic)

    # ------------------------------------------------------------ main
    def run_sync(self) -> dict[str, object]:
        return asyncio.run(self.run())

    async def run(self) -> dict[str, object]:
        """Record until stopped; returns the result dict (see :meth:`result`)."""
        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        stop = self._stop
        _prepare_out_dir(self.config.out)
        sources = self._build_sources()
        self._running_sources = list(sources)
        self._t_start = self._clock()

        ready: concurrent.futures.Future[None] = concurrent.futures.Future()
        done: concurrent.futures.Future[None] = concurrent.futures.Future()

        def thread_main() -> None:
            try:
                self._writer_main(ready)
            finally:
                done.set_result(None)

        self._writer_thread = threading.Thread(target=thread_main, name="sv-writer", daemon=True)
        self._writer_thread.start()
        try:
            await asyncio.wrap_future(ready)
        except SensorvaultError:
            await asyncio.wrap_future(done)
            raise
        except Exception as err:
            await asyncio.wrap_future(done)
            raise WriterError(f"cannot create the output file: {err}") from err

        signals = self._add_signal_handlers()
        display = self._display_factory(self) if self._display_factory else None
        tasks: list[asyncio.Task[None]] = []
        helpers: list[asyncio.Task[None]] = []
        try:
            if display is not None:
                display.start()
                helpers.append(asyncio.create_task(display.run(stop)))
            # a source that plays exactly the duration itself (the synthetic robot) ends on
            # its own; a wall-clock timer would cut its last messages when the machine lags
            if self.config.duration is not None and not all(
                getattr(src, "plays_duration", False) for src in sources
            ):
                helpers.append(asyncio.create_task(self._timer(self.config.duration)))
            for src in sources:
                tasks.append(asyncio.create_task(self._run_source(src, stop)))
            if tasks:
                all_done: asyncio.Future[Any] = asyncio.ensure_future(
                    asyncio.gather(*tasks, return_exceptions=True)
                )
                stop_wait: asyncio.Future[Any] = asyncio.ensure_future(stop.wait())
                await asyncio.wait({all_done, stop_wait}, return_when=asyncio.FIRST_COMPLETED)
                if all_done.done() and not self.stop_reason:
                    self.stop_reason = "sources finished"
                stop.set()
                stop_wait.cancel()
                _, pending = await asyncio.wait({all_done}, timeout=SOURCE_STOP_GRACE_S)
                if pending:
                    for t in tasks:
                        t.cancel()
                    await asyncio.wait(tasks, timeout=SOURCE_STOP_GRACE_S)
            else:
                await stop.wait()
        finally:
            stop.set()
            self.queue.close()
            await asyncio.wrap_future(done)
            self._t_end = self._clock()
            for h in helpers:
                h.cancel()
            with contextlib.suppress(BaseException):
                await asyncio.gather(*helpers, return_exceptions=True)
            if display is not None:
                display.stop()
            self._remove_signal_handlers(signals)
        if self._failure is not None:
            self._remove_empty_parts()
            failure = self._failure.error
            if isinstance(failure, SensorvaultError):
                raise failure
            raise RecorderError(f"{self._failure.where} failed: {failure}") from failure
        return self.result()

    def _remove_empty_parts(self) -> None:
        """After a failure: delete files this session created that hold no message."""
        for fp in list(self.files):
            if fp.closed and fp.messages == 0:
                with contextlib.suppress(OSError):
                    fp.path.unlink()
                self.files.remove(fp)

    async def _timer(self, seconds: float) -> None:
        await asyncio.sleep(seconds)
        self.request_stop("duration reached")

    async def _run_source(self, src: Source, stop: asyncio.Event) -> None:
        try:
            await src.run(self.ingest, stop)
        except asyncio.CancelledError:
            raise
        except SensorvaultError as err:
            self._fail(err, "source")
        except Exception as err:
            self._fail(SourceError(f"{type(src).__name__} failed: {err}"), "source")

    def _add_signal_handlers(self) -> list[signal.Signals]:
        if not self._install_signals or threading.current_thread() is not threading.main_thread():
            return []
        assert self._loop is not None
        installed: list[signal.Signals] = []
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                self._loop.add_signal_handler(sig, self.request_stop, f"signal {sig.name}")
                installed.append(sig)
            except (NotImplementedError, RuntimeError, ValueError):
                pass
        return installed

    def _remove_signal_handlers(self, signals: list[signal.Signals]) -> None:
        if self._loop is None:
            return
        for sig in signals:
            with contextlib.suppress(Exception):
                self._loop.remove_signal_handler(sig)

    # ------------------------------------------------------------ result
    def result(self) -> dict[str, object]:
        """Files, per-topic counts, throughput and drops of the finished session."""
        elapsed = max(1e-9, (self._t_end or self._clock()) - self._t_start)
        totals = self.stats.totals()
        written_bytes = sum(f.bytes for f in self.files)
        return {
            "mission": self.mission,
            "project_name": self.project_name,
            "files": [f.to_dict() for f in self.files],
            "topics": self.stats.to_dict(),
            "totals": {name: getattr(totals, name) for name in COUNTERS},
            "messages": totals.written,
            "dropped": totals.dropped,
            "bad": totals.bad,
            "duration_s": round(elapsed, 3),
            "messages_per_s": round(totals.written / elapsed, 2),
            "mib_per_s": round(written_bytes / MIB / elapsed, 2),
            "queue_high_water_bytes": self.queue.high_water,
            "stopped_by": self.stop_reason or "stopped",
            # messages a live source saw missing upstream (publisher sequence-number gaps)
            "missed": sum(
                int(getattr(src, "missed_total", lambda: 0)()) for src in self._running_sources
            ),
        }


# ---------------------------------------------------------------- helpers
def _running_in(loop: asyncio.AbstractEventLoop) -> bool:
    try:
        return asyncio.get_running_loop() is loop
    except RuntimeError:
        return False


def _as_writer_error(err: BaseException) -> BaseException:
    if isinstance(err, SensorvaultError):
        return err
    if isinstance(err, OSError) and err.errno == 28:
        from recorder.errors import DiskFullError

        return DiskFullError(f"no space left on device: {err}")
    return WriterError(f"writing failed: {type(err).__name__}: {err}")


def _prepare_out_dir(out: Path | None) -> None:
    if out is None:
        raise UsageError("no output directory given (--out)")
    if out.exists() and not out.is_dir():
        raise UsageError(f"output path is not a directory: {out}")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise UsageError(f"cannot create output directory {out}: {err.strerror}") from None
    probe = out / f".sensorvault-probe-{uuid_mod.uuid4().hex}"
    try:
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as err:
        raise UsageError(f"output directory is not writable: {out} ({err.strerror})") from None


def build_sources(config: RecordConfig) -> list[Source]:
    """The sources a config asks for (imports only the one needed)."""
    if config.source == "synthetic":
        from recorder.synthetic import RobotConfig, SyntheticRobot
        from recorder.synthetic_source import SyntheticSource

        s = config.synthetic
        robot = SyntheticRobot(
            RobotConfig(
                cameras=s.cameras,
                rate_hz=s.rate,
                width=s.width,
                height=s.height,
                lidar=s.lidar,
                detections=s.detections,
            )
        )
        duration = config.duration if config.duration is not None else math.inf
        return [SyntheticSource(robot, duration_s=duration, realtime=s.realtime)]
    if config.source == "zenoh":
        from recorder.zenoh_session import ZenohConfig
        from recorder.zenoh_source import ZenohSource

        z = config.zenoh
        zc = ZenohConfig.of(connect=z.connect, listen=z.listen)
        return [ZenohSource(zc, domain=z.domain, topics=config.topics or None)]
    if config.source == "bag":
        from recorder.bag_source import BagSource

        return [BagSource([str(p) for p in config.bags], config.topics or None)]
    raise UsageError(f"unknown source {config.source!r}")
