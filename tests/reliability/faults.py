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
    # subprocesses run this checkout's code, whatever the editable install points at
    root = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = os.pathsep.join([root, *filter(None, [env.get("PYTHONPATH")])])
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

    def wait(self, pred: Callable[[str], bool], timeout: float, start: int = 0) -> str | None:
        """The first line from index ``start`` on that satisfies ``pred`` (None: timeout)."""
        deadline = time.monotonic() + timeout
        seen = start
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
    file_size_limit: int | None = None,
    timeout: float = 60.0,
) -> tuple[Proc, str, dict[str, Any]]:
    """``sensorvault serve`` on 127.0.0.1 (port 0: a free one); (proc, address, ready)."""
    args = cli("serve", "--data", data, "--listen", f"{LOOPBACK}:{port}", "--json-ready", *extra)
    if file_size_limit is not None:
        args = limit_file_size(file_size_limit, args)
    proc = procs.start(args, env=env or clean_env())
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


_LIMITED = (
    "import os, resource, signal, sys; signal.signal(signal.SIGXFSZ, signal.SIG_IGN); "
    "n = int(sys.argv[1]); resource.setrlimit(resource.RLIMIT_FSIZE, (n, n)); "
    "os.execv(sys.argv[2], sys.argv[2:])"
)


def limit_file_size(limit: int, args: Sequence[str]) -> list[str]:
    """``args`` run with RLIMIT_FSIZE = ``limit`` bytes and SIGXFSZ ignored (writes fail
    EFBIG), set by a fresh interpreter that then execs them. Not a preexec_fn: that runs
    Python in the forked child of this multi-threaded process (gRPC loaded by other tests),
    where gRPC's fork handlers restart its poller thread, which aborted the child
    ('epoll_wait error: Bad file descriptor') when the child closed the inherited fds."""
    return [sys.executable, "-c", _LIMITED, str(limit), *args]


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
        images = r.image_uuids() + r.packed_image_uuids()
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


def recorder_kills(
    work: Path,
    kills: int,
    seed: int,
    truncations: int = 2,
    moment: str = "random",
    flush_s: tuple[float, float] = (0.1, 0.5),
) -> Outcome:
    """``kill -9`` of a live Zenoh recording at ``kills`` seeded moments; every file is
    recovered (and ``truncations`` power-cut copies per kill, cut at random offsets past the
    last flush); each must open with h5py and h5dump and hold every flushed message.

    ``moment``: ``random`` (anywhere, also inside a flush) or ``after_flush`` (at a seeded
    time, then right after the next flush line: between two flushes, the writer's promise).
    ``flush_s``: the range of the seeded ``--flush-interval``; a short one (tens of ms) makes
    the recorder spend a large part of its time inside flushes, so random kills land there.
    """
    rng = random.Random(seed)
    endpoint = f"tcp/{LOOPBACK}:{free_port()}"
    flushed_total = kept_total = lost = files = cuts = 0
    problems: list[str] = []
    journal: dict[str, int] = {}  # what recover did with the journal, per file
    with Procs() as procs:
        sim = procs.start(
            cli("simulate", "--listen", endpoint, *SIM_FLAGS, "--duration", "100000")
        )
        for i in range(kills):
            out = work / f"kill{i}"
            rec = procs.start(
                cli(
                    "record", "--source", "zenoh", "--connect", endpoint, "--all", "--out", out,
                    "--flush-interval", f"{rng.uniform(*flush_s):.3f}", "--progress", "--json",
                )
            )  # fmt: skip
            first = rec.err.wait(lambda s: bool(FLUSH_RE.search(s)) and " 0 msgs" not in s, 60)
            if first is None:
                procs.stop(rec)
                raise AssertionError(
                    f"recorder never flushed: {rec.err.join()[-5:]} / sim {sim.err.lines[-5:]}"
                )
            time.sleep(rng.uniform(0.0, 2.0))
            if moment == "after_flush":
                rec.err.wait(lambda s: bool(FLUSH_RE.search(s)), 10, start=len(rec.err.lines))
            rec.kill9()
            flushed = _flushes(rec.err.join())
            assert rec.popen.returncode == -signal.SIGKILL
            for path_text, count in flushed.items():
                path = Path(path_text)
                copies = _power_cuts(path, rng, truncations, work / f"cut{i}")
                for target in [path, *copies]:
                    kept = _recover_and_count(target, problems, journal)
                    files += 1
                    cuts += target is not path
                    flushed_total += count
                    kept_total += kept
                    lost += max(0, count - kept)
        procs.stop(sim)
    return Outcome(
        "recorder kill -9 (live zenoh) + power cut",
        f"kill -9 at seeded moments ({moment}, flush every {flush_s[0]:g}-{flush_s[1]:g} s), "
        f"{truncations} random truncations past the last flush each",
        kills,
        f"{files} files ({cuts} truncated) recovered, opened by h5py+h5dump; "
        f"{kept_total} msgs kept >= {flushed_total} flushed; journal "
        + ", ".join(f"{k} {v}" for k, v in sorted(journal.items()))
        + f"; problems {len(problems)}",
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
    journal = layout.journal_path(path)
    for k in range(n):
        cut = rng.randint(lo, size) if size > lo else lo
        dst = folder / f"{k}-{path.name}"
        shutil.copyfile(path, dst)
        os.truncate(dst, cut)
        if journal.exists():  # a power cut keeps the writer's (fsynced) journal too
            shutil.copyfile(journal, layout.journal_path(dst))
        copies.append(dst)
    return copies


def _recover_and_count(
    path: Path, problems: list[str], journal: dict[str, int] | None = None
) -> int:
    """Recover ``path`` with the CLI, then count what reads; ``journal`` counts what recover
    did with the writer's journal ("verified" / "rebuilt" / "none")."""
    done = subprocess.run(cli("recover", path, "--json"), capture_output=True, text=True,
                          timeout=120, env=clean_env())  # fmt: skip
    if done.returncode != 0 or "Traceback" in done.stderr:
        problems.append(f"recover {path.name}: {done.stderr.strip()[-300:]}")
        return 0
    if journal is not None:
        mode = str(json.loads(done.stdout).get("journal") or "none")
        journal[mode] = journal.get(mode, 0) + 1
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


# ---------------------------------------------------------------- server helpers
def served_projects(address: str) -> dict[str, int]:
    """uuid -> image count of every project a server lists."""
    from server.client import Client

    with Client(address, timeout=30) as c:
        return {p.uuid: int(p.image_count) for p in c.projects()}


def served_payloads(address: str, project: str) -> dict[str, str]:
    """data uuid -> sha256 of the payload, for every datum of ``project`` (with_data query)."""
    from server.client import Client
    from server.query import Query

    with Client(address, timeout=60) as c:
        out = {}
        for r in c.query(Query(projects=(project,), with_data=True)):
            blob = r.image.data if r.HasField("image") else r.pointcloud.data
            out[r.uuid] = hashlib.sha256(blob).hexdigest()
    return out


def file_payloads(path: Path) -> dict[str, str]:
    from recorder.h5reader import ProjectReader

    with ProjectReader(path) as r:
        return {
            u: hashlib.sha256(np.asarray(r.read_image(u, True).data).tobytes()).hexdigest()
            for u in r.image_uuids()
        }


def file_labels(path: Path, category: str) -> dict[str, list[str]]:
    """data uuid -> label names of ``category`` in the file."""
    from recorder.h5reader import ProjectReader

    cat = layout.label_category_name(category)
    out: dict[str, list[str]] = {}
    with ProjectReader(path) as r:
        for u in r.image_uuids():
            img = r.read_image(u, False)
            out[u] = [lb.name for lb in img.labels if lb.category == cat]
    return out


def _restart(procs: Procs, old: Proc, data: Path, port: int) -> tuple[Proc, str]:
    old.kill9()
    procs.all.remove(old)
    wait_port_free(port)
    proc, address, _ = serve(procs, data, port=port)
    return proc, address


# ---------------------------------------------------------------- case 3: server killed
def _wait_for_partial(incoming: Path, timeout: float) -> None:
    """Wait (bounded) until a partial upload in ``incoming`` holds at least one byte."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for part in incoming.glob("*.part"):
            with contextlib.suppress(OSError):
                if part.stat().st_size > 0:
                    return
        time.sleep(0.01)


def server_kill_handoff(work: Path, kills: int, seed: int) -> Outcome:
    """``kill -9`` of the server at ``kills`` seeded moments of one handoff; it is restarted
    each time and the client resumes; the project must arrive whole and be served."""
    import asyncio

    from server.handoff_client import Backoff, HandoffClient

    rng = random.Random(seed)
    robot, data = work / "robot", work / "data"
    robot.mkdir(parents=True, exist_ok=True)
    data.mkdir(parents=True, exist_ok=True)
    rec = write_project(robot, images=30, width=320, height=240, seed=seed)
    size = rec.stat().st_size
    chunk = 64 * 1024
    n_chunks = size // chunk
    at = sorted(rng.sample(range(2, n_chunks - 2), kills))
    port = free_port()
    with Procs() as procs:
        state = {"proc": serve(procs, data, port=port)[0], "sent": 0}
        address = f"{LOOPBACK}:{port}"

        async def hook(offset: int, index: int) -> None:
            state["sent"] += 1
            if at and state["sent"] >= at[0]:
                at.pop(0)
                # Kill only once the server holds some bytes of this upload (on a loaded
                # machine it can lag many chunks behind the client), so the case tests a
                # resume and not a restart from zero.
                await asyncio.to_thread(_wait_for_partial, data / ".incoming", 10.0)
                state["proc"], _ = await asyncio.to_thread(
                    _restart, procs, state["proc"], data, port
                )

        async def main() -> Any:
            client = HandoffClient(
                address, chunk_size=chunk, backoff=Backoff(initial=0.05, factor=2.0, cap=0.5)
            )
            return await client.handoff(rec, chunk_hook=hook)

        out = asyncio.run(main())
        resumed = [a.offset for a in out.attempts[1:]]
        sent = sum(a.sent for a in out.attempts)
        _restart(procs, state["proc"], data, port)  # and once more: still served
        served = served_projects(address)
        payloads = served_payloads(address, out.project_uuid)
    same = (data / rec.name).read_bytes() == rec.read_bytes()
    ok = same and served.get(out.project_uuid) == 30 and payloads == file_payloads(rec)
    leftovers = list((data / ".incoming").glob("*.part"))
    return Outcome(
        "server kill -9 during handoff",
        "kill -9 + restart of the server mid-upload",
        kills,
        f"{len(out.attempts)} attempts, resumed at {resumed}, {sent} of {size} B sent, "
        f"file identical {same}, served {ok}, partials left {len(leftovers)}",
        0 if ok and not leftovers else 1,
        {"attempts": len(out.attempts), "resumed": resumed, "sent": sent, "size": size},
    )


def server_kill_labels(work: Path, kills: int, seed: int, per_request: int = 3) -> Outcome:
    """``kill -9`` of the server while a client adds labels in a loop; after a restart the
    mission's payloads are unchanged and each AddLabels request is all there or not at all
    (and every acknowledged one is there)."""
    from server.client import Client

    rng = random.Random(seed)
    data = work / "data"
    data.mkdir(parents=True, exist_ok=True)
    path = write_project(data, images=12, seed=seed + 1)
    before = file_payloads(path)
    uuids = sorted(before)
    port = free_port()
    acked: set[int] = set()
    sent: dict[int, str] = {}  # request number -> data uuid
    torn = missing = 0
    with Procs() as procs:
        proc, address, _ = serve(procs, data, port=port)
        req = 0
        for _ in range(kills):
            stop = threading.Event()
            running = threading.Event()

            def writer(
                start: int, address: str, stop: threading.Event, running: threading.Event
            ) -> None:
                j = start
                with Client(address, timeout=10) as c:
                    while not stop.is_set():
                        u = uuids[j % len(uuids)]
                        sent[j] = u
                        names = [f"r{j}-{k}" for k in range(per_request)]
                        try:
                            c.add_labels(u, "review", names)
                        except Exception:
                            return  # the server died under us
                        acked.add(j)
                        running.set()
                        j += 1

            t = threading.Thread(target=writer, args=(req, address, stop, running), daemon=True)
            t.start()
            # the kill lands at a seeded moment while labels are being written: on a loaded
            # machine the first AddLabels can take longer than the whole random delay (the
            # case then killed an idle server and acknowledged nothing)
            running.wait(30)
            time.sleep(rng.uniform(0.3, 1.5))
            proc.kill9()
            stop.set()
            t.join(30)
            req = max(sent) + 1
            proc, address = _restart(procs, proc, data, port)
        served = served_projects(address)
        payloads = served_payloads(address, path.stem)
    labels = file_labels(path, "review")
    for j, u in sent.items():
        have = sum(f"r{j}-{k}" in labels[u] for k in range(per_request))
        if have not in (0, per_request):
            torn += 1
        if j in acked and have != per_request:
            missing += 1
    intact = file_payloads(path) == before and payloads == before and path.stem in served
    lost = torn + missing + (0 if intact else 1)
    return Outcome(
        "server kill -9 during label writes",
        f"kill -9 while AddLabels ({per_request} labels each) runs in a loop",
        kills,
        f"{len(sent)} requests ({len(acked)} acknowledged): torn {torn}, acknowledged but "
        f"missing {missing}; payloads intact and served {intact}",
        lost,
        {"requests": len(sent), "acked": len(acked), "torn": torn, "missing": missing},
    )


def server_kill_load(work: Path, kills: int, seed: int, projects: int = 6) -> Outcome:
    """``kill -9`` of the server at seeded moments while it starts and loads its folder; a
    restart loads every project and no file changed."""
    rng = random.Random(seed)
    data = work / "data"
    data.mkdir(parents=True, exist_ok=True)
    for k in range(projects):
        write_project(data, images=20, seed=seed * 100 + k)
    before = folder_state(data)
    port = free_port()
    loaded_ok = 0
    with Procs() as procs:
        t0 = time.monotonic()
        proc, _, _ = serve(procs, data, port=port)
        ready_s = time.monotonic() - t0
        proc.kill9()
        procs.all.remove(proc)
        for _ in range(kills):
            wait_port_free(port)
            p = procs.start(
                cli("serve", "--data", data, "--listen", f"{LOOPBACK}:{port}", "--json-ready")
            )
            time.sleep(rng.uniform(0.0, ready_s))
            p.kill9()
            procs.all.remove(p)
            wait_port_free(port)
            proc, _, ready = serve(procs, data, port=port)
            loaded_ok += int(ready["projects"] == projects and not ready["skipped"])
            proc.kill9()
            procs.all.remove(proc)
    after = folder_state(data)
    unchanged = {k: v for k, v in before.items() if after.get(k) == v}
    return Outcome(
        "server kill -9 during load",
        f"kill -9 at a seeded moment of startup/load ({projects} projects), then restart",
        kills,
        f"{loaded_ok}/{kills} restarts loaded all {projects} projects; "
        f"{len(unchanged)}/{len(before)} files unchanged",
        (kills - loaded_ok) + (len(before) - len(unchanged)),
    )


# ---------------------------------------------------------------- case 2: disk full
def disk_full_recording(work: Path, limit: int = 2_000_000) -> Outcome:
    """A live Zenoh recording whose file hits RLIMIT_FSIZE (a full disk): one clear error
    line, non-zero exit, the file closed (or recoverable) with every flushed message."""
    endpoint = f"tcp/{LOOPBACK}:{free_port()}"
    out = work / "rec"
    problems: list[str] = []
    with Procs() as procs:
        sim = procs.start(
            cli("simulate", "--listen", endpoint, *SIM_FLAGS, "--duration", "100000")
        )
        rec = procs.start(limit_file_size(limit, cli(
            "record", "--source", "zenoh", "--connect", endpoint, "--all", "--out", out,
            "--flush-interval", "0.2", "--progress", "--json")))  # fmt: skip
        try:
            rec.popen.wait(timeout=120)
        except subprocess.TimeoutExpired:
            problems.append("recorder did not stop at the file size limit")
        procs.stop(rec)
        procs.stop(sim)
    err_lines = [s for s in rec.err.lines if not s.startswith("[") and not FLUSH_RE.search(s)]
    flushed = _flushes(rec.err.lines)
    if rec.popen.returncode in (0, None):
        problems.append(f"exit code {rec.popen.returncode}")
    if len(err_lines) != 1 or "disk full" not in err_lines[0] or "Traceback" in rec.err.lines:
        problems.append(f"error lines: {err_lines[-3:]}")
    files = sorted(out.glob("*.h5"))
    kept = lost = 0
    closed = 0
    from recorder.h5reader import ProjectReader

    for f in files:
        try:
            with ProjectReader(f) as r:
                closed += int(r.info().closed_cleanly)
        except Exception as err:
            problems.append(f"{f.name} unreadable before recover: {err}")
        n = _recover_and_count(f, problems)
        kept += n
        lost += max(0, flushed.get(str(f), 0) - n)
    if not files:
        problems.append("no file left")
    return Outcome(
        "disk full while recording (RLIMIT_FSIZE)",
        f"live Zenoh recording into a {limit} B file size limit",
        1,
        f"exit {rec.popen.returncode}, error {err_lines[-1:] }, {len(files)} file(s), "
        f"{closed} closed cleanly, {kept} msgs kept >= {sum(flushed.values())} flushed; "
        f"problems {problems}",
        lost + len(problems),
        {"problems": problems},
    )


def disk_full_handoff(work: Path, limit: int = 3_000_000) -> Outcome:
    """A server under RLIMIT_FSIZE receives a project larger than it can write: a clear
    RESOURCE_EXHAUSTED error, the partial upload discarded, the earlier project untouched
    and still served; a file that fits is then still accepted."""
    import asyncio

    import grpc

    from server.handoff_client import HandoffClient, HandoffFailed

    robot, data = work / "robot", work / "data"
    robot.mkdir(parents=True, exist_ok=True)
    data.mkdir(parents=True, exist_ok=True)
    earlier = write_project(data, images=8, seed=41)
    big = write_project(robot, images=40, width=160, height=120, seed=42)  # ~2.3 MB
    small = write_project(robot, images=3, seed=43)
    assert big.stat().st_size > limit // 2
    before = folder_state(data)
    before_payloads = file_payloads(earlier)
    problems: list[str] = []
    attempts = 0
    with Procs() as procs:
        # The limit counts per file: two uploads of `big` side by side do not fit in it.
        proc, address, _ = serve(procs, data, file_size_limit=big.stat().st_size // 2)
        for _ in range(2):
            attempts += 1
            try:
                asyncio.run(HandoffClient(address, chunk_size=256 * 1024).handoff(big))
                problems.append("an upload beyond the disk was accepted")
            except HandoffFailed as err:
                if err.code is not grpc.StatusCode.RESOURCE_EXHAUSTED or "disk" not in str(err):
                    problems.append(f"unclear error: {err.code} {err}")
        parts = list((data / ".incoming").glob("*.part"))
        if parts:
            problems.append(f"partial uploads kept: {[p.name for p in parts]}")
        served = served_projects(address)
        if served != {earlier.stem: 8}:
            problems.append(f"served {served}")
        if served_payloads(address, earlier.stem) != before_payloads:
            problems.append("earlier project's payloads changed")
        asyncio.run(HandoffClient(address).handoff(small))
        if set(served_projects(address)) != {earlier.stem, small.stem}:
            problems.append("a file that fits was not accepted afterwards")
        alive = proc.popen.poll() is None
        if not alive:
            problems.append("server died")
    after = folder_state(data)
    if any(after.get(k) != v for k, v in before.items()):
        problems.append("earlier files changed")
    return Outcome(
        "disk full while receiving a handoff (RLIMIT_FSIZE)",
        "upload of a project larger than the server can write",
        attempts,
        f"earlier project intact and served, partial discarded, next upload accepted; "
        f"problems {problems}",
        len(problems),
        {"problems": problems},
    )


# ---------------------------------------------------------------- case 4: bad input
HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"
BAD_UPLOAD_KINDS = (
    "random bytes",
    "hdf5 signature + random",
    "truncated project",
    "valid hdf5, no project attributes",
    "images is a dataset",
    "stamp_seconds of wrong dtype",
    "frame_id of wrong dtype",
    "huge attribute",
    "group named like a path",
    "intrinsics without their matrix",
    "summary names missing groups",
    "image rawdata of wrong dtype",
)


def bad_upload(good: Path, kind: str, rng: random.Random, dst: Path) -> Path:
    """A file of the given bad kind (see BAD_UPLOAD_KINDS), derived from ``good``."""
    blob = good.read_bytes()
    if kind == "random bytes":
        dst.write_bytes(rng.randbytes(rng.randint(1, 200_000)))
        return dst
    if kind == "hdf5 signature + random":
        dst.write_bytes(HDF5_SIGNATURE + rng.randbytes(rng.randint(0, 200_000)))
        return dst
    if kind == "truncated project":
        dst.write_bytes(blob[: rng.randint(1, len(blob) - 1)])
        return dst
    if kind == "valid hdf5, no project attributes":
        with h5py.File(dst, "w") as f:
            f["images"] = np.arange(rng.randint(1, 100))
        return dst
    dst.write_bytes(blob)
    with h5py.File(dst, "r+") as f:
        images = f[layout.GROUP_IMAGES]
        names = sorted(images)
        victim = images[rng.choice(names)]
        if kind == "images is a dataset":
            del f[layout.GROUP_IMAGES]
            f[layout.GROUP_IMAGES] = np.zeros(10)
        elif kind == "stamp_seconds of wrong dtype":
            del victim.attrs[layout.ATTR_STAMP_SECONDS]
            victim.attrs[layout.ATTR_STAMP_SECONDS] = rng.choice(
                ["yesterday", np.float64(1.5e300), np.arange(3), np.nan]
            )
        elif kind == "frame_id of wrong dtype":
            del victim.attrs[layout.ATTR_FRAME_ID]
            victim.attrs[layout.ATTR_FRAME_ID] = rng.choice([np.arange(4), 7.5, np.int64(3)])
        elif kind == "huge attribute":
            f.attrs[layout.ATTR_PROJECT_NAME] = "x" * rng.randint(1 << 20, 8 << 20)
        elif kind == "group named like a path":
            g = images.create_group("..")
            g.create_group("etc").create_group("passwd")
            images.move(names[0], f"..{chr(92)}..{chr(92)}etc")
        elif kind == "intrinsics without their matrix":
            for g in f[layout.GROUP_INTRINSICS].values():
                del g.attrs[layout.ATTR_INTRINSIC_MATRIX]
        elif kind == "summary names missing groups":
            for name in names[: max(1, len(names) // 2)]:
                del images[name]
        elif kind == "image rawdata of wrong dtype":
            del victim[layout.DATASET_RAWDATA]
            victim[layout.DATASET_RAWDATA] = np.full((3, 3), 0.5, np.float64)
        else:
            raise ValueError(kind)
    return dst


def bad_uploads(address: str, data: Path, work: Path, n: int, seed: int) -> Outcome:
    """``n`` bad files (every kind in turn, seeded variations) handed off: each must end with
    a clear error code, leave no partial upload, serve nothing new and change no file."""
    import asyncio

    import grpc

    from server.handoff_client import Backoff, HandoffClient, HandoffFailed

    rng = random.Random(seed)
    work.mkdir(parents=True, exist_ok=True)
    good = write_project(work, images=5, seed=seed)
    before_files = folder_state(data)
    before_served = served_projects(address)
    clear = {
        grpc.StatusCode.INVALID_ARGUMENT,
        grpc.StatusCode.DATA_LOSS,
        grpc.StatusCode.RESOURCE_EXHAUSTED,
        grpc.StatusCode.FAILED_PRECONDITION,
    }
    accepted: list[str] = []
    unclear: list[str] = []
    codes: dict[str, int] = {}
    for i in range(n):
        kind = BAD_UPLOAD_KINDS[i % len(BAD_UPLOAD_KINDS)]
        dst = work / layout.file_name(str(uuid_mod.UUID(int=rng.getrandbits(122))))
        bad_upload(good, kind, rng, dst)
        client = HandoffClient(address, chunk_size=64 * 1024, backoff=Backoff(0.05, 2.0, 0.2))
        try:
            asyncio.run(client.handoff(dst, max_attempts=3))
            accepted.append(kind)
        except HandoffFailed as err:
            name = err.code.name if err.code is not None else "NONE"
            codes[name] = codes.get(name, 0) + 1
            if err.code not in clear:
                unclear.append(f"{kind}: {name} {err}")
        dst.unlink()
    parts = list((data / ".incoming").glob("*.part"))
    changed = folder_state(data) != before_files
    served_changed = served_projects(address) != before_served
    lost = len(accepted) + len(unclear) + len(parts) + int(changed) + int(served_changed)
    return Outcome(
        "bad HDF5 uploads",
        f"{len(BAD_UPLOAD_KINDS)} kinds (random, truncated, wrong layout/dtypes, huge "
        "attribute, path-like group) via handoff",
        n,
        f"codes {codes}; accepted {sorted(set(accepted))}; unclear {unclear[:3]}; partials "
        f"left {len(parts)}; files changed {changed}; served changed {served_changed}",
        lost,
        {"accepted": accepted, "unclear": unclear, "codes": codes},
    )


INT64 = (-(1 << 63), -1, 0, 1, (1 << 63) - 1)
FLOATS = (0.0, -1.0, 1e308, -1e308, float("inf"), float("-inf"), float("nan"), 5e-324)


def random_query(rng: random.Random, projects: Sequence[str], uuids: Sequence[str]) -> Any:
    """A random wire Query: random fields, out-of-range numbers, odd strings, unknown enums."""
    from server.api.v1 import common_pb2, query_pb2

    def text() -> str:
        return rng.choice(
            [
                "",
                "../../etc/passwd",
                "/etc/passwd",
                str(uuid_mod.uuid4()),
                f"{uuid_mod.uuid4()}/../x",
                rng.choice(list(projects) or ["x"]),
                rng.choice(list(uuids) or ["y"]),
                "\x00" * rng.randint(1, 5),
                "é" * rng.randint(1, 300),
            ]
        )

    def num() -> float:
        return rng.choice([*FLOATS, rng.uniform(-1e3, 1e3)])

    def polygon() -> Any:
        n = rng.choice([0, 1, 2, 3, 4, 10, 257, 300])
        return common_pb2.Polygon(
            vertices=[common_pb2.Point2(x=num(), y=num()) for _ in range(n)], z=num(), height=num()
        )

    q = query_pb2.Query()
    if rng.random() < 0.6:
        q.projects.extend(text() for _ in range(rng.randint(1, 3)))
    if rng.random() < 0.5:
        q.type = rng.choice([0, 1, 2, 3, -1, 1 << 30])
    if rng.random() < 0.4:
        q.polygon.CopyFrom(polygon())
    if rng.random() < 0.2:
        q.sensor_polygon.CopyFrom(polygon())
    q.fully_inside = rng.random() < 0.2
    for _ in range(rng.choice([0, 0, 1, 2, 50])):
        q.intervals.add(from_ns=rng.choice(INT64), to_ns=rng.choice(INT64))
    for _ in range(rng.choice([0, 0, 1, 3])):
        q.labels.add(category=text(), name=text())
    q.must_have_all_labels = rng.random() < 0.3
    if rng.random() < 0.3:
        q.uuids.extend(text() for _ in range(rng.randint(1, 4)))
    if rng.random() < 0.2:
        q.instance_uuids.extend(text() for _ in range(rng.randint(1, 4)))
    q.max_results = rng.choice([0, 0, 1, 5, (1 << 32) - 1, 1 << 31])
    q.sort_by_time = rng.random() < 0.5
    q.with_data = rng.random() < 0.3
    return q


CLEAR_CODES = ("OK", "INVALID_ARGUMENT", "NOT_FOUND", "RESOURCE_EXHAUSTED", "FAILED_PRECONDITION")


def bad_queries(address: str, n: int, seed: int) -> Outcome:
    """``n`` random Query messages, random LookupTransform / AddLabels / GetUploadStatus
    values and random raw request bytes; every answer is OK or a clear client-error code
    (never INTERNAL/UNKNOWN for a message that parses), and the server stays healthy."""
    import grpc

    from server.api.v1 import (
        handoff_pb2,
        handoff_pb2_grpc,
        labels_pb2,
        labels_pb2_grpc,
        meta_pb2,
        meta_pb2_grpc,
        query_pb2,
        query_pb2_grpc,
    )
    from server.client import Client

    rng = random.Random(seed)
    projects = list(served_projects(address))
    with Client(address, timeout=30) as c:
        uuids = [r.uuid for r in c.query(query_pb2.Query())][:20]
    codes: dict[str, int] = {}
    unclear: list[str] = []
    options = [("grpc.max_receive_message_length", 256 << 20)]
    with grpc.insecure_channel(address, options=options) as ch:
        qs = query_pb2_grpc.QueryServiceStub(ch)
        ms = meta_pb2_grpc.MetaServiceStub(ch)
        ls = labels_pb2_grpc.LabelServiceStub(ch)
        hs = handoff_pb2_grpc.HandoffServiceStub(ch)
        raw_calls = [
            (query_pb2.Query, lambda b: list(
                ch.unary_stream("/sensorvault.v1.QueryService/Query")(b, timeout=60))),
            (meta_pb2.GetFramesRequest, lambda b: ch.unary_unary(
                "/sensorvault.v1.MetaService/GetFrames")(b, timeout=30)),
            (handoff_pb2.UploadChunk, lambda b: ch.stream_unary(
                "/sensorvault.v1.HandoffService/Upload")(iter([b]), timeout=30)),
        ]  # fmt: skip

        def record(what: str, call: Callable[[], Any], parses: bool = True) -> None:
            try:
                call()
                code = "OK"
            except grpc.RpcError as err:
                code = err.code().name  # type: ignore[attr-defined]
            codes[code] = codes.get(code, 0) + 1
            if code not in CLEAR_CODES or (not parses and code != "INVALID_ARGUMENT"):
                unclear.append(f"{what}: {code}")

        for i in range(n):
            q = random_query(rng, projects, uuids)
            method = rng.choice([qs.Query, qs.QueryImages, qs.QueryPointClouds])
            record(f"query {i}", lambda m=method, q=q: list(m(q, timeout=60)))
            if i % 4 == 0:
                req = meta_pb2.LookupTransformRequest(
                    project=rng.choice([*projects, "x", ""]),
                    target_frame=rng.choice(["map", "cam", "", "../x"]),
                    source_frame=rng.choice(["cam", "map", "nope"]),
                    stamp_ns=rng.choice(INT64),
                )
                record("lookup", lambda r=req: ms.LookupTransform(r, timeout=30))
                record("frames", lambda: ms.GetFrames(
                    meta_pb2.GetFramesRequest(project=rng.choice([*projects, "../x"])), timeout=30))
            if i % 8 == 0:
                label_req = labels_pb2.AddLabelsRequest(
                    project=rng.choice(["", "../x", str(uuid_mod.uuid4())]),
                    data_uuid=rng.choice(["", "/etc/passwd", str(uuid_mod.uuid4())]),
                    category=rng.choice(["", "a/b", "..", "x" * 300]),
                    labels=[labels_pb2.NewLabel(name=rng.choice(["", "x"]), confidence=num)
                            for num in (rng.choice(FLOATS),)],
                )
                record("labels", lambda r=label_req: ls.AddLabels(r, timeout=30))
                st = handoff_pb2.UploadStatusRequest(
                    sha256=rng.choice(["", "a" * 64, "../" * 21 + "a", "A" * 64]),
                    size=rng.choice([0, 1, 5, (1 << 64) - 1, 1 << 63]),
                    name=rng.choice(["", "../x.h5", f"{uuid_mod.uuid4()}.h5", "/etc/passwd"]),
                )
                record("upload status", lambda r=st: hs.GetUploadStatus(r, timeout=30))
            blob = rng.randbytes(rng.randint(0, 400))
            msg_cls, raw_call = raw_calls[i % len(raw_calls)]
            try:
                msg_cls.FromString(blob)
                parses = True
            except Exception:
                parses = False
            record(f"raw {msg_cls.__name__} {i}", lambda b=blob, c=raw_call: c(b), parses)
    with Client(address, timeout=30) as c:
        healthy = c.health() == "SERVING" and set(served_projects(address)) == set(projects)
    return Outcome(
        "random protobuf requests",
        "random Query messages (out-of-range values, path-like ids), lookups, labels, upload "
        "status, raw random request bytes",
        n,
        f"codes {dict(sorted(codes.items()))}; unclear {unclear[:3]}; healthy {healthy}",
        len(unclear) + int(not healthy),
        {"codes": codes, "unclear": unclear},
    )


def random_bytes_on_port(address: str, n: int, seed: int) -> Outcome:
    """``n`` connections sending random bytes (some after a valid HTTP/2 preface) to the
    gRPC port; the server must keep answering health checks and queries."""
    from server.client import Client

    rng = random.Random(seed)
    host, port = address.rsplit(":", 1)
    preface = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n"
    before = served_projects(address)
    for i in range(n):
        with socket.create_connection((host, int(port)), timeout=5) as s:
            head = preface if i % 2 else b""
            try:
                s.sendall(head + rng.randbytes(rng.randint(1, 64 * 1024)))
                s.settimeout(0.2)
                with contextlib.suppress(TimeoutError, OSError):
                    s.recv(65536)
            except OSError:
                pass  # the server may close the connection early: that's fine
    with Client(address, timeout=30) as c:
        healthy = c.health() == "SERVING" and served_projects(address) == before
    return Outcome(
        "random bytes on the gRPC port",
        "raw TCP connections with random bytes (half after the HTTP/2 preface)",
        n,
        f"health SERVING and projects unchanged: {healthy}",
        int(not healthy),
    )


# ---------------------------------------------------------------- garbage over live Zenoh
def zenoh_garbage(work: Path, n: int, seed: int) -> Outcome:
    """A running recorder receives ``n`` payloads per recorded type on valid rmw_zenoh keys:
    random bytes, truncated and bit-flipped CDR, and valid messages between them. It keeps
    recording, counts every message (received == sent, nothing dropped), counts the garbage
    as bad, and writes a file that opens."""
    import test_fuzz_cdr as fz

    from recorder import rmw_zenoh
    from recorder.h5reader import ProjectReader
    from recorder.zenoh_publisher import RmwZenohPublisher
    from recorder.zenoh_session import ZenohConfig, build_config, open_session

    rng = random.Random(seed)
    endpoint = f"tcp/{LOOPBACK}:{free_port()}"
    out = work / "rec"
    sent: dict[str, dict[str, int]] = {}
    with Procs() as procs:
        rec = procs.start(
            cli("record", "--source", "zenoh", "--listen", endpoint, "--all", "--out", out,
                "--json")
        )  # fmt: skip
        deadline = time.monotonic() + 60
        while not list(out.glob("*.h5")) and time.monotonic() < deadline:
            time.sleep(0.05)
        session = open_session(build_config(ZenohConfig(mode="peer", connect=(endpoint,))))
        try:
            pub = RmwZenohPublisher(session)
            topics = {t: f"/fuzz/{t.split('/')[-1].lower()}" for t in fz.TYPES}
            for msgtype, topic in topics.items():
                pub.declare(topic, msgtype)
            deadline = time.monotonic() + 30
            while not pub.all_matched() and time.monotonic() < deadline:
                time.sleep(0.05)
            time.sleep(0.5)
            for i in range(n):
                for msgtype, topic in topics.items():
                    valid = fz.VALID_CDR[msgtype]
                    kind = ("valid", "random", "truncated", "bitflip", "nul")[i % 5]
                    if kind == "valid":
                        payload = valid
                    elif kind == "nul":  # valid CDR, a NUL inside the frame id string
                        payload = valid.replace(b"cam\x00", b"c\x00m\x00", 1).replace(
                            b"lidar\x00", b"li\x00ar\x00", 1
                        ).replace(b"a\x00", b"\x00\x00", 1)
                    elif kind == "random":
                        payload = rng.randbytes(rng.randint(0, 600))
                    elif kind == "truncated":
                        payload = valid[: rng.randint(0, len(valid) - 1)]
                    else:
                        b = bytearray(valid)
                        for _ in range(rng.randint(1, 8)):
                            b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
                        payload = bytes(b)
                    entry = pub._topics[topic]
                    entry.sequence += 1
                    att = rmw_zenoh.encode_attachment(entry.sequence, time.time_ns(), entry.gid)
                    entry.publisher.put(payload, attachment=att)
                    counts = sent.setdefault(topic, {})
                    counts[kind] = counts.get(kind, 0) + 1
            time.sleep(1.0)
            pub.close()
        finally:
            session.close()
        alive = rec.popen.poll() is None
        rec.popen.send_signal(signal.SIGINT)
        rec.popen.wait(timeout=60)
        lines = rec.out.join()
    problems: list[str] = []
    if not alive:
        problems.append("recorder died")
    if rec.popen.returncode != 0:
        problems.append(f"exit {rec.popen.returncode}: {rec.err.lines[-3:]}")
    result = json.loads(lines[-1]) if lines else {}
    bad = written = 0
    for topic, counts in sent.items():
        got = result.get("topics", {}).get(topic, {})
        total = sum(counts.values())
        if got.get("received") != total or got.get("dropped", 0) != 0:
            problems.append(f"{topic}: received {got.get('received')} of {total}")
        if got.get("written", 0) + got.get("skipped", 0) + got.get("bad", 0) != total:
            problems.append(f"{topic}: outcomes do not add up: {got}")
        # random bytes and truncations can never decode; bit flips may or may not
        must_be_bad = counts.get("random", 0) + counts.get("truncated", 0)
        if "detection" not in topic:  # a detection's frame id is matched, never stored
            must_be_bad += counts.get("nul", 0)
        if got.get("bad", 0) + got.get("skipped", 0) < must_be_bad:
            problems.append(f"{topic}: only {got.get('bad')} bad")
        bad += got.get("bad", 0)
        written += got.get("written", 0)
    files = [Path(f["path"]) for f in result.get("files", [])]
    for f in files:
        with ProjectReader(f) as r:
            if not r.info().closed_cleanly:
                problems.append(f"{f.name} not closed cleanly")
        project_messages(f)
    return Outcome(
        "garbage payloads over live Zenoh",
        f"random/truncated/bit-flipped CDR beside valid messages on {len(sent)} types "
        "(valid rmw_zenoh keys)",
        n * len(sent),
        f"recorder kept running, {bad} counted bad, {written} written, file(s) clean; "
        f"problems {problems[:3]}",
        len(problems),
        {"problems": problems, "bad": bad, "written": written},
    )


# ---------------------------------------------------------------- case 5: load
def metadata_project(folder: Path, n: int, seed: int = 1) -> tuple[Path, Any]:
    """A project of ``n`` data written fast: tf and root attributes by ProjectWriter, the
    summary tables (the index input) written directly from ``scripts/bench_index``'s
    synthetic generator. Metadata queries only (the data groups are not written)."""
    scripts = Path(__file__).resolve().parents[2] / "scripts"
    if str(scripts) not in sys.path:
        sys.path.insert(0, str(scripts))
    from bench_index import synthetic_summary

    from recorder.h5writer import write_summary_table

    summary, _ = synthetic_summary(n, np.random.default_rng(seed))
    project = str(uuid_mod.UUID(int=(seed << 64) | n))
    path = folder / layout.file_name(project)
    with ProjectWriter(path, project_uuid=project, name=f"load {n}", frame_id="map") as w:
        for s in summary.transforms:
            for k in range(len(s.stamps_ns)):
                t = s.translations[k]
                q = s.rotations[k]
                w.write_transform(
                    Transform(int(s.stamps_ns[k]), s.parent, s.child,
                              (float(t[0]), float(t[1]), float(t[2])),
                              (float(q[0]), float(q[1]), float(q[2]), float(q[3])), s.static)
                )  # fmt: skip
    with h5py.File(path, "r+") as f:
        grp = f.require_group(layout.GROUP_SUMMARY)
        for name, table in (
            (layout.SUMMARY_IMAGES, summary.images),
            (layout.SUMMARY_POINTCLOUDS, summary.pointclouds),
            (layout.SUMMARY_INTRINSICS, summary.intrinsics),
            (layout.SUMMARY_LABELS, summary.labels),
        ):
            write_summary_table(grp, name, table)
    return path, summary


def _rss_kib(pid: int) -> int:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    return 0


def load_case(work: Path, clients: int, seconds: float, n_meta: int, seed: int) -> Outcome:
    """``clients`` concurrent query clients (spatial / temporal / semantic metadata queries
    on an ``n_meta``-datum project, payload queries on a real one) plus handoffs in progress,
    for ``seconds``: every call must succeed; latency percentiles and server RSS reported."""
    import asyncio

    from server.client import Client
    from server.handoff_client import HandoffClient
    from server.query import LabelFilter, Polygon, Query, TimeInterval

    data, robot = work / "data", work / "robot"
    data.mkdir(parents=True, exist_ok=True)
    robot.mkdir(parents=True, exist_ok=True)
    meta_path, summary = metadata_project(data, n_meta, seed)
    real = write_project(data, images=40, seed=seed + 7)
    meta_uuid, real_uuid = meta_path.stem, real.stem
    secs = np.concatenate([summary.images["stamp_seconds"], summary.pointclouds["stamp_seconds"]])
    t_lo, t_hi = int(secs.min()), int(secs.max())
    base = next(s for s in summary.transforms if s.child == "base_link")
    path_xy = np.asarray(base.translations)[:, :2]
    latencies: dict[str, list[float]] = {"spatial": [], "temporal": [], "semantic": [],
                                         "payload": []}  # fmt: skip
    errors: list[str] = []
    results = [0]
    lock = threading.Lock()
    handoffs = [0]
    with Procs() as procs:
        proc, address, ready = serve(procs, data, timeout=600)
        rss_start = _rss_kib(proc.popen.pid)
        stop = threading.Event()

        def query_client(k: int) -> None:
            rng = random.Random(seed * 1000 + k)
            with Client(address, timeout=60) as c:
                while not stop.is_set():
                    kind = ("spatial", "temporal", "semantic", "payload")[rng.randrange(4)]
                    if kind == "spatial":
                        x, y = path_xy[rng.randrange(len(path_xy))]
                        h = rng.uniform(5, 20)
                        q = Query(projects=(meta_uuid,), polygon=Polygon(
                            ((x - h, y - h), (x + h, y - h), (x + h, y + h), (x - h, y + h)),
                            z=-5.0, height=10.0), max_results=500)  # fmt: skip
                    elif kind == "temporal":
                        s0 = rng.randint(t_lo, t_hi) * 1_000_000_000
                        q = Query(projects=(meta_uuid,),
                                  intervals=(TimeInterval(s0, s0 + 10_000_000_000),),
                                  sort_by_time=True, max_results=500)  # fmt: skip
                    elif kind == "semantic":
                        cat = rng.choice(("detections", "segmentation"))
                        label = LabelFilter(cat, f"class{rng.randrange(20):03d}")
                        q = Query(projects=(meta_uuid,), labels=(label,), max_results=200)
                    else:
                        q = Query(projects=(real_uuid,), with_data=True, max_results=8)
                    t0 = time.perf_counter()
                    try:
                        n = sum(1 for _ in c.query(q))
                    except Exception as err:
                        with lock:
                            errors.append(f"{kind}: {err}")
                        continue
                    dt = time.perf_counter() - t0
                    with lock:
                        latencies[kind].append(dt)
                        results[0] += n

        def handoff_loop() -> None:
            i = 0
            while not stop.is_set():
                f = write_project(robot, images=20, width=320, height=240, seed=seed * 97 + i)
                i += 1

                async def slow(offset: int, index: int) -> None:
                    await asyncio.sleep(0.02)  # a slow link: the upload spans the queries

                try:
                    asyncio.run(HandoffClient(address, chunk_size=128 * 1024).handoff(
                        f, chunk_hook=slow))  # fmt: skip
                    handoffs[0] += 1
                except Exception as err:
                    with lock:
                        errors.append(f"handoff: {err}")

        threads = [threading.Thread(target=query_client, args=(k,), daemon=True)
                   for k in range(clients)]  # fmt: skip
        threads.append(threading.Thread(target=handoff_loop, daemon=True))
        for t in threads:
            t.start()
        time.sleep(seconds)
        stop.set()
        for t in threads:
            t.join(120)
        rss_end = _rss_kib(proc.popen.pid)
        alive = proc.popen.poll() is None
        served = served_projects(address)
    all_lat = sorted(v for vs in latencies.values() for v in vs)

    def pct(vals: list[float], p: float) -> float:
        return sorted(vals)[min(len(vals) - 1, int(p * len(vals)))] * 1000 if vals else 0.0

    per_kind = ", ".join(
        f"{k} {len(v)} p50 {pct(v, 0.5):.0f} p99 {pct(v, 0.99):.0f} ms"
        for k, v in latencies.items()
    )
    lost = len(errors) + int(not alive) + int(served.get(real_uuid) != 40)
    return Outcome(
        "load",
        f"{clients} query clients (spatial/temporal/semantic/payload) + handoffs for "
        f"{seconds:.0f} s against {ready['data']} data",
        len(all_lat),
        f"{results[0]} results, {handoffs[0]} handoffs done, p50 {pct(all_lat, 0.5):.0f} ms, "
        f"p99 {pct(all_lat, 0.99):.0f} ms ({per_kind}); server RSS {rss_start // 1024} -> "
        f"{rss_end // 1024} MiB; errors {errors[:3]}",
        lost,
        {
            "errors": errors,
            "queries": len(all_lat),
            "handoffs": handoffs[0],
            "rss": (rss_start, rss_end),
            "data": ready["data"],
        },
    )
