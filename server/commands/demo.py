"""``sensorvault demo``: the whole pipeline on loopback, every step a real process.

1. ``sensorvault simulate`` publishes a robot (3 cameras, a lidar, tf, detections) over Zenoh
   on a free 127.0.0.1 port;
2. ``sensorvault record --source zenoh`` records its mission into ``WORKDIR/robot``;
3. ``sensorvault serve`` starts on a free loopback port over the empty ``WORKDIR/server``,
   with a random bearer token for the writing RPCs;
4. the recording is handed off (:class:`server.handoff_client.HandoffClient`);
5. a spatio-temporal-semantic query runs through :class:`server.client.Client`: images
   labelled with a detected class, whose view intersects a prism around that object, in the
   middle of the mission;
6. the matching images are written as PNG with one ``labels.json`` into ``WORKDIR/subset``.

Each step prints its figures (MiB/s recorded, seconds to hand off, results). Every child
process is stopped at the end, also on failure or Ctrl-C.
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import selectors
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import IO, Any

from recorder.errors import SensorvaultError, UsageError
from server.auth import TOKEN_ENV
from server.handoff import MIB

STEPS = 6


class DemoError(SensorvaultError):
    """A step of the demo failed (the message says which and why)."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--duration", type=float, default=5.0, help="seconds the robot publishes (default 5)"
    )
    parser.add_argument(
        "--workdir",
        type=Path,
        default=None,
        help="folder for the recording, the server's data and the sub-dataset "
        "(default: a new temporary folder, kept and printed at the end)",
    )
    parser.add_argument("--clean", action="store_true", help="remove the workdir at the end")


# ---------------------------------------------------------------- processes


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Children:
    """The demo's child processes; :meth:`stop_all` ends every one still running."""

    def __init__(self) -> None:
        self.procs: dict[str, subprocess.Popen[str]] = {}

    def start(
        self, name: str, args: Sequence[str], *, stderr: IO[str], env: dict[str, str] | None = None
    ) -> subprocess.Popen[str]:
        proc = subprocess.Popen(
            [sys.executable, "-m", "recorder.cli", *args],
            stdout=subprocess.PIPE,
            stderr=stderr,
            text=True,
            env=env,
        )
        self.procs[name] = proc
        return proc

    def stop(self, name: str, timeout: float = 15.0) -> int:
        proc = self.procs.pop(name)
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        return int(proc.returncode)

    def stop_all(self) -> None:
        for name in list(self.procs):
            self.stop(name)


def _tail(path: Path) -> str:
    try:
        lines = path.read_text().strip().splitlines()
    except OSError:
        return ""
    return lines[-1] if lines else ""


def _read_json_line(proc: subprocess.Popen[str], what: str, log: Path) -> dict[str, Any]:
    assert proc.stdout is not None
    line = proc.stdout.readline()
    if not line:
        proc.wait(10)
        raise DemoError(f"{what} printed nothing (exit {proc.returncode}): {_tail(log)}")
    try:
        return dict(json.loads(line))
    except json.JSONDecodeError as err:
        raise DemoError(f"{what} printed {line.strip()[:200]!r}, not JSON") from err


def _wait_ready(
    rec: subprocess.Popen[str], sim: subprocess.Popen[str], log: Path, timeout_s: float = 60.0
) -> None:
    """Wait for record's ``--json-ready`` line; DemoError when either child died or it is late."""
    assert rec.stdout is not None
    deadline = time.monotonic() + timeout_s
    with selectors.DefaultSelector() as sel:
        sel.register(rec.stdout, selectors.EVENT_READ)
        while not sel.select(0.2):
            if sim.poll() is not None:
                raise DemoError(f"simulate exited ({sim.returncode}) before record was ready")
            if time.monotonic() > deadline:
                raise DemoError(f"record not ready after {timeout_s:g} s: {_tail(log)}")
    if not _read_json_line(rec, "record", log).get("ready"):
        raise DemoError("record printed something else than its ready line")


def step(n: int, text: str) -> None:
    print(f"[{n}/{STEPS}] {text}", flush=True)


# ---------------------------------------------------------------- the demo


def run(args: argparse.Namespace) -> int:
    if not 1 <= args.duration <= 120:
        raise UsageError("--duration must be between 1 and 120 seconds")
    made = args.workdir is None
    work = Path(tempfile.mkdtemp(prefix="sensorvault-demo-")) if made else args.workdir
    work.mkdir(parents=True, exist_ok=True)
    for sub in ("robot", "server", "subset"):
        if (work / sub).exists() and any((work / sub).iterdir()):
            raise UsageError(f"--workdir {work}: {sub}/ is not empty")
    children = Children()
    try:
        _demo(work, args.duration, children)
    finally:
        children.stop_all()
        if args.clean:
            shutil.rmtree(work, ignore_errors=True)
    print("demo done: every child process stopped" + ("" if args.clean else f"; files in {work}"))
    return 0


def _demo(work: Path, duration: float, children: Children) -> None:
    robot_dir, data_dir, subset_dir, logs = (
        work / "robot",
        work / "server",
        work / "subset",
        work / "logs",
    )
    for d in (robot_dir, data_dir, subset_dir, logs):
        d.mkdir(parents=True, exist_ok=True)
    env = {k: v for k, v in os.environ.items() if k != TOKEN_ENV}

    # 1 + 2: simulate and record
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    step(
        1,
        f"simulate: robot with 3 cameras, a lidar, tf and detections publishing on "
        f"{endpoint} for {duration:g} s",
    )
    with open(logs / "simulate.log", "w") as sim_log, open(logs / "record.log", "w") as rec_log:
        sim = children.start(
            "simulate",
            [
                "simulate", "--listen", endpoint, "--cameras", "3", "--lidar", "--detections",
                "--duration", f"{duration:g}", "--wait-subscribers", "20", "--json",
            ],
            stderr=sim_log,
            env=env,
        )  # fmt: skip
        rec = children.start(
            "record",
            [
                "record", "--source", "zenoh", "--connect", endpoint, "--out", str(robot_dir),
                "--duration", f"{duration + 60:g}", "--json", "--json-ready",
            ],
            stderr=rec_log,
            env=env,
        )  # fmt: skip
        # subscribed and connected; simulate waits for the subscriptions to match
        _wait_ready(rec, sim, logs / "record.log")
        try:
            sim_report = _read_json_line(sim, "simulate", logs / "simulate.log")
            sim.wait(duration + 60)
        except subprocess.TimeoutExpired as err:
            raise DemoError("simulate did not finish") from err
        children.procs.pop("simulate", None)
        if rec.poll() is not None:
            raise DemoError(f"record exited early ({rec.returncode}): {_tail(logs / 'record.log')}")
        rec.terminate()  # SIGTERM: the recorder drains what is in flight, closes its file
        rec_report = _read_json_line(rec, "record", logs / "record.log")
        children.stop("record")
    print(
        f"      published {sim_report.get('messages', 0)} messages, "
        f"{sim_report.get('bytes', 0) / MIB:.1f} MiB",
        flush=True,
    )
    published = sim_report.get("messages", 0)
    received = rec_report.get("totals", {}).get("received", 0)
    if received != published:
        raise DemoError(f"record received {received} of {published} published messages")
    files = [Path(f["path"]) for f in rec_report.get("files", []) if f.get("records", 0) > 0]
    if not files:
        raise DemoError(f"record wrote nothing: {_tail(logs / 'record.log')}")
    rec_bytes = int(rec_report.get("totals", {}).get("bytes", 0))
    step(
        2,
        f"record: {received} of {published} messages received "
        f"({rec_report.get('messages', 0)} written), {rec_bytes / MIB:.1f} MiB in "
        f"{rec_report.get('duration_s', 0):.2f} s = {rec_report.get('mib_per_s', 0):.1f} MiB/s "
        f"recorded ({rec_report.get('dropped', 0)} dropped) -> "
        + ", ".join(f"{p.name} ({p.stat().st_size / MIB:.1f} MiB)" for p in files),
    )

    # 3: serve
    token = secrets.token_urlsafe(16)
    # through the environment, not argv: not shown by ps, and a token that starts with "-"
    # (token_urlsafe's alphabet has it) is not taken for an option
    with open(logs / "serve.log", "w") as srv_log:
        srv = children.start(
            "serve",
            ["serve", "--data", str(data_dir), "--listen", "127.0.0.1:0", "--json-ready"],
            stderr=srv_log,
            env={**env, TOKEN_ENV: token},
        )
        ready = _read_json_line(srv, "serve", logs / "serve.log")
    address = str(ready["address"])
    step(3, f"serve: server ready on {address} over {data_dir} (writing RPCs need a token)")

    # 4: hand off, through the Python client API
    from server.auth import bearer_metadata
    from server.client import Client

    started = time.perf_counter()
    with Client(address, metadata=bearer_metadata(token)) as client:
        outcomes = [client.handoff(path) for path in files]
    seconds = time.perf_counter() - started
    sent = sum(o.bytes_sent for o in outcomes)
    projects = [o.project_uuid for o in outcomes]
    counts = [
        (o.summary.image_count, o.summary.pointcloud_count) if o.summary else (0, 0)
        for o in outcomes
    ]
    step(
        4,
        f"handoff: {sent / MIB:.1f} MiB in {seconds:.2f} s ({sent / MIB / seconds:.1f} MiB/s, "
        f"verified, placed, indexed) -> project(s) "
        + ", ".join(
            f"{u} ({i} images, {c} point clouds)"
            for u, (i, c) in zip(projects, counts, strict=True)
        ),
    )

    # 5: query
    query, n_results, description, query_ms = _query(address, projects)
    step(5, f"query: {description}: {n_results} result(s) in {query_ms:.0f} ms")

    # 6: sub-dataset, written by the same export as `query --out DIR/` (server.export)
    from server.client import Client

    with Client(address) as client:
        report = client.export(query, str(subset_dir), "folder")
    step(
        6,
        f"sub-dataset: {report.get('images', 0)} PNG image(s) + labels.json in {subset_dir}",
    )


def _query(address: str, projects: list[str]) -> tuple[Any, int, str, float]:
    """The demo's query, how many results it has, its description and its time (ms)."""
    from recorder.synthetic import RobotConfig
    from server.client import Client
    from server.query import DataKind, LabelFilter, Polygon, Query, TimeInterval

    with Client(address) as client:
        summaries = [p for p in client.projects() if p.uuid in projects]
        if not summaries or not summaries[0].has_time_range:
            raise DemoError("the handed-off project holds no data")
        start = min(p.start_ns for p in summaries)
        end = max(p.end_ns for p in summaries)
        by_label: dict[str, list[str]] = {}
        for p in summaries:
            for cat in p.categories:
                for name in cat.labels:
                    by_label.setdefault(name, []).append(cat.name)
        objects = {o.label: o for o in RobotConfig().world_objects}
        label = next(
            (n for n in ("person", "car", "chair", "tree", "box") if n in by_label),
            next(iter(sorted(by_label)), ""),
        )
        obj = objects.get(label)
        cx, cy = (obj.position[0], obj.position[1]) if obj is not None else (0.0, 0.0)
        half = 4.0
        polygon = Polygon(
            vertices=(
                (cx - half, cy - half),
                (cx + half, cy - half),
                (cx + half, cy + half),
                (cx, cy + half / 2),  # not convex: a notch on the top edge
                (cx - half, cy + half),
            ),
            z=-1.0,
            height=5.0,
        )
        lo = start + (end - start) // 10
        hi = end - (end - start) // 10
        query = Query(
            projects=tuple(projects),
            kind=DataKind.IMAGE,
            polygon=polygon,
            intervals=(TimeInterval(lo, hi),),
            labels=tuple(LabelFilter(cat, label) for cat in sorted(set(by_label.get(label, [])))),
            sort_by_time=True,
        )
        t0 = time.perf_counter()
        n_results = sum(1 for _ in client.query(query))
        ms = (time.perf_counter() - t0) * 1000
    description = (
        f"images labelled {label!r} whose view meets a 5-vertex non-convex prism of 8x8x5 m "
        f"around ({cx:g}, {cy:g}), in the middle 80% of the mission ({(hi - lo) / 1e9:.1f} s)"
    )
    return query, n_results, description, ms
