"""MessageRouter: intrinsics dedup, camera linkage, holds, placeholders, labels, splits."""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Sequence
from typing import Any

import bagmaker as bm
import pytest
from bagmaker import FakeSink

from recorder import ros_types as rt
from recorder.envelope import Encoding, Envelope
from recorder.errors import WriterError
from recorder.model import PointCloud
from recorder.router import (
    HOLD_MAX_IMAGES,
    HOLD_MAX_WALL_NS,
    LABEL_WINDOW_NS,
    MessageRouter,
    RouteResult,
    image_camera_name,
)
from recorder.sink import KIND_IMAGE, KIND_POINTCLOUD

MS = 1_000_000


def env(topic: str, msgtype: str, msg: object, encoding: Encoding = Encoding.CDR) -> Envelope:
    if encoding is Encoding.OBJECT:
        return Envelope(topic, msgtype, msg, encoding, 0, 0)
    raw = bm.serialize(bm.Rec(topic, msgtype, 0, msg), ros1=encoding is Encoding.ROS1)
    return Envelope(topic, msgtype, raw, encoding, 0, len(raw))


def info(stamp: int, frame: str = "cam", topic: str = "/cam/camera_info", **kw: Any) -> Envelope:
    return env(topic, rt.CAMERA_INFO, bm.camera_info_msg(stamp, frame, **kw))


def image(stamp: int, frame: str = "cam", topic: str = "/cam/image_raw", **kw: Any) -> Envelope:
    return env(topic, rt.IMAGE, bm.image_msg(stamp, frame, **kw))


def compressed(
    stamp: int,
    frame: str = "cam",
    data: bytes | None = None,
    topic: str = "/cam/image_raw/compressed",
) -> Envelope:
    payload = data if data is not None else bm.png_bytes(bm.pixels(32, 24, 3, 0))
    return env(topic, rt.COMPRESSED_IMAGE, bm.compressed_image_msg(stamp, frame, payload))


def det2d(
    stamp: int,
    frame: str = "cam",
    names: Sequence[str] = ("person",),
    topic: str = "/cam/detections",
) -> Envelope:
    msg = bm.detection2d_array_msg(stamp, frame, [([(n, 0.5)], "") for n in names])
    return env(topic, rt.DETECTION2D_ARRAY, msg)


def cloud(stamp: int, frame: str = "lidar") -> Envelope:
    return env("/lidar/points", rt.POINTCLOUD2, bm.pointcloud_msg(stamp, frame, bm.lidar_points(1)))


class Clock:
    def __init__(self) -> None:
        self.now = 0

    def __call__(self) -> int:
        return self.now


def make(**kw: Any) -> tuple[MessageRouter, FakeSink]:
    sink = FakeSink()
    return MessageRouter(sink, **kw), sink


# ---------------------------------------------------------------- intrinsics
def test_identical_camera_info_is_one_group_and_change_makes_new() -> None:
    router, sink = make()
    results = [router.route(info(bm.T0 + i * 100 * MS)) for i in range(5)]
    assert results == [RouteResult.WRITTEN] + [RouteResult.SKIPPED] * 4
    assert len(sink.intrinsics) == 1
    first = next(iter(sink.intrinsics))
    router.route(image(bm.T0))
    assert router.route(info(bm.T0 + 600 * MS, fx=40.0)) is RouteResult.WRITTEN
    router.route(image(bm.T0 + 600 * MS))
    assert router.route(info(bm.T0 + 700 * MS)) is RouteResult.SKIPPED  # back to the first
    router.route(image(bm.T0 + 700 * MS))
    assert len(sink.intrinsics) == 2
    refs = [img.camera_intrinsics_uuid for img in sink.images.values()]
    second = next(u for u in sink.intrinsics if u != first)
    assert refs == [first, second, first]
    assert sink.intrinsics[second].k[0] == 40.0
    counts = router.close().per_topic["/cam/camera_info"]
    assert (counts["written"], counts["skipped"]) == (2, 5)


def test_viewing_distance_from_camera_name_or_frame() -> None:
    router, sink = make(
        camera_max_viewing_distance={"/cam": 25.0, "other_frame": 3.0},
        default_max_viewing_distance=8.0,
    )
    router.route(info(bm.T0))
    router.route(info(bm.T0, frame="other_frame", topic="/b/camera_info"))
    router.route(info(bm.T0, frame="f3", topic="/c/camera_info"))
    mvd = sorted(ci.max_viewing_distance for ci in sink.intrinsics.values())
    assert mvd == [3.0, 8.0, 25.0]


def test_unusable_camera_info_becomes_estimated() -> None:
    router, sink = make()
    assert router.route(info(bm.T0, fx=0.0, fy=0.0, width=640, height=480)) is RouteResult.WRITTEN
    [ci] = sink.intrinsics.values()
    assert ci.estimated and ci.width == 640 and ci.k[0] == pytest.approx(320.0)
    assert router.route(info(bm.T0, fx=0.0, width=0, height=0, topic="/z/camera_info")) is (
        RouteResult.BAD
    )


# ---------------------------------------------------------------- linkage
def test_images_link_to_camera_of_their_namespace() -> None:
    router, sink = make()
    router.route(info(bm.T0, frame="fa", topic="/robot/cam_a/camera_info"))
    router.route(info(bm.T0, frame="fb", topic="/robot/cam_b/camera_info", fx=50.0))
    by_topic = {}
    for topic in (
        "/robot/cam_a/image_raw",
        "/robot/cam_a/image_raw/compressed",
        "/robot/cam_b/image_rect",
        "/robot/cam_b/deep/er/image",
    ):
        e = (
            compressed(bm.T0, "x", topic=topic)
            if topic.endswith("compressed")
            else image(bm.T0, "x", topic=topic)
        )
        assert router.route(e) is RouteResult.WRITTEN
        by_topic[topic] = list(sink.images.values())[-1].camera_intrinsics_uuid
    fa = next(u for u, c in sink.intrinsics.items() if c.header.frame_id == "fa")
    fb = next(u for u, c in sink.intrinsics.items() if c.header.frame_id == "fb")
    assert by_topic == {
        "/robot/cam_a/image_raw": fa,
        "/robot/cam_a/image_raw/compressed": fa,
        "/robot/cam_b/image_rect": fb,
        "/robot/cam_b/deep/er/image": fb,
    }


def test_image_falls_back_to_equal_frame_then_root_camera() -> None:
    router, sink = make()
    router.route(info(bm.T0, frame="front", topic="/sensors/front/camera_info"))
    assert router.route(image(bm.T0, frame="front", topic="/elsewhere/img")) is RouteResult.WRITTEN
    front = next(iter(sink.intrinsics))
    assert list(sink.images.values())[-1].camera_intrinsics_uuid == front
    assert router.route(image(bm.T0, frame="nope", topic="/elsewhere/img")) is RouteResult.HELD
    router.route(info(bm.T0, frame="root", topic="/camera_info", fx=77.0))
    root = next(u for u, c in sink.intrinsics.items() if c.header.frame_id == "root")
    assert list(sink.images.values())[-1].camera_intrinsics_uuid == root
    assert router.route(image(bm.T0, frame="nope", topic="/image_raw")) is RouteResult.WRITTEN
    assert list(sink.images.values())[-1].camera_intrinsics_uuid == root


def test_image_camera_name() -> None:
    assert image_camera_name("/ns/image_raw") == "/ns"
    assert image_camera_name("/ns/image_raw/compressed") == "/ns"
    assert image_camera_name("/image") == "/"


def test_compressed_of_unknown_format_takes_size_from_camera_info() -> None:
    router, sink = make()
    router.route(info(bm.T0, width=320, height=200))
    router.route(compressed(bm.T0, data=b"\x00\x11" * 50))
    [img] = sink.images.values()
    assert (img.width, img.height) == (320, 200)
    assert img.compressed_format == "png"  # as declared, even though the bytes are not


# ---------------------------------------------------------------- holds
def test_images_before_camera_info_are_held_then_linked_in_order() -> None:
    router, sink = make()
    held = [router.route(image(bm.T0 + i * 100 * MS, seed=i)) for i in range(3)]
    held.append(router.route(compressed(bm.T0 + 300 * MS)))
    assert held == [RouteResult.HELD] * 4
    assert sink.images == {}
    assert router.topic_counts()["/cam/image_raw"]["pending"] == 3
    assert router.route(info(bm.T0 + 350 * MS)) is RouteResult.WRITTEN
    [ci] = sink.intrinsics
    kinds = [k for k, _ in sink.calls]
    assert kinds == ["intrinsics"] + ["image"] * 4
    stamps = [img.header.stamp_ns - bm.T0 for img in sink.images.values()]
    assert stamps == [0, 100 * MS, 200 * MS, 300 * MS]
    assert all(img.camera_intrinsics_uuid == ci for img in sink.images.values())
    counts = router.close()
    assert counts.per_topic["/cam/image_raw"]["pending"] == 0
    assert counts.per_topic["/cam/image_raw"]["written"] == 3
    assert counts.estimated_images == 0 and counts.placeholder_intrinsics == 0


def test_hold_overflow_by_count_writes_placeholder_then_goes_direct() -> None:
    router, sink = make(default_max_viewing_distance=6.0)
    results = [router.route(image(bm.T0 + i * MS)) for i in range(HOLD_MAX_IMAGES + 1)]
    assert results[:-1] == [RouteResult.HELD] * HOLD_MAX_IMAGES
    assert results[-1] is RouteResult.WRITTEN
    assert len(sink.images) == HOLD_MAX_IMAGES + 1
    [ph] = sink.intrinsics.values()
    assert ph.estimated and ph.max_viewing_distance == 6.0
    assert (ph.width, ph.height) == (32, 24)
    assert math.degrees(2 * math.atan(ph.width / 2 / ph.k[0])) == pytest.approx(90.0)
    assert router.route(image(bm.T0 + 999 * MS)) is RouteResult.WRITTEN  # no more holding
    # a real CameraInfo takes over for later images
    router.route(info(bm.T0 + 1000 * MS))
    router.route(image(bm.T0 + 1001 * MS))
    real = next(u for u, c in sink.intrinsics.items() if not c.estimated)
    assert list(sink.images.values())[-1].camera_intrinsics_uuid == real
    counts = router.close()
    assert counts.estimated_images == HOLD_MAX_IMAGES + 2
    assert counts.placeholder_intrinsics == 1


def test_hold_overflow_by_stamp_span() -> None:
    router, sink = make()
    assert router.route(image(bm.T0)) is RouteResult.HELD
    assert router.route(image(bm.T0 + 1500 * MS)) is RouteResult.HELD
    assert router.route(image(bm.T0 + 2100 * MS)) is RouteResult.WRITTEN
    assert len(sink.images) == 3
    assert all(sink.intrinsics[i.camera_intrinsics_uuid].estimated for i in sink.images.values())


def test_hold_expires_by_wall_clock_on_tick() -> None:
    clock = Clock()
    router, sink = make(clock=clock)
    assert router.route(image(bm.T0)) is RouteResult.HELD
    clock.now += HOLD_MAX_WALL_NS // 2
    router.tick()
    assert sink.images == {}
    clock.now += HOLD_MAX_WALL_NS
    router.tick()
    assert len(sink.images) == 1


def test_close_flushes_holds_against_placeholder() -> None:
    router, sink = make()
    router.route(image(bm.T0, topic="/a/image_raw", frame="fa", width=64, height=48))
    router.route(image(bm.T0, topic="/b/image_raw", frame="fb"))
    counts = router.close()
    assert len(sink.images) == 2
    assert counts.placeholder_intrinsics == 2
    assert {(c.header.frame_id, c.width) for c in sink.intrinsics.values()} == {
        ("fa", 64),
        ("fb", 32),
    }
    assert all(c.estimated for c in sink.intrinsics.values())


# ---------------------------------------------------------------- labels
def test_detections_after_data_added_to_raw_and_compressed() -> None:
    router, sink = make()
    router.route(info(bm.T0))
    router.route(image(bm.T0))
    router.route(compressed(bm.T0))
    router.route(image(bm.T0 + 100 * MS))
    assert router.route(det2d(bm.T0, names=("person", "dog"))) is RouteResult.WRITTEN
    raw, comp, later = list(sink.images)
    assert {u for u, _, _ in sink.added} == {raw, comp}
    assert sink.labels_of(raw) == ["person", "dog"]
    assert sink.labels_of(later) == []
    [(_, kind, labels), _] = sink.added
    assert kind == KIND_IMAGE
    assert labels[0].category == "cam_detections"


def test_detections_before_data_go_into_the_record() -> None:
    router, sink = make(detection_categories={"/cam/detections": "yolo"})
    assert router.route(det2d(bm.T0)) is RouteResult.HELD
    assert router.topic_counts()["/cam/detections"]["pending"] == 1
    router.route(info(bm.T0))
    router.route(image(bm.T0))
    [img] = sink.images.values()
    assert [(lb.name, lb.category) for lb in img.labels] == [("person", "yolo")]
    assert sink.added == []
    c = router.close().per_topic["/cam/detections"]
    assert (c["written"], c["pending"], c["unmatched"]) == (1, 0, 0)


def test_detections_for_held_image_attach_on_release() -> None:
    router, sink = make()
    assert router.route(image(bm.T0)) is RouteResult.HELD
    assert router.route(det2d(bm.T0)) is RouteResult.HELD
    router.route(info(bm.T0))
    [img] = sink.images.values()
    assert [lb.name for lb in img.labels] == ["person"]


def test_3d_detections_label_clouds() -> None:
    router, sink = make()
    router.route(cloud(bm.T0))
    msg = bm.detection3d_array_msg(bm.T0, "lidar", [([("car", 0.7)], "")])
    assert router.route(env("/lidar/detections", rt.DETECTION3D_ARRAY, msg)) is (
        RouteResult.WRITTEN
    )
    [(uuid, kind, labels)] = sink.added
    assert kind == KIND_POINTCLOUD and uuid in sink.clouds
    assert [lb.name for lb in labels] == ["car"]
    # a 3D detection does not label an image of the same stamp and frame
    router.route(info(bm.T0, frame="lidar"))
    router.route(image(bm.T0, frame="lidar"))
    assert all(not img.labels for img in sink.images.values())


def test_unmatched_detections_counted_at_close_and_on_expiry() -> None:
    router, sink = make()
    router.route(info(bm.T0))
    router.route(det2d(bm.T0 + 50 * MS, names=("a", "b")))  # no image with this stamp
    router.route(det2d(bm.T0 + 60 * MS, frame="elsewhere"))
    router.route(image(bm.T0 + LABEL_WINDOW_NS + 100 * MS))  # data moved on: first expire
    assert router.topic_counts()["/cam/detections"]["unmatched"] == 2
    router.route(det2d(bm.T0 + LABEL_WINDOW_NS + 200 * MS))
    counts = router.close()
    c = counts.per_topic["/cam/detections"]
    assert (c["unmatched"], c["skipped"], c["written"], c["pending"]) == (3, 3, 0, 0)
    assert counts.unmatched_labels == 4
    assert all(not img.labels for img in sink.images.values())


def test_empty_detection_array_is_skipped() -> None:
    router, _ = make()
    msg = bm.detection2d_array_msg(bm.T0, "cam", [])
    assert router.route(env("/d", rt.DETECTION2D_ARRAY, msg)) is RouteResult.SKIPPED


# ---------------------------------------------------------------- other types and errors
def test_unsupported_and_bad_are_counted_not_raised() -> None:
    router, sink = make()
    assert router.route(env("/chatter", "std_msgs/msg/String", bm.string_msg("x"))) is (
        RouteResult.SKIPPED_UNSUPPORTED
    )
    assert (
        router.route(
            Envelope("/cam/image_raw", rt.IMAGE, b"\x00\x01\x00\x00junk", Encoding.CDR, 0, 8)
        )
        is RouteResult.BAD
    )
    assert router.route(Envelope("/obj", rt.IMAGE, object(), Encoding.OBJECT, 0, 0)) is (
        RouteResult.BAD
    )
    assert router.route(Envelope("/tf", "tf/tfMessage", b"\x01", Encoding.ROS1, 0, 1)) is (
        RouteResult.BAD
    )
    counts = router.close()
    assert (counts.unsupported, counts.bad, counts.written) == (1, 3, 0)
    assert sink.calls == []


def test_sink_errors_propagate() -> None:
    class Broken(FakeSink):
        def write_pointcloud(self, pc: PointCloud) -> None:
            raise WriterError("disk gone")

    router = MessageRouter(Broken())
    with pytest.raises(WriterError):
        router.route(cloud(bm.T0))


def test_ros1_and_object_envelopes() -> None:
    router, sink = make()
    r1 = env(
        "/cam/camera_info",
        rt.CAMERA_INFO,
        bm.camera_info_msg(bm.T0, "/cam", ros1=True),
        Encoding.ROS1,
    )
    assert router.route(r1) is RouteResult.WRITTEN
    obj = env("/cam/image_raw", rt.IMAGE, bm.image_msg(bm.T0, "/cam"), Encoding.OBJECT)
    assert router.route(obj) is RouteResult.WRITTEN
    [img] = sink.images.values()
    assert img.header.frame_id == "cam"
    assert img.camera_intrinsics_uuid in sink.intrinsics


def test_tf_static_and_dynamic() -> None:
    router, sink = make()
    st = bm.tf_msg([bm.transform_stamped(bm.T0, "/base", "/cam", (1, 0, 0))])
    assert router.route(env("/tf_static", rt.TF_MESSAGE, st)) is RouteResult.WRITTEN
    dyn = bm.tf_msg([bm.transform_stamped(bm.T0, "odom", "base", (0, 1, 0))])
    assert router.route(env("/tf", rt.TF_MESSAGE, dyn)) is RouteResult.WRITTEN
    assert router.route(env("/tf", rt.TF_MESSAGE, bm.tf_msg([]))) is RouteResult.SKIPPED
    broken = bm.tf_msg([bm.transform_stamped(bm.T0, "a", "a", (0, 1, 0))])
    assert router.route(env("/tf", rt.TF_MESSAGE, broken)) is RouteResult.BAD
    assert [(t.parent, t.child, t.static) for t in sink.transforms] == [
        ("base", "cam", True),
        ("odom", "base", False),
    ]


# ---------------------------------------------------------------- whole scene, splitting
def scene_envelopes(frames: int = 5) -> list[Envelope]:
    return [env(r.topic, r.msgtype, r.msg) for r in bm.camera_scene(frames)]


def test_scene_counts_and_outcome_callback() -> None:
    outcomes: Counter[tuple[str, str]] = Counter()
    sink = FakeSink()
    router = MessageRouter(sink, on_outcome=lambda t, c: outcomes.update([(t, c)]))
    envs = scene_envelopes(5)
    for e in envs:
        router.route(e)
    counts = router.close()
    assert sum(outcomes.values()) == len(envs)
    for topic, c in counts.per_topic.items():
        assert c["written"] == outcomes[(topic, "written")]
        assert c["skipped"] == outcomes[(topic, "skipped")] + outcomes[(topic, "unsupported")]
        assert c["unsupported"] == outcomes[(topic, "unsupported")]
        assert c["pending"] == 0
    assert len(sink.images) == 10 and len(sink.clouds) == 5 and len(sink.intrinsics) == 1
    assert counts.unsupported == 5 == sum(n for (_, c), n in outcomes.items() if c == "unsupported")
    for img in sink.images.values():
        assert sink.labels_of(img.uuid) == ["person"]
    for pc in sink.clouds.values():
        assert sink.labels_of(pc.uuid) == ["car"]


def test_replay_state_and_switch_sink() -> None:
    router, first = make()
    envs = scene_envelopes(4)
    for e in envs[: len(envs) // 2]:
        router.route(e)
    state = router.replay_state()
    assert [ci.uuid for ci in state.intrinsics] == list(first.intrinsics)
    assert {(t.parent, t.child) for t in state.static_transforms} == {
        ("base_link", bm.CAMERA_FRAME),
        ("base_link", bm.LIDAR_FRAME),
    }
    [dyn] = state.dynamic_transforms
    last_dyn = [t for t in first.transforms if not t.static][-1]
    assert dyn == last_dyn
    second = FakeSink()
    router.switch_sink(second)
    assert [k for k, _ in second.calls] == ["intrinsics", "tf", "tf", "tf"]
    for e in envs[len(envs) // 2 :]:
        router.route(e)
    router.close()
    # images in the second file reference the replayed intrinsics; no new group needed
    assert set(second.intrinsics) == set(first.intrinsics)
    assert second.images and all(
        i.camera_intrinsics_uuid in second.intrinsics for i in second.images.values()
    )


def test_begin_new_file_forgets_written_data() -> None:
    router, sink = make()
    router.route(cloud(bm.T0))
    router.begin_new_file()
    msg = bm.detection3d_array_msg(bm.T0, "lidar", [([("car", 0.7)], "")])
    assert router.route(env("/lidar/detections", rt.DETECTION3D_ARRAY, msg)) is RouteResult.HELD
    assert sink.added == []
    assert router.close().unmatched_label_groups == 1


def test_label_kinds_are_the_writers() -> None:
    from recorder import h5writer

    assert (KIND_IMAGE, KIND_POINTCLOUD) == (h5writer.KIND_IMAGE, h5writer.KIND_POINTCLOUD)


def test_ros1_style_type_names_are_normalized() -> None:
    router, sink = make()
    e = env("/tf", rt.TF_MESSAGE, bm.tf_msg([bm.transform_stamped(bm.T0, "a", "b", (1, 2, 3))]))
    legacy = Envelope(e.topic, "tf2_msgs/TFMessage", e.payload, e.encoding, 0, e.nbytes)
    assert router.route(legacy) is RouteResult.WRITTEN
    assert [(t.parent, t.child) for t in sink.transforms] == [("a", "b")]


def test_tf_static_is_the_topic_name_not_a_suffix() -> None:
    router, sink = make()
    for i, topic in enumerate(("/robot1/tf_static", "/not_tf_static", "tf_static")):
        msg = bm.tf_msg([bm.transform_stamped(bm.T0, "base", f"c{i}", (1, 0, 0))])
        assert router.route(env(topic, rt.TF_MESSAGE, msg)) is RouteResult.WRITTEN
    assert [(t.child, t.static) for t in sink.transforms] == [
        ("c0", True), ("c1", False), ("c2", True),
    ]
