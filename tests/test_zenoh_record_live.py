"""Regression: a live Zenoh recording loses nothing at the start or the end of a mission.

``sensorvault simulate`` and ``sensorvault record --source zenoh`` run as real processes on a
free loopback port, in both start orders:

* recorder first: it listens; once it printed its ``--json-ready`` line the robot connects;
* robot first: it listens and waits for subscribers; the recorder connects.

No sleeps, no repeated /tf_static, ``--linger 0``, and the recorder is interrupted as soon as
the robot exits. The HDF5 file is then compared message by message with
:class:`recorder.synthetic.SyntheticRobot`'s stream: every image (stamp, frame, pixels and
labels), every point cloud, every transform of /tf and /tf_static, and the received count of
every topic (camera_info included).

(Before the fix, ``--wait-subscribers`` read zenoh's MatchingStatus object -- always truthy --
as "matched", published at once, and the first ~0.5 s of every topic were lost.)
"""

from __future__ import annotations

import json
import selectors
import signal
import subprocess
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from recorder.h5reader import ProjectReader
from recorder.synthetic import NS, RobotConfig, SyntheticRobot, camera_frame
from tests.zenoh_util import loopback_endpoint, sensorvault, stop_process

pytestmark = pytest.mark.timeout(180)

START_NS = 1_760_000_000 * NS
DURATION_S = 2.0
CONFIG = RobotConfig(
    cameras=2,
    rate_hz=15.0,
    width=64,
    height=48,
    lidar=True,
    lidar_rate_hz=10.0,
    lidar_points=64,
    detections=True,
    tf_rate_hz=50.0,
    start_ns=START_NS,
)
SIM_ARGS = [
    "--cameras", "2", "--rate", "15", "--width", "64", "--height", "48", "--lidar",
    "--lidar-rate", "10", "--lidar-points", "64", "--detections", "--tf-rate", "50",
    "--start-ns", str(START_NS), "--duration", str(DURATION_S), "--linger", "0",
    "--wait-subscribers", "60", "--json",
]  # fmt: skip


def _first_line(proc: subprocess.Popen[str], timeout_s: float = 60.0) -> dict[str, Any]:
    """The first stdout line of a running process, parsed (fails on timeout or exit)."""
    assert proc.stdout is not None
    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    try:
        assert sel.select(timeout_s), f"no output within {timeout_s} s"
        line = proc.stdout.readline()
    finally:
        sel.close()
    assert line, f"process exited ({proc.poll()}) without a line"
    return dict(json.loads(line))


def _record_live(out: Path, recorder_first: bool) -> tuple[dict[str, Any], dict[str, Any]]:
    """Run one mission; (simulate's report, record's result)."""
    ep = loopback_endpoint()
    rec_net = ["--listen", ep] if recorder_first else ["--connect", ep]
    sim_net = ["--connect", ep] if recorder_first else ["--listen", ep]
    rec_args = ["record", "--source", "zenoh", *rec_net, "--all", "--out", str(out)]
    rec_args += ["--json", "--json-ready"]
    sim: subprocess.Popen[str] | None = None
    rec: subprocess.Popen[str] | None = None
    try:
        if recorder_first:
            rec = sensorvault(*rec_args)
            ready = _first_line(rec)
            sim = sensorvault("simulate", *sim_net, *SIM_ARGS)
        else:
            sim = sensorvault("simulate", *sim_net, *SIM_ARGS)
            rec = sensorvault(*rec_args)
            ready = _first_line(rec)
            assert ready["peers"], ready  # dialing out: ready means connected
        assert ready["ready"] is True and ready["subscriptions"] == ["0/**"]
        sim_out, sim_err = sim.communicate(timeout=120)
        assert sim.returncode == 0, sim_err
        rec.send_signal(signal.SIGINT)  # right away: the recorder drains what is in flight
        rec_out, rec_err = rec.communicate(timeout=60)
        assert rec.returncode == 0, rec_err
    finally:
        for proc in (sim, rec):
            if proc is not None:
                stop_process(proc)
    assert "Traceback" not in rec_err
    return json.loads(sim_out), json.loads(rec_out)


def _check_recording(report: dict[str, Any], result: dict[str, Any]) -> None:
    robot = SyntheticRobot(CONFIG)
    expected = list(robot.messages(DURATION_S))
    counts = robot.expected_counts(DURATION_S)
    assert report["matched"] is True and report["interrupted"] is False
    assert {t: v["messages"] for t, v in report["topics"].items()} == counts
    assert result["dropped"] == 0 and result["bad"] == 0 and result["missed"] == 0
    assert {t: v["received"] for t, v in result["topics"].items()} == counts

    images: dict[str, list[tuple[int, bytes, list[str]]]] = defaultdict(list)
    clouds: list[tuple[str, int]] = []
    transforms: dict[tuple[str, str, bool], list[int]] = defaultdict(list)
    (entry,) = result["files"]
    with ProjectReader(entry["path"]) as reader:
        assert reader.info().closed_cleanly
        for uuid in reader.image_uuids():
            img = reader.read_image(uuid)
            data = np.asarray(img.data, dtype=np.uint8).tobytes()
            names = sorted(label.name for label in img.labels)
            images[img.header.frame_id].append((img.header.stamp_ns, data, names))
        for uuid in reader.pointcloud_uuids():
            pc = reader.read_pointcloud(uuid, with_data=False)
            clouds.append((pc.header.frame_id, pc.header.stamp_ns))
        for series in reader.transforms():
            key = (series.parent, series.child, series.static)
            transforms[key] = [int(s) for s in series.stamps_ns]
        assert len(reader.intrinsics_uuids()) == CONFIG.cameras

    want_images: dict[str, list[tuple[int, bytes, list[str]]]] = defaultdict(list)
    want_clouds: list[tuple[str, int]] = []
    want_tf: dict[tuple[str, str, bool], list[int]] = defaultdict(list)
    seen: dict[int, int] = defaultdict(int)
    labels: dict[tuple[str, int], list[str]] = {}
    for m in expected:
        if m.msgtype == "vision_msgs/msg/Detection2DArray":
            names = [d.results[0].hypothesis.class_id for d in m.msg.detections]
            labels[(m.msg.header.frame_id.lstrip("/"), m.stamp_ns)] = sorted(names)
    for m in expected:
        if m.msgtype == "sensor_msgs/msg/Image":
            cam = int(m.topic.split("_")[1].split("/")[0])
            frame = camera_frame(cam)
            pixels = robot.image_data(cam, seen[cam]).tobytes()
            seen[cam] += 1
            want_images[frame].append((m.stamp_ns, pixels, labels.get((frame, m.stamp_ns), [])))
        elif m.msgtype == "sensor_msgs/msg/PointCloud2":
            want_clouds.append((m.msg.header.frame_id.lstrip("/"), m.stamp_ns))
        elif m.msgtype == "tf2_msgs/msg/TFMessage":
            for t in m.msg.transforms:
                key = (t.header.frame_id.lstrip("/"), t.child_frame_id.lstrip("/"))
                stamp = t.header.stamp.sec * NS + t.header.stamp.nanosec
                want_tf[(*key, m.topic == "/tf_static")].append(stamp)

    assert sorted(images) == sorted(want_images)
    for frame, want in want_images.items():
        got = sorted(images[frame], key=lambda x: x[0])
        assert [g[0] for g in got] == [w[0] for w in want], frame  # every stamp, none extra
        for (stamp, data, names), (_, want_data, want_names) in zip(got, want, strict=True):
            assert data == want_data, (frame, stamp)
            assert names == want_names, (frame, stamp)
    assert sorted(clouds) == sorted(want_clouds)
    assert {k: sorted(v) for k, v in transforms.items()} == {
        k: sorted(v) for k, v in want_tf.items()
    }


@pytest.mark.parametrize("recorder_first", [True, False], ids=["recorder-first", "robot-first"])
def test_live_recording_keeps_every_message(tmp_path: Path, recorder_first: bool) -> None:
    report, result = _record_live(tmp_path / "out", recorder_first)
    _check_recording(report, result)


def test_json_ready_needs_the_zenoh_source(tmp_path: Path) -> None:
    proc = sensorvault(
        "record", "--source", "synthetic", "--json-ready", "--duration", "1", "--out",
        str(tmp_path / "out"),
    )  # fmt: skip
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 2, err
    assert err.strip() == "sensorvault record: error: --json-ready needs --source zenoh"
    assert out == "" and not (tmp_path / "out").exists()
