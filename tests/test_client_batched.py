"""server.client.Client.query uses QueryBatched and falls back to Query on older servers.

The servers run in process (grpc.aio on a loop in a background thread, loopback port 0); an
interceptor records which rpcs the client called.
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
from collections.abc import Awaitable, Callable, Iterator
from pathlib import Path
from typing import Any

import grpc
import pytest

from server import grpc_api
from server.api.v1 import query_pb2
from server.batching import BatchLimits
from server.client import Client, RemoteError
from server.query import DataKind, LabelFilter, Query, TimeInterval
from server.vault import Vault
from tests.server_data import SEC, T0, Scene, write_scene

SERVICE = "sensorvault.v1.QueryService"


class Recorder(grpc.aio.ServerInterceptor):  # type: ignore[misc]
    def __init__(self) -> None:
        self.methods: list[str] = []

    async def intercept_service(
        self,
        continuation: Callable[[grpc.HandlerCallDetails], Awaitable[grpc.RpcMethodHandler]],
        details: grpc.HandlerCallDetails,
    ) -> grpc.RpcMethodHandler:
        self.methods.append(details.method.rsplit("/", 1)[-1])  # type: ignore[attr-defined]
        return await continuation(details)


@contextlib.contextmanager
def serving(folder: Path, *, old: bool) -> Iterator[tuple[str, Recorder]]:
    """A QueryService over ``folder``; ``old``: one that has only the rpc ``Query``."""
    vault, _ = Vault.open(folder)
    small = BatchLimits(first_count=2, max_count=3)
    servicer = grpc_api.QueryServicer(vault, small, small)
    recorder = Recorder()
    loop = asyncio.new_event_loop()
    ready = threading.Event()
    stop = asyncio.Event()
    address: list[str] = []

    async def main() -> None:
        server = grpc.aio.server(interceptors=[recorder])
        if old:
            handler = grpc.method_handlers_generic_handler(SERVICE, {
                "Query": grpc.unary_stream_rpc_method_handler(
                    servicer.Query,
                    request_deserializer=query_pb2.Query.FromString,
                    response_serializer=query_pb2.Result.SerializeToString,
                )
            })
            server.add_generic_rpc_handlers((handler,))
        else:
            from server.api.v1 import query_pb2_grpc

            query_pb2_grpc.add_QueryServiceServicer_to_server(servicer, server)
        port = server.add_insecure_port("127.0.0.1:0")
        await server.start()
        address.append(f"127.0.0.1:{port}")
        ready.set()
        await stop.wait()
        await server.stop(0)

    thread = threading.Thread(target=loop.run_until_complete, args=(main(),))
    thread.start()
    try:
        assert ready.wait(10), "server did not start"
        yield address[0], recorder
    finally:
        loop.call_soon_threadsafe(stop.set)
        thread.join(10)
        loop.close()


@pytest.fixture(scope="module")
def folder(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Scene, Scene]:
    path = tmp_path_factory.mktemp("vault")
    return path, write_scene(path, "a"), write_scene(path, "b")


QUERIES = [
    Query(),
    Query(sort_by_time=True, max_results=7),
    Query(kind=DataKind.POINTCLOUD),
    Query(labels=(LabelFilter("detections", "person"),), with_data=True),
    Query(intervals=(TimeInterval(T0 + SEC, T0 + 5 * SEC),), sort_by_time=True),
]


def answers(client: Client) -> list[list[Any]]:
    return [list(client.query(q)) for q in QUERIES]


def test_the_client_uses_the_batched_rpc_and_gets_the_old_rpcs_results(
    folder: tuple[Path, Scene, Scene],
) -> None:
    path, a, b = folder
    with serving(path, old=False) as (address, rec):
        with Client(address) as client:
            batched = answers(client)
        calls_batched = list(rec.methods)
        rec.methods.clear()
        with Client(address, batched=False) as client:
            streamed = answers(client)
        calls_streamed = list(rec.methods)
    assert batched == streamed
    assert len(batched[0]) == len(a.all_data) + len(b.all_data)
    assert calls_batched == ["QueryBatched"] * len(QUERIES)
    assert calls_streamed == ["Query"] * len(QUERIES)


def test_the_client_falls_back_to_query_on_an_older_server(
    folder: tuple[Path, Scene, Scene],
) -> None:
    path, _, _ = folder
    with serving(path, old=False) as (address, _rec), Client(address, batched=False) as client:
        want = answers(client)
    with serving(path, old=True) as (address, rec), Client(address) as client:
        got = answers(client)
        with pytest.raises(RemoteError) as info:  # errors still come through
            list(client.query(Query(projects=("00000000-0000-4000-8000-000000000000",))))
    assert got == want
    # One probe that the old server does not know, then the old rpc for every query.
    assert rec.methods == ["QueryBatched", *["Query"] * (len(QUERIES) + 1)]
    assert info.value.code == "NOT_FOUND"


def test_errors_of_the_batched_rpc_are_not_mistaken_for_an_old_server(
    folder: tuple[Path, Scene, Scene],
) -> None:
    path, _, _ = folder
    with serving(path, old=False) as (address, rec), Client(address) as client:
        with pytest.raises(RemoteError) as info:
            list(client.query(Query(intervals=(TimeInterval(T0, T0 - 1),))))
        assert list(client.query(Query(max_results=1)))
    assert info.value.code == "INVALID_ARGUMENT"
    assert rec.methods == ["QueryBatched", "QueryBatched"]


def test_stopping_early_leaves_the_client_usable(folder: tuple[Path, Scene, Scene]) -> None:
    path, a, b = folder
    with serving(path, old=False) as (address, _rec), Client(address) as client:
        stream = client.query(Query(sort_by_time=True))
        first = next(stream)
        stream.close()  # the caller stops reading after one result
        again = list(client.query(Query(sort_by_time=True)))
    assert again[0] == first
    assert len(again) == len(a.all_data) + len(b.all_data)
