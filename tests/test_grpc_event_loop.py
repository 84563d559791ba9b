"""Meta calls wait for the vault lock in a worker thread, never on the event loop.

A query's select() holds the vault lock in a worker thread; a ListProjects / GetFrames /
LookupTransform arriving meanwhile must not stall the loop, so health checks keep answering
while it waits. The lock holder releases on its own after a long safety wait, so a blocked
loop shows up as the health answer arriving only after the release, not as a hang.
"""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import grpc
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from server import app
from server.api.v1 import meta_pb2, meta_pb2_grpc
from server.index import ProjectIndex
from server.vault import Vault
from tests.server_data import SEC, T0, Scene, write_scene
from tests.test_grpc_api import with_server

SAFETY_RELEASE_S = 10.0


def hold_lock(vault: Vault, held: threading.Event, release: threading.Event,
              released: threading.Event) -> threading.Thread:
    """A started thread holding the vault lock, as a long select() does: ``held`` is set
    once it has it, it lets go at ``release`` (or after SAFETY_RELEASE_S), then sets
    ``released``."""

    def holder() -> None:
        with vault._lock:
            held.set()
            release.wait(SAFETY_RELEASE_S)
            released.set()

    thread = threading.Thread(target=holder, daemon=True)
    thread.start()
    return thread


async def health_answers_while_held(ch: grpc.aio.Channel, released: threading.Event) -> bool:
    """Whether a health check on ``ch`` answered SERVING before ``released`` was set."""
    answer = await health_pb2_grpc.HealthStub(ch).Check(health_pb2.HealthCheckRequest(service=""))
    answered_while_held = not released.is_set()
    assert answer.status == health_pb2.HealthCheckResponse.SERVING
    return answered_while_held


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Scene]:
    folder = tmp_path_factory.mktemp("loop")
    return folder, write_scene(folder, "loop")


def _calls(project: str) -> dict[str, tuple[str, Callable[[meta_pb2_grpc.MetaServiceStub], Any]]]:
    return {
        "ListProjects": (
            "projects",
            lambda m: m.ListProjects(meta_pb2.ListProjectsRequest()),
        ),
        "GetFrames": (
            "frames",
            lambda m: m.GetFrames(meta_pb2.GetFramesRequest(project=project)),
        ),
        "LookupTransform": (
            "lookup_transform",
            lambda m: m.LookupTransform(
                meta_pb2.LookupTransformRequest(
                    project=project, target_frame="map", source_frame="camera",
                    stamp_ns=T0 + 5 * SEC,
                )
            ),
        ),
    }


@pytest.mark.parametrize("rpc", ["ListProjects", "GetFrames", "LookupTransform"])
def test_health_answers_while_a_meta_call_waits_for_the_vault_lock(
    scene: tuple[Path, Scene], rpc: str
) -> None:
    folder, sc = scene
    method, make_call = _calls(sc.project)[rpc]

    async def body(ch: grpc.aio.Channel, srv: app.RunningServer) -> tuple[bool, Any]:
        vault: Vault = srv.vault
        held, release, released = threading.Event(), threading.Event(), threading.Event()
        entered = threading.Event()
        original = getattr(vault, method)

        def spy(*args: Any, **kw: Any) -> Any:
            entered.set()
            return original(*args, **kw)

        setattr(vault, method, spy)

        thread = hold_lock(vault, held, release, released)
        try:
            await asyncio.to_thread(held.wait, 10)
            pending = asyncio.ensure_future(make_call(meta_pb2_grpc.MetaServiceStub(ch)))
            await asyncio.to_thread(entered.wait, 10)
            answered_while_held = await health_answers_while_held(ch, released)
        finally:
            release.set()
            await asyncio.to_thread(thread.join)
        return answered_while_held, await pending

    answered_while_held, reply = with_server(folder, body)
    assert answered_while_held
    if rpc == "ListProjects":
        assert [p.uuid for p in reply.projects] == [sc.project]
    elif rpc == "GetFrames":
        assert "camera" in reply.frames
    else:
        assert reply.translation.x == pytest.approx(5)


def test_stats_follow_added_labels_and_are_fresh_copies(tmp_path: Path) -> None:
    from recorder.h5reader import ProjectReader
    from recorder.model import Label

    sc = write_scene(tmp_path, "stats")
    with ProjectReader(sc.path) as r:
        summary = r.index_tables()
    index = ProjectIndex.build(summary, "map")
    first = index.stats()
    before = {c: set(n) for c, n in first.categories.items()}
    first.categories.setdefault("scratch", set()).add("x")  # callers may mutate their copy
    index.add_labels(sc.images[0], [Label("weather", "rain", "", 0.5)])
    index.add_labels(sc.images[1], [Label("weather", "snow", "", 0.5)])
    after = index.stats()
    assert "scratch" not in after.categories
    assert after.categories == {**before, "weather": {"rain", "snow"}}
    assert after.image_count == first.image_count and after.time_range == first.time_range
