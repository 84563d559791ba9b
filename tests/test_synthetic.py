"""The synthetic robot's geometry, messages and determinism, and the SyntheticSource."""

from __future__ import annotations

import asyncio
import math
from collections import defaultdict
from typing import Any

import numpy as np
import pytest

from recorder.envelope import Encoding, Envelope
from recorder.ros_types import TYPESTORE
from recorder.synthetic import (
    BASE_FRAME,
    LIDAR_FRAME,
    MAP_FRAME,
    NS,
    ODOM_FRAME,
    RobotConfig,
    SyntheticRobot,
    WorldObject,
    camera_detections_topic,
    camera_frame,
    image_topic,
    matrix_of,
    quaternion_of,
)
from recorder.synthetic_source import SyntheticSource

SMALL = RobotConfig(cameras=3, width=64, height=48, lidar_points=64)


def _tf_matrix(ts: Any) -> np.ndarray:
    t, q = ts.transform.translation, ts.transform.rotation
    out = np.eye(4)
    out[:3, :3] = matrix_of((q.x, q.y, q.z, q.w))
    out[:3, 3] = (t.x, t.y, t.z)
    return out


def _stamp(header: Any) -> int:
    return int(header.stamp.sec) * NS + int(header.stamp.nanosec)


# ---------------------------------------------------------------- config
@pytest.mark.parametrize(
    "bad",
    [
        {"cameras": -1},
        {"rate_hz": 0},
        {"hfov_deg": 180},
        {"encoding": "yuv422"},
        {"path": "spiral"},
        {"width": 2},
        {"lidar_points": 0},
        {"tf_static_period_s": -1.0},
    ],
)
def test_bad_config_rejected(bad: dict[str, Any]) -> None:
    with pytest.raises(ValueError):
        SyntheticRobot(RobotConfig(**bad))


# ---------------------------------------------------------------- poses along the path
def test_circle_path_poses_at_known_times() -> None:
    cfg = RobotConfig(path="circle", radius=5.0, speed=1.0, map_to_odom=(2.0, 1.0, 0.0, 0.0))
    robot = SyntheticRobot(cfg)
    quarter = math.pi * 5.0 / 2.0  # seconds to drive a quarter circle at 1 m/s
    cases = [
        (0.0, (7.0, 1.0), math.pi / 2),
        (quarter, (2.0, 6.0), math.pi),
        (2 * quarter, (-3.0, 1.0), -math.pi / 2),
    ]
    for t, (x, y), yaw in cases:
        pose = robot.pose_of(BASE_FRAME, cfg.start_ns + round(t * NS))
        np.testing.assert_allclose(pose[:3, 3], (x, y, 0.0), atol=1e-6)
        np.testing.assert_allclose(pose[:3, 0], (math.cos(yaw), math.sin(yaw), 0.0), atol=1e-6)
        np.testing.assert_allclose(pose[:3, 2], (0.0, 0.0, 1.0), atol=1e-9)


def test_line_path_with_rotated_odom() -> None:
    cfg = RobotConfig(path="line", speed=2.0, map_to_odom=(1.0, 0.0, 0.0, math.pi / 2))
    robot = SyntheticRobot(cfg)
    pose = robot.pose_of(BASE_FRAME, cfg.start_ns + 3 * NS)
    # 6 m along odom +x, which is map +y, starting at map (1, 0).
    np.testing.assert_allclose(pose[:3, 3], (1.0, 6.0, 0.0), atol=1e-9)
    np.testing.assert_allclose(pose[:3, 0], (0.0, 1.0, 0.0), atol=1e-9)
    np.testing.assert_allclose(robot.pose_of(ODOM_FRAME, cfg.start_ns)[:3, 3], (1.0, 0.0, 0.0))
    np.testing.assert_allclose(robot.pose_of(MAP_FRAME, cfg.start_ns), np.eye(4))


def test_camera_optical_frames() -> None:
    robot = SyntheticRobot(RobotConfig(cameras=4))
    for i in robot.camera_ids:
        mount = robot.static_transform(camera_frame(i))
        yaw = i * math.pi / 2
        forward = (math.cos(yaw), math.sin(yaw), 0.0)
        right = (math.sin(yaw), -math.cos(yaw), 0.0)
        np.testing.assert_allclose(mount[:3, 2], forward, atol=1e-12)  # z forward
        np.testing.assert_allclose(mount[:3, 0], right, atol=1e-12)  # x right
        np.testing.assert_allclose(mount[:3, 1], (0.0, 0.0, -1.0), atol=1e-12)  # y down
        assert np.linalg.det(mount[:3, :3]) == pytest.approx(1.0)


def test_quaternion_round_trip() -> None:
    rng = np.random.default_rng(3)
    for _ in range(50):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        m = matrix_of(tuple(q))
        back = np.array(quaternion_of(m))
        assert back[3] >= 0
        assert np.allclose(back, q) or np.allclose(back, -q)


# ---------------------------------------------------------------- tf chain
def test_tf_chain_matches_ground_truth() -> None:
    robot = SyntheticRobot(SMALL)
    static: dict[str, tuple[str, np.ndarray]] = {}
    dynamic: dict[int, np.ndarray] = {}
    image_stamps: list[tuple[int, int]] = []
    for m in robot.messages(2.0):
        if m.topic == "/tf_static":
            for ts in m.msg.transforms:
                static[ts.child_frame_id] = (ts.header.frame_id, _tf_matrix(ts))
        elif m.topic == "/tf":
            (ts,) = m.msg.transforms
            assert (ts.header.frame_id, ts.child_frame_id) == (ODOM_FRAME, BASE_FRAME)
            dynamic[_stamp(ts.header)] = _tf_matrix(ts)
        elif m.msgtype == "sensor_msgs/msg/Image":
            image_stamps.append((int(m.topic.split("_")[1].split("/")[0]), m.stamp_ns))
    assert static[ODOM_FRAME][0] == MAP_FRAME
    assert static[LIDAR_FRAME][0] == BASE_FRAME
    checked = 0
    for cam, stamp in image_stamps:
        if stamp not in dynamic:  # 15 Hz and 50 Hz stamps meet every 0.2 s
            continue
        parent, mount = static[camera_frame(cam)]
        assert parent == BASE_FRAME
        chain = static[ODOM_FRAME][1] @ dynamic[stamp] @ mount
        np.testing.assert_allclose(chain, robot.pose_of(camera_frame(cam), stamp), atol=1e-9)
        checked += 1
    assert checked == 3 * 10  # three cameras, stamps 0.0, 0.2, ... 1.8 s


# ---------------------------------------------------------------- messages
def test_messages_in_stamp_order_with_expected_counts() -> None:
    for cfg in (
        SMALL,
        RobotConfig(cameras=1, width=16, height=8, lidar=False, detections=False),
        RobotConfig(cameras=2, width=16, height=8, tf_static_period_s=0.5, rate_hz=7.0),
    ):
        robot = SyntheticRobot(cfg)
        counts: dict[str, int] = defaultdict(int)
        last = cfg.start_ns
        for m in robot.messages(1.5):
            assert m.stamp_ns >= last
            assert cfg.start_ns <= m.stamp_ns < cfg.start_ns + round(1.5 * NS)
            assert robot.topics()[m.topic] == m.msgtype
            header = getattr(m.msg, "header", None)
            if header is not None:
                assert _stamp(header) == m.stamp_ns
            last = m.stamp_ns
            counts[m.topic] += 1
        assert dict(counts) == robot.expected_counts(1.5)
        assert set(counts) == set(robot.topics())
        assert counts[image_topic(0)] == robot.expected_image_count(1.5)
    assert SyntheticRobot(SMALL).expected_image_count(1.0) == 15
    assert SyntheticRobot(SMALL).expected_image_count(1.01) == 16


def test_deterministic() -> None:
    a = [
        (m.stamp_ns, m.topic, bytes(TYPESTORE.serialize_cdr(m.msg, m.msgtype)))
        for m in SyntheticRobot(SMALL).messages(1.0)
    ]
    b = [
        (m.stamp_ns, m.topic, bytes(TYPESTORE.serialize_cdr(m.msg, m.msgtype)))
        for m in SyntheticRobot(SMALL).messages(1.0)
    ]
    assert a == b
    c = [m.stamp_ns for m in SyntheticRobot(RobotConfig(start_ns=5 * NS)).messages(0.5)]
    assert c[0] == 5 * NS


def test_images_distinct_and_recomputable() -> None:
    robot = SyntheticRobot(SMALL)
    seen: dict[int, list[np.ndarray]] = defaultdict(list)
    for m in robot.messages(1.0):
        if m.msgtype != "sensor_msgs/msg/Image":
            continue
        cam = int(m.msg.header.frame_id.split("_")[1])
        k = len(seen[cam])
        data = m.msg.data
        assert data.dtype == np.uint8 and data.size == m.msg.height * m.msg.step
        assert m.msg.step == 64 * 3 and m.msg.encoding == "rgb8"
        assert int.from_bytes(data[:8].tobytes(), "little") == k
        np.testing.assert_array_equal(data, robot.image_data(cam, k))
        seen[cam].append(data)
    for frames in seen.values():
        assert len({f.tobytes() for f in frames}) == len(frames)
    assert seen[0][0][8:].tobytes() != seen[1][0][8:].tobytes()  # cameras differ
    # Messages keep their own buffers: later frames never change earlier ones.
    assert int.from_bytes(seen[0][0][:8].tobytes(), "little") == 0


def test_camera_info_from_fov() -> None:
    cfg = RobotConfig(width=640, height=480, hfov_deg=90.0)
    robot = SyntheticRobot(cfg)
    info = robot.camera_info_message(1, cfg.start_ns)
    assert info.header.frame_id == "camera_1"
    assert (info.width, info.height) == (640, 480)
    np.testing.assert_allclose(info.k, [320.0, 0, 320.0, 0, 320.0, 240.0, 0, 0, 1], atol=1e-9)
    assert info.p[0] == pytest.approx(320.0) and info.p[10] == 1.0


def test_pointcloud_on_cylinder() -> None:
    cfg = RobotConfig(lidar_points=100, lidar_radius=3.0)
    msg = SyntheticRobot(cfg).pointcloud_message(cfg.start_ns)
    assert msg.header.frame_id == LIDAR_FRAME
    assert [f.name for f in msg.fields] == ["x", "y", "z", "intensity"]
    assert (msg.width, msg.height, msg.point_step, msg.row_step) == (100, 1, 16, 1600)
    pts = np.frombuffer(msg.data.tobytes(), dtype="<f4").reshape(-1, 4)
    np.testing.assert_allclose(np.hypot(pts[:, 0], pts[:, 1]), 3.0, rtol=1e-6)
    assert pts[:, 2].min() == pytest.approx(-1.0) and pts[:, 2].max() <= 1.0


# ---------------------------------------------------------------- detections
def _project(k: np.ndarray, cam_from_map: np.ndarray, p_map: tuple[float, ...]) -> tuple:
    p = cam_from_map[:3, :3] @ np.asarray(p_map) + cam_from_map[:3, 3]
    if p[2] <= 0:
        return (None, None, p[2])
    uvw = k.reshape(3, 3) @ p
    return (uvw[0] / uvw[2], uvw[1] / uvw[2], p[2])


def test_camera_detections_iff_inside_pyramid() -> None:
    cfg = RobotConfig(cameras=3, width=64, height=48, lidar=False, max_range=10.0)
    robot = SyntheticRobot(cfg)
    static: dict[str, np.ndarray] = {}
    odom_base: dict[int, np.ndarray] = {}
    infos: dict[str, Any] = {}
    seen_any: dict[int, set[str]] = defaultdict(set)
    missed_any: dict[int, set[str]] = defaultdict(set)
    checked = 0
    for m in robot.messages(30.0):
        if m.topic == "/tf_static":
            static = {ts.child_frame_id: _tf_matrix(ts) for ts in m.msg.transforms}
        elif m.topic == "/tf":
            odom_base[m.stamp_ns] = _tf_matrix(m.msg.transforms[0])
        elif m.msgtype == "sensor_msgs/msg/CameraInfo":
            infos[m.msg.header.frame_id] = m.msg
        elif m.msgtype == "vision_msgs/msg/Detection2DArray" and m.stamp_ns in odom_base:
            frame = m.msg.header.frame_id
            cam = int(frame.split("_")[1])
            assert m.topic == camera_detections_topic(cam)
            map_cam = static[ODOM_FRAME] @ odom_base[m.stamp_ns] @ static[frame]
            cam_from_map = np.linalg.inv(map_cam)
            info = infos[frame]
            expected = set()
            for obj in robot.world_objects:
                u, v, depth = _project(np.asarray(info.k), cam_from_map, obj.position)
                inside = u is not None and 0 <= u <= info.width and 0 <= v <= info.height
                if inside and depth <= cfg.max_range:
                    expected.add(obj.name)
            got = {d.id for d in m.msg.detections}
            assert got == expected, (m.stamp_ns, frame)
            for d in m.msg.detections:
                obj = next(o for o in robot.world_objects if o.name == d.id)
                assert d.results[0].hypothesis.class_id == obj.label
                u, v, _ = _project(np.asarray(info.k), cam_from_map, obj.position)
                assert d.bbox.center.position.x == pytest.approx(u)
                assert d.bbox.center.position.y == pytest.approx(v)
            seen_any[cam] |= got
            missed_any[cam] |= {o.name for o in robot.world_objects} - got
            checked += 1
    assert checked == 3 * 150  # every 0.2 s for 30 s, three cameras
    for cam in robot.camera_ids:  # each camera sees some objects and misses others
        assert seen_any[cam] and missed_any[cam]


def test_lidar_detections_within_range() -> None:
    objects = (
        WorldObject("near", "box", (7.0, 1.0, 0.5)),
        WorldObject("far", "box", (40.0, 1.0, 0.5)),
    )
    cfg = RobotConfig(cameras=0, max_range=6.0, world_objects=objects)
    robot = SyntheticRobot(cfg)
    near_counts = 0
    for m in robot.messages(20.0):
        if m.msgtype != "vision_msgs/msg/Detection3DArray":
            continue
        lidar = robot.pose_of(LIDAR_FRAME, m.stamp_ns)
        expected = {
            o.name
            for o in objects
            if np.linalg.norm(np.asarray(o.position) - lidar[:3, 3]) <= cfg.max_range
        }
        got = {d.id for d in m.msg.detections}
        assert got == expected
        for d in m.msg.detections:
            obj = next(o for o in objects if o.name == d.id)
            c = d.bbox.center.position
            back = lidar[:3, :3] @ np.array([c.x, c.y, c.z]) + lidar[:3, 3]
            np.testing.assert_allclose(back, obj.position, atol=1e-9)
            assert (d.bbox.size.x, d.bbox.size.y, d.bbox.size.z) == obj.size
        near_counts += "near" in got
    assert 0 < near_counts < 200  # the robot drives into range and out again


# ---------------------------------------------------------------- SyntheticSource
class _Ingest:
    def __init__(self, accept: bool = True) -> None:
        self.accept = accept
        self.offered: list[Envelope] = []
        self.put_items: list[Envelope] = []

    def offer(self, env: Envelope) -> bool:
        self.offered.append(env)
        return self.accept

    async def put(self, env: Envelope) -> bool:
        self.put_items.append(env)
        return True


def test_source_as_fast_as_possible_puts_everything() -> None:
    robot = SyntheticRobot(SMALL)
    ingest = _Ingest()
    source = SyntheticSource(robot, 1.0, realtime=False)
    asyncio.run(source.run(ingest, asyncio.Event()))
    expected = list(SyntheticRobot(SMALL).messages(1.0))
    assert not ingest.offered
    assert [(e.topic, e.msgtype) for e in ingest.put_items] == [
        (m.topic, m.msgtype) for m in expected
    ]
    assert all(e.encoding is Encoding.OBJECT for e in ingest.put_items)
    images = [e for e in ingest.put_items if e.msgtype == "sensor_msgs/msg/Image"]
    assert all(e.nbytes >= 64 * 48 * 3 for e in images)
    assert source.finished and source.accepted == len(expected) and source.dropped == 0


def test_source_realtime_counts_refused_offers() -> None:
    cfg = RobotConfig(cameras=1, width=16, height=8, lidar=False, detections=False)
    ingest = _Ingest(accept=False)
    source = SyntheticSource(SyntheticRobot(cfg), 0.3, realtime=True)
    asyncio.run(source.run(ingest, asyncio.Event()))
    n = sum(SyntheticRobot(cfg).expected_counts(0.3).values())
    assert len(ingest.offered) == n and not ingest.put_items
    assert source.dropped == n and source.accepted == 0 and source.finished


def test_source_stops_on_event() -> None:
    ingest = _Ingest()
    source = SyntheticSource(SyntheticRobot(SMALL), 600.0, realtime=True)

    async def main() -> None:
        stop = asyncio.Event()
        task = asyncio.create_task(source.run(ingest, stop))
        await asyncio.sleep(0.3)
        stop.set()
        await asyncio.wait_for(task, 5.0)

    asyncio.run(main())
    assert not source.finished
    assert 0 < len(ingest.offered) < sum(SyntheticRobot(SMALL).expected_counts(600.0).values())


def test_source_rejects_bad_duration() -> None:
    with pytest.raises(ValueError):
        SyntheticSource(SyntheticRobot(SMALL), 0.0)
