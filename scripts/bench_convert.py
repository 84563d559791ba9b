"""Experiment 2, the paper's experiment A: converting a Lero-like bag after the mission.

A ROS 1 bag like the Lero robot's (3 cameras x 15 Hz x 640x480 rgb8 with CameraInfo, /tf at
50 Hz, /tf_static once) is written with rosbags' writer. Then, interleaved per repeat:

* ``cp`` of the bag (the limit: the bytes must be read and written once);
* rosbags merely iterating its messages (``AnyReader.messages()``, no deserialization);
* ``rosbags-convert`` to rosbag2 MCAP;
* ``sensorvault import`` into a project file.

Each tool runs as a subprocess (except the iteration); its seconds are measured, then its
output is fsynced (``+ fsync`` column) and deleted. Overhead = seconds / mission seconds.
"""

from __future__ import annotations

import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from bench_report import Spread, Table

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
import bagmaker as bm

from recorder import ros_types as rt

NS = 1_000_000_000
T0 = 1_700_000_000 * NS
MIB = 1 << 20
CAMERAS, RATE, WIDTH, HEIGHT, TF_RATE = 3, 15.0, 640, 480, 50.0


def make_lero_bag(path: Path, seconds: float) -> dict[str, float]:
    """Write the bag streaming (messages serialized one by one); returns its figures."""
    from rosbags.rosbag1 import Writer as Writer1

    ts = rt.ROS1_TYPESTORE
    frames = [bm.pixels(WIDTH, HEIGHT, 3, seed).reshape(-1) for seed in range(8)]
    events: list[tuple[int, int, int]] = []  # (log ns, kind, index) 0=tf, 1=camera k
    n_frames = int(seconds * RATE)
    for i in range(n_frames):
        for k in range(CAMERAS):
            events.append((T0 + int(i * NS / RATE) + k * 1_000_000, 1 + k, i))
    for i in range(int(seconds * TF_RATE)):
        events.append((T0 + int(i * NS / TF_RATE), 0, i))
    events.sort()
    images = 0
    t0 = time.perf_counter()
    with Writer1(path) as w:
        c_static = w.add_connection("/tf_static", rt.TF_MESSAGE, typestore=ts)
        c_tf = w.add_connection("/tf", rt.TF_MESSAGE, typestore=ts)
        c_img = [w.add_connection(f"/camera{k}/color/image_raw", rt.IMAGE, typestore=ts)
                 for k in range(CAMERAS)]
        c_info = [w.add_connection(f"/camera{k}/color/camera_info", rt.CAMERA_INFO,
                                   typestore=ts) for k in range(CAMERAS)]
        static = [bm.transform_stamped(T0, "base_link", f"camera{k}_optical",
                                       (0.2, 0.1 * (k - 1), 0.6), (-0.5, 0.5, -0.5, 0.5),
                                       ros1=True) for k in range(CAMERAS)]
        w.write(c_static, T0, bytes(ts.serialize_ros1(bm.tf_msg(static, True), rt.TF_MESSAGE)))
        for log_ns, kind, i in events:
            if kind == 0:
                yaw = 0.05 * i / TF_RATE
                msg = bm.tf_msg([bm.transform_stamped(
                    log_ns, "map", "base_link", (math.cos(yaw) * 20, math.sin(yaw) * 20, 0),
                    (0, 0, math.sin(yaw / 2), math.cos(yaw / 2)), ros1=True)], True)
                w.write(c_tf, log_ns, bytes(ts.serialize_ros1(msg, rt.TF_MESSAGE)))
                continue
            k = kind - 1
            frame = f"camera{k}_optical"
            info = bm.camera_info_msg(log_ns, frame, width=WIDTH, height=HEIGHT, fx=600.0,
                                      fy=600.0, ros1=True)
            w.write(c_info[k], log_ns, bytes(ts.serialize_ros1(info, rt.CAMERA_INFO)))
            img = ts.types[rt.IMAGE](
                header=bm.header(log_ns, frame, True, i), height=HEIGHT, width=WIDTH,
                encoding="rgb8", is_bigendian=0, step=WIDTH * 3,
                data=frames[(i + k) % len(frames)])
            w.write(c_img[k], log_ns + 1, bytes(ts.serialize_ros1(img, rt.IMAGE)))
            images += 1
    return {"images": images, "seconds_to_write": time.perf_counter() - t0,
            "bytes": path.stat().st_size}


def _fsync_tree(path: Path) -> None:
    files = [path] if path.is_file() else [p for p in path.rglob("*") if p.is_file()]
    for p in files:
        fd = os.open(p, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _run(cmd: list[str]) -> None:
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise SystemExit(f"{cmd[0]} failed: {proc.stderr.strip()[-500:]}")


def iterate(bag: Path) -> int:
    from rosbags.highlevel import AnyReader

    n = 0
    with AnyReader([bag], default_typestore=rt.ROS1_TYPESTORE) as reader:
        for _conn, _t, raw in reader.messages():
            n += len(raw) > 0
    return n


def run(
    seconds: float = 60.0,
    repeats: int = 2,
    workdir: Path | None = None,
    log: Callable[[str], None] = print,
) -> tuple[list[Table], list[object]]:
    base = Path(tempfile.mkdtemp(prefix="bench_convert_", dir=workdir))
    try:
        bag = base / "lero.bag"
        info = make_lero_bag(bag, seconds)
        size = bag.stat().st_size
        log(f"  convert: bag {size / MIB:.0f} MiB, {info['images']:.0f} images, written in "
            f"{info['seconds_to_write']:.1f} s")
        _fsync_tree(bag)
        tools: dict[str, list[str] | None] = {
            "cp of the bag": ["cp", str(bag)],
            "rosbags iterate": None,
            "rosbags-convert to MCAP": ["rosbags-convert", "--src", str(bag), "--dst-storage",
                                        "mcap", "--dst"],
            "sensorvault import": ["sensorvault", "import", str(bag), "--json", "--out"],
        }
        secs: dict[str, list[float]] = {n: [] for n in tools}
        synced: dict[str, list[float]] = {n: [] for n in tools}
        for _ in range(repeats):
            for name, tool in tools.items():
                out = base / "out"
                t0 = time.perf_counter()
                if tool is None:
                    iterate(bag)
                else:
                    _run([*tool, str(out)])
                t1 = time.perf_counter()
                if tool is not None:
                    _fsync_tree(out)
                t2 = time.perf_counter()
                secs[name].append(t1 - t0)
                synced[name].append(t2 - t0)
                if out.is_dir():
                    shutil.rmtree(out)
                elif out.exists():
                    out.unlink()
        table = Table(
            "conversion",
            f"Conversion (experiment A): Lero-like ROS 1 bag, {CAMERAS} cameras x {RATE:.0f} Hz "
            f"x {WIDTH}x{HEIGHT} rgb8 + CameraInfo + tf, {seconds:.0f} s mission, "
            f"{info['images']:.0f} images, {size / MIB:,.0f} MiB; median of {repeats}",
            ["tool", "seconds", "min", "max", "+ fsync s", "MiB/s", "overhead % of mission",
             "/ cp"],
        )
        cp = Spread.of(secs["cp of the bag"]).median
        for name in tools:
            sp = Spread.of(secs[name])
            table.add(name, sp.median, sp.lo, sp.hi, Spread.of(synced[name]).median,
                      size / MIB / sp.median, 100 * sp.median / seconds, sp.median / cp)
        imp = Spread.of(secs["sensorvault import"]).median
        conv = Spread.of(secs["rosbags-convert to MCAP"]).median
        table.notes.append(
            f"targets: import <= 1.5 x cp: {imp / cp:.2f} x "
            f"({'met' if imp <= 1.5 * cp else 'MISSED'}); "
            f"faster than rosbags-convert: {conv / imp:.2f} x "
            f"({'met' if imp < conv else 'MISSED'})")
        table.notes.append("paper: 26.43 s for a 4 min mission (+11 %), C++ on 8 cores")
        table.notes.append(
            "where import time goes (py-spy, 10 s bag): ~0.7 s process start and imports, "
            "then rosbags reading the bag (Python read + copy per message) ~30 %, the HDF5 "
            "rawdata writes ~30 %, per-message groups/attributes and CDR handling the rest; "
            "cp copies in the kernel at page-cache speed, which a Python pipeline that reads, "
            "decodes and writes every message cannot approach")
        return [table], []
    finally:
        shutil.rmtree(base, ignore_errors=True)


def frames_per_second() -> float:
    return CAMERAS * RATE * float(np.prod((WIDTH, HEIGHT, 3)))
