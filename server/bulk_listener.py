"""The server side of bulk handoff transfers: a TCP listener beside the gRPC port.

``OpenBulk`` (``server.grpc_handoff``) begins an :class:`server.handoff.UploadSession` exactly
as the first ``UploadChunk`` would, and :meth:`BulkListener.issue` registers it under a
one-time ticket (:mod:`server.bulk_protocol`). The client connects to :attr:`port`, sends the
ticket and then the raw bytes; one thread per connection checks the ticket (unknown, used,
expired or another upload's: refused, nothing written), receives with ``recv_into`` into a
ring of reused buffers and hands each filled buffer to ``session.write`` -- the same hashing
(in the session's own thread, pipelined) and file writes as the gRPC path. Once every byte is
written it replies "received"; ``CommitBulk`` then takes the session with :meth:`finish` and
commits it (verify, place, load) as after an Upload. A connection that ends early closes the
session and keeps what arrived for a resume.

The listener binds the gRPC server's host on a free port, speaks TLS with the server's
certificate when the gRPC port does, and :meth:`stop` closes it, cuts open connections and
closes every session still registered. No gRPC here: status code names for errors come from
the callback given to :meth:`attach`.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import secrets
import select
import socket
import ssl
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from recorder.errors import UsageError
from server.bulk_protocol import (
    HELLO_HEAD,
    BulkProtocolError,
    Reply,
    TicketBinding,
    TicketRefused,
    check_mac,
    check_ticket,
    encode_reply,
    make_ticket,
    parse_hello_head,
    read_exact,
    ticket_id_of,
)
from server.errors import FailedPrecondition, ServerError
from server.handoff import HASH_BACKLOG, MIB, UploadSession

log = logging.getLogger("sensorvault.server.bulk")

DEFAULT_TICKET_SECONDS = 30.0  # an issued ticket must be used within this long
DEFAULT_IDLE_SECONDS = 60.0  # a connection silent this long is closed (kept for a resume)
# One recv_into buffer (HASH_BACKLOG + 1 of them per connection). 1 MiB: on the benchmark VM's
# ext4 disk, 4 MiB writes of a 200 MiB transfer cost 1-3 s of system CPU under writeback (50-100
# MiB/s) where 1 MiB writes cost 0.1 s (300-550 MiB/s); on tmpfs both sizes run alike.
DEFAULT_BUFFER_BYTES = 1 * MIB
FLUSH_WAIT_MS = 20  # a partly filled buffer is written when no byte arrives for this long
HELLO_SECONDS = 10.0  # TLS handshake and ticket must arrive within this long
DRAIN_SECONDS = 2.0  # after an error reply: how long the rest of a transfer is discarded
MAX_CONNECTIONS = 16
SWEEP_SECONDS = 1.0  # how often expired tickets are looked for while no connection comes
MAX_ENTRIES = 1024

ErrorCode = Callable[[Exception], str]  # exception -> grpc status code name
Rejected = Callable[[UploadSession, Exception], None]


@dataclass(slots=True, eq=False)
class _Entry:
    binding: TicketBinding
    session: UploadSession
    state: str = "issued"  # issued -> receiving -> received | failed
    done: threading.Event = field(default_factory=threading.Event)
    error: Exception | None = None
    touched_ns: int = 0


class _Cut(Exception):
    """The client's connection ended before all bytes arrived."""


def _drain(conn: socket.socket, seconds: float = DRAIN_SECONDS) -> None:
    """Half-closes and discards what the client still sends, for up to ``seconds`` (closing
    with unread bytes would reset the connection and could lose the reply just sent)."""
    with contextlib.suppress(OSError):
        conn.shutdown(socket.SHUT_WR)
        deadline = time.monotonic() + seconds
        conn.settimeout(seconds)
        sink = bytearray(1 << 20)
        while time.monotonic() < deadline and conn.recv_into(sink):
            pass


class BulkListener:
    """Accepts bulk connections for the sessions registered with :meth:`issue`."""

    def __init__(
        self,
        *,
        tls_cert: Path | None = None,
        tls_key: Path | None = None,
        ticket_seconds: float = DEFAULT_TICKET_SECONDS,
        idle_seconds: float = DEFAULT_IDLE_SECONDS,
        buffer_bytes: int = DEFAULT_BUFFER_BYTES,
        clock: Callable[[], int] = time.monotonic_ns,
        port: int = 0,
    ) -> None:
        if not 0 <= port <= 65535:
            raise UsageError(f"the bulk port must be 0..65535 (0: a free one), got {port}")
        self._want_port = port
        self._key = secrets.token_bytes(32)
        self._ticket_ns = int(ticket_seconds * 1e9)
        self._idle = idle_seconds
        self._buffer = buffer_bytes
        self._clock = clock
        self._ssl: ssl.SSLContext | None = None
        if (tls_cert is None) != (tls_key is None):
            raise UsageError("the bulk listener's TLS certificate and key go together")
        if tls_cert is not None and tls_key is not None:
            ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
            try:
                ctx.load_cert_chain(tls_cert, tls_key)
            except (OSError, ssl.SSLError) as err:
                raise UsageError(f"cannot load the TLS certificate {tls_cert}: {err}") from err
            self._ssl = ctx
        self._lock = threading.Lock()
        self._entries: dict[bytes, _Entry] = {}
        self._conns: set[socket.socket] = set()
        self._threads: set[threading.Thread] = set()
        self._sock: socket.socket | None = None
        self._accepter: threading.Thread | None = None
        self._closing = False
        self._code_of: ErrorCode = lambda _err: "INTERNAL"
        self._rejected: Rejected | None = None
        self.port = 0

    @property
    def tls(self) -> bool:
        return self._ssl is not None

    @property
    def ticket_seconds(self) -> float:
        return self._ticket_ns / 1e9

    def attach(self, code_of: ErrorCode, rejected: Rejected | None = None) -> None:
        """How errors are named to the client (status code names) and reported (the
        service's ``record_rejection``)."""
        self._code_of = code_of
        self._rejected = rejected

    # ------------------------------------------------------------ lifecycle

    async def start(self, host: str) -> None:
        """Binds ``host`` (the gRPC server's; ``[v6]`` brackets allowed) on the port asked
        for, or on a free one (port 0)."""
        bind_host = host[1:-1] if host.startswith("[") and host.endswith("]") else host
        try:
            sock = socket.create_server(
                (bind_host, self._want_port), family=self._family(bind_host)
            )
        except OSError as err:
            raise UsageError(f"cannot listen for bulk transfers on {host}: {err}") from err
        self._sock = sock
        self.port = sock.getsockname()[1]
        self._accepter = threading.Thread(
            target=self._accept_loop, name="sv-bulk-accept", daemon=True
        )
        self._accepter.start()

    @staticmethod
    def _family(host: str) -> socket.AddressFamily:
        return socket.AF_INET6 if ":" in host else socket.AF_INET

    async def stop(self) -> None:
        """Closes the port, cuts open connections, closes every registered session."""
        await asyncio.to_thread(self.close)

    def close(self) -> None:
        with self._lock:
            self._closing = True
            sock, self._sock = self._sock, None
            conns = list(self._conns)
        if sock is not None:
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_RDWR)  # wakes the accept() in its thread
            sock.close()
        for conn in conns:
            with contextlib.suppress(OSError):
                conn.shutdown(socket.SHUT_RDWR)
        if self._accepter is not None:
            self._accepter.join(timeout=5)
        with self._lock:
            threads = list(self._threads)
        for t in threads:
            t.join(timeout=5)
        with self._lock:
            entries = list(self._entries.values())
            self._entries.clear()
        for entry in entries:
            entry.session.close()
            entry.done.set()

    # ------------------------------------------------------------ tickets

    def issue(self, session: UploadSession) -> bytes:
        """Registers ``session`` (begun at its resume offset) under a new one-time ticket."""
        binding = TicketBinding(
            session.header.name,
            session.header.size,
            session.offset,
            self._clock() + self._ticket_ns,
        )
        ticket = make_ticket(self._key, secrets.token_bytes(16), binding)
        self._sweep()
        with self._lock:
            if self._closing:
                raise FailedPrecondition("the server is stopping")
            if len(self._entries) >= MAX_ENTRIES:
                raise FailedPrecondition("too many bulk transfers are open; try again")
            self._entries[ticket_id_of(ticket)] = _Entry(
                binding, session, touched_ns=self._clock()
            )
        return ticket

    def _claim(self, ticket: bytes) -> _Entry:
        """The entry a connection's ticket admits (once); TicketRefused otherwise."""
        ticket_id = ticket_id_of(ticket)
        with self._lock:
            entry = self._entries.get(ticket_id)
            if entry is None:
                raise TicketRefused("unknown bulk ticket (expired and removed, or never issued)")
            if entry.state != "issued":
                raise TicketRefused("the bulk ticket was already used")
            check_ticket(self._key, ticket, entry.binding, self._clock())
            entry.state = "receiving"
            entry.touched_ns = self._clock()
            return entry

    def finish(self, ticket: bytes, timeout: float = 30.0) -> UploadSession:
        """The session whose bytes all arrived with ``ticket`` (unregistered; the caller
        commits it). Raises the receiving error, or FailedPrecondition when they did not."""
        try:
            ticket_id = ticket_id_of(ticket)
        except BulkProtocolError as err:
            raise FailedPrecondition(str(err)) from None
        with self._lock:
            entry = self._entries.get(ticket_id)
        if entry is None:
            raise FailedPrecondition("unknown bulk ticket (expired, committed or never issued)")
        try:
            check_mac(self._key, ticket, entry.binding)  # a commit may come after the expiry
        except TicketRefused as err:
            raise FailedPrecondition(str(err)) from None
        if entry.state == "issued":
            raise FailedPrecondition("no bulk connection was made with this ticket")
        entry.done.wait(timeout)
        with self._lock:
            if self._entries.get(ticket_id) is entry:
                del self._entries[ticket_id]
        if entry.state != "received":
            if entry.error is not None:
                raise entry.error
            raise FailedPrecondition("the bulk transfer of this ticket did not complete")
        return entry.session

    def _sweep(self) -> None:
        """Closes the sessions of tickets never used in time, and of transfers received but
        not committed for the idle time (their bytes stay for a resume)."""
        now = self._clock()
        idle_ns = int(self._idle * 1e9)
        stale: list[_Entry] = []
        with self._lock:
            for key, entry in list(self._entries.items()):
                if (entry.state == "issued" and now >= entry.binding.expires_ns) or (
                    entry.state in ("received", "failed") and now - entry.touched_ns > idle_ns
                ):
                    stale.append(entry)
                    del self._entries[key]
        for entry in stale:
            entry.session.close()

    # ------------------------------------------------------------ connections

    def _accept_loop(self) -> None:
        sock = self._sock
        assert sock is not None
        sock.settimeout(SWEEP_SECONDS)
        while True:
            try:
                conn, _ = sock.accept()
            except TimeoutError:
                self._sweep()  # tickets never used, transfers never committed
                continue
            except OSError:
                return  # closed by stop()
            with self._lock:
                if self._closing or len(self._conns) >= MAX_CONNECTIONS:
                    refuse = True
                else:
                    refuse = False
                    self._conns.add(conn)
            if refuse:
                with contextlib.suppress(OSError):
                    conn.sendall(
                        encode_reply(Reply(False, "UNAVAILABLE", "too many bulk connections"))
                    )
                conn.close()
                continue
            t = threading.Thread(target=self._serve, args=(conn,), name="sv-bulk", daemon=True)
            with self._lock:
                self._threads.add(t)
            t.start()

    def _serve(self, raw: socket.socket) -> None:
        conn: socket.socket = raw
        try:
            raw.settimeout(min(self._idle, HELLO_SECONDS))
            raw.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            if self._ssl is not None:
                conn = self._ssl.wrap_socket(raw, server_side=True)
            try:
                length = parse_hello_head(read_exact(conn.recv, HELLO_HEAD.size))
                entry = self._claim(read_exact(conn.recv, length))
            except (BulkProtocolError, TicketRefused) as err:
                bad = isinstance(err, BulkProtocolError)
                code = "INVALID_ARGUMENT" if bad else "PERMISSION_DENIED"
                conn.sendall(encode_reply(Reply(False, code, str(err))))
                return
            conn.settimeout(self._idle)
            conn.sendall(encode_reply(Reply(True, message="accepted")))
            self._receive(conn, entry)
        except (OSError, ssl.SSLError) as err:
            log.info("bulk connection ended: %s", err)
        finally:
            with contextlib.suppress(OSError):
                conn.close()
            with self._lock:
                self._conns.discard(raw)
                self._threads.discard(threading.current_thread())

    def _receive(self, conn: socket.socket, entry: _Entry) -> None:
        session, binding = entry.session, entry.binding
        try:
            self._receive_into(conn, session, binding)
        except _Cut as err:
            entry.error = FailedPrecondition(str(err))
            self._settle(entry, "failed")
            return
        except (OSError, ssl.SSLError) as err:
            entry.error = FailedPrecondition(f"bulk connection failed: {err}")
            self._settle(entry, "failed")
            raise
        except ServerError as err:  # disk full, taken over by a newer session, ...
            entry.error = err
            self._settle(entry, "failed")
            if self._rejected is not None:
                self._rejected(session, err)
            conn.sendall(encode_reply(Reply(False, self._code_of(err), str(err))))
            _drain(conn)  # let a client still sending reach its read of the reply
            return
        except BaseException as err:
            entry.error = ServerError(f"bulk transfer failed: {err}")
            self._settle(entry, "failed")
            raise
        self._settle(entry, "received")
        conn.sendall(encode_reply(Reply(True, message="received")))

    def _settle(self, entry: _Entry, state: str) -> None:
        if state != "received":
            entry.session.close()  # what arrived stays in the partial file for a resume
        entry.state = state
        entry.touched_ns = self._clock()
        entry.done.set()

    def _receive_into(
        self, conn: socket.socket, session: UploadSession, binding: TicketBinding
    ) -> None:
        """Receives ``binding.length`` bytes into a ring of buffers, each written (and hashed
        in the session's thread) once full, or once the sender pauses. The ring holds one
        buffer more than the session may still be hashing, so none is refilled early."""
        ring = [memoryview(bytearray(self._buffer)) for _ in range(HASH_BACKLOG + 1)]
        poller = select.poll()
        poller.register(conn, select.POLLIN)
        pos, remaining, k = binding.offset, binding.length, 0
        while remaining:
            view = ring[k]
            want = min(len(view), remaining)
            filled = 0
            eof = False
            while filled < want:
                n = conn.recv_into(view[filled:want])
                if not n:
                    eof = True
                    break
                filled += n
                buffered = isinstance(conn, ssl.SSLSocket) and conn.pending() > 0
                paused = filled < want and not buffered
                if paused and not poller.poll(FLUSH_WAIT_MS):
                    break  # the sender paused: write what arrived
            if filled:
                session.write(pos, view[:filled], None)
                pos += filled
                remaining -= filled
                k = (k + 1) % len(ring)
            if eof and remaining:
                raise _Cut(
                    f"bulk connection closed at byte {pos} of {binding.size}; "
                    "the bytes received are kept for a resume"
                )
