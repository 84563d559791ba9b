"""The bulk handoff's side-connection protocol: tickets and framing (pure, no sockets).

A bulk transfer moves a handoff's file bytes over a plain TCP (or TLS) connection beside the
gRPC control (``OpenBulk`` / ``CommitBulk`` in ``handoff.proto``). On that connection::

    client -> server   HELLO  = MAGIC (4 bytes) | ticket length (u16, big endian) | ticket
    server -> client   REPLY  = accepted (or refused: then the server closes)
    client -> server   the file's bytes from the ticket's offset to the end, nothing else
    server -> client   REPLY  = received (all bytes hashed and written) or the error

    REPLY = status (1 byte: 0 ok, 1 error) | text length (u32, big endian) | UTF-8 text
            (an error's text: "<grpc status code name>\\n<message>")

A ticket is ``id (16 random bytes) | mac (32 bytes)`` with ``mac = HMAC-SHA256(server key,
id | name | size | offset | expiry)``: the server keeps one entry per id and accepts a ticket
once, before its expiry, and only when its mac matches the upload the entry was opened for.
"""

from __future__ import annotations

import hashlib
import hmac
import struct
from collections.abc import Callable
from dataclasses import dataclass

MAGIC = b"SVB1"
TICKET_ID_BYTES = 16
TICKET_MAC_BYTES = 32
TICKET_BYTES = TICKET_ID_BYTES + TICKET_MAC_BYTES
HELLO_HEAD = struct.Struct(">4sH")  # magic, ticket length
REPLY_HEAD = struct.Struct(">BI")  # status, text length
MAX_REPLY_TEXT = 64 * 1024
STATUS_OK, STATUS_ERROR = 0, 1


class BulkProtocolError(ValueError):
    """Bytes that are not this protocol (a wrong magic, a malformed ticket or reply)."""


class TicketRefused(Exception):
    """A ticket that does not admit its connection (unknown, used, expired, not this upload)."""


@dataclass(frozen=True, slots=True)
class TicketBinding:
    """What a ticket admits: the bytes ``offset..size`` of the upload ``name``, until
    ``expires_ns`` (time.monotonic_ns of the server)."""

    name: str
    size: int
    offset: int
    expires_ns: int

    @property
    def length(self) -> int:
        return self.size - self.offset


def _mac(key: bytes, ticket_id: bytes, binding: TicketBinding) -> bytes:
    name = binding.name.encode()
    message = b"".join(
        (
            ticket_id,
            struct.pack(">I", len(name)),
            name,
            struct.pack(">QQq", binding.size, binding.offset, binding.expires_ns),
        )
    )
    return hmac.new(key, message, hashlib.sha256).digest()


def make_ticket(key: bytes, ticket_id: bytes, binding: TicketBinding) -> bytes:
    if len(ticket_id) != TICKET_ID_BYTES:
        raise ValueError(f"a ticket id has {TICKET_ID_BYTES} bytes, got {len(ticket_id)}")
    return ticket_id + _mac(key, ticket_id, binding)


def ticket_id_of(ticket: bytes) -> bytes:
    """The id part of a ticket; BulkProtocolError when it is not a ticket's length."""
    if len(ticket) != TICKET_BYTES:
        raise BulkProtocolError(f"a bulk ticket has {TICKET_BYTES} bytes, got {len(ticket)}")
    return bytes(ticket[:TICKET_ID_BYTES])


def check_mac(key: bytes, ticket: bytes, binding: TicketBinding) -> None:
    """Raises TicketRefused unless ``ticket`` was made for ``binding`` (expired or not)."""
    ticket_id = ticket_id_of(ticket)
    if not hmac.compare_digest(bytes(ticket[TICKET_ID_BYTES:]), _mac(key, ticket_id, binding)):
        raise TicketRefused("the bulk ticket does not match its upload")


def check_ticket(key: bytes, ticket: bytes, binding: TicketBinding, now_ns: int) -> None:
    """Raises TicketRefused unless ``ticket`` was made for ``binding`` and has not expired."""
    check_mac(key, ticket, binding)
    if now_ns >= binding.expires_ns:
        raise TicketRefused("the bulk ticket expired")


def encode_hello(ticket: bytes) -> bytes:
    return HELLO_HEAD.pack(MAGIC, len(ticket)) + bytes(ticket)


def parse_hello_head(head: bytes) -> int:
    """The ticket length announced by the first :data:`HELLO_HEAD` bytes of a connection."""
    if len(head) != HELLO_HEAD.size:
        raise BulkProtocolError("connection closed before the bulk hello")
    magic, length = HELLO_HEAD.unpack(head)
    if magic != MAGIC:
        raise BulkProtocolError("not a sensorvault bulk connection (wrong magic)")
    if length != TICKET_BYTES:
        raise BulkProtocolError(f"a bulk ticket has {TICKET_BYTES} bytes, got {length}")
    return int(length)


@dataclass(frozen=True, slots=True)
class Reply:
    ok: bool
    code: str = ""  # a grpc status code name for an error, e.g. "RESOURCE_EXHAUSTED"
    message: str = ""


def encode_reply(reply: Reply) -> bytes:
    text = (reply.message if reply.ok else f"{reply.code}\n{reply.message}").encode()
    text = text[:MAX_REPLY_TEXT]
    return REPLY_HEAD.pack(STATUS_OK if reply.ok else STATUS_ERROR, len(text)) + text


def parse_reply_head(head: bytes) -> tuple[bool, int]:
    """(ok, text length) from the first :data:`REPLY_HEAD` bytes of a reply."""
    if len(head) != REPLY_HEAD.size:
        raise BulkProtocolError("the bulk connection closed before the server's reply")
    status, length = REPLY_HEAD.unpack(head)
    if status not in (STATUS_OK, STATUS_ERROR):
        raise BulkProtocolError(f"unknown bulk reply status {status}")
    if length > MAX_REPLY_TEXT:
        raise BulkProtocolError(f"bulk reply text of {length} bytes is too long")
    return status == STATUS_OK, int(length)


def decode_reply(ok: bool, text: bytes) -> Reply:
    try:
        decoded = text.decode()
    except UnicodeDecodeError as err:
        raise BulkProtocolError("bulk reply text is not UTF-8") from err
    if ok:
        return Reply(True, "", decoded)
    code, _, message = decoded.partition("\n")
    return Reply(False, code, message)


def read_exact(recv: Callable[[int], bytes], n: int) -> bytes:
    """Up to ``n`` bytes from ``recv`` (a socket's ``recv``), fewer only when it reports the
    end of the stream (an empty read): the caller checks the length."""
    out = bytearray()
    while len(out) < n:
        part = recv(n - len(out))
        if not part:
            break
        out += part
    return bytes(out)
