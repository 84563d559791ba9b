"""Fault-injection cases shared by ``tests/reliability`` (quick counts) and ``scripts/soak.py``
(long counts). Real processes on 127.0.0.1 only; every process started is stopped.

Each case function returns a :class:`Outcome` (what was tried, how many times, what survived,
what was lost); the tests assert on it, the soak prints it as one line.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import random
import re
import resource
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid as uuid_mod
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from recorder import layout
from recorder.h5writer import ProjectWriter
from recorder.model import CameraIntrinsics, Header, Image, Label, Transform

LOOPBACK = "127.0.0.1"
FLUSH_RE = re.compile(r"flushed (\d+) msgs \((\d+) B\) part (\d+) to (\S+)")


# ---------------------------------------------------------------- outcome
@dataclass
class Outcome:
    case: str
    tried: str
    times: int
    survived: str
    lost: int
    details: dict[str, Any] = field(default_factory=dict)

    def line(self) -> str:
        return (
            f"{self.case}: tried {self.tried} x{self.times}; survived: {self.survived}; "
            f"lost: {self.lost}"
        )


# ---------------------------------------------------------------- processes
def cli(*args: object) -> list[str]:
    return [sys.executable, "-m", "recorder.cli", *(str(a) for a in args)]


def free_port() -> int:
    with socket.socket() as s:
        s.bind((LOOPBACK, 0))
        return int(s.getsockname()[1])


def clean_env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "SENSORVAULT_TOKEN"}
    env.setdefault("GRPC_VERBOSITY", "NONE")
    env.update(extra)
    return env


class Lines:
    """Collects the lines of a text stream in a thread; wait for a line with ``wait``."""

    def __init__(self, stream: Any) -> None:
        self.lines: list[str] = []
        self._cond = threading.Condition()
        self._eof = False
        self._thread = threading.Thread(target=self._pump, args=(stream,), daemon=True)
        self._thread.start()

    def _pump(self, stream: Any) -> None:
        with contextlib.suppress(ValueError, OSError):
            for line in stream:
                with self._cond:
                    self.lines.append(line.rstrip("\n"))
                    self._cond.notify_all()
        with self._cond:
            self._eof = True
            self._cond.notify_all()

    def wait(self, pred: Callable[[str], bool], timeout: float) -> str | None:
        deadline = time.monotonic() + timeout
        seen = 0
        with self._cond:
            while True:
                for line in self.lines[seen:]:
                    if pred(line):
                        return line
                seen = len(self.lines)
                left = deadline - time.monotonic()
                if self._eof or left <= 0:
                    return None
                self._cond.wait(left)

    def join(self, timeout: float = 10.0) -> list[str]:
        self._thread.join(timeout)
        with self._cond:
            return list(self.lines)


@dataclass
class Proc:
    popen: subprocess.Popen[str]
    out: Lines
    err: Lines

    def kill9(self) -> None:
        if self.popen.poll() is None:
            self.popen.send_signal(signal.SIGKILL)
        self.popen.wait(timeout=30)


class Procs:
    """Every process started through it is stopped at exit (terminate, then kill)."""

    def __init__(self) -> None:
        self.all: list[Proc] = []

    def start(self, args: Sequence[str], **kw: Any) -> Proc:
        popen = subprocess.Popen(
            list(args),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            stdin=subprocess.DEVNULL,
            text=True,
            env=kw.pop("env", clean_env()),
            **kw,
        )
        proc = Proc(popen, Lines(popen.stdout), Lines(popen.stderr))
        self.all.append(proc)
        return proc

    def stop(self, proc: Proc, timeout: float = 15.0) -> None:
        p = proc.popen
        if p.poll() is None:
            p.terminate()
            try:
                p.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=30)
        proc.out.join(5)
        proc.err.join(5)

    def close(self) -> None:
        for proc in self.all:
            with contextlib.suppress(Exception):
                self.stop(proc, timeout=5.0)

    def __enter__(self) -> Procs:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def serve(
    procs: Procs,
    data: Path,
    *extra: str,
    port: int = 0,
    env: dict[str, str] | None = None,
    preexec_fn: Callable[[], None] | None = None,
    timeout: float = 60.0,
) -> tuple[Proc, str, dict[str, Any]]:
    """``sensorvault serve`` on 127.0.0.1 (port 0: a free one); (proc, address, ready)."""
    args = cli("serve", "--data", data, "--listen", f"{LOOPBACK}:{port}", "--json-ready", *extra)
    proc = procs.start(args, env=env or clean_env(), preexec_fn=preexec_fn)
    line = proc.out.wait(lambda s: s.startswith("{"), timeout)
    if line is None:
        procs.stop(proc)
        raise AssertionError(f"server did not get ready: {proc.err.join()[-5:]}")
    ready = json.loads(line)
    return proc, str(ready["address"]), ready


def wait_port_free(port: int, timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with socket.socket() as s:
            try:
                s.bind((LOOPBACK, port))
                return
            except OSError:
                time.sleep(0.05)


def limit_file_size(limit: int) -> Callable[[], None]:
    """A preexec_fn: RLIMIT_FSIZE = ``limit`` bytes, SIGXFSZ ignored (writes fail EFBIG)."""

    def apply() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    return apply


# ---------------------------------------------------------------- files
def sha(path: Path) -> str:
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def h5dump_ok(path: Path) -> bool:
    exe = shutil.which("h5dump")
    if exe is None:
        raise AssertionError("h5dump (hdf5-tools) must be installed")
    done = subprocess.run([exe, "-H", str(path)], capture_output=True, timeout=120)
    return done.returncode == 0


def write_project(
    folder: Path,
    *,
    images: int = 6,
    seed: int = 0,
    width: int = 64,
    height: int = 48,
    name: str = "mission",
) -> Path:
    """A closed recorder project of ``images`` random rgb8 images with tf and intrinsics."""
    rng = np.random.default_rng(seed)
    project = str(uuid_mod.UUID(int=int(rng.integers(1, 2**62)) << 48 | seed))
    path = folder / layout.file_name(project)
    intr = str(uuid_mod.UUID(int=int(rng.integers(1, 2**62)) << 20))
    with ProjectWriter(path, project_uuid=project, name=name, frame_id="map") as w:
        w.write_intrinsics(
            CameraIntrinsics(
                uuid=intr,
                header=Header(1_000_000_000, "cam"),
                height=height,
                width=width,
                distortion_model="plumb_bob",
                distortion=np.zeros(5),
                k=np.array([50.0, 0, width / 2, 0, 50.0, height / 2, 0, 0, 1]),
                r=np.eye(3).reshape(9),
                p=np.zeros(12),
            )
        )
        w.write_transform(Transform(0, "map", "cam", (0.0, 0.0, 1.0), (0, 0, 0, 1), static=True))
        for i in range(images):
            w.write_image(
                Image(
                    uuid=str(uuid_mod.UUID(int=int(rng.integers(1, 2**62)))),
                    header=Header(1_000_000_000 + i * 100_000_000, "cam"),
                    height=height,
                    width=width,
                    encoding="rgb8",
                    is_bigendian=False,
                    step=3 * width,
                    data=rng.integers(0, 256, height * width * 3, dtype=np.uint8),
                    camera_intrinsics_uuid=intr,
                    labels=[Label("objects", ("car", "tree")[i % 2])],
                )
            )
    return path


def project_messages(path: Path) -> dict[str, int]:
    """Counts of a project file read back (every image and cloud payload read)."""
    from recorder.h5reader import ProjectReader

    with ProjectReader(path) as r:
        images = r.image_uuids()
        clouds = r.pointcloud_uuids()
        for u in images:
            r.read_image(u, True)
        for u in clouds:
            r.read_pointcloud(u, True)
        tf_rows = sum(len(s.stamps_ns) for s in r.transforms())
        intr = len(r.intrinsics_uuids())
    return {
        "images": len(images),
        "pointclouds": len(clouds),
        "intrinsics": intr,
        "transforms": tf_rows,
        "messages": len(images) + len(clouds) + intr + tf_rows,
    }


def folder_state(folder: Path) -> dict[str, str]:
    """name -> sha256 of every regular file directly in ``folder`` (not .incoming)."""
    return {p.name: sha(p) for p in sorted(folder.iterdir()) if p.is_file()}


# ---------------------------------------------------------------- case 1: recorder killed
SIM_FLAGS = (
    "--cameras", "2", "--rate", "10", "--width", "64", "--height", "48", "--lidar",
    "--lidar-rate", "5", "--lidar-points", "256", "--detections", "--tf-rate", "50",
)  # fmt: skip


def _flushes(lines: Sequence[str]) -> dict[str, int]:
    """path -> the largest flushed message count a recorder reported for it."""
    out: dict[str, int] = {}
    for line in lines:
        m = FLUSH_RE.search(line)
        if m:
            out[m.group(4)] = max(out.get(m.group(4), 0), int(m.group(1)))
    return out


def recorder_kills(work: Path, kills: int, seed: int, truncations: int = 2) -> Outcome:
    """``kill -9`` of a live Zenoh recording at ``kills`` seeded moments; every file is
    recovered (and ``truncations`` power-cut copies per kill, cut at random offsets past the
    last flush); each must open with h5py and h5dump and hold every flushed message."""
    rng = random.Random(seed)
    endpoint = f"tcp/{LOOPBACK}:{free_port()}"
    flushed_total = kept_total = lost = files = cuts = 0
    problems: list[str] = []
    with Procs() as procs:
        sim = procs.start(
            cli("simulate", "--listen", endpoint, *SIM_FLAGS, "--duration", "100000")
        )
        for i in range(kills):
            out = work / f"kill{i}"
            rec = procs.start(
                cli(
                    "record", "--source", "zenoh", "--connect", endpoint, "--all", "--out", out,
                    "--flush-interval", f"{rng.uniform(0.1, 0.5):.2f}", "--progress", "--json",
                )
            )  # fmt: skip
            first = rec.err.wait(lambda s: bool(FLUSH_RE.search(s)) and " 0 msgs" not in s, 60)
            if first is None:
                procs.stop(rec)
                raise AssertionError(
                    f"recorder never flushed: {rec.err.join()[-5:]} / sim {sim.err.lines[-5:]}"
                )
            time.sleep(rng.uniform(0.0, 2.0))
            rec.kill9()
            flushed = _flushes(rec.err.join())
            assert rec.popen.returncode == -signal.SIGKILL
            for path_text, count in flushed.items():
                path = Path(path_text)
                copies = _power_cuts(path, rng, truncations, work / f"cut{i}")
                for target in [path, *copies]:
                    kept = _recover_and_count(target, problems)
                    files += 1
                    cuts += target is not path
                    flushed_total += count
                    kept_total += kept
                    lost += max(0, count - kept)
        procs.stop(sim)
    return Outcome(
        "recorder kill -9 (live zenoh) + power cut",
        f"kill -9 at seeded moments, {truncations} random truncations past the last flush each",
        kills,
        f"{files} files ({cuts} truncated) recovered, opened by h5py+h5dump; "
        f"{kept_total} msgs kept >= {flushed_total} flushed; problems {len(problems)}",
        lost + len(problems),
        {"problems": problems},
    )


def _power_cuts(path: Path, rng: random.Random, n: int, folder: Path) -> list[Path]:
    from recorder.superblock import read_superblock

    sb = read_superblock(path)
    size = path.stat().st_size
    if sb is None or n <= 0:
        return []
    folder.mkdir(parents=True, exist_ok=True)
    lo = min(sb.stored_eof, size)
    copies = []
    for k in range(n):
        cut = rng.randint(lo, size) if size > lo else lo
        dst = folder / f"{k}-{path.name}"
        shutil.copyfile(path, dst)
        os.truncate(dst, cut)
        copies.append(dst)
    return copies


def _recover_and_count(path: Path, problems: list[str]) -> int:
    done = subprocess.run(cli("recover", path, "--json"), capture_output=True, text=True,
                          timeout=120, env=clean_env())  # fmt: skip
    if done.returncode != 0 or "Traceback" in done.stderr:
        problems.append(f"recover {path.name}: {done.stderr.strip()[-300:]}")
        return 0
    try:
        with h5py.File(path, "r") as f:
            f.attrs.get(layout.ATTR_PROJECT_NAME)
        kept = project_messages(path)["messages"]
    except Exception as err:
        problems.append(f"read {path.name}: {err}")
        return 0
    if not h5dump_ok(path):
        problems.append(f"h5dump {path.name} failed")
    return kept
