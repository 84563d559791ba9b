"""`sensorvault record --source synthetic` end to end: counts, splitting, SIGTERM, bad input."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest

from recorder import layout
from recorder.h5reader import ProjectReader
from recorder.synthetic import RobotConfig, SyntheticRobot, camera_frame


def cli(*args: str | Path) -> list[str]:
    return [sys.executable, "-m", "recorder.cli", *map(str, args)]


def sensorvault(*args: str | Path, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run(cli(*args), capture_output=True, text=True, timeout=timeout)


def record_json(*args: str | Path) -> dict[str, Any]:
    proc = sensorvault("record", "--source", "synthetic", *args, "--json")
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == ""  # no TTY, no --progress: quiet
    result = json.loads(proc.stdout)
    assert isinstance(result, dict)
    return result


def all_images(reader: ProjectReader) -> list[str]:
    """Every image: SEEREP groups and (small images, the default) the packed store."""
    return sorted(reader.image_uuids() + reader.packed_image_uuids())


def images_per_frame(path: Path) -> Counter[str]:
    with ProjectReader(path) as reader:
        return Counter(
            reader.read_image(u, with_data=False).header.frame_id for u in all_images(reader)
        )


def test_three_cameras_15hz_for_10s_records_450_images(tmp_path: Path) -> None:
    out = tmp_path / "out"
    result = record_json(
        "--cameras",
        "3",
        "--rate",
        "15",
        "--duration",
        "10",
        "--out",
        out,
        "--project-name",
        "lero",
        "--max-viewing-distance",
        "camera_1=4.5",
    )
    assert result["dropped"] == 0
    assert result["bad"] == 0
    (entry,) = result["files"]
    path = Path(entry["path"])
    assert path.parent == out and path.name == f"{entry['project_uuid']}.h5"
    robot = SyntheticRobot(RobotConfig(cameras=3, rate_hz=15, lidar=False, detections=False))
    expected = robot.expected_counts(10.0)
    assert expected["/camera_0/image_raw"] == 150
    for topic, n in expected.items():
        assert result["topics"][topic]["received"] == n
        assert result["topics"][topic]["dropped"] == 0
    assert images_per_frame(path) == {camera_frame(i): 150 for i in range(3)}
    with ProjectReader(path) as reader:
        info = reader.info()
        assert info.closed_cleanly and info.name == "lero" and info.frame_id == "map"
        assert len(all_images(reader)) == 450
        # files[].records counts stored records (every tf row), messages counts ROS messages
        tf_rows = sum(len(s.stamps_ns) for s in reader.index_tables().transforms)
        assert "messages" not in entry
        assert entry["records"] == 450 + len(reader.intrinsics_uuids()) + tf_rows
        assert result["messages"] == sum(t["written"] for t in result["topics"].values())
        img = reader.read_image(all_images(reader)[0])
        assert (img.height, img.width, img.encoding) == (480, 640, "rgb8")
        assert np.asarray(img.data).size == 480 * 640 * 3
        distances = {
            reader.read_intrinsics(u).header.frame_id: reader.read_intrinsics(
                u
            ).max_viewing_distance
            for u in reader.intrinsics_uuids()
        }
        assert distances == {
            "camera_0": layout.DEFAULT_MAX_VIEWING_DISTANCE,
            "camera_1": 4.5,
            "camera_2": layout.DEFAULT_MAX_VIEWING_DISTANCE,
        }
        assert info.stats["/camera_0/image_raw"]["written"] == 150
    with h5py.File(path, "r") as f:
        assert len(f[layout.GROUP_IMAGES]) == 450


def _check_mission(files: list[dict[str, Any]]) -> tuple[int, set[str]]:
    """Every part loads on its own, shares the mission, has its own uuid; returns the
    total image count and the mission names."""
    missions, uuids, total = set(), set(), 0
    for k, entry in enumerate(files):
        path = Path(entry["path"])
        with ProjectReader(path) as reader:
            info = reader.info()
            assert info.closed_cleanly
            assert info.part == k == entry["part"]
            missions.add(info.mission)
            uuids.add(info.uuid)
            summary = reader.index_tables()
            assert summary.from_summary_tables
            assert len(summary.images) == len(all_images(reader))
            total += len(summary.images)
            intr = set(reader.intrinsics_uuids())
            assert intr  # replayed into every part
            for u in all_images(reader):
                assert reader.read_image(u, with_data=False).camera_intrinsics_uuid in intr
            assert any(s.static for s in reader.transforms())  # tf_static replayed too
    assert len(uuids) == len(files)
    return total, missions


def test_split_by_max_size(tmp_path: Path) -> None:
    result = record_json(
        "--cameras",
        "2",
        "--width",
        "160",
        "--height",
        "120",
        "--duration",
        "4",
        "--no-realtime",
        "--max-size",
        "1M",
        "--out",
        tmp_path / "out",
    )
    files = result["files"]
    image_bytes = 160 * 120 * 3
    n_images = 2 * 15 * 4
    assert len(files) >= (n_images * image_bytes) // (1024 * 1024)
    for entry in files:
        assert entry["bytes"] <= 1024 * 1024
    total, missions = _check_mission(files)
    assert total == n_images
    assert len(missions) == 1 and result["mission"] in missions


def test_split_by_max_duration(tmp_path: Path) -> None:
    result = record_json(
        "--cameras",
        "1",
        "--width",
        "64",
        "--height",
        "48",
        "--duration",
        "3.2",
        "--max-duration",
        "1",
        "--out",
        tmp_path / "out",
    )
    files = result["files"]
    assert 3 <= len(files) <= 5
    total, missions = _check_mission(files)
    assert total == result["topics"]["/camera_0/image_raw"]["written"] == 48
    assert len(missions) == 1


def test_sigterm_mid_recording_closes_cleanly(tmp_path: Path) -> None:
    out = tmp_path / "out"
    proc = subprocess.Popen(
        cli(
            "record",
            "--source",
            "synthetic",
            "--cameras",
            "2",
            "--width",
            "64",
            "--height",
            "48",
            "--duration",
            "120",
            "--out",
            out,
            "--json",
        ),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 30
        while not list(out.glob("*.h5")) and time.monotonic() < deadline:
            time.sleep(0.1)
        time.sleep(1.5)
        proc.send_signal(signal.SIGTERM)
        stdout, stderr = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, stderr
    assert "Traceback" not in stderr
    result = json.loads(stdout)
    assert result["stopped_by"] == "signal SIGTERM"
    (entry,) = result["files"]
    with ProjectReader(entry["path"]) as reader:
        info = reader.info()
        assert info.closed_cleanly
        n = len(all_images(reader))
    assert n == result["topics"]["/camera_0/image_raw"]["written"] * 2 > 0


# ---------------------------------------------------------------- bad input
def _bad(proc: subprocess.CompletedProcess[str], needle: str) -> None:
    assert proc.returncode != 0
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert needle in lines[0]
    assert proc.stdout == ""


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--max-size", "huge"], "--max-size"),
        (["--duration", "-3"], "--duration"),
        (["--cameras", "two"], "--cameras"),
        (["--max-viewing-distance", "camera_0"], "CAMERA=METRES"),
        (["--source", "ftp"], "--source"),
        (["--all", "--topic", "/a"], "--all"),
        (["--flush-interval", "0"], "--flush-interval"),
        (["--topic", "/nope"], "--topic /nope: the synthetic robot publishes no such topic"),
        (["--topic", "/camera_0/image raw"], "not a valid ROS topic name"),
        (["--topic", "/camera_0//image_raw"], "not a valid ROS topic name"),
    ],
)
def test_bad_flags(tmp_path: Path, args: list[str], needle: str) -> None:
    _bad(sensorvault("record", "--source", "synthetic", "--out", tmp_path / "o", *args), needle)
    assert not (tmp_path / "o").exists()


def test_bad_config_and_out(tmp_path: Path) -> None:
    cfg = tmp_path / "c.toml"
    cfg.write_text("[synthetic]\ncameras = 3\nfps = 30\n")
    _bad(sensorvault("record", "--config", cfg, "--out", tmp_path / "o"), "synthetic.fps")
    _bad(
        sensorvault("record", "--config", tmp_path / "none.toml", "--out", tmp_path / "o"),
        "none.toml",
    )
    _bad(sensorvault("record", "--source", "synthetic"), "--out")
    blocker = tmp_path / "file"
    blocker.write_text("x")
    _bad(
        sensorvault("record", "--source", "synthetic", "--duration", "1", "--out", blocker),
        "not a directory",
    )
    assert blocker.read_text() == "x"


def test_config_file_drives_a_recording(tmp_path: Path) -> None:
    cfg = tmp_path / "rec.toml"
    cfg.write_text(
        f'source = "synthetic"\nout = "{tmp_path / "from_cfg"}"\nproject_name = "cfg"\n'
        "duration = 1.0\n[synthetic]\ncameras = 1\nwidth = 32\nheight = 24\n"
        "realtime = false\n[cameras.camera_0]\nmax_viewing_distance = 3.0\n"
    )
    result = record_json("--config", cfg, "--project-name", "flag")
    (entry,) = result["files"]
    assert Path(entry["path"]).parent == tmp_path / "from_cfg"
    with ProjectReader(entry["path"]) as reader:
        assert reader.info().name == "flag"  # the flag wins over the file
        (ci,) = reader.intrinsics_uuids()
        assert reader.read_intrinsics(ci).max_viewing_distance == 3.0
        assert len(all_images(reader)) == 15


def test_progress_lines_go_to_stderr_json_to_stdout(tmp_path: Path) -> None:
    proc = sensorvault(
        "record",
        "--source",
        "synthetic",
        "--cameras",
        "1",
        "--width",
        "32",
        "--height",
        "24",
        "--duration",
        "1",
        "--no-realtime",
        "--progress",
        "--out",
        tmp_path / "o",
        "--json",
    )
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    assert result["topics"]["/camera_0/image_raw"]["written"] == 15
    lines = proc.stderr.strip().splitlines()
    assert lines and all("msgs" in line for line in lines)
    assert "15 written" not in proc.stdout


def test_record_zenoh_from_a_simulated_robot(tmp_path: Path) -> None:
    """The live path on loopback: `simulate` publishes rmw_zenoh topics, `record` stores them."""
    from zenoh_util import loopback_endpoint

    endpoint = loopback_endpoint()
    out = tmp_path / "out"
    recorder = subprocess.Popen(
        cli(
            "record", "--source", "zenoh", "--listen", endpoint, "--all", "--out", out,
            "--json", "--json-ready",
        ),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )  # fmt: skip
    simulator = None
    try:
        assert recorder.stdout is not None
        ready = json.loads(recorder.stdout.readline())  # printed once subscribed
        assert ready["ready"] is True and ready["subscriptions"] == ["0/**"]
        simulator = subprocess.run(
            cli(
                "simulate",
                "--connect",
                endpoint,
                "--cameras",
                "2",
                "--width",
                "64",
                "--height",
                "48",
                "--no-lidar",
                "--no-detections",
                "--duration",
                "2",
                "--wait-subscribers",
                "20",
                "--linger",
                "0",
                "--json",
            ),
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert simulator.returncode == 0, simulator.stderr
        recorder.send_signal(signal.SIGINT)
        stdout, stderr = recorder.communicate(timeout=30)
    finally:
        if recorder.poll() is None:
            recorder.kill()
            recorder.wait()
    assert recorder.returncode == 0, stderr
    published = json.loads(simulator.stdout)["topics"]
    result = json.loads(stdout)
    assert result["stopped_by"] == "signal SIGINT"
    assert result["dropped"] == 0
    for topic, t in published.items():
        assert result["topics"][topic]["received"] == t["messages"], topic
    (entry,) = result["files"]
    with ProjectReader(entry["path"]) as reader:
        assert reader.info().closed_cleanly
        assert len(all_images(reader)) == (
            published["/camera_0/image_raw"]["messages"]
            + published["/camera_1/image_raw"]["messages"]
        )
        assert len(reader.intrinsics_uuids()) == 2


def test_disk_full_stops_with_the_file_closed(tmp_path: Path) -> None:
    """A file size limit (RLIMIT_FSIZE) plays a full disk: one line, exit 1, a clean file."""
    from tests.reliability.faults import limit_file_size

    limit = 3_000_000
    out = tmp_path / "out"
    proc = subprocess.run(
        limit_file_size(limit, cli(
            "record",
            "--source",
            "synthetic",
            "--cameras",
            "1",
            "--width",
            "160",
            "--height",
            "120",
            "--duration",
            "5",
            "--no-realtime",
            "--out",
            out,
            "--json",
        )),
        capture_output=True,
        text=True,
        timeout=120,
    )
    _bad(proc, "disk full")
    assert proc.returncode == 1
    (path,) = out.glob("*.h5")
    assert path.stat().st_size <= limit
    with ProjectReader(path) as reader:
        info = reader.info()
        assert info.closed_cleanly
        n = len(all_images(reader))
        assert n > 0
        counts = info.stats["/camera_0/image_raw"]
    assert counts["written"] == n
    assert counts["received"] == counts["written"] + counts["dropped"]


def test_topic_selection_of_the_synthetic_robot(tmp_path: Path) -> None:
    result = record_json(
        "--cameras",
        "2",
        "--width",
        "32",
        "--height",
        "24",
        "--duration",
        "1",
        "--no-realtime",
        "--topic",
        "/camera_1/image_raw",
        "--topic",
        "/camera_1/camera_info",
        "--out",
        tmp_path / "o",
    )
    assert set(result["topics"]) == {"/camera_1/image_raw", "/camera_1/camera_info"}
    (entry,) = result["files"]
    assert images_per_frame(Path(entry["path"])) == {"camera_1": 15}


def test_detection_categories_from_the_config(tmp_path: Path) -> None:
    cfg = tmp_path / "rec.toml"
    cfg.write_text('[detections]\n"/camera_0/detections" = "people"\n')
    result = record_json(
        "--config",
        cfg,
        "--cameras",
        "2",
        "--width",
        "64",
        "--height",
        "48",
        "--duration",
        "2",
        "--no-realtime",
        "--detections",
        "--out",
        tmp_path / "o",
    )
    (entry,) = result["files"]
    categories: dict[str, set[str]] = {}
    with ProjectReader(entry["path"]) as reader:
        for u in all_images(reader):
            img = reader.read_image(u, with_data=False)
            categories.setdefault(img.header.frame_id, set()).update(
                lb.category for lb in img.labels
            )
    assert categories["camera_0"] == {"people"}
    assert categories["camera_1"] == {layout.label_category_name("/camera_1/detections")}
