"""Small queries run on the event loop, the others in worker threads, with the same answers.

``QueryServicer`` runs a metadata query in place when the index bounds its work within the
servicer's ``inline`` bound before it runs, the vault lock is free at once
(``Vault.select_within``) and no other query is being answered; otherwise the query goes to
a worker thread as before. Both paths must send the same batches and errors, and a long
query in a worker thread must leave the loop free: health checks answer and a small query
waits for the lock off the loop.
"""

from __future__ import annotations

import asyncio
import threading
from pathlib import Path
from typing import Any

import grpc
import pytest

from server import app, errors, grpc_api
from server import index as index_mod
from server.api.v1 import common_pb2, query_pb2, query_pb2_grpc
from server.index import WorkBound
from server.query import DataKind, Query
from server.vault import Vault
from tests.server_data import INSTANCE, SEC, T0, Scene, write_scene
from tests.test_grpc_api import square, with_server
from tests.test_grpc_event_loop import SAFETY_RELEASE_S, health_answers_while_held, hold_lock

UNBOUNDED = WorkBound(1 << 62, 1 << 62, 1 << 62)


@pytest.fixture(scope="module")
def scenes(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Scene, Scene]:
    folder = tmp_path_factory.mktemp("inline")
    return folder, write_scene(folder, "a"), write_scene(folder, "b")


def _queries(a: Scene, b: Scene) -> list[query_pb2.Query]:
    iv = common_pb2.TimeInterval
    return [
        query_pb2.Query(),
        query_pb2.Query(sort_by_time=True, max_results=3),
        query_pb2.Query(type=common_pb2.DATA_TYPE_IMAGE, projects=[b.project]),
        query_pb2.Query(polygon=square(0, 0, 50, -10, 30)),
        query_pb2.Query(polygon=square(0, 0, 50, -10, 30), fully_inside=True, max_results=2),
        query_pb2.Query(polygon=square(3, 0, 1, -10, 30),
                        intervals=[iv(from_ns=T0, to_ns=T0 + 5 * SEC)]),
        query_pb2.Query(sensor_polygon=square(0, 0, 50, -10, 30), sort_by_time=True),
        query_pb2.Query(labels=[query_pb2.LabelFilter(name="person")]),
        query_pb2.Query(labels=[query_pb2.LabelFilter(category="detections", name="car"),
                                query_pb2.LabelFilter(name="person")],
                        must_have_all_labels=True),
        query_pb2.Query(instance_uuids=[INSTANCE]),
        query_pb2.Query(uuids=[a.images[1], b.clouds[0], a.missing_tf_image]),
        query_pb2.Query(intervals=[iv(from_ns=T0 + SEC, to_ns=T0 + 3 * SEC),
                                   iv(from_ns=T0 + 8 * SEC, to_ns=T0 + 30 * SEC)]),
        query_pb2.Query(polygon=square(500, 500, 1, -10, 30)),  # far away: nothing
    ]


async def _answer(servicer: grpc_api.QueryServicer, msg: query_pb2.Query,
                  forced: DataKind | None) -> list[bytes] | str:
    try:
        return [b.SerializeToString() async for b in servicer._run(msg, forced)]
    except errors.ServerError as err:  # the servicer's decorators turn these into statuses
        return f"{type(err).__name__}: {err}"


def _count_selects(vault: Vault) -> list[int]:
    calls = [0]
    original = vault.select

    def spy(query: Query) -> Any:
        calls[0] += 1
        return original(query)

    vault.select = spy  # type: ignore[method-assign]
    return calls


def test_inline_and_threaded_paths_send_the_same_batches(
    scenes: tuple[Path, Scene, Scene],
) -> None:
    folder, a, b = scenes
    vault, _ = Vault.open(folder)
    threaded_selects = _count_selects(vault)
    threaded = grpc_api.QueryServicer(vault, inline=None)
    inline = grpc_api.QueryServicer(vault, inline=UNBOUNDED)
    default = grpc_api.QueryServicer(vault)  # the server's bound: these small queries pass
    msgs = _queries(a, b)
    bad = [query_pb2.Query(projects=["00000000-0000-4000-8000-000000000000"]),
           query_pb2.Query(uuids=["not-a-uuid"])]

    async def run() -> None:
        for forced in (None, DataKind.IMAGE, DataKind.POINTCLOUD):
            for msg in [*msgs, *bad]:
                before = threaded_selects[0]
                want = await _answer(threaded, msg, forced)
                good = isinstance(want, list)  # errors may end the call before the select
                assert not good or threaded_selects[0] == before + 1  # always a thread
                for other in (inline, default):
                    before = threaded_selects[0]
                    assert await _answer(other, msg, forced) == want, (msg, forced)
                    if good and not msg.HasField("sensor_polygon"):  # (tree built once)
                        assert threaded_selects[0] == before, "answered in place"

    asyncio.run(run())
    answers = asyncio.run(_answer(inline, msgs[0], None))
    assert isinstance(answers, list) and len(answers) == 1  # every datum, one batch
    assert asyncio.run(_answer(inline, bad[0], None)).startswith("NotFound")


def test_payload_and_large_queries_go_to_a_worker_thread(
    scenes: tuple[Path, Scene, Scene],
) -> None:
    folder, a, _ = scenes
    vault, _ = Vault.open(folder)
    selects = _count_selects(vault)
    # the rows every project's planning is charged, and 4 more: a uuid lookup fits
    rows = 2 * index_mod._PLAN_ROWS + 4
    tight = grpc_api.QueryServicer(vault, inline=WorkBound(rows=rows, exact=0, results=1))
    loose = grpc_api.QueryServicer(vault, inline=UNBOUNDED)

    async def run() -> None:
        everything = query_pb2.Query()
        small = query_pb2.Query(uuids=[a.images[0]])
        with_data = query_pb2.Query(uuids=[a.images[0]], with_data=True)
        got = [await _answer(tight, m, None) for m in (everything, small, with_data)]
        assert selects[0] == 2  # the first (its bounds exceed those rows) and the payload one
        assert got == [await _answer(loose, m, None) for m in (everything, small, with_data)]
        assert selects[0] == 3  # with_data always loads in a worker thread

    asyncio.run(run())


def test_select_within_declines_at_once_while_the_lock_is_held(
    scenes: tuple[Path, Scene, Scene],
) -> None:
    folder, a, _ = scenes
    vault, _ = Vault.open(folder)
    q = Query(uuids=(a.images[2],)).validate()
    held, release = threading.Event(), threading.Event()

    def holder() -> None:  # what a long select() in a worker thread does
        with vault._lock:
            held.set()
            release.wait(SAFETY_RELEASE_S)

    thread = threading.Thread(target=holder, daemon=True)
    thread.start()
    try:
        assert held.wait(10)
        assert vault.select_within(q, UNBOUNDED) is None  # returns instead of waiting
        still_held = not release.is_set()
    finally:
        release.set()
        thread.join()
    assert still_held
    got = vault.select_within(q, UNBOUNDED)
    assert got is not None and [r.uuid for r in got] == [a.images[2]]
    assert vault.select_within(q, WorkBound(0, 0, 0)) is None  # one uuid lookup: rows 1
    with pytest.raises(errors.NotFound):  # the checks of select(), in its order
        vault.select_within(Query(projects=("00000000-0000-4000-8000-000000000000",)),
                            UNBOUNDED)


def test_a_long_query_in_a_thread_leaves_the_loop_free(
    scenes: tuple[Path, Scene, Scene],
) -> None:
    """A query holding the vault lock in a worker thread (a long select): meanwhile a health
    check answers and a small query (another query being answered) waits in a thread too;
    once the long one ends both queries answer fully."""
    folder, a, b = scenes

    async def body(ch: grpc.aio.Channel, srv: app.RunningServer) -> tuple[bool, Any, Any]:
        vault: Vault = srv.vault
        entered, release, released = threading.Event(), threading.Event(), threading.Event()
        original = vault.select
        first = [True]

        def slow_select(query: Query) -> Any:
            if not first[0]:
                return original(query)
            first[0] = False
            with vault._lock:  # holds the lock like a long select
                entered.set()
                release.wait(SAFETY_RELEASE_S)
                released.set()
                return original(query)

        vault.select = slow_select  # type: ignore[method-assign]
        stub = query_pb2_grpc.QueryServiceStub(ch)

        async def batched(msg: query_pb2.Query) -> list[str]:
            return [r.uuid async for batch in stub.QueryBatched(msg) for r in batch.results]

        long_call = asyncio.ensure_future(batched(query_pb2.Query(with_data=True)))
        try:
            await asyncio.to_thread(entered.wait, 10)
            small_call = asyncio.ensure_future(batched(query_pb2.Query(uuids=[b.images[3]])))
            answered_while_held = await health_answers_while_held(ch, released)
        finally:
            release.set()
        return answered_while_held, await long_call, await small_call

    answered_while_held, long_uuids, small_uuids = with_server(folder, body)
    assert answered_while_held
    assert sorted(long_uuids) == sorted([*a.all_data, *b.all_data])
    assert small_uuids == [b.images[3]]


def test_a_small_query_finding_the_lock_busy_waits_off_the_loop(
    scenes: tuple[Path, Scene, Scene],
) -> None:
    """The vault lock held by something other than a query (no other query is answered, so
    the servicer tries in place): the small query declines instead of waiting on the loop,
    a health check answers meanwhile, and the query answers once the lock is free."""
    folder, _, b = scenes

    async def body(ch: grpc.aio.Channel, srv: app.RunningServer) -> tuple[bool, bool, Any]:
        vault: Vault = srv.vault
        held, release, released = threading.Event(), threading.Event(), threading.Event()

        thread = hold_lock(vault, held, release, released)
        stub = query_pb2_grpc.QueryServiceStub(ch)

        async def batched(msg: query_pb2.Query) -> list[str]:
            return [r.uuid async for batch in stub.QueryBatched(msg) for r in batch.results]

        try:
            await asyncio.to_thread(held.wait, 10)
            small_call = asyncio.ensure_future(batched(query_pb2.Query(uuids=[b.images[3]])))
            answered_while_held = await health_answers_while_held(ch, released)
            small_done_while_held = small_call.done()
        finally:
            release.set()
        uuids = await small_call
        await asyncio.to_thread(thread.join)
        return answered_while_held, small_done_while_held, uuids

    answered_while_held, small_done_while_held, small_uuids = with_server(folder, body)
    assert answered_while_held and not small_done_while_held
    assert small_uuids == [b.images[3]]


def test_small_queries_go_to_threads_too_while_another_query_is_answered(
    scenes: tuple[Path, Scene, Scene],
) -> None:
    """While another query is being answered (here loading payloads in a worker thread, the
    vault lock free), a small query goes to a thread too; once none is, small ones run in
    place again."""
    folder, a, _ = scenes
    vault, _ = Vault.open(folder)
    selects = _count_selects(vault)
    entered, release = threading.Event(), threading.Event()
    original_load = vault.load

    def slow_load(record: Any) -> Any:
        entered.set()
        release.wait(SAFETY_RELEASE_S)
        return original_load(record)

    vault.load = slow_load  # type: ignore[method-assign]
    servicer = grpc_api.QueryServicer(vault)
    small = query_pb2.Query(uuids=[a.images[1]])

    async def run() -> tuple[list[bytes] | str, list[bytes] | str, list[bytes] | str]:
        payloads = asyncio.ensure_future(
            _answer(servicer, query_pb2.Query(uuids=[a.images[0]], with_data=True), None))
        try:
            await asyncio.to_thread(entered.wait, 10)
            assert not payloads.done()
            before = selects[0]
            during = await _answer(servicer, small, None)  # the lock is free meanwhile
            assert selects[0] == before + 1, "went to a worker thread"
        finally:
            release.set()
        loaded = await payloads
        before = selects[0]
        after = await _answer(servicer, small, None)
        assert selects[0] == before, "in place again"
        return during, after, loaded

    during, after, loaded = asyncio.run(run())
    assert during == after and isinstance(during, list) and len(during) == 1
    assert isinstance(loaded, list) and len(loaded) == 1
