"""The grpc.aio server: sensorvault services, standard health checking and reflection.

:func:`start` binds and starts a server around a :class:`server.vault.Vault`;
:func:`serve` loads a data folder, starts, reports readiness and runs until its stop event is
set, then shuts down gracefully (health NOT_SERVING, in-flight calls get ``grace`` seconds).
Message size limits are set explicitly on both directions (default 64 MiB).
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from recorder.errors import UsageError
from server import grpc_api, grpc_transforms
from server.decode_guard import DecodeGuard
from server.loader import LoadReport
from server.vault import DEFAULT_MAX_MESSAGE_BYTES, Vault

log = logging.getLogger("sensorvault.server")

DEFAULT_LISTEN = "127.0.0.1:9090"
DEFAULT_GRACE_SECONDS = 2.0

# A hook that registers more services on the server (e.g. the handoff) and returns their
# full names, so health and reflection list them too.
ExtraServices = Callable[[grpc.aio.Server, Vault], Sequence[str]]


class SideListener(Protocol):
    """A port served beside gRPC (the handoff's bulk transfers): bound on the gRPC server's
    host once it is up, stopped with it."""

    async def start(self, host: str) -> None: ...

    async def stop(self) -> None: ...


def channel_options(max_message_bytes: int) -> list[tuple[str, int]]:
    """The gRPC options both server and client use: explicit message size limits."""
    return [
        ("grpc.max_send_message_length", int(max_message_bytes)),
        ("grpc.max_receive_message_length", int(max_message_bytes)),
    ]


def parse_listen(listen: str) -> tuple[str, int]:
    """``HOST:PORT`` (``[v6]:PORT`` too) -> (host, port); UsageError when malformed."""
    host, sep, port_text = listen.rpartition(":")
    if not sep or not host or not port_text.isdigit() or int(port_text) > 65535:
        raise UsageError(f"listen address {listen!r} is not HOST:PORT (e.g. 127.0.0.1:9090)")
    return host, int(port_text)


@dataclass(slots=True)
class RunningServer:
    server: grpc.aio.Server
    vault: Vault
    host: str
    port: int
    health: health.aio.HealthServicer
    services: list[str] = field(default_factory=list)
    listeners: list[SideListener] = field(default_factory=list)

    @property
    def address(self) -> str:
        return f"{self.host}:{self.port}"

    async def stop(self, grace: float | None = DEFAULT_GRACE_SECONDS) -> None:
        for name in ("", *self.services):
            await self.health.set(name, health_pb2.HealthCheckResponse.NOT_SERVING)
        for listener in self.listeners:
            await listener.stop()
        await self.server.stop(grace)


async def start(
    vault: Vault,
    listen: str = "127.0.0.1:0",
    *,
    max_message_bytes: int | None = None,
    interceptors: Sequence[grpc.aio.ServerInterceptor] = (),
    extra_services: Sequence[ExtraServices] = (),
    credentials: grpc.ServerCredentials | None = None,
    listeners: Sequence[SideListener] = (),
) -> RunningServer:
    """Build, bind and start the server; ``listen`` port 0 picks a free port.

    With ``credentials`` (``server.auth.server_credentials``) the port speaks TLS only.
    ``listeners`` are started on the same host after the server, and stopped before it.
    """
    host, _ = parse_listen(listen)
    limit = vault.max_message_bytes if max_message_bytes is None else max_message_bytes
    # gRPC sets SO_REUSEPORT by default, so a second server on a busy port would bind
    # silently and share (steal) the first one's calls; off, the bind fails loudly.
    server = grpc.aio.server(
        options=[*channel_options(limit), ("grpc.so_reuseport", 0)],
        # DecodeGuard innermost: a bad token is refused before the request is looked at.
        interceptors=[*interceptors, DecodeGuard()],
    )
    services = grpc_api.add_servicers(server, vault)
    services.extend(grpc_transforms.add_servicer(server, vault))  # sub-dataset tf samples
    for hook in extra_services:
        services.extend(hook(server, vault))
    health_servicer = health.aio.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    reflection.enable_server_reflection(
        [
            *services,
            health_pb2.DESCRIPTOR.services_by_name["Health"].full_name,
            reflection.SERVICE_NAME,
        ],
        server,
    )
    try:
        if credentials is None:
            port = server.add_insecure_port(listen)
        else:
            port = server.add_secure_port(listen, credentials)
    except RuntimeError as err:
        raise UsageError(f"cannot listen on {listen}: {err}") from err
    if port == 0:
        raise UsageError(f"cannot listen on {listen} (address in use or not available)")
    await server.start()
    started: list[SideListener] = []
    try:
        for listener in listeners:
            await listener.start(host)
            started.append(listener)
    except BaseException:
        for listener in started:
            await listener.stop()
        await server.stop(0)
        raise
    for name in ("", *services):
        await health_servicer.set(name, health_pb2.HealthCheckResponse.SERVING)
    return RunningServer(server, vault, host, port, health_servicer, services, started)


async def serve(
    data_dir: Path,
    listen: str = DEFAULT_LISTEN,
    *,
    max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
    stop: asyncio.Event | None = None,
    on_ready: Callable[[RunningServer, LoadReport], None] | None = None,
    interceptors: Sequence[grpc.aio.ServerInterceptor] = (),
    extra_services: Sequence[ExtraServices] = (),
    grace: float = DEFAULT_GRACE_SECONDS,
    credentials: grpc.ServerCredentials | None = None,
    listeners: Sequence[SideListener] = (),
) -> LoadReport:
    """Load ``data_dir``, serve it until ``stop`` is set, stop gracefully; returns the report."""
    vault, report = await asyncio.to_thread(
        Vault.open, Path(data_dir), max_message_bytes=max_message_bytes
    )
    running = await start(
        vault,
        listen,
        max_message_bytes=max_message_bytes,
        interceptors=interceptors,
        extra_services=extra_services,
        credentials=credentials,
        listeners=listeners,
    )
    log.info("serving %s on %s", report.describe(), running.address)
    if on_ready is not None:
        on_ready(running, report)
    stop_event = stop if stop is not None else asyncio.Event()
    try:
        await stop_event.wait()
    finally:
        await running.stop(grace)
    return report
