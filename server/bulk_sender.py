"""The client side of a bulk handoff connection (blocking sockets; run it in a thread).

:func:`open_connection` connects to the server's bulk port (TLS when the server said so,
verified against the same CA as the gRPC channel), sends the ticket and waits for "accepted";
:func:`send_range` sends a byte range of the file (``socket.sendfile``: zero-copy on a plain
socket); :func:`read_reply` reads the server's verdict once every byte was sent. Framing is
in :mod:`server.bulk_protocol`. No gRPC here.
"""

from __future__ import annotations

import contextlib
import socket
import ssl
from pathlib import Path
from typing import BinaryIO

from server.bulk_protocol import (
    REPLY_HEAD,
    BulkProtocolError,
    Reply,
    decode_reply,
    encode_hello,
    parse_reply_head,
    read_exact,
)

CONNECT_TIMEOUT = 5.0
IO_TIMEOUT = 120.0  # a send or the final reply (the server writes what it received first)


class BulkRefused(Exception):
    """The server refused the connection's ticket (nothing was written)."""

    def __init__(self, reply: Reply) -> None:
        super().__init__(f"{reply.code}: {reply.message}")
        self.reply = reply


def read_reply(sock: socket.socket) -> Reply:
    """The server's next reply; BulkProtocolError when the connection ends before it."""
    ok, length = parse_reply_head(read_exact(sock.recv, REPLY_HEAD.size))
    text = read_exact(sock.recv, length)
    if len(text) != length:
        raise BulkProtocolError("the bulk connection closed inside the server's reply")
    return decode_reply(ok, text)


def tls_context(ca: Path) -> ssl.SSLContext:
    return ssl.create_default_context(cafile=str(ca))


def open_connection(
    host: str,
    port: int,
    ticket: bytes,
    *,
    tls: ssl.SSLContext | None = None,
    timeout: float = CONNECT_TIMEOUT,
) -> socket.socket:
    """A connection whose ticket the server accepted; OSError when it cannot be made,
    BulkRefused when the ticket is refused."""
    raw = socket.create_connection((host, port), timeout=timeout)
    sock: socket.socket = raw
    try:
        raw.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        if tls is not None:
            sock = tls.wrap_socket(raw, server_hostname=host)
        sock.sendall(encode_hello(ticket))
        reply = read_reply(sock)
        if not reply.ok:
            raise BulkRefused(reply)
        sock.settimeout(IO_TIMEOUT)
        return sock
    except BaseException:
        with contextlib.suppress(OSError):
            sock.close()
        raise


def send_range(sock: socket.socket, f: BinaryIO, offset: int, count: int) -> int:
    """Sends ``count`` bytes of ``f`` from ``offset``; the bytes sent (fewer: the file is
    shorter)."""
    if count <= 0:
        return 0
    sent = sock.sendfile(f, offset, count)  # plain: os.sendfile; TLS: reads and sends
    return int(sent)
