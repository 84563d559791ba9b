"""Messages from recorded bags: ROS 1 ``.bag`` files, rosbag2 folders, ``.db3`` or ``.mcap``.

:class:`BagSource` reads with rosbags' ``AnyReader`` (ROS 1 chunks sliced without copies by
:mod:`recorder.rosbag1_raw`) in a worker thread and hands one
:class:`~recorder.envelope.Envelope` per message to the session's queue (a file source waits
for room and never drops). The type name is normalized to ROS 2 style and ``recv_ns`` is the
bag's log time. Messages of the supported types are decoded in the reading thread, so the
writer thread only converts and writes, and handed over as message objects
(``Encoding.OBJECT``): ROS 1 sensor_msgs/Image parsed by hand with its pixels a slice of the
bag, the rest with the recorder's typestores -- or, for a supported type whose definition in
the bag differs from the recorder's (another vision_msgs revision, a custom CameraInfo
fork), with the bag's own definition. Messages of other types, and any that do not decode,
stay raw (CDR for rosbag2, ROS 1 bytes for ``.bag`` files) for the router to count.
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
import weakref
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from rosbags.highlevel import AnyReader

from recorder import convert, ros_types, rosbag1_raw
from recorder.envelope import Encoding, Envelope
from recorder.errors import SourceError

# Envelopes per hand-over from the reading thread to the event loop.
_BATCH = 64
# Batches waiting between the thread and the loop (the ingest queue bounds the rest).
_BACKLOG = 4


class IngestLike(Protocol):
    def offer(self, env: Envelope) -> bool: ...

    async def put(self, env: Envelope) -> bool | None: ...


class BlockingIngest(Protocol):
    def put_blocking(self, env: Envelope, halt: threading.Event | None = None) -> bool: ...


@dataclass(frozen=True, slots=True)
class TopicSummary:
    topic: str
    msgtype: str  # normalized, ROS 2 style
    count: int
    supported: bool
    as_object: bool  # decoded with the bag's own definition (differs from the recorder's)


def _connection_matches(conn: Any, reader: AnyReader, msgtype: str) -> bool:
    """True when the raw bytes can be decoded with the recorder's own typestore."""
    if not ros_types.is_supported(msgtype):
        return True  # counted as unsupported by the router; no need to decode
    digest = str(getattr(conn, "digest", "") or "")
    if reader.is2:
        if not digest:  # Humble-era bags carry no type hash: hash the bag's definition
            try:
                digest = reader.typestore.hash_rihs01(conn.msgtype)
            except Exception:
                return True  # no definition in the bag either: trust the name
        try:
            return digest == ros_types.rihs01(msgtype)
        except Exception:
            return False
    return digest == ros_types.ros1_md5(msgtype)


def _close_all(readers: list[AnyReader]) -> None:
    while readers:
        with contextlib.suppress(Exception):
            readers.pop().close()


def _decoder(conn: Any, reader: AnyReader, msgtype: str) -> Callable[[Any], object] | None:
    """How the reading thread decodes a connection's messages (None: hand them on raw)."""
    if not ros_types.is_supported(msgtype):
        return None
    if not _connection_matches(conn, reader, msgtype):  # the bag's own definition
        typename = conn.msgtype
        return lambda raw: reader.deserialize(raw, typename)
    if reader.is2:
        cdr = ros_types.TYPESTORE
        return lambda raw: cdr.deserialize_cdr(raw, msgtype)
    if msgtype == ros_types.IMAGE:
        return convert.image_from_ros1_bytes
    ros1 = ros_types.ROS1_TYPESTORE
    return lambda raw: ros1.deserialize_ros1(raw, msgtype)


def _ros1_messages(reader: AnyReader, conns: Sequence[Any]) -> Iterator[tuple[Any, int, Any]]:
    """The selected connections' raw messages of every ROS 1 bag of ``reader``, merged in
    log-time order the way AnyReader merges them (bags grouped by reader)."""
    by_owner: dict[int, tuple[Any, list[Any]]] = {}
    for c in sorted(conns, key=lambda x: id(x.owner)):
        by_owner.setdefault(id(c.owner), (c.owner, []))[1].append(c)
    return rosbag1_raw.merge_messages(
        rosbag1_raw.messages(owner, owned) for owner, owned in by_owner.values()
    )


class BagSource:
    """One recording (several ROS 1 bags, or one rosbag2 folder / .db3 / .mcap)."""

    def __init__(
        self, paths: Sequence[str | Path] | str | Path, topics: Sequence[str] | None = None
    ):
        if isinstance(paths, (str, Path)):
            paths = [paths]
        self.paths = [Path(p) for p in paths]
        if not self.paths:
            raise SourceError("no bag given")
        for p in self.paths:
            if not p.exists():
                raise SourceError(f"bag {str(p)!r} does not exist")
        kinds = {p.suffix == ".bag" for p in self.paths}
        if len(kinds) > 1:
            raise SourceError("cannot mix ROS 1 .bag files with rosbag2 recordings")
        if not next(iter(kinds)) and len(self.paths) > 1:
            raise SourceError("give one rosbag2 recording (folder, .db3 or .mcap) at a time")
        self._summary: list[TopicSummary] = []
        self._start_ns = 0
        self._end_ns = 0
        reader = self._open()
        try:
            self._is2 = reader.is2
            by_topic: dict[str, list[Any]] = {}
            for conn in reader.connections:
                by_topic.setdefault(conn.topic, []).append(conn)
            for topic in sorted(by_topic):
                conns = by_topic[topic]
                msgtype = ros_types.normalize_msgtype(conns[0].msgtype)
                self._summary.append(
                    TopicSummary(
                        topic=topic,
                        msgtype=msgtype,
                        count=sum(int(c.msgcount) for c in conns),
                        supported=ros_types.is_supported(msgtype),
                        as_object=not all(_connection_matches(c, reader, msgtype) for c in conns),
                    )
                )
            if reader.message_count:
                self._start_ns, self._end_ns = reader.start_time, reader.end_time
        except BaseException:
            reader.close()
            raise
        # Kept open for the first envelopes() (opening reads the whole bag index again);
        # closed when this source is dropped without reading.
        self._kept: list[AnyReader] = [reader]
        weakref.finalize(self, _close_all, self._kept)
        known = {s.topic for s in self._summary}
        if topics is not None:
            wanted = [t if t.startswith("/") else "/" + t for t in topics]
            unknown = [t for t in wanted if t not in known]
            if unknown:
                raise SourceError(
                    f"topic {unknown[0]!r} is not in the bag (it has: "
                    f"{', '.join(sorted(known)) or 'no topics'})"
                )
            self._selected: set[str] = set(wanted)
        else:
            self._selected = known

    def _open(self) -> AnyReader:
        try:
            ros1 = self.paths[0].suffix == ".bag"  # (ROS 1 bags carry their definitions)
            default = ros_types.ROS1_TYPESTORE if ros1 else ros_types.TYPESTORE
            reader = AnyReader(self.paths, default_typestore=default)
            reader.open()
        except Exception as err:  # AnyReaderError, FileNotFoundError, yaml / sqlite errors
            names = ", ".join(str(p) for p in self.paths)
            raise SourceError(f"cannot read bag {names}: {err}") from err
        return reader

    # ------------------------------------------------------------ summary
    def topics(self) -> list[TopicSummary]:
        """Every topic of the recording (selected or not), sorted by name."""
        return list(self._summary)

    @property
    def selected_topics(self) -> list[str]:
        return sorted(self._selected)

    def total_messages(self) -> int:
        """Messages of the selected topics."""
        return sum(s.count for s in self._summary if s.topic in self._selected)

    @property
    def start_ns(self) -> int:
        return self._start_ns

    @property
    def end_ns(self) -> int:
        return self._end_ns

    # ------------------------------------------------------------ reading
    def envelopes(self, stop: threading.Event | None = None) -> Iterator[Envelope]:
        """Every selected message as an Envelope, in log-time order (blocking; a thread).

        Messages of the supported types are decoded here, in the reading thread (while the
        writer thread waits in its disk writes), and handed on as message objects
        (``Encoding.OBJECT``): ROS 1 sensor_msgs/Image by hand
        (:func:`~recorder.convert.image_from_ros1_bytes`, the pixels a slice of the bag),
        the rest with the recorder's typestores, or with the bag's own definitions where
        they differ from the recorder's. A message that does not decode, and any message of
        an unsupported type, is handed on raw (the router counts it bad / unsupported).
        ROS 1 bags are read by :mod:`recorder.rosbag1_raw` (chunks sliced without copies).
        """
        reader = self._kept.pop() if self._kept else self._open()
        try:
            conns = [c for c in reader.connections if c.topic in self._selected]
            if not conns:
                return
            meta: dict[int, tuple[str, Callable[[Any], object] | None]] = {}
            for c in conns:
                msgtype = ros_types.normalize_msgtype(c.msgtype)
                meta[id(c)] = (msgtype, _decoder(c, reader, msgtype))
            raw_encoding = Encoding.CDR if reader.is2 else Encoding.ROS1
            stream: Iterator[tuple[Any, int, Any]] = (
                reader.messages(connections=conns) if reader.is2 else _ros1_messages(reader, conns)
            )
            try:
                for conn, t_ns, raw in stream:
                    if stop is not None and stop.is_set():
                        return
                    msgtype, decode = meta[id(conn)]
                    payload: object = raw
                    encoding = raw_encoding
                    if decode is not None:
                        try:
                            payload = decode(raw)
                            encoding = Encoding.OBJECT
                        except Exception:
                            pass  # handed on raw: the router finds it bad
                    yield Envelope(
                        topic=conn.topic,
                        msgtype=msgtype,
                        payload=payload,
                        encoding=encoding,
                        recv_ns=int(t_ns),
                        nbytes=len(raw),
                    )
            except SourceError:
                raise
            except Exception as err:  # a truncated / corrupt bag chunk
                raise SourceError(f"error while reading bag: {err}") from err
        finally:
            reader.close()

    async def run(self, ingest: IngestLike, stop: asyncio.Event) -> int:
        """Read every selected message into ``ingest`` until done or ``stop`` is set.

        With an ingest that offers ``put_blocking`` (the session's :class:`Ingest`), the
        reading thread hands each message straight to the queue; otherwise batches of
        messages hop through the event loop to ``await ingest.put(env)``. Returns the
        number of envelopes handed over. Raises SourceError when the bag cannot be read.
        """
        put_blocking = getattr(ingest, "put_blocking", None)
        if put_blocking is not None:
            return await self._run_direct(put_blocking, stop)
        loop = asyncio.get_running_loop()
        # Unbounded on purpose: ``room`` limits the batches in flight to _BACKLOG.
        batches: asyncio.Queue[list[Envelope] | BaseException | None] = asyncio.Queue()
        halt = threading.Event()
        room = threading.Semaphore(_BACKLOG)

        def hand(item: list[Envelope] | BaseException | None) -> None:
            loop.call_soon_threadsafe(batches.put_nowait, item)

        def worker() -> None:
            def wait_room() -> bool:
                while not room.acquire(timeout=0.1):
                    if halt.is_set():
                        return False
                return True

            batch: list[Envelope] = []
            try:
                for env in self.envelopes(halt):
                    batch.append(env)
                    if len(batch) >= _BATCH:
                        if not wait_room():
                            return
                        hand(batch)
                        batch = []
                if batch:
                    if not wait_room():
                        return
                    hand(batch)
                hand(None)
            except BaseException as err:  # handed to the loop, re-raised there
                hand(err)

        thread_done = asyncio.ensure_future(asyncio.to_thread(worker))
        stop_wait = asyncio.ensure_future(stop.wait())
        sent = 0
        get: asyncio.Future[list[Envelope] | BaseException | None] | None = None
        try:
            while True:
                get = asyncio.ensure_future(batches.get())
                done, _ = await asyncio.wait({get, stop_wait}, return_when=asyncio.FIRST_COMPLETED)
                if get not in done:
                    get.cancel()
                    break
                item = get.result()
                if item is None:
                    break
                if isinstance(item, BaseException):
                    if isinstance(item, SourceError):
                        raise item
                    raise SourceError(f"error while reading bag: {item}") from item
                room.release()
                for env in item:
                    if stop.is_set():
                        break
                    if await ingest.put(env) is False:
                        halt.set()
                        return sent
                    sent += 1
                if stop.is_set():
                    break
        finally:
            halt.set()
            stop_wait.cancel()
            if get is not None and not get.done():
                get.cancel()
            # Let the worker see the halt flag and finish before returning.
            while not thread_done.done():
                while not batches.empty():
                    batches.get_nowait()
                    room.release()
                await asyncio.sleep(0.01)
            if not thread_done.cancelled():
                thread_done.exception()
        return sent

    async def _run_direct(self, put_blocking: Any, stop: asyncio.Event) -> int:
        """The reading thread puts every envelope itself; the loop only watches ``stop``."""
        halt = threading.Event()
        sent = 0

        def worker() -> None:
            nonlocal sent
            for env in self.envelopes(halt):
                if not put_blocking(env, halt):
                    return
                sent += 1

        thread_done = asyncio.ensure_future(asyncio.to_thread(worker))
        stop_wait = asyncio.ensure_future(stop.wait())
        try:
            await asyncio.wait({thread_done, stop_wait}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            halt.set()
            stop_wait.cancel()
            # The worker sees the halt flag within one put slice.
            while not thread_done.done():
                await asyncio.sleep(0.01)
        err = thread_done.exception() if not thread_done.cancelled() else None
        if err is not None:
            if isinstance(err, SourceError):
                raise err
            raise SourceError(f"error while reading bag: {err}") from err
        return sent
