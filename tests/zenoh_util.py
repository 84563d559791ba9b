"""Helpers for tests that run Zenoh: free loopback ports and peer configs (multicast off)."""

from __future__ import annotations

import socket
import subprocess
import sys
import time
from collections.abc import Callable, Sequence

from recorder.zenoh_session import ZenohConfig

LOOPBACK = "127.0.0.1"


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((LOOPBACK, 0))
        return int(s.getsockname()[1])


def loopback_endpoint(port: int | None = None) -> str:
    return f"tcp/{LOOPBACK}:{port if port is not None else free_port()}"


def peer_config(
    listen: Sequence[str] | None = None, connect: Sequence[str] | None = None
) -> ZenohConfig:
    """Peer mode, only the given loopback endpoints, multicast and gossip scouting off."""
    for ep in (*(listen or ()), *(connect or ())):
        assert f"/{LOOPBACK}:" in ep, f"tests must stay on loopback, got {ep}"
    return ZenohConfig(
        mode="peer",
        listen=tuple(listen or ()),
        connect=tuple(connect or ()),
        multicast_scouting=False,
        gossip_scouting=False,
    )


def wait_until(
    predicate: Callable[[], bool], timeout_s: float = 10.0, step_s: float = 0.02
) -> bool:
    """Poll ``predicate`` until it holds; False when it still does not after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while True:
        if predicate():
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(step_s)


def sensorvault(*args: str, **kwargs: object) -> subprocess.Popen[str]:
    """Start ``sensorvault <args>`` as a subprocess (the test must stop it)."""
    return subprocess.Popen(
        [sys.executable, "-m", "recorder.cli", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        **kwargs,  # type: ignore[call-overload]
    )


def stop_process(proc: subprocess.Popen[str], timeout_s: float = 10.0) -> tuple[str, str]:
    """Terminate (then kill) a subprocess if still running; returns its stdout and stderr."""
    if proc.poll() is None:
        proc.terminate()
    try:
        return proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.communicate()
