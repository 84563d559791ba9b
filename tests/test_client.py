"""Client streams do not hang on a peer that accepts TCP but never speaks gRPC."""

from __future__ import annotations

import contextlib
import socket
import subprocess
import sys
import threading
from collections.abc import Iterator

import pytest

from server.client import Client, RemoteError
from server.query import Query


@contextlib.contextmanager
def silent_listener() -> Iterator[int]:
    """A loopback TCP port that accepts connections and never sends a byte."""
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen()
    accepted: list[socket.socket] = []
    stop = threading.Event()

    def accept() -> None:
        server.settimeout(0.1)
        while not stop.is_set():
            with contextlib.suppress(TimeoutError, OSError):
                accepted.append(server.accept()[0])

    thread = threading.Thread(target=accept, daemon=True)
    thread.start()
    try:
        yield server.getsockname()[1]
    finally:
        stop.set()
        thread.join()
        for conn in accepted:
            conn.close()
        server.close()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_query_against_a_silent_peer_fails_instead_of_hanging() -> None:
    with silent_listener() as port, Client(f"127.0.0.1:{port}", timeout=1.0) as client:
        with pytest.raises(RemoteError) as info:
            list(client.query(Query()))
        assert info.value.code == "DEADLINE_EXCEEDED"
        assert "accepted no gRPC connection" in info.value.details
        with pytest.raises(RemoteError) as info:
            client.transform_samples("00000000-0000-4000-8000-000000000000", all_frames=True)
        assert info.value.code == "DEADLINE_EXCEEDED"


def test_query_against_a_closed_port_is_unavailable() -> None:
    with Client(f"127.0.0.1:{free_port()}", timeout=30.0) as client, pytest.raises(
        RemoteError
    ) as info:
        list(client.query(Query()))
    assert info.value.code == "UNAVAILABLE"


def test_query_command_against_a_silent_peer_is_one_line() -> None:
    with silent_listener() as port:
        proc = subprocess.run(
            [sys.executable, "-m", "recorder.cli", "query", "--server", f"127.0.0.1:{port}",
             "--connect-timeout", "1"],
            capture_output=True, text=True, timeout=60,
        )
    assert proc.returncode == 1, proc.stderr
    assert proc.stderr.strip().splitlines() == [
        f"sensorvault query: error: DEADLINE_EXCEEDED: 127.0.0.1:{port} accepted no gRPC "
        "connection within 1.0 s (is it a sensorvault server?)"
    ]
