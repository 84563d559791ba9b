"""The gRPC API against a real grpc.aio server on port 0 (in process, loopback only)."""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

from recorder.errors import UsageError
from recorder.h5reader import ProjectReader
from server import app, errors, grpc_api
from server.api.v1 import (
    common_pb2,
    labels_pb2,
    labels_pb2_grpc,
    meta_pb2,
    meta_pb2_grpc,
    query_pb2,
    query_pb2_grpc,
)
from server.vault import Vault
from tests.server_data import INSTANCE, SEC, T0, Scene, write_scene

UNKNOWN_PROJECT = "00000000-0000-4000-8000-000000000000"


@pytest.fixture(scope="module")
def scenes(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Scene, Scene]:
    folder = tmp_path_factory.mktemp("vault")
    return folder, write_scene(folder, "a"), write_scene(folder, "b")


Body = Callable[[grpc.aio.Channel, app.RunningServer], Awaitable[Any]]


def with_server(folder: Path, body: Body, **vault_kw: Any) -> Any:
    """Start a server on port 0 over ``folder``, run ``body(channel, server)``, stop it."""

    async def main() -> Any:
        vault, report = Vault.open(folder, **vault_kw)
        assert not report.skipped
        running = await app.start(vault, "127.0.0.1:0")
        assert running.port > 0
        try:
            async with grpc.aio.insecure_channel(
                running.address, options=app.channel_options(64 << 20)
            ) as channel:
                return await body(channel, running)
        finally:
            await running.stop(0)

    return asyncio.run(main())


async def collect(stream: Any) -> list[query_pb2.Result]:
    return [r async for r in stream]


def square(cx: float, cy: float, half: float, z: float, height: float) -> common_pb2.Polygon:
    pts = [
        (cx - half, cy - half),
        (cx + half, cy - half),
        (cx + half, cy + half),
        (cx - half, cy + half),
    ]
    return common_pb2.Polygon(
        vertices=[common_pb2.Point2(x=x, y=y) for x, y in pts], z=z, height=height
    )


async def status_of(call: Awaitable[Any] | Any) -> tuple[grpc.StatusCode, str]:
    """Run a unary call or drain a stream; return the status code and details it failed with."""
    with pytest.raises(grpc.aio.AioRpcError) as info:
        if hasattr(call, "__aiter__"):
            await collect(call)
        else:
            await call
    return info.value.code(), info.value.details() or ""


# ------------------------------------------------------------------ meta
def test_list_projects(scenes: tuple[Path, Scene, Scene]) -> None:
    folder, a, b = scenes

    async def body(ch: grpc.aio.Channel, srv: app.RunningServer) -> meta_pb2.ListProjectsResponse:
        return await meta_pb2_grpc.MetaServiceStub(ch).ListProjects(meta_pb2.ListProjectsRequest())

    resp = with_server(folder, body)
    by_uuid = {p.uuid: p for p in resp.projects}
    assert set(by_uuid) == {a.project, b.project}
    p = by_uuid[a.project]
    assert (p.name, p.frame_id) == ("scene a", "map")
    assert (p.image_count, p.pointcloud_count, p.missing_tf_count) == (6, 3, 1)
    assert p.has_time_range and (p.start_ns, p.end_ns) == (T0, T0 + 20 * SEC)
    assert {c.name: list(c.labels) for c in p.categories} == {
        "detections": ["car", "person"],
        "objects": ["tree"],
    }
    assert p.from_summary_tables
    assert p.has_bbox
    # The camera moves from x=0 to x=8 and looks up 5 m from z=1; clouds are +-1 m boxes.
    assert p.bbox.min.z == pytest.approx(-0.5)
    assert p.bbox.max.z == pytest.approx(6.0)
    assert p.bbox.min.x < 0 < 8 < p.bbox.max.x


def test_get_frames_and_lookup_transform(scenes: tuple[Path, Scene, Scene]) -> None:
    folder, a, _ = scenes

    async def body(ch: grpc.aio.Channel, srv: app.RunningServer) -> tuple[Any, ...]:
        meta = meta_pb2_grpc.MetaServiceStub(ch)
        frames = await meta.GetFrames(meta_pb2.GetFramesRequest(project=a.project))
        tf = await meta.LookupTransform(
            meta_pb2.LookupTransformRequest(
                project=a.project,
                target_frame="map",
                source_frame="camera",
                stamp_ns=T0 + 5 * SEC,
            )
        )
        slash = await meta.LookupTransform(
            meta_pb2.LookupTransformRequest(
                project=a.project,
                target_frame="/map",
                source_frame="/lidar",
                stamp_ns=T0 + 10 * SEC,
            )
        )
        return frames, tf, slash

    frames, tf, slash = with_server(folder, body)
    assert frames.project_frame == "map"
    assert {"map", "odom", "base_link", "camera", "lidar"} <= set(frames.frames)
    assert list(frames.frames) == sorted(frames.frames)
    assert (tf.translation.x, tf.translation.y, tf.translation.z) == pytest.approx((5, 0, 1))
    assert (tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w) == pytest.approx(
        (0, 0, 0, 1)
    )
    m = np.array(tf.matrix).reshape(4, 4)
    assert m[:3, 3] == pytest.approx([5, 0, 1])
    assert (slash.translation.x, slash.translation.z) == pytest.approx((10, 0.5))


def test_meta_errors(scenes: tuple[Path, Scene, Scene]) -> None:
    folder, a, _ = scenes

    async def body(ch: grpc.aio.Channel, srv: app.RunningServer) -> list[tuple[Any, str]]:
        meta = meta_pb2_grpc.MetaServiceStub(ch)

        def lookup(project: str, target: str, source: str, stamp: int) -> Any:
            return meta.LookupTransform(
                meta_pb2.LookupTransformRequest(
                    project=project, target_frame=target, source_frame=source, stamp_ns=stamp
                )
            )

        return [
            await status_of(meta.GetFrames(meta_pb2.GetFramesRequest(project=UNKNOWN_PROJECT))),
            await status_of(meta.GetFrames(meta_pb2.GetFramesRequest(project="../../etc"))),
            await status_of(lookup(a.project, "map", "camera", T0 + 30 * SEC)),  # after range
            await status_of(lookup(a.project, "map", "nowhere", T0)),
            await status_of(lookup(UNKNOWN_PROJECT, "map", "camera", T0)),
        ]

    results = with_server(folder, body)
    codes = [code for code, _ in results]
    assert codes == [
        grpc.StatusCode.NOT_FOUND,
        grpc.StatusCode.INVALID_ARGUMENT,
        grpc.StatusCode.NOT_FOUND,
        grpc.StatusCode.NOT_FOUND,
        grpc.StatusCode.NOT_FOUND,
    ]
    assert UNKNOWN_PROJECT in results[0][1]
    assert "not a UUID" in results[1][1]


# ------------------------------------------------------------------ queries
def test_query_everything_metadata(scenes: tuple[Path, Scene, Scene]) -> None:
    folder, a, b = scenes

    async def body(ch: grpc.aio.Channel, srv: app.RunningServer) -> list[query_pb2.Result]:
        return await collect(query_pb2_grpc.QueryServiceStub(ch).Query(query_pb2.Query()))

    results = with_server(folder, body)
    expected = {(a.project, u) for u in a.all_data} | {(b.project, u) for u in b.all_data}
    assert {(r.project, r.uuid) for r in results} == expected
    assert len(results) == len(expected)
    # Without sort_by_time: ordered by (uuid, project).
    assert [(r.uuid, r.project) for r in results] == sorted((r.uuid, r.project) for r in results)
    by = {(r.project, r.uuid): r for r in results}
    img = by[(a.project, a.images[2])]
    assert img.type == common_pb2.DATA_TYPE_IMAGE
    assert img.stamp_ns == T0 + 4 * SEC
    assert (img.stamp.seconds, img.stamp.nanos) == divmod(T0 + 4 * SEC, SEC)
    assert img.frame_id == "camera"
    assert img.intrinsics_uuid == a.intrinsics
    assert [(lb.category, lb.name) for lb in img.labels] == [("detections", "person")]
    assert img.labels[0].HasField("confidence")
    assert img.labels[0].confidence == pytest.approx(0.9)
    assert not img.missing_tf
    assert len(img.extent.points) == 5  # view pyramid: apex + 4 far corners
    apex = img.extent.points[0]
    assert (apex.x, apex.y, apex.z) == pytest.approx((4, 0, 1))
    assert (img.extent.aabb.min.z, img.extent.aabb.max.z) == pytest.approx((1, 6))
    assert not img.HasField("image") and not img.HasField("intrinsics")
    cloud = by[(a.project, a.clouds[0])]
    assert cloud.type == common_pb2.DATA_TYPE_POINTCLOUD
    assert len(cloud.extent.points) == 8
    assert (cloud.extent.aabb.min.x, cloud.extent.aabb.max.x) == pytest.approx((0, 2))
    late = by[(a.project, a.missing_tf_image)]
    assert late.missing_tf and len(late.extent.points) == 0


def test_typed_queries(scenes: tuple[Path, Scene, Scene]) -> None:
    folder, a, _ = scenes

    async def body(ch: grpc.aio.Channel, srv: app.RunningServer) -> tuple[Any, ...]:
        stub = query_pb2_grpc.QueryServiceStub(ch)
        q = query_pb2.Query(projects=[a.project])
        images = await collect(stub.QueryImages(q))
        clouds = await collect(stub.QueryPointClouds(q))
        typed = await collect(
            stub.Query(query_pb2.Query(projects=[a.project], type=common_pb2.DATA_TYPE_POINTCLOUD))
        )
        mismatch = await status_of(
            stub.QueryImages(query_pb2.Query(type=common_pb2.DATA_TYPE_POINTCLOUD))
        )
        return images, clouds, typed, mismatch

    images, clouds, typed, mismatch = with_server(folder, body)
    assert sorted(r.uuid for r in images) == sorted([*a.images, a.missing_tf_image])
    assert sorted(r.uuid for r in clouds) == sorted(a.clouds)
    assert [r.uuid for r in typed] == [r.uuid for r in clouds]
    assert mismatch[0] == grpc.StatusCode.INVALID_ARGUMENT


def test_time_sort_and_limit(scenes: tuple[Path, Scene, Scene]) -> None:
    folder, a, _ = scenes
    interval = common_pb2.TimeInterval(from_ns=T0 + 2 * SEC, to_ns=T0 + 6 * SEC)
    late = common_pb2.TimeInterval(from_ns=T0 + 20 * SEC, to_ns=T0 + 20 * SEC)

    async def body(ch: grpc.aio.Channel, srv: app.RunningServer) -> tuple[Any, ...]:
        stub = query_pb2_grpc.QueryServiceStub(ch)
        base = {"projects": [a.project], "sort_by_time": True}
        window = await collect(stub.Query(query_pb2.Query(intervals=[interval], **base)))
        two = await collect(
            stub.Query(query_pb2.Query(intervals=[interval, late], max_results=2, **base))
        )
        union = await collect(stub.QueryImages(query_pb2.Query(intervals=[interval, late], **base)))
        return window, two, union

    window, two, union = with_server(folder, body)
    # Inclusive bounds: images at 2, 4, 6 s and clouds at 3, 5 s.
    assert [r.uuid for r in window] == [
        a.images[1],
        a.clouds[1],
        a.images[2],
        a.clouds[2],
        a.images[3],
    ]
    assert [r.stamp_ns for r in window] == sorted(r.stamp_ns for r in window)
    assert [r.uuid for r in two] == [a.images[1], a.clouds[1]]
    assert [r.uuid for r in union] == [a.images[1], a.images[2], a.images[3], a.missing_tf_image]


def test_label_and_instance_filters(scenes: tuple[Path, Scene, Scene]) -> None:
    folder, a, b = scenes

    def lf(cat: str, name: str) -> query_pb2.LabelFilter:
        return query_pb2.LabelFilter(category=cat, name=name)

    async def body(ch: grpc.aio.Channel, srv: app.RunningServer) -> tuple[Any, ...]:
        stub = query_pb2_grpc.QueryServiceStub(ch)
        person = await collect(
            stub.Query(query_pb2.Query(projects=[a.project], labels=[lf("detections", "person")]))
        )
        either = await collect(
            stub.Query(
                query_pb2.Query(
                    projects=[a.project], labels=[lf("detections", "person"), lf("objects", "tree")]
                )
            )
        )
        both = await collect(
            stub.Query(
                query_pb2.Query(
                    labels=[lf("detections", "person"), lf("detections", "car")],
                    must_have_all_labels=True,
                )
            )
        )
        inst = await collect(stub.Query(query_pb2.Query(instance_uuids=[INSTANCE])))
        uuids = await collect(stub.Query(query_pb2.Query(uuids=[a.clouds[1], b.images[4]])))
        return person, either, both, inst, uuids

    person, either, both, inst, uuids = with_server(folder, body)
    assert {r.uuid for r in person} == {a.images[0], a.images[2], a.images[4]}
    assert {r.uuid for r in either} == {a.images[0], a.images[2], a.images[4], *a.clouds}
    assert both == []
    assert {(r.project, r.uuid) for r in inst} == {
        (a.project, a.images[0]),
        (b.project, b.images[0]),
    }
    assert {(r.project, r.uuid) for r in uuids} == {
        (a.project, a.clouds[1]),
        (b.project, b.images[4]),
    }


def test_spatial_queries(scenes: tuple[Path, Scene, Scene]) -> None:
    folder, a, _ = scenes

    async def body(ch: grpc.aio.Channel, srv: app.RunningServer) -> tuple[Any, ...]:
        stub = query_pb2_grpc.QueryServiceStub(ch)
        p = [a.project]
        # A thin slab around image 4's camera (x=8, z=1): only that pyramid reaches it.
        near = await collect(
            stub.Query(query_pb2.Query(projects=p, polygon=square(8, 0, 0.1, 0.0, 1.05)))
        )
        big = square(4, 0, 20, -5, 20)
        inside = await collect(
            stub.Query(query_pb2.Query(projects=p, polygon=big, fully_inside=True))
        )
        # Non-convex L: its arm crosses cloud 0's box (x 0..2); its convex hull would also
        # take cloud 1 (x 2..4, y -1..1), the L itself does not.
        ell = common_pb2.Polygon(
            vertices=[
                common_pb2.Point2(x=x, y=y)
                for x, y in [
                    (-0.5, -0.5),
                    (0.5, -0.5),
                    (0.5, 4.0),
                    (5.0, 4.0),
                    (5.0, 5.0),
                    (-0.5, 5.0),
                ]
            ],
            z=-0.6,
            height=0.2,
        )
        ell_hits = await collect(stub.QueryPointClouds(query_pb2.Query(projects=p, polygon=ell)))
        sensor = await collect(
            stub.Query(query_pb2.Query(projects=p, sensor_polygon=square(2, 0, 0.1, 0.9, 0.2)))
        )
        return near, inside, ell_hits, sensor

    near, inside, ell_hits, sensor = with_server(folder, body)
    assert [r.uuid for r in near] == [a.images[4]]
    assert {r.uuid for r in inside} == {*a.images, *a.clouds}  # not the one without tf
    assert {r.uuid for r in ell_hits} == {a.clouds[0]}
    assert [r.uuid for r in sensor] == [a.images[1]]  # camera at (2, 0, 1) at T0+2 s


def test_with_data_payloads(scenes: tuple[Path, Scene, Scene]) -> None:
    folder, a, _ = scenes

    async def body(ch: grpc.aio.Channel, srv: app.RunningServer) -> list[query_pb2.Result]:
        stub = query_pb2_grpc.QueryServiceStub(ch)
        return await collect(
            stub.Query(
                query_pb2.Query(
                    uuids=[a.images[0], a.clouds[0]], projects=[a.project], with_data=True
                )
            )
        )

    results = {r.uuid: r for r in with_server(folder, body)}
    with ProjectReader(a.path) as reader:
        img = reader.read_image(a.images[0], True)
        pc = reader.read_pointcloud(a.clouds[0], True)
    r_img = results[a.images[0]]
    assert r_img.HasField("image")
    assert (r_img.image.height, r_img.image.width, r_img.image.encoding) == (48, 64, "rgb8")
    assert r_img.image.step == 64 * 3
    assert r_img.image.data == bytes(np.asarray(img.data, dtype=np.uint8))
    assert r_img.intrinsics.uuid == a.intrinsics
    assert list(r_img.intrinsics.k) == [50.0, 0, 32, 0, 50.0, 24, 0, 0, 1]
    assert r_img.intrinsics.max_viewing_distance == 5.0
    r_pc = results[a.clouds[0]]
    assert r_pc.HasField("pointcloud") and not r_pc.HasField("intrinsics")
    assert [f.name for f in r_pc.pointcloud.fields] == ["x", "y", "z"]
    assert (r_pc.pointcloud.point_step, r_pc.pointcloud.row_step) == (12, 36)
    assert r_pc.pointcloud.data == bytes(np.asarray(pc.data, dtype=np.uint8))
    assert list(r_pc.pointcloud.boundingbox) == [-1, -1, -1, 1, 1, 1]


def test_payload_above_message_limit_is_resource_exhausted(tmp_path: Path) -> None:
    scene = write_scene(tmp_path, "big", big_bytes=300_000)

    async def body(ch: grpc.aio.Channel, srv: app.RunningServer) -> tuple[Any, ...]:
        stub = query_pb2_grpc.QueryServiceStub(ch)
        small = await collect(stub.Query(query_pb2.Query(uuids=[scene.images[0]], with_data=True)))
        err = await status_of(stub.Query(query_pb2.Query(uuids=[scene.big_image], with_data=True)))
        meta_only = await collect(stub.Query(query_pb2.Query(uuids=[scene.big_image])))
        return small, err, meta_only

    small, (code, details), meta_only = with_server(tmp_path, body, max_message_bytes=256 << 10)
    assert small[0].image.data
    assert code == grpc.StatusCode.RESOURCE_EXHAUSTED
    assert scene.big_image in details and "message limit" in details
    assert [r.uuid for r in meta_only] == [scene.big_image]


def test_invalid_arguments(scenes: tuple[Path, Scene, Scene]) -> None:
    folder, _, _ = scenes
    bowtie = common_pb2.Polygon(
        vertices=[common_pb2.Point2(x=x, y=y) for x, y in [(0, 0), (1, 1), (1, 0), (0, 1)]],
        z=0,
        height=1,
    )
    two = common_pb2.Polygon(
        vertices=[common_pb2.Point2(x=0, y=0), common_pb2.Point2(x=1, y=0)], z=0, height=1
    )
    cases = {
        "self-intersecting": query_pb2.Query(polygon=bowtie),
        "vertices": query_pb2.Query(polygon=two),
        "before": query_pb2.Query(intervals=[common_pb2.TimeInterval(from_ns=10, to_ns=5)]),
        "negative": query_pb2.Query(polygon=square(0, 0, 1, 0, -1)),
        "unknown data type": query_pb2.Query(type=7),  # type: ignore[arg-type]
        "not a UUID": query_pb2.Query(projects=["a/../../x"]),
    }

    async def body(ch: grpc.aio.Channel, srv: app.RunningServer) -> dict[str, tuple[Any, str]]:
        stub = query_pb2_grpc.QueryServiceStub(ch)
        out = {k: await status_of(stub.Query(q)) for k, q in cases.items()}
        out["sensor"] = await status_of(stub.Query(query_pb2.Query(sensor_polygon=bowtie)))
        out["unknown project"] = await status_of(
            stub.Query(query_pb2.Query(projects=[UNKNOWN_PROJECT]))
        )
        return out

    out = with_server(folder, body)
    for key in cases:
        code, details = out[key]
        assert code == grpc.StatusCode.INVALID_ARGUMENT, (key, details)
        assert key.lower() in details.lower(), (key, details)
    assert out["sensor"][0] == grpc.StatusCode.INVALID_ARGUMENT
    assert "sensor_polygon" in out["sensor"][1]
    assert out["unknown project"][0] == grpc.StatusCode.NOT_FOUND


# ------------------------------------------------------------------ labels
def test_add_labels_written_and_queryable(tmp_path: Path) -> None:
    scene = write_scene(tmp_path, "labels")
    target = scene.clouds[2]

    async def body(ch: grpc.aio.Channel, srv: app.RunningServer) -> tuple[Any, ...]:
        labels = labels_pb2_grpc.LabelServiceStub(ch)
        stub = query_pb2_grpc.QueryServiceStub(ch)
        before = await collect(
            stub.Query(
                query_pb2.Query(labels=[query_pb2.LabelFilter(category="manual", name="bicycle")])
            )
        )
        resp = await labels.AddLabels(
            labels_pb2.AddLabelsRequest(
                data_uuid=target,
                category="/manual",
                labels=[
                    labels_pb2.NewLabel(name="bicycle", confidence=0.5),
                    labels_pb2.NewLabel(name="wheel", instance_uuid=INSTANCE),
                ],
            )
        )
        after = await collect(
            stub.Query(
                query_pb2.Query(labels=[query_pb2.LabelFilter(category="manual", name="bicycle")])
            )
        )
        inst = await collect(stub.Query(query_pb2.Query(instance_uuids=[INSTANCE])))
        errs = [
            await status_of(
                labels.AddLabels(
                    labels_pb2.AddLabelsRequest(
                        data_uuid=UNKNOWN_PROJECT,
                        category="c",
                        labels=[labels_pb2.NewLabel(name="x")],
                    )
                )
            ),
            await status_of(
                labels.AddLabels(
                    labels_pb2.AddLabelsRequest(
                        project=UNKNOWN_PROJECT,
                        data_uuid=target,
                        category="c",
                        labels=[labels_pb2.NewLabel(name="x")],
                    )
                )
            ),
            await status_of(
                labels.AddLabels(
                    labels_pb2.AddLabelsRequest(
                        data_uuid=target, category="///", labels=[labels_pb2.NewLabel(name="x")]
                    )
                )
            ),
            await status_of(
                labels.AddLabels(
                    labels_pb2.AddLabelsRequest(
                        data_uuid="not-a-uuid", category="c", labels=[labels_pb2.NewLabel(name="x")]
                    )
                )
            ),
            await status_of(
                labels.AddLabels(
                    labels_pb2.AddLabelsRequest(data_uuid=target, category="c", labels=[])
                )
            ),
        ]
        return before, resp, after, inst, errs

    before, resp, after, inst, errs = with_server(tmp_path, body)
    assert before == []
    assert (resp.project, resp.data_uuid, resp.type) == (
        scene.project,
        target,
        common_pb2.DATA_TYPE_POINTCLOUD,
    )
    got = {(lb.category, lb.name, lb.instance_uuid) for lb in resp.labels}
    assert got == {
        ("objects", "tree", ""),
        ("manual", "bicycle", ""),
        ("manual", "wheel", INSTANCE),
    }
    assert [r.uuid for r in after] == [target]
    assert target in {r.uuid for r in inst}
    assert [c for c, _ in errs] == [
        grpc.StatusCode.NOT_FOUND,
        grpc.StatusCode.NOT_FOUND,
        grpc.StatusCode.INVALID_ARGUMENT,
        grpc.StatusCode.INVALID_ARGUMENT,
        grpc.StatusCode.INVALID_ARGUMENT,
    ]
    # Written into the file: the reader sees them, and a fresh load indexes them.
    with ProjectReader(scene.path) as reader:
        names = {(lb.category, lb.name) for lb in reader.read_pointcloud(target, False).labels}
    assert {("manual", "bicycle"), ("manual", "wheel"), ("objects", "tree")} == names
    vault, _ = Vault.open(tmp_path)
    stats = vault.projects()[0]
    assert stats.categories["manual"] == ["bicycle", "wheel"]


# ------------------------------------------------------------------ health, reflection
def test_health_and_reflection(scenes: tuple[Path, Scene, Scene]) -> None:
    folder, _, _ = scenes

    async def body(ch: grpc.aio.Channel, srv: app.RunningServer) -> tuple[Any, ...]:
        health = health_pb2_grpc.HealthStub(ch)
        overall = await health.Check(health_pb2.HealthCheckRequest(service=""))
        per = [
            (await health.Check(health_pb2.HealthCheckRequest(service=name))).status
            for name in (
                "sensorvault.v1.QueryService",
                "sensorvault.v1.MetaService",
                "sensorvault.v1.LabelService",
            )
        ]
        unknown = await status_of(health.Check(health_pb2.HealthCheckRequest(service="nope")))
        refl = reflection_pb2_grpc.ServerReflectionStub(ch)
        requests = [
            reflection_pb2.ServerReflectionRequest(list_services=""),
            reflection_pb2.ServerReflectionRequest(
                file_containing_symbol="sensorvault.v1.QueryService"
            ),
        ]
        answers = [a async for a in refl.ServerReflectionInfo(iter(requests))]
        return overall, per, unknown, answers

    overall, per, unknown, answers = with_server(folder, body)
    assert overall.status == health_pb2.HealthCheckResponse.SERVING
    assert per == [health_pb2.HealthCheckResponse.SERVING] * 3
    assert unknown[0] == grpc.StatusCode.NOT_FOUND
    listed = {s.name for s in answers[0].list_services_response.service}
    assert {
        "sensorvault.v1.QueryService",
        "sensorvault.v1.MetaService",
        "sensorvault.v1.LabelService",
        "grpc.health.v1.Health",
        "grpc.reflection.v1alpha.ServerReflection",
    } <= listed
    assert answers[1].file_descriptor_response.file_descriptor_proto


# ------------------------------------------------------------------ robustness
def test_concurrent_clients(scenes: tuple[Path, Scene, Scene]) -> None:
    folder, a, b = scenes

    async def body(ch: grpc.aio.Channel, srv: app.RunningServer) -> list[Any]:
        address = srv.address

        async def client(i: int) -> tuple[list[str], int]:
            async with grpc.aio.insecure_channel(address) as own:
                stub = query_pb2_grpc.QueryServiceStub(own)
                meta = meta_pb2_grpc.MetaServiceStub(own)
                q = query_pb2.Query(sort_by_time=True, with_data=i % 2 == 0)
                results, projects = await asyncio.gather(
                    collect(stub.Query(q)), meta.ListProjects(meta_pb2.ListProjectsRequest())
                )
                return [f"{r.project}/{r.uuid}" for r in results], len(projects.projects)

        return list(await asyncio.gather(*(client(i) for i in range(8))))

    answers = with_server(folder, body)
    first = answers[0]
    assert len(first[0]) == len(a.all_data) + len(b.all_data)
    assert first[1] == 2
    assert all(ans == first for ans in answers)


def test_unexpected_error_is_internal_and_server_survives(
    scenes: tuple[Path, Scene, Scene], monkeypatch: pytest.MonkeyPatch
) -> None:
    folder, _, _ = scenes

    def boom(self: Vault) -> None:
        raise RuntimeError("secret detail that must not leak")

    monkeypatch.setattr(Vault, "projects", boom)

    async def body(ch: grpc.aio.Channel, srv: app.RunningServer) -> tuple[Any, ...]:
        meta = meta_pb2_grpc.MetaServiceStub(ch)
        err = await status_of(meta.ListProjects(meta_pb2.ListProjectsRequest()))
        still = await collect(query_pb2_grpc.QueryServiceStub(ch).Query(query_pb2.Query()))
        return err, still

    (code, details), still = with_server(folder, body)
    assert code == grpc.StatusCode.INTERNAL
    assert "secret" not in details and details == grpc_api.INTERNAL_MESSAGE
    assert still


def test_error_table_follows_the_mro() -> None:
    class Custom(errors.InvalidArgument):
        pass

    assert grpc_api.status_for(Custom("x")) == grpc.StatusCode.INVALID_ARGUMENT
    assert grpc_api.status_for(errors.MissingTransform("x")) == grpc.StatusCode.NOT_FOUND
    assert grpc_api.status_for(errors.ResourceExhausted("x")) == grpc.StatusCode.RESOURCE_EXHAUSTED
    assert grpc_api.status_for(ValueError("x")) is None


def test_listen_address_validation() -> None:
    with pytest.raises(UsageError, match="HOST:PORT"):
        app.parse_listen("9090")
    assert app.parse_listen("127.0.0.1:0") == ("127.0.0.1", 0)


def test_concurrent_label_writes_and_reads(tmp_path: Path) -> None:
    scene = write_scene(tmp_path, "busy")
    targets = [*scene.images, *scene.clouds]

    async def body(ch: grpc.aio.Channel, srv: app.RunningServer) -> tuple[Any, ...]:
        labels = labels_pb2_grpc.LabelServiceStub(ch)
        stub = query_pb2_grpc.QueryServiceStub(ch)

        async def write(i: int, uid: str) -> labels_pb2.AddLabelsResponse:
            return await labels.AddLabels(labels_pb2.AddLabelsRequest(
                data_uuid=uid, category="batch", labels=[labels_pb2.NewLabel(name=f"n{i}")]))

        async def read() -> int:
            return len(await collect(stub.Query(query_pb2.Query(with_data=True))))

        outcome = await asyncio.gather(*(write(i, u) for i, u in enumerate(targets)),
                                       *(read() for _ in range(4)))
        after = await collect(stub.Query(query_pb2.Query(
            labels=[query_pb2.LabelFilter(category="batch", name=f"n{i}")
                    for i in range(len(targets))])))
        return outcome, after

    outcome, after = with_server(tmp_path, body)
    writes, reads = outcome[: len(targets)], outcome[len(targets):]
    assert [w.data_uuid for w in writes] == targets
    assert reads == [len(scene.all_data)] * 4
    assert sorted(r.uuid for r in after) == sorted(targets)
    vault, _ = Vault.open(tmp_path)
    assert vault.projects()[0].categories["batch"] == sorted(f"n{i}" for i in range(len(targets)))


def test_cancelled_stream_leaves_the_server_serving(scenes: tuple[Path, Scene, Scene]) -> None:
    folder, a, b = scenes

    async def body(ch: grpc.aio.Channel, srv: app.RunningServer) -> tuple[Any, ...]:
        stub = query_pb2_grpc.QueryServiceStub(ch)
        call = stub.Query(query_pb2.Query(with_data=True, sort_by_time=True))
        first = await call.read()
        call.cancel()
        with pytest.raises(asyncio.CancelledError):
            await call.read()
        again = await collect(stub.Query(query_pb2.Query()))
        return first, again

    first, again = with_server(folder, body)
    assert first.uuid
    assert len(again) == len(a.all_data) + len(b.all_data)
