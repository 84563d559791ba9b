"""The whole pipeline on loopback, every step a real ``sensorvault`` process.

``simulate`` plays a robot (3 cameras, a lidar, tf, detections) over Zenoh on a free
loopback port; ``record --source zenoh`` records it; ``serve`` starts over an empty folder and
``handoff`` hands the recording to it. Queries over space, time, labels and their
combinations must return exactly the data expected from the simulation's known geometry:
the expected sets are computed here from :class:`recorder.synthetic.SyntheticRobot`'s ground
truth (camera and lidar poses at each stamp, view pyramids, bounding boxes, objects in view)
with a 2-D separating-axis test written in this file -- not with the server's index code.
Results are compared by (frame, stamp), since uuids are random.

Then ``query --out`` writes the three sub-dataset formats: the ``.h5`` is loaded by a second
``serve`` and must answer every query as the first server does for those data; the
``.mcap`` opens with rosbags (every message deserialized), the mcap reader and the mcap ROS 2
decoder; the folder's PNGs decode to the simulated pixels and labels.json carries the true
poses.
"""

from __future__ import annotations

import json
import math
import os
import selectors
import signal
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from test_png import decode_png
from zenoh_util import loopback_endpoint

from recorder.convert import instance_uuid
from recorder.synthetic import (
    LIDAR_FRAME,
    LIDAR_POINTS_TOPIC,
    RobotConfig,
    SyntheticRobot,
    camera_frame,
    image_topic,
)
from server.client import Client
from server.query import DataKind, LabelFilter, Polygon, Query, TimeInterval

pytestmark = [pytest.mark.slow, pytest.mark.timeout(240)]

NS = 1_000_000_000
START = 1_700_000_000 * NS
DURATION_S = 4.0
CONFIG = RobotConfig(
    cameras=3,
    rate_hz=5.0,  # camera, lidar and tf stamps coincide: the recorded tf is exact there
    width=64,
    height=48,
    encoding="bgr8",
    lidar=True,
    lidar_rate_hz=5.0,
    lidar_points=256,
    detections=True,
    tf_rate_hz=50.0,
    path="circle",
    start_ns=START,
)
ROBOT = SyntheticRobot(CONFIG)
SIM_FLAGS = [
    "--cameras", "3", "--rate", "5", "--width", "64", "--height", "48", "--encoding", "bgr8",
    "--lidar", "--lidar-rate", "5", "--lidar-points", "256", "--detections",
    "--tf-rate", "50", "--path", "circle",
    "--start-ns", str(START), "--duration", str(DURATION_S),
]
Key = tuple[str, int]  # (frame_id, stamp_ns)


# ---------------------------------------------------------------- processes
def _cmd(*args: object) -> list[str]:
    return [sys.executable, "-m", "recorder.cli", *(str(a) for a in args)]


def _start(*args: object) -> subprocess.Popen[str]:
    return subprocess.Popen(
        _cmd(*args), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


def _run(*args: object, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    proc = subprocess.run(_cmd(*args), capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, f"sensorvault {args[0]} failed: {proc.stderr[-2000:]}"
    return proc


def _stop(proc: subprocess.Popen[str], sig: int = signal.SIGTERM) -> tuple[str, str]:
    if proc.poll() is None:
        proc.send_signal(sig)
    try:
        return proc.communicate(timeout=20)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.communicate()


def _json_line(proc: subprocess.Popen[str], timeout: float = 30) -> dict[str, Any]:
    """The first stdout line of a running process, parsed; fails on timeout or exit."""
    assert proc.stdout is not None
    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    try:
        if not sel.select(timeout):
            raise AssertionError(f"no output within {timeout} s")
        line = proc.stdout.readline()
    finally:
        sel.close()
    assert line, f"process exited ({proc.poll()}): {proc.stderr.read() if proc.stderr else ''}"
    return dict(json.loads(line))


@dataclass
class Pipeline:
    address: str
    project: str
    recording: Path
    work: Path
    procs: list[subprocess.Popen[str]]

    def serve(self, data: Path) -> str:
        proc = _start("serve", "--data", data, "--listen", "127.0.0.1:0", "--json-ready")
        self.procs.append(proc)
        return str(_json_line(proc)["address"])


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Pipeline]:
    work = tmp_path_factory.mktemp("e2e")
    robot_dir, server_dir = work / "robot", work / "server"
    server_dir.mkdir()
    endpoint = loopback_endpoint()
    procs: list[subprocess.Popen[str]] = []
    try:
        recorder = _start(
            "record", "--source", "zenoh", "--listen", endpoint, "--all", "--out", robot_dir,
            "--json", "--json-ready",
        )
        procs.append(recorder)
        server = _start("serve", "--data", server_dir, "--listen", "127.0.0.1:0",
                        "--json-ready")
        procs.append(server)
        assert _json_line(recorder)["ready"] is True  # subscribed
        sim = _run("simulate", "--connect", endpoint, *SIM_FLAGS, "--wait-subscribers", "20",
                   "--linger", "0", "--json", timeout=90)
        published = json.loads(sim.stdout)["topics"]
        out, err = _stop(recorder, signal.SIGINT)
        assert recorder.returncode == 0, err
        report = json.loads(out)
        assert report["dropped"] == 0
        for topic, t in published.items():
            assert report["topics"][topic]["received"] == t["messages"], topic
        (entry,) = report["files"]
        recording = Path(entry["path"])
        address = str(_json_line(server)["address"])
        handoff = _run("handoff", recording, "--server", address, "--json")
        assert handoff.stdout.strip(), handoff.stderr
        with Client(address) as client:
            (summary,) = client.projects()
        yield Pipeline(address, summary.uuid, recording, work, procs)
    finally:
        for proc in procs:
            _stop(proc)


# ---------------------------------------------------------------- ground truth
@dataclass(frozen=True)
class Truth:
    key: Key
    kind: DataKind
    extent: np.ndarray  # (N, 3) in map
    sensor: np.ndarray  # (3,)
    labels: frozenset[tuple[str, str]]
    instances: frozenset[str]


def _apply(pose: np.ndarray, pts: np.ndarray) -> np.ndarray:
    return np.asarray(pts, dtype=np.float64) @ pose[:3, :3].T + pose[:3, 3]


def ground_truth() -> dict[Key, Truth]:
    stamps = [m.stamp_ns for m in ROBOT.messages(DURATION_S) if m.topic == image_topic(0)]
    lidar_stamps = [m.stamp_ns for m in ROBOT.messages(DURATION_S)
                    if m.topic == LIDAR_POINTS_TOPIC]
    d = CONFIG.max_range
    tan_h = (CONFIG.width / 2) / ROBOT.fx
    tan_v = (CONFIG.height / 2) / ROBOT.fy
    pyramid = np.array([[0, 0, 0], [-d * tan_h, -d * tan_v, d], [d * tan_h, -d * tan_v, d],
                        [d * tan_h, d * tan_v, d], [-d * tan_h, d * tan_v, d]], dtype=float)
    pts = ROBOT.cloud_points()[:, :3].astype(np.float64)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    box = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                    for z in (lo[2], hi[2])])
    out: dict[Key, Truth] = {}
    for i in range(CONFIG.cameras):
        frame = camera_frame(i)
        for s in stamps:
            pose = ROBOT.pose_of(frame, s)
            seen = ROBOT.objects_in_view(i, s)
            out[(frame, s)] = Truth(
                (frame, s), DataKind.IMAGE, _apply(pose, pyramid), pose[:3, 3],
                frozenset((f"camera_{i}_detections", o.label) for o in seen),
                frozenset(instance_uuid(o.name) for o in seen),
            )
    for s in lidar_stamps:
        pose = ROBOT.pose_of(LIDAR_FRAME, s)
        near = ROBOT.objects_near_lidar(s)
        out[(LIDAR_FRAME, s)] = Truth(
            (LIDAR_FRAME, s), DataKind.POINTCLOUD, _apply(pose, box), pose[:3, 3],
            frozenset(("lidar_detections", o.label) for o in near),
            frozenset(instance_uuid(o.name) for o in near),
        )
    return out


def _hull(points: np.ndarray) -> np.ndarray:
    """Convex hull (counter-clockwise) of 2-D points, monotone chain."""
    pts = sorted({(float(x), float(y)) for x, y in points})

    def cross(o: tuple[float, float], a: tuple[float, float], b: tuple[float, float]) -> float:
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower: list[tuple[float, float]] = []
    for p in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 0:
            lower.pop()
        lower.append(p)
    upper: list[tuple[float, float]] = []
    for p in reversed(pts):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 0:
            upper.pop()
        upper.append(p)
    return np.array(lower[:-1] + upper[:-1])


def separation(a: np.ndarray, b: np.ndarray) -> float:
    """Largest gap between two convex polygons along their edge normals (<= 0: they meet)."""
    best = -math.inf
    for poly in (a, b):
        for k in range(len(poly)):
            e = poly[(k + 1) % len(poly)] - poly[k]
            n = np.array([e[1], -e[0]]) / math.hypot(e[0], e[1])
            pa, pb = a @ n, b @ n
            best = max(best, pb.min() - pa.max(), pa.min() - pb.max())
    return float(best)


def square(cx: float, cy: float, half: float) -> np.ndarray:
    return np.array([[cx - half, cy - half], [cx + half, cy - half], [cx + half, cy + half],
                     [cx - half, cy + half]])


def to_polygon(sq: np.ndarray, z: float = -50.0, height: float = 100.0) -> Polygon:
    return Polygon(tuple((float(x), float(y)) for x, y in sq), z, height)


def expected(truth: dict[Key, Truth], q: Query) -> set[Key]:
    """The keys a query must return, from the ground truth (tall prisms: a 2-D test)."""
    out = set()
    for key, t in truth.items():
        if q.kind is not None and t.kind is not q.kind:
            continue
        if q.intervals and not any(iv.start_ns <= key[1] <= iv.end_ns for iv in q.intervals):
            continue
        if q.labels:
            hits = [any(name == n and (not cat or cat == c) for c, n in t.labels)
                    for cat, name in ((lf.category, lf.name) for lf in q.labels)]
            if not (all(hits) if q.must_have_all_labels else any(hits)):
                continue
        if q.instance_uuids and not t.instances & set(q.instance_uuids):
            continue
        if q.polygon is not None:
            poly = np.array(q.polygon.vertices)
            gap = separation(_hull(t.extent[:, :2]), poly)
            assert abs(gap) > 1e-6, f"{key} touches the query polygon: ambiguous test scene"
            if gap > 0:
                continue
        if q.sensor_polygon is not None:
            (x0, y0), (x1, y1) = np.min(q.sensor_polygon.vertices, 0), np.max(
                q.sensor_polygon.vertices, 0)
            x, y, _ = t.sensor
            assert min(abs(x - x0), abs(x - x1), abs(y - y0), abs(y - y1)) > 1e-6
            if not (x0 <= x <= x1 and y0 <= y <= y1):
                continue
        out.add(key)
    return out


def same_points(a: np.ndarray, b: np.ndarray, tol: float = 1e-6) -> bool:
    """The same point sets (any order)."""
    if a.shape != b.shape:
        return False
    d = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2)
    return bool(np.all(d.min(axis=0) < tol) and np.all(d.min(axis=1) < tol))


def keys(client: Client, q: Query) -> set[Key]:
    got = [(r.frame_id, int(r.stamp_ns)) for r in client.query(q)]
    assert len(got) == len(set(got))
    return set(got)


def queries(project: str) -> dict[str, Query]:
    p = (project,)
    t1, t2 = START + 1 * NS, START + 2 * NS
    near_car = to_polygon(square(3.0, -5.0, 1.5))  # south of the circle, where the car is
    west = to_polygon(square(2.2, 2.0, 0.3))  # inside the circle, west of the robot
    out = {
        "everything": Query(projects=p),
        "images": Query(projects=p, kind=DataKind.IMAGE),
        "time": Query(projects=p, intervals=(TimeInterval(t1, t2),)),
        "two intervals": Query(projects=p, intervals=(
            TimeInterval(START, START + NS // 2), TimeInterval(START + 3 * NS, START + 5 * NS))),
        "label any category": Query(projects=p, labels=(LabelFilter("", "car"),)),
        "label camera_1": Query(projects=p, labels=(LabelFilter("camera_1_detections",
                                                                "car"),)),
        "labels all": Query(projects=p, labels=(LabelFilter("", "tree"), LabelFilter("", "box")),
                            must_have_all_labels=True),
        "instance": Query(projects=p, instance_uuids=(instance_uuid("chair_1"),)),
        "space": Query(projects=p, polygon=near_car),
        "space west clouds": Query(projects=p, polygon=west, kind=DataKind.POINTCLOUD),
        "sensor": Query(projects=p, sensor_polygon=to_polygon(square(6.7, 2.0, 0.6))),
        "space+time+label": Query(projects=p, polygon=near_car,
                                  intervals=(TimeInterval(START, START + 3 * NS),),
                                  labels=(LabelFilter("", "car"), LabelFilter("", "person"))),
    }
    return out


# ---------------------------------------------------------------- tests
def test_recording_holds_every_simulated_datum(pipeline: Pipeline) -> None:
    truth = ground_truth()
    with Client(pipeline.address) as client:
        got = {(r.frame_id, int(r.stamp_ns)): r for r in client.query(Query())}
    assert set(got) == set(truth)
    for key, r in got.items():
        assert not r.missing_tf, key
        assert {(lb.category, lb.name) for lb in r.labels} == set(truth[key].labels), key
        ext = np.array([[p.x, p.y, p.z] for p in r.extent.points])
        assert same_points(ext, truth[key].extent), key


def test_queries_return_exactly_the_expected_data(pipeline: Pipeline) -> None:
    truth = ground_truth()
    with Client(pipeline.address) as client:
        for name, q in queries(pipeline.project).items():
            want = expected(truth, q)
            assert keys(client, q) == want, name
            if name != "everything":
                assert 0 < len(want) < len(truth), f"{name}: the test query does not select"


def test_h5_subdataset_reloads_and_answers_the_same(pipeline: Pipeline) -> None:
    ell = [(8.0, -2.0), (12.0, -2.0), (12.0, 0.0), (10.0, 0.0), (10.0, 3.0), (8.0, 3.0)]
    subset_q = ["--from", str(START + NS), "--to", str(START + 3 * NS),
                "--polygon", " ".join(f"{x},{y}" for x, y in ell), "--z", "-50",
                "--height", "100"]
    out_dir = pipeline.work / "sub_h5"
    out_dir.mkdir()
    proc = _run("query", "--server", pipeline.address, "--project", pipeline.project,
                *subset_q, "--out", f"{out_dir}/", "--format", "h5", "--json")
    report = json.loads(proc.stdout)
    new = report["project_uuid"]
    assert Path(report["path"]) == out_dir / f"{new}.h5" and "serve_as" not in report
    address2 = pipeline.serve(out_dir)
    with Client(pipeline.address) as a, Client(address2) as b:
        (summary,) = b.projects()
        assert summary.uuid == new and summary.frame_id == "map"
        base = Query(projects=(pipeline.project,), intervals=(TimeInterval(START + NS,
                     START + 3 * NS),), polygon=to_polygon(np.array(ell)))
        exported = {r.uuid: r for r in a.query(base)}
        assert report["results"] == len(exported) > 0
        got = {r.uuid: r for r in b.query(Query(projects=(new,)))}
        assert set(got) == set(exported)  # same uuids, nothing missing or extra
        for uid, r in got.items():
            s = exported[uid]
            assert (r.frame_id, r.stamp_ns, r.missing_tf) == (s.frame_id, s.stamp_ns, False)
            assert sorted((lb.category, lb.name, lb.instance_uuid) for lb in r.labels) == sorted(
                (lb.category, lb.name, lb.instance_uuid) for lb in s.labels)
            np.testing.assert_allclose(
                [[p.x, p.y, p.z] for p in r.extent.points],
                [[p.x, p.y, p.z] for p in s.extent.points], atol=1e-9)
        for name, q in queries(pipeline.project).items():
            want = {r.uuid for r in a.query(q)} & set(exported)
            assert {r.uuid for r in b.query(replace(q, projects=(new,)))} == want, name
        # payloads survive byte for byte
        one = next(iter(sorted(exported)))
        pa = next(iter(a.query(Query(uuids=(one,), with_data=True))))
        pb = next(iter(b.query(Query(uuids=(one,), with_data=True))))
        assert pa.WhichOneof("payload") == pb.WhichOneof("payload")
        assert getattr(pa, pa.WhichOneof("payload")).data == getattr(
            pb, pb.WhichOneof("payload")).data


def _index_of(stamp: int) -> int:
    return round((stamp - START) * CONFIG.rate_hz / NS)


def test_mcap_subdataset_opens_with_rosbags_and_mcap(pipeline: Pipeline) -> None:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from rosbags.highlevel import AnyReader

    path = pipeline.work / "sub.mcap"
    q = Query(projects=(pipeline.project,), labels=(LabelFilter("", "car"),))
    want = expected(ground_truth(), q)
    proc = _run("query", "--server", pipeline.address, "--project", pipeline.project,
                "--label", "camera_0_detections=car",
                "--label", "camera_1_detections=car", "--label", "camera_2_detections=car",
                "--label", "lidar_detections=car", "--out", path, "--json")
    report = json.loads(proc.stdout)
    assert report["results"] == len(want) and path.exists()
    seen: set[Key] = set()
    counts: dict[str, int] = {}
    with AnyReader([path]) as reader:
        for conn, _, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            counts[conn.msgtype] = counts.get(conn.msgtype, 0) + 1
            if conn.msgtype == "sensor_msgs/msg/Image":
                stamp = msg.header.stamp.sec * NS + msg.header.stamp.nanosec
                cam = int(msg.header.frame_id.split("_")[1])
                np.testing.assert_array_equal(msg.data, ROBOT.image_data(cam, _index_of(stamp)))
                seen.add((msg.header.frame_id, stamp))
            elif conn.msgtype == "sensor_msgs/msg/PointCloud2":
                stamp = msg.header.stamp.sec * NS + msg.header.stamp.nanosec
                pts = np.frombuffer(msg.data.tobytes(), np.float32).reshape(-1, 4)
                np.testing.assert_array_equal(pts, ROBOT.cloud_points())
                seen.add((msg.header.frame_id, stamp))
            elif conn.msgtype == "vision_msgs/msg/Detection2DArray":
                assert any(d.results[0].hypothesis.class_id == "car" for d in msg.detections)
    assert seen == want
    assert counts["tf2_msgs/msg/TFMessage"] >= 2 and counts["sensor_msgs/msg/CameraInfo"] > 0
    decoders = DecoderFactory()
    with open(path, "rb") as fh:
        mreader = make_reader(fh, decoder_factories=[decoders])
        assert mreader.get_header().profile == "ros2"
        n = sum(1 for _ in mreader.iter_decoded_messages(log_time_order=True))
    assert n == sum(counts.values())


def test_folder_pngs_decode_to_the_recorded_pixels(pipeline: Pipeline) -> None:
    out = pipeline.work / "sub_folder"
    q = Query(projects=(pipeline.project,), intervals=(TimeInterval(START, START + NS),))
    want = expected(ground_truth(), q)
    proc = _run("query", "--server", pipeline.address, "--from", str(START),
                "--to", str(START + NS), "--out", f"{out}/", "--json")
    report = json.loads(proc.stdout)
    assert report["results"] == len(want)
    doc = json.loads((out / "labels.json").read_text())
    assert doc["count"] == len(doc["items"]) == len(want)
    truth = ground_truth()
    got = set()
    for item in doc["items"]:
        key = (item["frame_id"], item["stamp_ns"])
        got.add(key)
        pose = np.array(item["pose"]["matrix"])
        np.testing.assert_allclose(pose, ROBOT.pose_of(item["frame_id"], item["stamp_ns"]),
                                   atol=1e-6)
        assert {(lb["category"], lb["name"]) for lb in item["labels"]} == set(truth[key].labels)
        if item["type"] == "image":
            pixels, depth, ctype = decode_png((out / item["file"]).read_bytes())
            assert (depth, ctype) == (8, 2) and item["file"].endswith(".png")
            cam = int(item["frame_id"].split("_")[1])
            bgr = ROBOT.image_data(cam, _index_of(item["stamp_ns"])).reshape(48, 64, 3)
            np.testing.assert_array_equal(pixels, bgr[:, :, ::-1])
            assert item["intrinsics"]["k"][0][0] == pytest.approx(ROBOT.fx)
        else:
            pts = np.load(out / item["file"])
            np.testing.assert_array_equal(pts, ROBOT.cloud_points())
    assert got == want
    assert not any(p.name.endswith(".part") for p in out.iterdir())


def test_export_refuses_to_overwrite(pipeline: Pipeline) -> None:
    target = pipeline.work / "taken.mcap"
    target.write_bytes(b"keep me")
    proc = subprocess.run(
        _cmd("query", "--server", pipeline.address, "--out", target),
        capture_output=True, text=True, timeout=60,
    )
    assert proc.returncode != 0 and "exists" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
    assert target.read_bytes() == b"keep me"
    assert os.path.exists(target) and not (pipeline.work / "taken.mcap.part").exists()
