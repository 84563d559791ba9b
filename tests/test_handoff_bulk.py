"""Bulk handoff transfers: the file's bytes over a side TCP port negotiated over gRPC.

Pure parts first (tickets, framing, target parsing: no sockets), then real grpc.aio servers
with their bulk listener on 127.0.0.1: a bulk handoff is verified and served; a cut mid-
transfer resumes with only the rest and gives the identical file; bad, tampered, reused and
expired tickets are refused and never write; OpenBulk checks the header as Upload does; wrong
bytes fail at commit; the client falls back to the gRPC data path when the server offers no
bulk port or it cannot be reached; old clients still work; TLS; the listener closes with the
server; the CLI's --no-bulk switches.
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
import socket
import subprocess
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import blake3
import grpc
import pytest

from server import app, bulk_sender
from server.api.v1 import handoff_pb2, handoff_pb2_grpc
from server.auth import TOKEN_ENV, TokenInterceptor, server_credentials
from server.bulk_listener import BulkListener
from server.bulk_protocol import (
    HELLO_HEAD,
    MAGIC,
    TICKET_BYTES,
    BulkProtocolError,
    Reply,
    TicketBinding,
    TicketRefused,
    check_ticket,
    decode_reply,
    encode_hello,
    encode_reply,
    make_ticket,
    parse_hello_head,
    parse_reply_head,
    read_exact,
    ticket_id_of,
)
from server.grpc_handoff import handoff_services
from server.handoff_client import HandoffClient, HandoffFailed, target_host
from server.vault import Vault
from tests.test_handoff import (
    CHUNK,
    FAST,
    Server,
    _md,
    make_cert,
    parts,
    run,
    serving,
    write_project,
)

KEY = b"k" * 32


@pytest.fixture()
def recording(tmp_path: Path) -> Path:
    robot = tmp_path / "robot"
    robot.mkdir()
    return write_project(robot)


@pytest.fixture()
def data(tmp_path: Path) -> Path:
    d = tmp_path / "data"
    d.mkdir()
    return d


# ---------------------------------------------------------------- pure: tickets, framing


def test_ticket_admits_only_its_upload_until_it_expires() -> None:
    binding = TicketBinding("a.h5", 1000, 200, expires_ns=5_000)
    ticket = make_ticket(KEY, b"i" * 16, binding)
    assert len(ticket) == TICKET_BYTES and ticket_id_of(ticket) == b"i" * 16
    check_ticket(KEY, ticket, binding, now_ns=4_999)
    for other in (
        TicketBinding("b.h5", 1000, 200, 5_000),
        TicketBinding("a.h5", 1001, 200, 5_000),
        TicketBinding("a.h5", 1000, 0, 5_000),
        TicketBinding("a.h5", 1000, 200, 6_000),
    ):
        with pytest.raises(TicketRefused, match="does not match"):
            check_ticket(KEY, ticket, other, now_ns=0)
    with pytest.raises(TicketRefused, match="does not match"):
        check_ticket(b"x" * 32, ticket, binding, now_ns=0)  # another server's key
    tampered = ticket[:-1] + bytes([ticket[-1] ^ 1])
    with pytest.raises(TicketRefused, match="does not match"):
        check_ticket(KEY, tampered, binding, now_ns=0)
    with pytest.raises(TicketRefused, match="expired"):
        check_ticket(KEY, ticket, binding, now_ns=5_000)
    with pytest.raises(BulkProtocolError):
        ticket_id_of(ticket[:-1])
    with pytest.raises(ValueError):
        make_ticket(KEY, b"short", binding)
    assert binding.length == 800


def test_hello_and_reply_framing() -> None:
    ticket = make_ticket(KEY, b"j" * 16, TicketBinding("a.h5", 10, 0, 1))
    hello = encode_hello(ticket)
    assert hello[:4] == MAGIC and hello[HELLO_HEAD.size :] == ticket
    assert parse_hello_head(hello[: HELLO_HEAD.size]) == TICKET_BYTES
    with pytest.raises(BulkProtocolError, match="magic"):
        parse_hello_head(b"HTTP/1"[: HELLO_HEAD.size])
    with pytest.raises(BulkProtocolError, match="bytes"):
        parse_hello_head(encode_hello(b"x" * 5)[: HELLO_HEAD.size])
    with pytest.raises(BulkProtocolError, match="closed"):
        parse_hello_head(hello[:3])

    for reply in (Reply(True, "", "received"), Reply(False, "DATA_LOSS", "bad\nbytes ü")):
        raw = encode_reply(reply)
        ok, length = parse_reply_head(raw[:5])
        assert decode_reply(ok, raw[5 : 5 + length]) == reply
        assert len(raw) == 5 + length
    with pytest.raises(BulkProtocolError, match="status"):
        parse_reply_head(b"\x07\x00\x00\x00\x00")
    with pytest.raises(BulkProtocolError, match="too long"):
        parse_reply_head(b"\x00\xff\xff\xff\xff")
    with pytest.raises(BulkProtocolError, match="closed"):
        parse_reply_head(b"\x00\x00")
    with pytest.raises(BulkProtocolError, match="UTF-8"):
        decode_reply(False, b"\xff\xfe")


def test_target_host() -> None:
    assert target_host("127.0.0.1:9090") == "127.0.0.1"
    assert target_host("[::1]:9090") == "::1"
    assert target_host("robot-base.local:1") == "robot-base.local"
    assert target_host("dns:///base:9090") is None
    assert target_host("unix:/tmp/sock") is None
    assert target_host("no-port") is None


# ---------------------------------------------------------------- helpers (real sockets)


def blake3_hex(blob: bytes) -> str:
    return blake3.blake3(blob).hexdigest()


def header_of(path: Path, offset: int = 0) -> handoff_pb2.UploadHeader:
    blob = path.read_bytes()
    return handoff_pb2.UploadHeader(
        name=path.name,
        size=len(blob),
        digest_algorithm="blake3",
        resume_digest=blake3_hex(blob[:offset]) if offset else "",
    )


async def open_bulk(
    address: str, header: handoff_pb2.UploadHeader, offset: int = 0, token: str | None = None
) -> handoff_pb2.BulkOpenResponse:
    async with grpc.aio.insecure_channel(address) as ch:
        return await handoff_pb2_grpc.HandoffServiceStub(ch).OpenBulk(
            handoff_pb2.BulkOpenRequest(header=header, offset=offset), metadata=_md(token)
        )


async def commit_bulk(
    address: str, ticket: bytes, digest: str, token: str | None = None
) -> handoff_pb2.UploadResponse:
    async with grpc.aio.insecure_channel(address) as ch:
        return await handoff_pb2_grpc.HandoffServiceStub(ch).CommitBulk(
            handoff_pb2.BulkCommitRequest(ticket=ticket, digest=digest), metadata=_md(token)
        )


def send_raw(port: int, ticket: bytes, payload: bytes, close_early: bool = False) -> Reply | None:
    """Connects with ``ticket``, sends ``payload``; the server's final reply (None when
    ``close_early``: the connection is closed after the payload instead)."""
    sock = bulk_sender.open_connection("127.0.0.1", port, ticket)
    try:
        sock.sendall(payload)
        if close_early:
            return None
        return bulk_sender.read_reply(sock)
    finally:
        sock.close()


def refusal(port: int, hello: bytes) -> Reply:
    """The reply to a connection that sends ``hello`` (raw bytes)."""
    with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
        s.sendall(hello)
        return bulk_sender.read_reply(s)


async def held(srv: Server, path: Path) -> int:
    return await srv.held("", path.stat().st_size, path.name)


def bulk_port(srv: Server) -> int:
    assert srv.running is not None and srv.running.listeners
    listener = srv.running.listeners[0]
    assert isinstance(listener, BulkListener)
    return listener.port


# ---------------------------------------------------------------- the bulk path


@pytest.mark.parametrize("digest", ["auto", "sha256"])
def test_bulk_handoff_is_verified_placed_and_served(
    recording: Path, data: Path, digest: str
) -> None:
    async def main() -> None:
        async with serving(data) as srv:
            seen: list[int] = []
            client = HandoffClient(srv.address, chunk_size=CHUNK, backoff=FAST, digest=digest)
            out = await client.handoff(recording, progress=lambda done, _t: seen.append(done))
            size = recording.stat().st_size
            assert out.transport == "bulk"
            assert out.digest_algorithm == ("blake3" if digest == "auto" else "sha256")
            assert out.bytes_sent == size and seen[-1] == size and seen == sorted(seen)
            assert out.summary is not None and out.summary.image_count == 6
            assert [p.uuid for p in await srv.projects()] == [out.project_uuid]
            assert (data / recording.name).read_bytes() == recording.read_bytes()
            assert parts(data) == []
            again = await client.handoff(recording)  # the same file: one project
            assert again.already_present and again.bytes_sent == 0

    run(main)


@pytest.mark.parametrize("digest", ["auto", "sha256"])
def test_bulk_cut_mid_transfer_resumes_with_only_the_rest(
    recording: Path, data: Path, digest: str
) -> None:
    size = recording.stat().st_size

    class Cut(Exception):
        pass

    async def main() -> None:
        async with serving(data) as srv:

            async def cut_after_three(offset: int, index: int) -> None:
                if index == 3:
                    while await held(srv, recording) < offset:
                        await asyncio.sleep(0.01)
                    raise Cut  # the client dies: its bulk connection closes

            client = HandoffClient(srv.address, chunk_size=CHUNK, backoff=FAST, digest=digest)
            with pytest.raises(Cut):
                await client.handoff(recording, chunk_hook=cut_after_three)
            assert client.bulk and not client._bulk_unsupported
            for _ in range(200):  # the server sees the end of the connection
                if await held(srv, recording) == 3 * CHUNK:
                    break
                await asyncio.sleep(0.01)
            assert await held(srv, recording) == 3 * CHUNK
            assert await srv.projects() == [] and not (data / recording.name).exists()

            out = await HandoffClient(srv.address, chunk_size=CHUNK, digest=digest).handoff(
                recording
            )
            assert out.transport == "bulk"
            assert [(a.offset, a.sent) for a in out.attempts] == [(3 * CHUNK, size - 3 * CHUNK)]
            assert [p.uuid for p in await srv.projects()] == [out.project_uuid]
            assert (data / recording.name).read_bytes() == recording.read_bytes()
            assert parts(data) == []

    run(main)


def test_bad_tampered_reused_and_expired_tickets_are_refused_and_never_write(
    recording: Path, data: Path
) -> None:
    blob = recording.read_bytes()

    async def main() -> None:
        async with serving(data) as srv:
            port = bulk_port(srv)
            opened = await open_bulk(srv.address, header_of(recording))
            assert opened.port == port and len(opened.ticket) == TICKET_BYTES
            assert opened.expires_in_seconds > 0 and not opened.tls
            ticket = bytes(opened.ticket)
            tampered = ticket[:-1] + bytes([ticket[-1] ^ 1])
            unknown = bytes(16) + ticket[16:]
            for bad in (tampered, unknown):
                with pytest.raises(bulk_sender.BulkRefused) as info:
                    await asyncio.to_thread(send_raw, port, bad, blob)
                assert info.value.reply.code == "PERMISSION_DENIED"
            assert await held(srv, recording) == 0  # nothing written
            short = await asyncio.to_thread(refusal, port, encode_hello(b"t" * 10))
            assert (short.ok, short.code) == (False, "INVALID_ARGUMENT")
            garbage = await asyncio.to_thread(refusal, port, b"GET / HTTP/1.1\r\n\r\n")
            assert (garbage.ok, garbage.code) == (False, "INVALID_ARGUMENT")
            assert "magic" in garbage.message

            reply = await asyncio.to_thread(send_raw, port, ticket, blob)
            assert reply is not None and reply.ok
            with pytest.raises(bulk_sender.BulkRefused, match="already used"):
                await asyncio.to_thread(send_raw, port, ticket, b"x" * len(blob))
            resp = await commit_bulk(srv.address, ticket, blake3_hex(blob))
            assert resp.project.uuid == recording.stem and not resp.already_present
            with pytest.raises(grpc.aio.AioRpcError) as err:  # one commit per ticket
                await commit_bulk(srv.address, ticket, blake3_hex(blob))
            assert err.value.code() is grpc.StatusCode.FAILED_PRECONDITION
            assert (data / recording.name).read_bytes() == blob

    run(main)


def test_expired_ticket_is_refused_and_its_session_closed(recording: Path, data: Path) -> None:
    blob = recording.read_bytes()

    async def main() -> None:
        vault, _ = await asyncio.to_thread(Vault.open, data)
        bulk = BulkListener(ticket_seconds=0.0)
        running = await app.start(
            vault,
            "127.0.0.1:0",
            interceptors=[TokenInterceptor(None)],
            extra_services=[handoff_services(bulk=bulk)],
            listeners=[bulk],
        )
        try:
            opened = await open_bulk(running.address, header_of(recording))
            with pytest.raises(bulk_sender.BulkRefused, match="expired") as info:
                await asyncio.to_thread(send_raw, bulk.port, bytes(opened.ticket), blob)
            assert info.value.reply.code == "PERMISSION_DENIED"
            with pytest.raises(grpc.aio.AioRpcError) as err:
                await commit_bulk(running.address, bytes(opened.ticket), blake3_hex(blob))
            assert err.value.code() is grpc.StatusCode.FAILED_PRECONDITION
            assert [p.stat().st_size for p in parts(data)] == [0]
            assert not (data / recording.name).exists()
            # the client gets a fresh ticket each attempt; with no time to use it, it
            # streams over gRPC instead
            out = await HandoffClient(running.address, chunk_size=CHUNK).handoff(recording)
            assert out.transport == "grpc"
            assert (data / recording.name).read_bytes() == blob
        finally:
            await running.stop(0)

    run(main)


def test_open_bulk_checks_the_header_and_token_like_upload(recording: Path, data: Path) -> None:
    async def main() -> None:
        async with serving(data, token="tok", max_upload=1 << 16) as srv:
            size = recording.stat().st_size
            cases = [
                (handoff_pb2.UploadHeader(name="../x.h5", size=10), 0, "INVALID_ARGUMENT"),
                (handoff_pb2.UploadHeader(name=recording.name, size=size), 0,
                 "RESOURCE_EXHAUSTED"),
                (handoff_pb2.UploadHeader(name=recording.name, size=100), 50,
                 "FAILED_PRECONDITION"),
                (handoff_pb2.UploadHeader(name=recording.name, size=100, digest_algorithm="md5"),
                 0, "INVALID_ARGUMENT"),
            ]  # fmt: skip
            for header, offset, want in cases:
                with pytest.raises(grpc.aio.AioRpcError) as info:
                    await open_bulk(srv.address, header, offset, token="tok")
                assert info.value.code().name == want, (header, info.value.details())
            with pytest.raises(grpc.aio.AioRpcError) as info:
                await open_bulk(srv.address, handoff_pb2.UploadHeader(name=recording.name,
                                                                      size=100))
            assert info.value.code() is grpc.StatusCode.UNAUTHENTICATED
            with pytest.raises(grpc.aio.AioRpcError) as info:
                await commit_bulk(srv.address, b"t" * TICKET_BYTES, "0" * 64)
            assert info.value.code() is grpc.StatusCode.UNAUTHENTICATED
            assert parts(data) == []  # refused before anything was written

    run(main)


def test_wrong_bytes_fail_at_commit_and_a_short_transfer_is_kept_for_resume(
    recording: Path, data: Path
) -> None:
    blob = recording.read_bytes()
    bad = bytearray(blob)
    bad[len(bad) // 2] ^= 0xFF

    async def main() -> None:
        async with serving(data) as srv:
            port = bulk_port(srv)
            opened = await open_bulk(srv.address, header_of(recording))
            reply = await asyncio.to_thread(send_raw, port, bytes(opened.ticket), bytes(bad))
            assert reply is not None and reply.ok  # bytes arrived; the digest decides
            with pytest.raises(grpc.aio.AioRpcError) as info:
                await commit_bulk(srv.address, bytes(opened.ticket), blake3_hex(blob))
            assert info.value.code() is grpc.StatusCode.DATA_LOSS
            assert await srv.projects() == [] and parts(data) == []

            half = len(blob) // 2
            opened = await open_bulk(srv.address, header_of(recording))
            await asyncio.to_thread(
                send_raw, port, bytes(opened.ticket), blob[:half], close_early=True
            )
            with pytest.raises(grpc.aio.AioRpcError) as info:
                await commit_bulk(srv.address, bytes(opened.ticket), blake3_hex(blob))
            assert info.value.code() is grpc.StatusCode.FAILED_PRECONDITION
            assert "closed at byte" in (info.value.details() or "")
            assert await held(srv, recording) == half
            opened = await open_bulk(srv.address, header_of(recording, half), half)
            reply = await asyncio.to_thread(send_raw, port, bytes(opened.ticket), blob[half:])
            assert reply is not None and reply.ok
            resp = await commit_bulk(srv.address, bytes(opened.ticket), blake3_hex(blob))
            assert resp.received_bytes == len(blob) - half
            assert (data / recording.name).read_bytes() == blob

    run(main)


def test_client_falls_back_to_grpc_when_bulk_is_not_offered_or_unreachable(
    recording: Path, data: Path, tmp_path: Path
) -> None:
    blob = recording.read_bytes()

    async def main() -> None:
        async with serving(data, bulk=False) as srv:  # an older server, or serve --no-bulk
            with pytest.raises(grpc.aio.AioRpcError) as info:
                await open_bulk(srv.address, header_of(recording))
            assert info.value.code() is grpc.StatusCode.UNIMPLEMENTED
            client = HandoffClient(srv.address, chunk_size=CHUNK)
            out = await client.handoff(recording)
            assert out.transport == "grpc" and client._bulk_unsupported
            assert (data / recording.name).read_bytes() == blob

        other = tmp_path / "other"
        other.mkdir()
        async with serving(other) as srv:
            listener = srv.running.listeners[0] if srv.running else None
            assert isinstance(listener, BulkListener)
            with socket.socket() as s:  # a port where nothing listens (e.g. a firewall)
                s.bind(("127.0.0.1", 0))
                listener.port = s.getsockname()[1]
            client = HandoffClient(srv.address, chunk_size=CHUNK)
            out = await client.handoff(recording)
            assert out.transport == "grpc" and out.bytes_sent == len(blob)
            assert (other / recording.name).read_bytes() == blob
            assert client._bulk_retry_at > 0  # not tried again at once for the next file

    run(main)


def test_old_client_against_a_bulk_server(recording: Path, data: Path) -> None:
    async def main() -> None:
        async with serving(data) as srv:
            out = await HandoffClient(
                srv.address, chunk_size=CHUNK, bulk=False, digest="sha256"
            ).handoff(recording)
            assert out.transport == "grpc" and out.digest_algorithm == "sha256"
            assert (data / recording.name).read_bytes() == recording.read_bytes()

    run(main)


def test_listener_closes_with_the_server_and_keeps_what_arrived(
    recording: Path, data: Path
) -> None:
    blob = recording.read_bytes()

    async def main() -> None:
        srv = await Server(data).start()
        port = bulk_port(srv)
        opened = await open_bulk(srv.address, header_of(recording))
        sock = await asyncio.to_thread(
            bulk_sender.open_connection, "127.0.0.1", port, bytes(opened.ticket)
        )
        try:
            await asyncio.to_thread(sock.sendall, blob[: 2 * CHUNK])
            for _ in range(200):
                if await held(srv, recording) == 2 * CHUNK:
                    break
                await asyncio.sleep(0.01)
            await srv.stop()
            with pytest.raises(OSError):
                await asyncio.to_thread(socket.create_connection, ("127.0.0.1", port), 2)
            reply = await asyncio.to_thread(
                lambda: sock.recv(1)
            )  # the server cut the connection
            assert reply == b""
        finally:
            sock.close()
        assert [p.stat().st_size for p in parts(data)] == [2 * CHUNK]
        assert not (data / recording.name).exists()
        async with serving(data) as again:  # a later handoff resumes from there
            out = await HandoffClient(again.address, chunk_size=CHUNK).handoff(recording)
            assert out.transport == "bulk" and out.attempts[0].offset == 2 * CHUNK
            assert (data / recording.name).read_bytes() == blob

    run(main)


def test_tls_bulk_transfer(recording: Path, data: Path, tmp_path: Path) -> None:
    cert, key = make_cert(tmp_path)

    async def main() -> None:
        vault, _ = await asyncio.to_thread(Vault.open, data)
        bulk = BulkListener(tls_cert=cert, tls_key=key)
        running = await app.start(
            vault,
            "127.0.0.1:0",
            interceptors=[TokenInterceptor("t")],
            extra_services=[handoff_services(bulk=bulk)],
            credentials=server_credentials(cert, key),
            listeners=[bulk],
        )
        try:
            with pytest.raises(OSError):  # the bulk port speaks TLS only
                await asyncio.to_thread(
                    bulk_sender.open_connection, "127.0.0.1", bulk.port, b"t" * TICKET_BYTES
                )
            client = HandoffClient(running.address, token="t", chunk_size=CHUNK, tls_ca=cert)
            out = await client.handoff(recording)
            assert out.transport == "bulk" and out.bytes_sent == recording.stat().st_size
            assert (data / recording.name).read_bytes() == recording.read_bytes()
            with pytest.raises(HandoffFailed) as info:  # the token still guards the control
                await HandoffClient(running.address, chunk_size=CHUNK, tls_ca=cert).handoff(
                    recording
                )
            assert info.value.code is grpc.StatusCode.UNAUTHENTICATED
        finally:
            await running.stop(0)

    run(main)


# ---------------------------------------------------------------- CLI switches


@contextmanager
def serve_process(data: Path, *extra: str) -> Iterator[str]:
    cmd = ["sensorvault", "serve", "--data", str(data), "--listen", "127.0.0.1:0", "--json-ready"]
    env = {k: v for k, v in os.environ.items() if k != TOKEN_ENV}
    proc = subprocess.Popen([*cmd, *extra], stdout=subprocess.PIPE, text=True, env=env)
    try:
        assert proc.stdout is not None
        yield json.loads(proc.stdout.readline())["address"]
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def test_cli_bulk_by_default_and_no_bulk_switches(tmp_path: Path) -> None:
    robot = tmp_path / "robot"
    robot.mkdir()
    files = [write_project(robot, seed=s) for s in (1, 2, 3)]
    env = {k: v for k, v in os.environ.items() if k != TOKEN_ENV}

    def handoff(address: str, path: Path, *extra: str) -> str:
        res = subprocess.run(
            ["sensorvault", "handoff", str(path), "--server", address, "--json", *extra],
            capture_output=True, text=True, env=env, timeout=120,
        )  # fmt: skip
        assert res.returncode == 0, res.stderr
        return str(json.loads(res.stdout)["handoffs"][0]["transport"])

    for i, (serve_args, client_args, want) in enumerate(
        [((), (), "bulk"), (("--no-bulk",), (), "grpc"), ((), ("--no-bulk",), "grpc")]
    ):
        folder = tmp_path / f"data{i}"
        folder.mkdir()
        with serve_process(folder, *serve_args) as address:
            assert handoff(address, files[i], *client_args) == want
        assert (folder / files[i].name).read_bytes() == files[i].read_bytes()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_serve_bulk_port_is_the_one_asked_for_and_bad_ports_are_refused(tmp_path: Path) -> None:
    robot = tmp_path / "robot"
    robot.mkdir()
    path = write_project(robot)
    env = {k: v for k, v in os.environ.items() if k != TOKEN_ENV}
    port = _free_port()
    folder = tmp_path / "data"
    folder.mkdir()
    with serve_process(folder, "--bulk-port", str(port)) as address:
        with socket.create_connection(("127.0.0.1", port), timeout=5):
            pass  # the bulk listener is on the asked port (a connection without a ticket)
        res = subprocess.run(
            ["sensorvault", "handoff", str(path), "--server", address, "--json"],
            capture_output=True, text=True, env=env, timeout=120,
        )  # fmt: skip
        assert res.returncode == 0, res.stderr
        assert json.loads(res.stdout)["handoffs"][0]["transport"] == "bulk"
    assert (folder / path.name).read_bytes() == path.read_bytes()

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        busy = str(taken.getsockname()[1])
        for bad, why in (("70000", "0..65535"), ("-1", "0..65535"), (busy, "cannot listen")):
            res = subprocess.run(
                ["sensorvault", "serve", "--data", str(folder), "--listen", "127.0.0.1:0",
                 "--bulk-port", bad],
                capture_output=True, text=True, env=env, timeout=60,
            )  # fmt: skip
            assert res.returncode != 0 and why in res.stderr, (bad, res.stderr)
            assert len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert (folder / path.name).read_bytes() == path.read_bytes()  # nothing was changed


def test_read_exact_joins_short_reads_and_stops_at_the_end_of_the_stream() -> None:
    def reader(pieces: list[bytes]) -> Callable[[int], bytes]:
        def recv(n: int) -> bytes:
            assert n > 0
            return pieces.pop(0)[:n] if pieces else b""

        return recv

    assert read_exact(reader([b"ab", b"c", b"defg"]), 5) == b"abcde"
    assert read_exact(reader([b"ab", b""]), 5) == b"ab"  # closed early: the caller sees 2
    assert read_exact(reader([]), 0) == b""
