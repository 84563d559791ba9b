"""Experiment 2, the paper's experiment A: converting a Lero-like bag after the mission.

A ROS 1 bag like the Lero robot's (3 cameras x 15 Hz x 640x480 rgb8 with CameraInfo, /tf at
50 Hz, /tf_static once) is written with rosbags' writer and fsynced (it stays in the page
cache, as after a copy off the robot). Then, interleaved per repeat (A B C D A B C D):

* ``cp`` of the bag (the limit: the bytes must be read and written once);
* rosbags merely iterating its messages (``AnyReader.messages()``, no deserialization);
* ``rosbags-convert`` to rosbag2 MCAP;
* ``sensorvault import`` into a project file;
* ``sensorvault import`` once more with ``os.fsync`` stubbed out in a wrapper (a measurement
  only: what the import costs at page-cache speed, like the other tools' ``seconds``).

What is timed: ``seconds`` = the tool's process from start to exit (its own durability
included: the import fsyncs at every flush and at close; cp and rosbags-convert do not
fsync). ``+ fsync s`` = until the output is on disk (the output fsynced after the tool
exited; for the import that is a no-op). ``no fsync s`` = page-cache speed (cp and rosbags:
their seconds; the import: the stubbed run). Each tool runs as a subprocess of this
checkout (PYTHONPATH), started without pyenv shims. The import's ``start s`` = its process
time minus its session time (interpreter start, imports, opening the bag's index).
Overhead = seconds / mission seconds.
"""

from __future__ import annotations

import json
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
from recorder.fsync import fsync_path

NS = 1_000_000_000
T0 = 1_700_000_000 * NS
MIB = 1 << 20
CAMERAS, RATE, WIDTH, HEIGHT, TF_RATE = 3, 15.0, 640, 480, 50.0
NO_FSYNC = "sensorvault import, os.fsync stubbed"
DD_DIRECT = "dd oflag=direct of the bag"  # the disk's own rate, past the page cache
PROFILE_NOTE = (
    "where import time goes (py-spy --idle, a 20 s Lero bag on the disk, 2026-12-15, load "
    "average ~3): ~0.8-1 s start-up (interpreter, numpy/h5py, rosbags and the ROS 1 "
    "typestore, the bag index); then the pixels: two write-behind threads copy each image "
    "from the bag's mmap into an aligned buffer and write it with O_DIRECT (busy ~40 % and "
    "~25 %), and the writer thread waits for them ~26 % of its time (the disk is the bound), "
    "makes groups and attributes ~30 % and routes and converts the rest. Before direct I/O "
    "(2026-12-14) ~45 % of the writer thread was the kernel copying pixels into the page "
    "cache, at this VM's page refill rate. On tmpfs direct I/O is off (auto)"
)


def _met(ok: bool) -> str:
    return "met" if ok else "MISSED"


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
        fsync_path(p)


REPO = Path(__file__).resolve().parents[1]
# The import with os.fsync stubbed out: a measurement of the page-cache speed only.
_NO_FSYNC = (
    "import os, sys; os.fsync = lambda fd: None; sys.argv[0] = 'sensorvault'; "
    "from recorder.cli import main; sys.exit(main())"
)


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(
        [str(REPO), *([env["PYTHONPATH"]] if env.get("PYTHONPATH") else [])]
    )
    return env


def _exe(name: str) -> str:
    """The console script next to this interpreter (no pyenv shim in the timing)."""
    here = Path(sys.executable).parent / name
    return str(here) if here.exists() else name


def _run(cmd: list[str]) -> str:
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False, env=_env())
    if proc.returncode != 0:
        raise SystemExit(f"{cmd[0]} failed: {proc.stderr.strip()[-500:]}")
    return proc.stdout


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
        importer = [sys.executable, "-m", "recorder.cli", "import", str(bag), "--json", "--out"]
        tools: dict[str, list[str] | None] = {
            "cp of the bag": ["cp", str(bag)],
            DD_DIRECT: ["dd", f"if={bag}", "bs=4M", "oflag=direct", "status=none"],
            "rosbags iterate": None,
            "rosbags-convert to MCAP": [_exe("rosbags-convert"), "--src", str(bag),
                                        "--dst-storage", "mcap", "--dst"],
            "sensorvault import": importer,
            NO_FSYNC: [sys.executable, "-c", _NO_FSYNC, *importer[3:]],
        }
        secs: dict[str, list[float]] = {n: [] for n in tools}
        synced: dict[str, list[float]] = {n: [] for n in tools}
        start: list[float] = []
        for _ in range(repeats):
            for name, tool in tools.items():
                out = base / "out"
                t0 = time.perf_counter()
                if tool is None:
                    iterate(bag)
                    stdout = ""
                else:
                    stdout = _run([*tool, f"of={out}" if name == DD_DIRECT else str(out)])
                t1 = time.perf_counter()
                if tool is not None and name != NO_FSYNC:  # (stubbed: deleted unsynced)
                    _fsync_tree(out)
                t2 = time.perf_counter()
                secs[name].append(t1 - t0)
                synced[name].append(t2 - t0)
                if name == "sensorvault import":
                    start.append(t1 - t0 - float(json.loads(stdout)["duration_s"]))
                if out.is_dir():
                    shutil.rmtree(out)
                elif out.exists():
                    out.unlink()
        table = Table(
            "conversion",
            f"Conversion (experiment A): Lero-like ROS 1 bag, {CAMERAS} cameras x {RATE:.0f} Hz "
            f"x {WIDTH}x{HEIGHT} rgb8 + CameraInfo + tf, {seconds:.0f} s mission, "
            f"{info['images']:.0f} images, {size / MIB:,.0f} MiB; median of {repeats}",
            ["tool", "seconds", "min", "max", "+ fsync s", "no fsync s", "MiB/s",
             "overhead % of mission", "/ cp"],
        )

        def med(values: list[float]) -> float:
            return Spread.of(values).median

        cp = med(secs["cp of the bag"])
        for name in tools:
            if name == NO_FSYNC:
                continue
            sp = Spread.of(secs[name])
            page = med(secs[NO_FSYNC] if name == "sensorvault import" else secs[name])
            table.add(name, sp.median, sp.lo, sp.hi, med(synced[name]), page,
                      size / MIB / sp.median, 100 * sp.median / seconds, sp.median / cp)
        imp, imp_page = med(secs["sensorvault import"]), med(secs[NO_FSYNC])
        conv = med(secs["rosbags-convert to MCAP"])
        conv_synced = med(synced["rosbags-convert to MCAP"])
        cp_synced = med(synced["cp of the bag"])
        table.notes.append(
            f"targets, page-cache speed (no fsync anywhere): import <= 1.5 x cp: "
            f"{imp_page / cp:.2f} x ({_met(imp_page <= 1.5 * cp)}); faster than "
            f"rosbags-convert: {conv / imp_page:.2f} x ({_met(imp_page < conv)})")
        table.notes.append(
            f"targets, durable (until the output is on disk): import {imp:.2f} s vs cp + fsync "
            f"{cp_synced:.2f} s = {imp / cp_synced:.2f} x ({_met(imp <= 1.5 * cp_synced)}); vs "
            f"rosbags-convert + fsync {conv_synced:.2f} s: {conv_synced / imp:.2f} x "
            f"({_met(imp < conv_synced)})")
        table.notes.append(
            f"the disk: cp + fsync wrote the bag at {size / MIB / cp_synced:,.0f} MiB/s; the "
            f"import's own start (interpreter, imports, bag index) {med(start):.2f} s of its "
            f"{imp:.2f} s; 'no fsync s' of the import = the same import with os.fsync stubbed "
            f"out (a measurement, not a mode)")
        table.notes.append(
            f"{DD_DIRECT} (4 MiB blocks): the copy without the page cache, as the import writes "
            f"its pixels on a disk: {med(secs[DD_DIRECT]):.2f} s; cp through the page cache "
            "runs at this VM's page refill rate unless memory was freed just before (see the "
            "Benchmarks section)")
        table.notes.append("paper: 26.43 s for a 4 min mission (+11 %), C++ on 8 cores")
        table.notes.append(PROFILE_NOTE)
        return [table], []
    finally:
        shutil.rmtree(base, ignore_errors=True)


def frames_per_second() -> float:
    return CAMERAS * RATE * float(np.prod((WIDTH, HEIGHT, 3)))
