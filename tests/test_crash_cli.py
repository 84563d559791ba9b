"""kill -9 in the middle of a recording, then `sensorvault recover`: h5py and h5dump read the
file, and what survives is exactly the start of the stream (only the unflushed tail is lost)."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np

from recorder import layout
from recorder.h5reader import ProjectReader
from recorder.synthetic import IMAGE, RobotConfig, SyntheticRobot, camera_frame

WIDTH, HEIGHT, CAMERAS, RATE = 96, 72, 2, 15.0


def cli(*args: str | Path) -> list[str]:
    return [sys.executable, "-m", "recorder.cli", *map(str, args)]


def test_kill_9_then_recover(tmp_path: Path) -> None:
    out = tmp_path / "out"
    proc = subprocess.Popen(
        cli(
            "record",
            "--source",
            "synthetic",
            "--cameras",
            str(CAMERAS),
            "--rate",
            str(RATE),
            "--width",
            str(WIDTH),
            "--height",
            str(HEIGHT),
            "--duration",
            "120",
            "--flush-interval",
            "0.25",
            "--out",
            out,
            "--json",
        ),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 30
        while not list(out.glob("*.h5")) and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(2.0)  # several flushes happen
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -signal.SIGKILL
    (path,) = out.glob("*.h5")

    rec = subprocess.run(cli("recover", path), capture_output=True, text=True, timeout=120)
    assert rec.returncode == 0, rec.stderr
    assert "Traceback" not in rec.stderr

    dump = subprocess.run(["h5dump", "-H", str(path)], capture_output=True, text=True, timeout=60)
    assert dump.returncode == 0, dump.stderr[-2000:]
    assert layout.GROUP_IMAGES in dump.stdout

    with h5py.File(path, "r") as f:
        assert bool(f.attrs[layout.ATTR_RECOVERED])
        # small images (the default): the packed store; SEEREP's groups from 256 KiB
        assert len(f[layout.GROUP_IMAGES]) + len(f[layout.PACKED_IMAGES][layout.PACKED_INDEX]) > 0

    # What survived is the first N images of the deterministic stream, bit for bit.
    robot = SyntheticRobot(
        RobotConfig(
            cameras=CAMERAS, rate_hz=RATE, width=WIDTH, height=HEIGHT, lidar=False, detections=False
        )
    )
    with ProjectReader(path) as reader:
        uuids = reader.image_uuids() + reader.packed_image_uuids()
        images = [reader.read_image(u) for u in uuids]
        assert len(reader.intrinsics_uuids()) == CAMERAS
    got = sorted(
        (img.header.stamp_ns, int(img.header.frame_id.split("_")[-1]), img) for img in images
    )
    stream = [
        (m.stamp_ns, int(m.msg.header.frame_id.split("_")[-1]), m.msg)
        for m in _first_images(robot, len(got))
    ]
    assert [(s, c) for s, c, _ in got] == [(s, c) for s, c, _ in stream]
    for (_, cam, img), (_, _, msg) in zip(got, stream, strict=True):
        assert img.header.frame_id == camera_frame(cam)
        np.testing.assert_array_equal(np.asarray(img.data).reshape(-1), msg.data)


def _first_images(robot: SyntheticRobot, n: int) -> list:
    out = []
    for m in robot.messages(3600.0):
        if m.msgtype == IMAGE:
            out.append(m)
            if len(out) == n:
                break
    return out


def test_recover_of_a_clean_file_changes_nothing(tmp_path: Path) -> None:
    out = tmp_path / "out"
    done = subprocess.run(
        cli(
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
            "--out",
            out,
        ),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    (path,) = out.glob("*.h5")
    before = path.read_bytes()
    rec = subprocess.run(cli("recover", path), capture_output=True, text=True, timeout=120)
    assert rec.returncode == 0, rec.stderr
    assert path.read_bytes() == before
