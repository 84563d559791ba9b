"""The batched query rpcs (QueryBatched & co.) against a real grpc.aio server (loopback).

They must return exactly the results of the one-result-per-message rpcs, in the same order,
cut into batches within the servicer's limits; errors map like the old rpcs'.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

import grpc
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from server import app, grpc_api
from server.api.v1 import common_pb2, query_pb2, query_pb2_grpc
from server.batching import BatchLimits
from server.index import DatumRecord
from server.query import DataKind, Query
from server.vault import QueryResult, Vault
from tests.server_data import SEC, T0, Scene, write_scene

SMALL = BatchLimits(first_count=2, max_count=5, max_bytes=1 << 30, growth=2)


@pytest.fixture(scope="module")
def scenes(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Scene, Scene]:
    folder = tmp_path_factory.mktemp("vault")
    return folder, write_scene(folder, "a"), write_scene(folder, "b")


Body = Callable[[query_pb2_grpc.QueryServiceStub], Awaitable[Any]]


def with_query_server(folder: Path, body: Body, limits: BatchLimits | None = None,
                      **vault_kw: Any) -> Any:
    """Serve ``folder``'s QueryService (with ``limits``) on port 0, run ``body(stub)``."""

    async def main() -> Any:
        vault, _ = Vault.open(folder, **vault_kw)
        server = grpc.aio.server(options=app.channel_options(vault.max_message_bytes))
        query_pb2_grpc.add_QueryServiceServicer_to_server(
            grpc_api.QueryServicer(vault, limits, limits)
            if limits is not None
            else grpc_api.QueryServicer(vault),
            server,
        )
        port = server.add_insecure_port("127.0.0.1:0")
        await server.start()
        try:
            async with grpc.aio.insecure_channel(
                f"127.0.0.1:{port}", options=app.channel_options(64 << 20)
            ) as channel:
                return await body(query_pb2_grpc.QueryServiceStub(channel))
        finally:
            await server.stop(0)

    return asyncio.run(main())


async def collect(stream: Any) -> list[Any]:
    return [m async for m in stream]


def flat(batches: list[query_pb2.ResultBatch]) -> list[query_pb2.Result]:
    return [r for b in batches for r in b.results]


QUERIES = {
    "everything": query_pb2.Query(),
    "by time, limited": query_pb2.Query(sort_by_time=True, max_results=7),
    "images": query_pb2.Query(type=common_pb2.DATA_TYPE_IMAGE, sort_by_time=True),
    "label": query_pb2.Query(labels=[query_pb2.LabelFilter(category="detections", name="car")]),
    "interval": query_pb2.Query(
        intervals=[common_pb2.TimeInterval(from_ns=T0 + SEC, to_ns=T0 + 5 * SEC)]
    ),
    "with data": query_pb2.Query(with_data=True, sort_by_time=True),
    "nothing": query_pb2.Query(uuids=["00000000-0000-4000-8000-000000000000"]),
}


@pytest.mark.parametrize("limits", [None, SMALL], ids=["default limits", "small batches"])
def test_batched_results_equal_the_streamed_ones(
    scenes: tuple[Path, Scene, Scene], limits: BatchLimits | None
) -> None:
    folder, a, b = scenes

    async def body(stub: query_pb2_grpc.QueryServiceStub) -> dict[str, tuple[Any, Any]]:
        return {
            name: (await collect(stub.Query(q)), await collect(stub.QueryBatched(q)))
            for name, q in QUERIES.items()
        }

    out = with_query_server(folder, body, limits)
    for name, (streamed, batches) in out.items():
        assert flat(batches) == streamed, name  # same messages, same order
        assert all(len(batch.results) > 0 for batch in batches), name
    everything = out["everything"][0]
    assert len(everything) == len(a.all_data) + len(b.all_data)
    assert out["nothing"] == ([], [])  # no results: not even an empty batch
    with_data = flat(out["with data"][1])
    assert all(r.HasField("image") or r.HasField("pointcloud") for r in with_data)
    assert [r.stamp_ns for r in with_data] == sorted(r.stamp_ns for r in with_data)


def test_batch_sizes_follow_the_count_limits(scenes: tuple[Path, Scene, Scene]) -> None:
    folder, _, _ = scenes  # 2 x (6 images + 3 clouds) = 18 data

    async def body(stub: query_pb2_grpc.QueryServiceStub) -> list[query_pb2.ResultBatch]:
        return await collect(stub.QueryBatched(query_pb2.Query(sort_by_time=True)))

    batches = with_query_server(folder, body, SMALL)
    assert [len(b.results) for b in batches] == [2, 4, 5, 5, 2]  # first 2, x2, at most 5


def test_default_limits_differ_for_metadata_and_payload_queries(
    scenes: tuple[Path, Scene, Scene],
) -> None:
    folder, a, b = scenes
    n = len(a.all_data) + len(b.all_data)

    async def body(stub: query_pb2_grpc.QueryServiceStub) -> tuple[Any, Any]:
        meta = await collect(stub.QueryBatched(query_pb2.Query()))
        data = await collect(stub.QueryBatched(query_pb2.Query(with_data=True)))
        return meta, data

    meta, data = with_query_server(folder, body)
    meta_first = grpc_api.METADATA_BATCHES.first_count
    data_first = grpc_api.PAYLOAD_BATCHES.first_count
    assert data_first < n <= meta_first  # this scene: one metadata batch, several payload ones
    assert [len(m.results) for m in meta] == [n]
    assert len(data[0].results) == data_first
    assert sum(len(m.results) for m in data) == n


def test_payload_batches_respect_the_byte_bound(tmp_path: Path) -> None:
    scene = write_scene(tmp_path, "big", big_bytes=300_000)
    image_bytes = 64 * 48 * 3
    # Room for two small images (and their metadata), not three; the big image is alone.
    limits = BatchLimits(first_count=100, max_count=100, max_bytes=2 * image_bytes + 4000)

    async def body(stub: query_pb2_grpc.QueryServiceStub) -> list[query_pb2.ResultBatch]:
        return await collect(stub.QueryImagesBatched(query_pb2.Query(with_data=True,
                                                                     sort_by_time=True)))

    batches = with_query_server(tmp_path, body, limits)
    results = flat(batches)
    assert [r.uuid for r in results] == [*scene.images, scene.big_image, scene.missing_tf_image]
    assert all(len(r.image.data) == image_bytes for r in results if r.uuid != scene.big_image)
    sizes = [[len(r.image.data) for r in b.results] for b in batches]
    assert sizes == [[image_bytes] * 2, [image_bytes] * 2, [image_bytes],
                     [len(results[5].image.data)], [image_bytes]]
    assert len(results[5].image.data) >= 300_000


def test_typed_batched_rpcs(scenes: tuple[Path, Scene, Scene]) -> None:
    folder, a, _ = scenes

    async def body(stub: query_pb2_grpc.QueryServiceStub) -> tuple[Any, ...]:
        q = query_pb2.Query(projects=[a.project])
        images = flat(await collect(stub.QueryImagesBatched(q)))
        clouds = flat(await collect(stub.QueryPointCloudsBatched(q)))
        old_images = await collect(stub.QueryImages(q))
        with pytest.raises(grpc.aio.AioRpcError) as info:
            await collect(stub.QueryPointCloudsBatched(
                query_pb2.Query(type=common_pb2.DATA_TYPE_IMAGE)))
        return images, clouds, old_images, info.value.code()

    images, clouds, old_images, mismatch = with_query_server(folder, body, SMALL)
    assert sorted(r.uuid for r in images) == sorted([*a.images, a.missing_tf_image])
    assert images == old_images
    assert sorted(r.uuid for r in clouds) == sorted(a.clouds)
    assert {r.type for r in clouds} == {common_pb2.DATA_TYPE_POINTCLOUD}
    assert mismatch == grpc.StatusCode.INVALID_ARGUMENT


def test_batched_errors_map_like_the_old_rpcs(scenes: tuple[Path, Scene, Scene]) -> None:
    folder, _, _ = scenes
    bad = {
        "before": query_pb2.Query(intervals=[common_pb2.TimeInterval(from_ns=10, to_ns=5)]),
        "unknown project": query_pb2.Query(projects=["00000000-0000-4000-8000-000000000000"]),
    }

    async def body(stub: query_pb2_grpc.QueryServiceStub) -> dict[str, Any]:
        out = {}
        for name, q in bad.items():
            codes = []
            for call in (stub.Query, stub.QueryBatched):
                with pytest.raises(grpc.aio.AioRpcError) as info:
                    await collect(call(q))
                codes.append((info.value.code(), info.value.details()))
            out[name] = codes
        return out

    out = with_query_server(folder, body)
    assert out["before"][0] == out["before"][1]
    assert out["before"][0][0] == grpc.StatusCode.INVALID_ARGUMENT
    assert out["unknown project"][0] == out["unknown project"][1]
    assert out["unknown project"][0][0] == grpc.StatusCode.NOT_FOUND


@pytest.mark.parametrize("rpc", ["Query", "QueryBatched"])
def test_results_before_an_oversized_payload_arrive_then_resource_exhausted(
    tmp_path: Path, rpc: str
) -> None:
    scene = write_scene(tmp_path, "big", big_bytes=300_000)

    async def body(stub: query_pb2_grpc.QueryServiceStub) -> tuple[list[Any], Any]:
        call = getattr(stub, rpc)(query_pb2.Query(with_data=True, sort_by_time=True))
        got: list[Any] = []
        with pytest.raises(grpc.aio.AioRpcError) as info:
            async for msg in call:
                got.append(msg)
        return got, info.value

    got, err = with_query_server(tmp_path, body, SMALL, max_message_bytes=256 << 10)
    results = got if rpc == "Query" else flat(got)
    before = sorted(
        [(s, u) for s, u in zip(scene.image_stamps, scene.images, strict=True) if s < T0 + 9 * SEC]
        + list(zip(scene.cloud_stamps, scene.clouds, strict=True))
    )
    assert [(r.stamp_ns, r.uuid) for r in results] == before  # everything before the big one
    assert err.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    assert scene.big_image in (err.details() or "")


# ------------------------------------------------------------------ batch encoding
coord = st.one_of(st.just(0.0), st.just(-0.0),
                  st.floats(allow_nan=False, allow_infinity=True, width=64))


@st.composite
def records(draw: st.DrawFn) -> DatumRecord:
    kind = draw(st.sampled_from(list(DataKind)))
    n = 5 if kind is DataKind.IMAGE else 8
    has_extent, has_tf = draw(st.booleans()), draw(st.booleans())

    def arr(*shape: int) -> np.ndarray:
        return np.array(draw(st.lists(coord, min_size=int(np.prod(shape)),
                                      max_size=int(np.prod(shape)))), dtype=np.float64
                        ).reshape(shape)

    return DatumRecord(
        uuid=str(draw(st.uuids())), project=str(draw(st.uuids())), kind=kind,
        stamp_ns=draw(st.integers(-(2**62), 2**62)), frame_id=draw(st.text(max_size=8)),
        labels=[], intrinsics_uuid="", extent=arr(n, 3) if has_extent else None,
        aabb=arr(6) if has_extent else None, sensor_position=arr(3) if has_tf else None,
        has_tf=has_tf)


@settings(max_examples=150, deadline=None)
@given(recs=st.lists(records(), max_size=6))
def test_batch_extent_encoding_equals_field_by_field(recs: list[DatumRecord]) -> None:
    blobs = grpc_api.extent_fields(recs)
    for rec, blob in zip(recs, blobs, strict=True):
        want = grpc_api.result_to_wire(QueryResult(rec))
        got = grpc_api.fill_result(query_pb2.Result(), QueryResult(rec), blob)
        assert got == want
        assert got.HasField("extent") == want.HasField("extent")
        for a, b in zip(got.extent.points, want.extent.points, strict=True):  # -0.0 kept
            assert [math.copysign(1, v) for v in (a.x, a.y, a.z)] == [
                math.copysign(1, v) for v in (b.x, b.y, b.z)]


def test_batch_encoding_of_real_records(scenes: tuple[Path, Scene, Scene]) -> None:
    vault, _ = Vault.open(scenes[0])
    recs = vault.select(Query(sort_by_time=True))
    assert any(r.extent is None for r in recs) and {len(r.extent) for r in recs if
                                                   r.extent is not None} == {5, 8}
    for rec, blob in zip(recs, grpc_api.extent_fields(recs), strict=True):
        want = grpc_api.result_to_wire(QueryResult(rec))
        assert grpc_api.fill_result(query_pb2.Result(), QueryResult(rec), blob) == want
    assert grpc_api.extent_fields([]) == []
