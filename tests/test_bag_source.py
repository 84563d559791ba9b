"""BagSource over the real ROS 1 bags and over rosbag2 .mcap / .db3 made with rosbags."""

from __future__ import annotations

import asyncio
import re
from pathlib import Path

import bagmaker as bm
import numpy as np
import pytest
from bagmaker import FakeSink
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from recorder import convert
from recorder import ros_types as rt
from recorder.bag_source import BagSource
from recorder.envelope import Encoding, Envelope
from recorder.errors import SourceError
from recorder.router import MessageRouter
from tests.testdata import LUMINAR, TILT


class FakeIngest:
    """Collects envelopes; optionally sets ``stop`` after some or refuses (closed) after some."""

    def __init__(self, stop_after: int | None = None, close_after: int | None = None) -> None:
        self.items: list[Envelope] = []
        self.stop = asyncio.Event()
        self.stop_after = stop_after
        self.close_after = close_after
        self.offered = 0

    def offer(self, env: Envelope) -> bool:
        self.offered += 1
        return False

    async def put(self, env: Envelope) -> bool:
        if self.close_after is not None and len(self.items) >= self.close_after:
            return False
        await asyncio.sleep(0)  # a real ingest yields to the loop while waiting for room
        self.items.append(env)
        if self.stop_after is not None and len(self.items) >= self.stop_after:
            self.stop.set()
        return True


def run(src: BagSource, ingest: FakeIngest) -> int:
    async def main() -> int:
        return await src.run(ingest, ingest.stop)

    return asyncio.run(main())


# ---------------------------------------------------------------- real ROS 1 bags
def test_tilt_laser_bag_all_messages_in_log_order() -> None:
    src = BagSource(TILT)
    summary = {s.topic: s for s in src.topics()}
    assert summary["/tf"].msgtype == rt.TF_MESSAGE and summary["/tf"].supported
    assert summary["/tf"].count == 711 and not summary["/tf"].as_object
    assert summary["/imu_data"].msgtype == "sensor_msgs/msg/Imu"
    assert not summary["/imu_data"].supported
    assert src.total_messages() == 4093
    ingest = FakeIngest()
    assert run(src, ingest) == 4093
    assert len(ingest.items) == 4093 and ingest.offered == 0
    stamps = [e.recv_ns for e in ingest.items]
    assert stamps == sorted(stamps)
    assert src.start_ns <= stamps[0] and stamps[-1] < src.end_ns
    tf = [e for e in ingest.items if e.topic == "/tf"]
    assert len(tf) == 711 and all(e.msgtype == rt.TF_MESSAGE and e.nbytes > 0 for e in tf)
    # supported types arrive decoded (in the reading thread), the others raw
    assert all(e.encoding is Encoding.OBJECT and e.payload.transforms for e in tf)
    imu = [e for e in ingest.items if e.topic == "/imu_data"]
    assert imu and all(e.encoding is Encoding.ROS1 for e in imu)
    assert all(len(e.payload) == e.nbytes for e in imu)


def test_luminar_topic_selection_and_routing() -> None:
    src = BagSource([LUMINAR], topics=["luminar_pointcloud"])
    assert src.selected_topics == ["/luminar_pointcloud"]
    assert src.total_messages() == 5
    ingest = FakeIngest()
    run(src, ingest)
    assert [e.topic for e in ingest.items] == ["/luminar_pointcloud"] * 5
    sink = FakeSink()
    router = MessageRouter(sink)
    for e in ingest.items:
        router.route(e)
    counts = router.close()
    assert counts.written == 5 and counts.bad == 0
    for pc in sink.clouds.values():
        assert pc.header.frame_id == "luminar_lidar"
        assert np.isfinite(pc.boundingbox).all() and (pc.boundingbox[3:] > pc.boundingbox[:3]).all()


def test_two_ros1_bags_merged() -> None:
    src = BagSource([LUMINAR, TILT], topics=["/tf", "/luminar_pointcloud"])
    assert src.total_messages() == 716
    ingest = FakeIngest()
    assert run(src, ingest) == 716


def test_errors_are_source_errors(tmp_path: Path) -> None:
    with pytest.raises(SourceError, match="does not exist"):
        BagSource(tmp_path / "missing.bag")
    junk = tmp_path / "junk.bag"
    junk.write_bytes(b"this is not a bag at all" * 10)
    with pytest.raises(SourceError, match="cannot read bag"):
        BagSource(junk)
    with pytest.raises(SourceError, match="/nope"):
        BagSource(TILT, topics=["/tf", "/nope"])
    folder = bm.write_ros2_bag(tmp_path / "b", bm.camera_scene(1))
    with pytest.raises(SourceError, match="mix"):
        BagSource([TILT, folder])
    with pytest.raises(SourceError):
        BagSource([])


# ---------------------------------------------------------------- rosbag2 made here
@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_rosbag2_scene_through_router(tmp_path: Path, storage: str) -> None:
    recs = bm.camera_scene(4)
    folder = bm.write_ros2_bag(tmp_path / "rec", recs, storage=storage)
    src = BagSource(folder)
    assert src.total_messages() == len(recs)
    assert {s.topic for s in src.topics() if s.supported} == {
        r.topic for r in recs if rt.is_supported(r.msgtype)
    }
    assert not any(s.as_object for s in src.topics())
    ingest = FakeIngest()
    run(src, ingest)
    assert [(e.topic, e.recv_ns) for e in ingest.items] == [(r.topic, r.t_ns) for r in recs]
    assert all(
        e.encoding is (Encoding.OBJECT if rt.is_supported(e.msgtype) else Encoding.CDR)
        for e in ingest.items
    )
    sink = FakeSink()
    router = MessageRouter(sink)
    for e in ingest.items:
        router.route(e)
    counts = router.close()
    assert counts.bad == 0 and counts.unsupported == 4
    assert len(sink.images) == 8 and len(sink.clouds) == 4 and len(sink.intrinsics) == 1
    assert all([lb.name for lb in i.labels] or sink.labels_of(i.uuid) for i in sink.images.values())


def test_single_mcap_and_db3_files(tmp_path: Path) -> None:
    recs = bm.camera_scene(2)
    for storage, suffix in (("mcap", ".mcap"), ("sqlite3", ".db3")):
        folder = bm.write_ros2_bag(tmp_path / storage, recs, storage=storage)
        [file] = folder.glob("*" + suffix)
        src = BagSource(file)
        assert src.total_messages() == len(recs)
        ingest = FakeIngest()
        assert run(src, ingest) == len(recs)


def test_ros1_bag_made_here(tmp_path: Path) -> None:
    recs = bm.camera_scene(3, ros1=True)
    path = bm.write_ros1_bag(tmp_path / "scene.bag", recs)
    src = BagSource(path)
    assert not any(s.as_object for s in src.topics())
    ingest = FakeIngest()
    run(src, ingest)
    sink = FakeSink()
    router = MessageRouter(sink)
    sent = {(r.topic, r.t_ns): r.msg for r in recs}
    images = 0
    for e in ingest.items:
        if e.msgtype == rt.IMAGE:  # parsed in the reading thread, pixels not copied
            assert e.encoding is Encoding.OBJECT
            assert isinstance(e.payload, convert.RawImageMsg)
            assert isinstance(e.payload.data, memoryview)
            got = convert.image_from_ros(e.payload, "u")
            want = convert.image_from_ros(sent[(e.topic, e.recv_ns)], "u")
            assert got.header == want.header and got.header.seq == want.header.seq
            assert (got.height, got.width, got.step, got.encoding, got.is_bigendian) == (
                want.height,
                want.width,
                want.step,
                want.encoding,
                want.is_bigendian,
            )
            assert bytes(got.data) == bytes(want.data) and len(got.data) > 0
            images += 1
        elif rt.is_supported(e.msgtype):
            assert e.encoding is Encoding.OBJECT  # decoded in the reading thread
        else:
            assert e.encoding is Encoding.ROS1 and len(e.payload) == e.nbytes
        router.route(e)
    counts = router.close()
    assert counts.bad == 0 and images == 3
    assert len(sink.images) == 6 and len(sink.intrinsics) == 1
    assert {(t.parent, t.child) for t in sink.transforms if t.static} == {
        ("base_link", bm.CAMERA_FRAME),
        ("base_link", bm.LIDAR_FRAME),
    }


def test_other_vision_msgs_revision_is_decoded_as_object(tmp_path: Path) -> None:
    """A bag with Foxy-era vision_msgs (string id in the hypothesis) still gives labels."""
    ts = get_typestore(Stores.ROS2_JAZZY)
    defs = {
        "vision_msgs/msg/ObjectHypothesisWithPose": (
            "string id\nfloat64 score\ngeometry_msgs/PoseWithCovariance pose\n"
        ),
        "vision_msgs/msg/BoundingBox2D": (
            "geometry_msgs/Pose2D center\nfloat64 size_x\nfloat64 size_y\n"
        ),
        "vision_msgs/msg/Detection2D": (
            "std_msgs/Header header\nvision_msgs/ObjectHypothesisWithPose[] results\n"
            "vision_msgs/BoundingBox2D bbox\nsensor_msgs/Image source_img\n"
            "bool is_tracking\nstring tracking_id\n"
        ),
        "vision_msgs/msg/Detection2DArray": (
            "std_msgs/Header header\nvision_msgs/Detection2D[] detections\n"
        ),
    }
    types = {}
    for name, text in defs.items():
        types.update(get_types_from_msg(text, name))
    ts.register(types)
    t = ts.types
    g = "geometry_msgs/msg/"
    pose = t[g + "PoseWithCovariance"](
        pose=t[g + "Pose"](
            position=t[g + "Point"](x=0.0, y=0.0, z=0.0),
            orientation=t[g + "Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
        ),
        covariance=np.zeros(36),
    )
    img = bm.image_msg(bm.T0, "cam")
    det = t["vision_msgs/msg/Detection2D"](
        header=img.header,
        results=[t["vision_msgs/msg/ObjectHypothesisWithPose"](id="tree", score=0.6, pose=pose)],
        bbox=t["vision_msgs/msg/BoundingBox2D"](
            center=t[g + "Pose2D"](x=1.0, y=1.0, theta=0.0), size_x=2.0, size_y=2.0
        ),
        source_img=bm.image_msg(0, "", width=0, height=0),
        is_tracking=True,
        tracking_id="tree-7",
    )
    arr = t["vision_msgs/msg/Detection2DArray"](header=img.header, detections=[det])
    recs = [
        bm.Rec("/cam/camera_info", rt.CAMERA_INFO, bm.T0, bm.camera_info_msg(bm.T0, "cam")),
        bm.Rec("/cam/image_raw", rt.IMAGE, bm.T0 + 1, img),
        bm.Rec("/cam/detections", rt.DETECTION2D_ARRAY, bm.T0 + 2, arr),
    ]
    folder = bm.write_ros2_bag(tmp_path / "foxy", recs, typestore=ts)
    expect = {"/cam/camera_info": False, "/cam/image_raw": False, "/cam/detections": True}
    # Humble-era metadata has no type hashes: the bag's own definitions are hashed instead
    hashless = bm.write_ros2_bag(tmp_path / "humble", recs, typestore=ts)
    meta = hashless / "metadata.yaml"
    text = meta.read_text()
    hashes = re.compile(r"type_description_hash:\s*RIHS01_[0-9a-f]{64}")
    assert len(hashes.findall(text)) == 3
    meta.write_text(hashes.sub("type_description_hash: ''", text))
    assert {s.topic: s.as_object for s in BagSource(hashless).topics()} == expect
    src = BagSource(folder)
    assert {s.topic: s.as_object for s in src.topics()} == expect
    ingest = FakeIngest()
    run(src, ingest)
    assert [e.encoding for e in ingest.items] == [Encoding.OBJECT] * 3
    # the detections were decoded with the bag's own (Foxy) definition
    assert ingest.items[2].payload.detections[0].results[0].id == "tree"
    sink = FakeSink()
    router = MessageRouter(sink)
    for e in ingest.items:
        router.route(e)
    [image] = sink.images.values()
    [label] = [lb for _, _, ls in sink.added for lb in ls]
    assert (label.name, label.confidence) == ("tree", 0.6)
    assert label.instance_uuid == convert.instance_uuid("tree-7")
    assert sink.added[0][0] == image.uuid


# ---------------------------------------------------------------- stopping
def test_stop_event_ends_run_early(tmp_path: Path) -> None:
    src = BagSource(TILT)
    ingest = FakeIngest(stop_after=10)
    sent = run(src, ingest)
    assert sent == 10 == len(ingest.items)


def test_closed_ingest_ends_run(tmp_path: Path) -> None:
    src = BagSource(TILT)
    ingest = FakeIngest(close_after=100)
    assert run(src, ingest) == 100


def test_corrupt_rosbag2_is_source_error(tmp_path: Path) -> None:
    folder = bm.write_ros2_bag(tmp_path / "r", bm.camera_scene(2), storage="sqlite3")
    [db] = folder.glob("*.db3")
    db.write_bytes(b"\x00" * 4096)
    with pytest.raises(SourceError):
        src = BagSource(folder)
        run(src, FakeIngest())


# ---------------------------------------------------------------- into a real project file
def test_bag_to_project_file(tmp_path: Path) -> None:
    """Bag -> BagSource -> MessageRouter -> ProjectWriter -> ProjectReader round trip."""
    import uuid

    from recorder.h5reader import ProjectReader
    from recorder.h5writer import ProjectWriter

    folder = bm.write_ros2_bag(tmp_path / "rec", bm.camera_scene(3))
    ingest = FakeIngest()
    run(BagSource(folder), ingest)
    project = str(uuid.uuid4())
    path = tmp_path / f"{project}.h5"
    writer = ProjectWriter(path, project_uuid=project, name="t", frame_id="odom")
    router = MessageRouter(writer)
    for e in ingest.items:
        router.route(e)
    counts = router.close()
    writer.close(counts.per_topic)
    with ProjectReader(path) as reader:
        images = [reader.read_image(u) for u in reader.image_uuids()]
        clouds = [reader.read_pointcloud(u) for u in reader.pointcloud_uuids()]
        [ci_uuid] = reader.intrinsics_uuids()
        ci = reader.read_intrinsics(ci_uuid)
    assert len(images) == 6 and len(clouds) == 3
    assert {i.camera_intrinsics_uuid for i in images} == {ci_uuid}
    assert not ci.estimated and ci.k[0] == 30.0
    compressed = [i for i in images if i.compressed_format]
    assert len(compressed) == 3 and all((i.width, i.height) == (32, 24) for i in compressed)
    assert all([lb.name for lb in i.labels] == ["person"] for i in images)
    assert all([lb.name for lb in c.labels] == ["car"] for c in clouds)
    for c in clouds:  # the stored blob is the raw cloud: x, y, z, intensity float32
        blob = np.frombuffer(bytes(c.data), dtype="<f4").reshape(-1, 4)[:, :3]
        good = blob[np.isfinite(blob).all(axis=1)]
        assert len(good) == len(blob) - 3  # lidar_points marks three returns invalid
        np.testing.assert_array_equal(
            c.boundingbox, np.concatenate([good.min(axis=0), good.max(axis=0)])
        )


def test_cancelled_run_finishes_cleanly() -> None:
    class Stuck(FakeIngest):
        async def put(self, env: Envelope) -> bool:
            self.items.append(env)
            if len(self.items) >= 3:
                await asyncio.Event().wait()  # never returns: a queue that never drains
            return True

    async def main() -> tuple[bool, int]:
        ingest = Stuck()
        task = asyncio.ensure_future(BagSource(TILT).run(ingest, ingest.stop))
        while len(ingest.items) < 3:
            await asyncio.sleep(0)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        return task.cancelled(), len(ingest.items)

    assert asyncio.run(main()) == (True, 3)


# ---------------------------------------------------------------- the raw ROS 1 reader
def _rosbags_messages(paths: list[Path]) -> list[tuple[str, int, bytes]]:
    from rosbags.highlevel import AnyReader

    with AnyReader(paths, default_typestore=rt.ROS1_TYPESTORE) as reader:
        return [(c.topic, t, bytes(raw)) for c, t, raw in reader.messages()]


def _raw_messages(paths: list[Path]) -> list[tuple[str, int, bytes]]:
    from rosbags.highlevel import AnyReader

    from recorder.bag_source import _ros1_messages

    with AnyReader(paths, default_typestore=rt.ROS1_TYPESTORE) as reader:
        return [
            (c.topic, t, bytes(raw)) for c, t, raw in _ros1_messages(reader, reader.connections)
        ]


@pytest.mark.parametrize("compression", [None, "BZ2", "LZ4"])
def test_raw_ros1_reader_gives_what_rosbags_gives(tmp_path: Path, compression: str | None) -> None:
    from rosbags.rosbag1 import Writer as Writer1

    recs = bm.camera_scene(3, ros1=True)
    path = tmp_path / "c.bag"
    writer = Writer1(path)
    if compression is not None:
        writer.set_compression(getattr(Writer1.CompressionFormat, compression))
    writer.chunk_threshold = 3000  # several chunks, some holding a single message
    with writer:
        conns: dict[str, object] = {}
        for rec in recs:
            if rec.topic not in conns:
                conns[rec.topic] = writer.add_connection(
                    rec.topic, rec.msgtype, typestore=rt.ROS1_TYPESTORE
                )
            writer.write(conns[rec.topic], rec.t_ns, bm.serialize(rec, ros1=True))
    want = _rosbags_messages([path])
    assert len(want) == len(recs)
    assert _raw_messages([path]) == want


def test_raw_ros1_reader_real_bags_and_merge() -> None:
    for paths in ([TILT], [LUMINAR], [LUMINAR, TILT]):
        assert _raw_messages(paths) == _rosbags_messages(paths)


def test_truncated_ros1_chunk_is_source_error(tmp_path: Path) -> None:
    from rosbags.highlevel import AnyReader

    from recorder import rosbag1_raw

    recs = bm.camera_scene(2, ros1=True)
    path = bm.write_ros1_bag(tmp_path / "t.bag", recs)
    with AnyReader([path], default_typestore=rt.ROS1_TYPESTORE) as reader:
        owner = reader.connections[0].owner
        first = min(owner.chunks)
        info = owner.chunks[first]
        owner.chunks[first] = info._replace(datasize=10)  # the index claims a tiny chunk
        with pytest.raises(SourceError, match="truncated"):
            list(rosbag1_raw.messages(owner, owner.connections))


def test_undecodable_messages_stay_raw_and_count_bad(tmp_path: Path) -> None:
    from rosbags.rosbag1 import Writer as Writer1

    img = bm.image_msg(bm.T0, "cam", ros1=True)
    good = bytes(rt.ROS1_TYPESTORE.serialize_ros1(img, rt.IMAGE))
    info = bm.camera_info_msg(bm.T0, "cam", ros1=True)
    good_info = bytes(rt.ROS1_TYPESTORE.serialize_ros1(info, rt.CAMERA_INFO))
    path = tmp_path / "bad.bag"
    with Writer1(path) as w:
        c_img = w.add_connection("/cam/image_raw", rt.IMAGE, typestore=rt.ROS1_TYPESTORE)
        c_info = w.add_connection("/cam/camera_info", rt.CAMERA_INFO, typestore=rt.ROS1_TYPESTORE)
        w.write(c_info, bm.T0, good_info[:-3])  # truncated
        w.write(c_info, bm.T0 + 1, good_info)
        w.write(c_img, bm.T0 + 2, good[:-1])  # one pixel byte short
        w.write(c_img, bm.T0 + 3, good + b"\0")  # one byte too many
        w.write(c_img, bm.T0 + 4, good)
    ingest = FakeIngest()
    assert run(BagSource(path), ingest) == 5
    assert [e.encoding for e in ingest.items] == [
        Encoding.ROS1, Encoding.OBJECT, Encoding.ROS1, Encoding.ROS1, Encoding.OBJECT
    ]  # fmt: skip
    sink = FakeSink()
    router = MessageRouter(sink)
    for e in ingest.items:
        router.route(e)
    counts = router.close()
    assert counts.bad == 3 and counts.written == 2 and len(sink.images) == 1


# ---------------------------------------------------------------- into the session's Ingest
@pytest.mark.parametrize("queue_bytes", [64 * 1024, 128 * 1024 * 1024])  # waits / polls
def test_reading_thread_puts_into_a_real_ingest(queue_bytes: int) -> None:
    """The reader thread puts straight into the byte queue; a slow consumer loses nothing."""
    import threading
    import time

    from recorder.byte_queue import ByteQueue
    from recorder.ingest import Ingest
    from recorder.stats import RecorderStats

    queue: ByteQueue[Envelope] = ByteQueue(queue_bytes)
    stats = RecorderStats()
    got: list[Envelope] = []

    def consume() -> None:
        while (env := queue.get(timeout=5)) is not None:
            got.append(env)
            if len(got) % 500 == 0:
                time.sleep(0.05)  # the queue fills up meanwhile

    consumer = threading.Thread(target=consume)
    consumer.start()

    async def main() -> int:
        return await BagSource(TILT).run(Ingest(queue, stats), asyncio.Event())

    sent = asyncio.run(main())
    queue.close()
    consumer.join(10)
    assert sent == len(got) == 4093 and stats.totals().received == 4093
    assert [e.recv_ns for e in got] == sorted(e.recv_ns for e in got)


@pytest.mark.parametrize("poll", [True, False])
def test_closed_queue_ends_the_reading_thread(monkeypatch: pytest.MonkeyPatch, poll: bool) -> None:
    from recorder import ingest as ingest_mod
    from recorder.byte_queue import ByteQueue
    from recorder.ingest import Ingest
    from recorder.stats import RecorderStats

    monkeypatch.setattr(ingest_mod, "REFILL_QUEUE_BYTES", 0 if poll else 1 << 40)
    queue: ByteQueue[Envelope] = ByteQueue(4096)  # full after a few messages: the reader waits
    ingest = Ingest(queue, RecorderStats())

    async def main() -> int:
        task = asyncio.ensure_future(BagSource(TILT).run(ingest, asyncio.Event()))
        while len(queue) < 3:
            await asyncio.sleep(0.001)
        queue.close()  # the session stops: the reader gives up, nothing more is counted
        return await task

    sent = asyncio.run(main())
    assert 3 <= sent < 100 and ingest.stats.totals().received == sent
