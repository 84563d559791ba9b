"""Client side of the handoff: stream a project file to a server, resuming and retrying.

:meth:`HandoffClient.handoff`, per attempt: opens a channel, asks ``GetUploadStatus`` how
many bytes the server already holds of this upload (known by the file's name and size), and
streams the rest in ``chunk_size`` pieces; the first one carries the header and the resume
offset. The digest is BLAKE3 when the server lists it in the status (chunks then carry no
crc32, and a resume states the BLAKE3 of the part the server holds, which the server checks
against those bytes), else sha256 with a crc32 per chunk. It is computed while streaming, in
the thread that reads the chunks (after hashing the part the server already holds, on a
resume), and sent with the last chunk -- no pass over the whole file before the first byte
goes out. When the server already serves a project of that name, the client hashes the file
first and asks again with the digest: the same file is "already present", another one
ALREADY_EXISTS. A resumed upload whose digest does not match (the file changed since the
first part was sent) starts once more from byte 0.

Bulk transfers: when the server offers them (``OpenBulk``), the bytes from the resume offset
go over a plain TCP connection to the server's bulk port instead (TLS with the gRPC channel's
CA when the server uses TLS) -- ``socket.sendfile``, no protobuf framing, no gRPC copies --
while the client hashes the file through a read-only mapping beside it; then ``CommitBulk``
carries the digest and the server verifies exactly as after an Upload. A server that answers
UNIMPLEMENTED (older, or ``serve --no-bulk``), a bulk port that cannot be reached (then for
:data:`BULK_RETRY_SECONDS`) or a refused ticket fall back to the UploadChunk stream; a bulk
connection cut mid-transfer is retried and resumed like a broken stream.

While the server is unreachable (UNAVAILABLE and the other transient codes in
:data:`RETRYABLE`) it waits with capped exponential backoff and tries again -- a robot in the
field keeps trying until it reaches its base station. Any other status ends the handoff with
:class:`HandoffFailed`. Chunks are encoded by :mod:`server.handoff_wire` (one copy of the
payload) and the process keeps chunk-sized buffers (:mod:`server.malloc_tuning`).
"""

from __future__ import annotations

import asyncio
import contextlib
import inspect
import logging
import mmap
import socket
import threading
import time
import zlib
from collections.abc import Awaitable, Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

import blake3
import grpc

from recorder import layout
from recorder.errors import UsageError
from server import bulk_sender
from server.api.v1 import handoff_pb2, handoff_pb2_grpc, meta_pb2
from server.auth import bearer_metadata, channel_credentials
from server.bulk_protocol import BulkProtocolError, Reply
from server.errors import ServerError
from server.handoff import (
    BLAKE3,
    CHUNK_SIZE,
    MIB,
    SHA256,
    Hasher,
    file_digest,
    new_hasher,
)
from server.handoff_wire import OutgoingChunk, encode_chunk
from server.malloc_tuning import keep_large_buffers

RETRYABLE: frozenset[grpc.StatusCode] = frozenset(
    {
        grpc.StatusCode.UNAVAILABLE,
        grpc.StatusCode.DEADLINE_EXCEEDED,
        grpc.StatusCode.ABORTED,
        grpc.StatusCode.CANCELLED,  # the server went away mid-stream
        grpc.StatusCode.FAILED_PRECONDITION,  # resume point moved (a newer session); re-ask
        grpc.StatusCode.INTERNAL,  # "Internal error from Core": a write to a dead stream
    }
)
# Codes that are not a network state are retried at most this many times in a row without
# progress, so a persistent server-side problem ends the handoff instead of looping forever.
BOUNDED: frozenset[grpc.StatusCode] = frozenset(
    {grpc.StatusCode.FAILED_PRECONDITION, grpc.StatusCode.INTERNAL}
)
MAX_BOUNDED_RETRIES = 5
_MESSAGE_OVERHEAD = 64 * 1024
# A bulk transfer sends the file in pieces of this size (progress is reported per piece);
# with a chunk_hook (tests), in chunk_size pieces.
BULK_SEGMENT = 8 * MIB
BULK_RETRY_SECONDS = 300.0  # a bulk port that could not be reached is tried again after this
_HASH_STEP = 4 * MIB  # the bulk client's hashing checks for a cancelled attempt this often

log = logging.getLogger("sensorvault.handoff")


class HandoffFailed(ServerError):
    """The server refused the upload (or the client gave up waiting for it)."""

    def __init__(self, message: str, code: grpc.StatusCode | None = None) -> None:
        super().__init__(message)
        self.code = code


@dataclass(frozen=True, slots=True)
class Backoff:
    """Capped exponential backoff: initial, initial*factor, ... up to ``cap`` seconds."""

    initial: float = 0.2
    factor: float = 2.0
    cap: float = 10.0

    def delays(self) -> Iterator[float]:
        delay = self.initial
        while True:
            yield min(delay, self.cap)
            delay = min(delay * self.factor, self.cap)


@dataclass(frozen=True, slots=True)
class Attempt:
    offset: int  # where this attempt started sending
    sent: int  # payload bytes written to the stream by this attempt
    error: str = ""  # status of a failed attempt, "" for the one that succeeded


@dataclass(slots=True)
class HandoffOutcome:
    path: Path
    project_uuid: str
    size: int
    sha256: str  # set when the upload was verified by sha256 (else "")
    seconds: float = 0.0
    hash_seconds: float = 0.0  # hashing before streaming (a resume's prefix, a served name)
    already_present: bool = False
    summary: meta_pb2.ProjectSummary | None = None
    attempts: list[Attempt] = field(default_factory=list)
    digest_algorithm: str = ""  # what the server verified: "sha256" or "blake3"
    digest: str = ""  # the file's digest in that algorithm
    transport: str = ""  # how the last attempt's bytes went: "bulk" or "grpc"

    @property
    def bytes_sent(self) -> int:
        return sum(a.sent for a in self.attempts)

    @property
    def mib_per_s(self) -> float:
        return self.bytes_sent / (1 << 20) / self.seconds if self.seconds > 0 else 0.0

    def to_dict(self) -> dict[str, object]:
        return {
            "path": str(self.path),
            "project_uuid": self.project_uuid,
            "size": self.size,
            "sha256": self.sha256,
            "digest_algorithm": self.digest_algorithm,
            "digest": self.digest,
            "bytes_sent": self.bytes_sent,
            "seconds": round(self.seconds, 6),
            "mib_per_s": round(self.mib_per_s, 3),
            "already_present": self.already_present,
            "attempts": len(self.attempts),
            "transport": self.transport,
            "resumed_from": self.attempts[0].offset if self.attempts else 0,
        }


Progress = Callable[[int, int], None]  # (bytes the server holds or was sent, file size)
ChunkHook = Callable[[int, int], Awaitable[None] | None]  # (offset after chunk, chunk index)


def project_uuid_of_path(path: Path) -> str:
    """The project uuid of a recording's file name; UsageError for other names."""
    uuid = layout.project_uuid_from_filename(path.name)
    if uuid is None or path.name != layout.file_name(uuid):
        raise UsageError(
            f"{path}: a project file is named '<uuid>{layout.FILE_SUFFIX}' (lowercase)"
        )
    return uuid


def _read_chunk(f: BinaryIO, size: int) -> tuple[bytes, int]:
    data = f.read(size)
    return data, zlib.crc32(data)


UPLOAD_METHOD = "/sensorvault.v1.HandoffService/Upload"


class _ResumeRejected(Exception):
    """The server refused a resumed upload's held bytes (DATA_LOSS) and discarded them."""


class _BulkError(Exception):
    """A bulk transfer that failed after its ticket was accepted: the server's error reply,
    or the connection cut (``UNAVAILABLE``: retried and resumed like a broken stream)."""

    def __init__(self, code: grpc.StatusCode, details: str) -> None:
        super().__init__(f"{code.name}: {details}")
        self._code = code
        self._details = details

    def code(self) -> grpc.StatusCode:
        return self._code

    def details(self) -> str:
        return self._details


def target_host(target: str) -> str | None:
    """The host part of a ``HOST:PORT`` target (brackets of ``[v6]`` removed); None for other
    target forms (``dns:///...``, ``unix:...``), which get no bulk transfer."""
    if "/" in target or target.startswith("unix:"):
        return None
    host, sep, port = target.rpartition(":")
    if not sep or not host or not port.isdigit():
        return None
    return host[1:-1] if host.startswith("[") and host.endswith("]") else host


class HandoffClient:
    """Hands project files to the server at ``target`` (``HOST:PORT``)."""

    def __init__(
        self,
        target: str,
        *,
        token: str | None = None,
        chunk_size: int = CHUNK_SIZE,
        backoff: Backoff | None = None,
        give_up_after: float | None = None,
        tls_ca: Path | None = None,
        rpc_timeout: float = 30.0,
        digest: str = "auto",
        bulk: bool = True,
    ) -> None:
        """``digest``: "auto" verifies by BLAKE3 when the server lists it (else sha256),
        "sha256" always by sha256 with a crc32 per chunk (as clients before BLAKE3).
        ``bulk``: send the bytes over the server's bulk port when it offers one (else, and
        when that connection cannot be made, as UploadChunks over gRPC)."""
        if chunk_size <= 0:
            raise UsageError(f"chunk size must be positive, got {chunk_size}")
        self.target = target
        self.chunk_size = chunk_size
        self.backoff = backoff or Backoff()
        self.give_up_after = give_up_after
        self.rpc_timeout = rpc_timeout
        if digest not in ("auto", SHA256):
            raise UsageError(f"digest must be 'auto' or 'sha256', got {digest!r}")
        self.digest = digest
        self.bulk = bulk
        self._bulk_unsupported = False  # the server answered OpenBulk with UNIMPLEMENTED
        self._bulk_retry_at = 0.0  # after a bulk port could not be reached: gRPC until then
        self._tls_ca = tls_ca
        self._metadata = bearer_metadata(token)
        self._credentials = channel_credentials(tls_ca) if tls_ca is not None else None
        keep_large_buffers()  # chunk buffers reused, not faulted in afresh (malloc_tuning)

    def _channel(self) -> grpc.aio.Channel:
        options = [
            ("grpc.max_send_message_length", self.chunk_size + _MESSAGE_OVERHEAD),
            ("grpc.max_receive_message_length", 16 << 20),
            ("grpc.initial_reconnect_backoff_ms", 100),
            ("grpc.max_reconnect_backoff_ms", 1000),
        ]
        if self._credentials is not None:
            return grpc.aio.secure_channel(self.target, self._credentials, options=options)
        return grpc.aio.insecure_channel(self.target, options=options)

    async def handoff(
        self,
        path: Path,
        *,
        progress: Progress | None = None,
        chunk_hook: ChunkHook | None = None,
        max_attempts: int | None = None,
    ) -> HandoffOutcome:
        """Uploads ``path`` until the server answers with its project summary.

        ``chunk_hook`` (tests) is awaited after each chunk is written to the stream;
        ``max_attempts`` bounds the attempts (None: retry until ``give_up_after``).
        """
        path = Path(path)
        project_uuid = project_uuid_of_path(path)
        if not path.is_file():
            raise UsageError(f"{path}: not a file")
        started = time.perf_counter()
        size = path.stat().st_size
        outcome = HandoffOutcome(path, project_uuid, size, "")  # sha256: known at the end
        delays = self.backoff.delays()
        bounded = 0
        follow_up = False
        restarted = False
        while True:
            sent = [0]
            offset = [0]
            try:
                resp = await self._attempt(outcome, sent, offset, progress, chunk_hook, follow_up)
            except _ResumeRejected as err:
                # The previous (resumed) stream broke while the server refused its held bytes
                # (they were discarded): start once more from byte 0, as after DATA_LOSS.
                if restarted:
                    raise HandoffFailed(
                        f"{path.name}: DATA_LOSS: {err}", grpc.StatusCode.DATA_LOSS
                    ) from None
                restarted, follow_up = True, False
                outcome.sha256 = outcome.digest = ""
                continue
            except (grpc.aio.AioRpcError, _BulkError) as err:
                outcome.attempts.append(Attempt(offset[0], sent[0], err.code().name))
                code = err.code()
                # a broken stream or bulk connection: the server's reason may be in the status
                follow_up = code is grpc.StatusCode.INTERNAL or isinstance(err, _BulkError)
                if code is grpc.StatusCode.DATA_LOSS and offset[0] > 0 and not restarted:
                    # A resumed upload whose whole-file digest did not match: the file changed
                    # since the server's part was sent (same name and size). The server
                    # discarded that part; start once more from byte 0.
                    restarted = True
                    outcome.sha256 = outcome.digest = ""
                    continue
                if code not in RETRYABLE:
                    raise HandoffFailed(f"{path.name}: {code.name}: {err.details()}", code) from err
                bounded = bounded + 1 if code in BOUNDED and sent[0] == 0 else 0
                if bounded > MAX_BOUNDED_RETRIES:
                    raise HandoffFailed(f"{path.name}: {err.details()}", code) from err
                if max_attempts is not None and len(outcome.attempts) >= max_attempts:
                    raise HandoffFailed(
                        f"{path.name}: gave up after {len(outcome.attempts)} attempts: "
                        f"{code.name}: {err.details()}",
                        code,
                    ) from err
                if sent[0] > 0:
                    delays = self.backoff.delays()  # progress was made: start small again
                delay = next(delays)
                elapsed = time.perf_counter() - started
                if self.give_up_after is not None and elapsed + delay > self.give_up_after:
                    raise HandoffFailed(
                        f"{path.name}: server {self.target} unreachable for {elapsed:.1f} s: "
                        f"{code.name}: {err.details()}",
                        code,
                    ) from err
                await asyncio.sleep(delay)
                continue
            outcome.attempts.append(Attempt(offset[0], sent[0]))
            outcome.seconds = time.perf_counter() - started
            outcome.already_present = resp.already_present
            outcome.summary = resp.project
            if progress is not None:
                progress(size, size)
            return outcome

    async def _attempt(
        self,
        outcome: HandoffOutcome,
        sent: list[int],
        offset_box: list[int],
        progress: Progress | None,
        chunk_hook: ChunkHook | None,
        follow_up: bool,
    ) -> handoff_pb2.UploadResponse:
        size, name = outcome.size, outcome.path.name
        async with self._channel() as channel:
            stub = handoff_pb2_grpc.HandoffServiceStub(channel)

            async def upload_status(
                digest: str, algorithm: str = SHA256
            ) -> handoff_pb2.UploadStatusResponse:
                return await stub.GetUploadStatus(
                    handoff_pb2.UploadStatusRequest(
                        sha256=digest,
                        size=size,
                        name=name,
                        digest_algorithm="" if algorithm == SHA256 else algorithm,
                    ),
                    metadata=self._metadata,
                    timeout=self.rpc_timeout,
                )

            # Known by name and size: the digest is computed while streaming and sent last.
            status = await upload_status("")
            if follow_up and status.rejected_code:
                # The previous stream broke while the server was rejecting it: say why.
                code = grpc.StatusCode.__members__.get(
                    status.rejected_code, grpc.StatusCode.INTERNAL
                )
                resumed = bool(outcome.attempts) and outcome.attempts[-1].offset > 0
                if code is grpc.StatusCode.DATA_LOSS and resumed:
                    raise _ResumeRejected(status.rejected)
                if code not in RETRYABLE:
                    raise HandoffFailed(f"{name}: {code.name}: {status.rejected}", code)
            # BLAKE3 when the server verifies it (a server before it lists nothing)
            algorithm = SHA256
            if self.digest == "auto" and BLAKE3 in status.digest_algorithms:
                algorithm = BLAKE3
            if outcome.digest and outcome.digest_algorithm != algorithm:
                outcome.sha256 = outcome.digest = ""  # another server answered this attempt
            outcome.digest_algorithm = algorithm
            by_digest = status.project_exists
            if by_digest:
                # A project of this name is served: is it this very file? Only the digest
                # tells (ALREADY_EXISTS when it is another); upload by digest from here on.
                if not outcome.digest:
                    t0 = time.perf_counter()
                    outcome.digest = await asyncio.to_thread(
                        file_digest, outcome.path, algorithm
                    )
                    outcome.hash_seconds += time.perf_counter() - t0
                    if algorithm == SHA256:
                        outcome.sha256 = outcome.digest
                status = await upload_status(outcome.digest, algorithm)
            offset = size if status.complete else min(int(status.received_bytes), size)
            offset_box[0] = offset
            hasher = None
            resume_digest = ""
            if not by_digest or (algorithm == BLAKE3 and offset and not status.complete):
                t0 = time.perf_counter()  # resuming: the digest covers what the server holds
                hasher = await asyncio.to_thread(_hash_prefix, outcome.path, offset, algorithm)
                outcome.hash_seconds += time.perf_counter() - t0
                if algorithm == BLAKE3 and offset:
                    resume_digest = hasher.hexdigest()
                if by_digest:
                    hasher = None  # the header carries the whole file's digest already
            if progress is not None:
                progress(offset, size)
            if (
                self.bulk
                and not self._bulk_unsupported
                and not by_digest
                and not status.complete
                and hasher is not None  # set when not by_digest (and narrows the type)
            ):
                header_msg = handoff_pb2.UploadHeader(
                    name=name,
                    size=size,
                    digest_algorithm=algorithm if algorithm != SHA256 else "",
                    resume_digest=resume_digest,
                )
                done = await self._bulk_attempt(
                    stub, outcome, header_msg, offset, hasher, sent, progress, chunk_hook
                )
                if done is not None:
                    outcome.transport = "bulk"
                    return done
            outcome.transport = "grpc"
            upload = channel.stream_unary(  # chunks encoded by hand: one copy less
                UPLOAD_METHOD,
                request_serializer=encode_chunk,
                response_deserializer=handoff_pb2.UploadResponse.FromString,
            )
            call = upload(metadata=self._metadata)
            header = handoff_pb2.UploadHeader(
                name=name,
                sha256=outcome.digest if by_digest else "",
                size=size,
                digest_algorithm=algorithm if algorithm != SHA256 else "",
                resume_digest=resume_digest,
            ).SerializeToString()
            try:
                with open(outcome.path, "rb") as f:
                    reader = _ChunkReader(
                        f, offset, size, self.chunk_size, hasher, crc=algorithm == SHA256
                    )
                    try:
                        index = 0
                        while True:
                            data, crc, digest = await reader.next()
                            if not data and offset < size:
                                raise UsageError(f"{outcome.path}: file shrank during the handoff")
                            blake = ""
                            if digest:
                                outcome.digest = digest
                                if algorithm == SHA256:
                                    outcome.sha256 = digest
                                else:
                                    blake, digest = digest, ""
                            await call.write(
                                OutgoingChunk(
                                    offset,
                                    data,
                                    crc,
                                    header if index == 0 else None,
                                    digest,
                                    blake,
                                )
                            )
                            offset += len(data)
                            sent[0] += len(data)
                            index += 1
                            if progress is not None:
                                progress(offset, size)
                            if chunk_hook is not None:
                                maybe = chunk_hook(offset, index)
                                if inspect.isawaitable(maybe):
                                    await maybe
                            if offset >= size:
                                break
                    finally:
                        await reader.aclose()
                await call.done_writing()
            except asyncio.InvalidStateError:
                pass  # the call already ended (the server answered early); its status follows
            except BaseException:
                call.cancel()
                raise
            return await call

    async def _bulk_attempt(
        self,
        stub: handoff_pb2_grpc.HandoffServiceStub,
        outcome: HandoffOutcome,
        header: handoff_pb2.UploadHeader,
        offset: int,
        hasher: Hasher,
        sent: list[int],
        progress: Progress | None,
        chunk_hook: ChunkHook | None,
    ) -> handoff_pb2.UploadResponse | None:
        """Sends the bytes from ``offset`` over the server's bulk port and commits them; None
        when the server offers no bulk transfer or its port cannot be reached (the caller
        then streams UploadChunks). Other errors are raised as the gRPC path raises them."""
        host = target_host(self.target)
        if host is None or time.monotonic() < self._bulk_retry_at:
            return None
        try:
            opened = await stub.OpenBulk(
                handoff_pb2.BulkOpenRequest(header=header, offset=offset),
                metadata=self._metadata,
                timeout=self.rpc_timeout,
            )
        except grpc.aio.AioRpcError as err:
            if err.code() is grpc.StatusCode.UNIMPLEMENTED:  # an older server, or --no-bulk
                self._bulk_unsupported = True
                return None
            raise
        if opened.HasField("done"):
            return opened.done
        if not opened.port or not opened.ticket or (opened.tls and self._tls_ca is None):
            return None
        tls = bulk_sender.tls_context(self._tls_ca) if opened.tls and self._tls_ca else None
        try:
            sock = await asyncio.to_thread(
                bulk_sender.open_connection, host, opened.port, opened.ticket, tls=tls
            )
        except (OSError, BulkProtocolError, bulk_sender.BulkRefused) as err:
            log.info("bulk port %s:%s not reached (%s): over gRPC", host, opened.port, err)
            if not isinstance(err, bulk_sender.BulkRefused):  # e.g. a firewall: not each time
                self._bulk_retry_at = time.monotonic() + BULK_RETRY_SECONDS
            return None
        path, size = outcome.path, outcome.size
        if offset == 0:
            # one thread: the hashing runs beside the send, off its critical path, and the
            # server's threads need the other core (BLAKE3's AUTO threads only compete there)
            hasher = new_hasher(outcome.digest_algorithm)
        stop = threading.Event()
        hashing = asyncio.ensure_future(
            asyncio.to_thread(_hash_range, path, offset, size, hasher, stop)
        )
        segment = self.chunk_size if chunk_hook is not None else max(self.chunk_size, BULK_SEGMENT)
        reply: Reply | None = None
        failed = True
        try:
            try:
                with open(path, "rb") as f:
                    pos, index = offset, 0
                    while pos < size:
                        n = min(segment, size - pos)
                        k = await asyncio.to_thread(bulk_sender.send_range, sock, f, pos, n)
                        if k < n:
                            raise UsageError(f"{path}: file shrank during the handoff")
                        pos += k
                        sent[0] += k
                        index += 1
                        if progress is not None:
                            progress(pos, size)
                        if chunk_hook is not None:
                            maybe = chunk_hook(pos, index)
                            if inspect.isawaitable(maybe):
                                await maybe
                reply = await asyncio.to_thread(bulk_sender.read_reply, sock)
            except (OSError, BulkProtocolError) as err:
                reply = await asyncio.to_thread(_late_reply, sock)
                if reply is None:
                    raise _BulkError(
                        grpc.StatusCode.UNAVAILABLE, f"bulk connection cut: {err}"
                    ) from err
            failed = False
        finally:
            with contextlib.suppress(OSError):
                sock.close()
            if failed:
                stop.set()  # the digest is not needed: end the hashing early
            await asyncio.wait([hashing])
        assert reply is not None
        if not reply.ok:
            code = grpc.StatusCode.__members__.get(reply.code, grpc.StatusCode.INTERNAL)
            raise _BulkError(code, reply.message)
        digest = hashing.result()
        if not digest:
            raise UsageError(f"{path}: could not hash the file")  # not reached: stop unset
        outcome.digest = digest
        if outcome.digest_algorithm == SHA256:
            outcome.sha256 = digest
        is_sha = outcome.digest_algorithm == SHA256
        return await stub.CommitBulk(
            handoff_pb2.BulkCommitRequest(
                ticket=opened.ticket,
                sha256=digest if is_sha else "",
                digest="" if is_sha else digest,
            ),
            metadata=self._metadata,
            timeout=max(self.rpc_timeout, 600.0),  # verify + place + load a large file
        )


def _late_reply(sock: socket.socket) -> Reply | None:
    """After a failed send: the server's error reply if it sent one before closing."""
    try:
        sock.settimeout(2.0)
        return bulk_sender.read_reply(sock)
    except (OSError, BulkProtocolError):
        return None


def _hash_range(path: Path, offset: int, size: int, hasher: Hasher, stop: threading.Event) -> str:
    """Feeds bytes ``offset..size`` of ``path`` to ``hasher`` (which holds the ones before);
    the hex digest of the whole file. Stops early (returns "") when ``stop`` is set."""
    if size <= offset:
        return hasher.hexdigest()
    # hashed straight from the page cache through a mapping: no copy into a read buffer
    with open(path, "rb") as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as mm:
        if len(mm) < size:
            raise UsageError(f"{path}: file shrank during the handoff")
        view = memoryview(mm)
        try:
            for start in range(offset, size, _HASH_STEP):
                if stop.is_set():
                    return ""
                hasher.update(view[start : min(start + _HASH_STEP, size)])
        finally:
            view.release()
    return hasher.hexdigest()


def _hash_prefix(path: Path, length: int, algorithm: str = SHA256) -> Hasher:
    """A hash object fed with the first ``length`` bytes of ``path``."""
    digest = new_hasher(algorithm)
    if algorithm == BLAKE3:  # one large pass before streaming: all cores help
        digest = blake3.blake3(max_threads=blake3.blake3.AUTO)
    with open(path, "rb") as f:
        block = bytearray(8 << 20)
        view = memoryview(block)
        left = length
        while left:
            n = f.readinto(view[: min(len(block), left)])
            if not n:
                raise UsageError(f"{path}: file shrank during the handoff")
            digest.update(view[:n])
            left -= n
    return digest


class _ChunkReader:
    """Reads a file's chunks (with their crc32) one ahead, in a worker thread; with
    ``hasher`` (the sha256 of everything before ``offset``) it also hashes each chunk there,
    in order, and gives the whole file's hex digest with the last chunk ("" before)."""

    def __init__(
        self,
        f: BinaryIO,
        offset: int,
        size: int,
        chunk_size: int,
        hasher: Hasher | None = None,
        *,
        crc: bool = True,
    ) -> None:
        f.seek(offset)
        self._f = f
        self._left = size - offset
        self._chunk = chunk_size
        self._hasher = hasher
        self._crc = crc
        self._ahead: asyncio.Future[tuple[bytes, int, str]] = self._read()

    def _read(self) -> asyncio.Future[tuple[bytes, int, str]]:
        n = min(self._chunk, self._left)
        self._left -= n
        last = self._left == 0
        return asyncio.ensure_future(asyncio.to_thread(self._read_chunk, n, last))

    def _read_chunk(self, n: int, last: bool) -> tuple[bytes, int, str]:
        if self._crc:
            data, crc = _read_chunk(self._f, n)
        else:
            data, crc = self._f.read(n), 0
        if self._hasher is None:
            return data, crc, ""
        self._hasher.update(data)
        return data, crc, self._hasher.hexdigest() if last else ""

    async def next(self) -> tuple[bytes, int, str]:
        chunk = await self._ahead
        self._ahead = self._read()
        return chunk

    async def aclose(self) -> None:
        """Waits for the read in flight (the file closes after this)."""
        await asyncio.wait([self._ahead])
        if not self._ahead.cancelled():
            self._ahead.exception()
