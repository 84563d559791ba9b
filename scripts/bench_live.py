"""Experiment 3: live recording over Zenoh on loopback, highest rate with zero drops.

For rising multiples of the Lero load (3 cameras x 15 Hz x 640x480 rgb8 = ~40 MiB/s, plus
CameraInfo and /tf at 50 Hz), ``sensorvault simulate`` publishes for ``seconds`` on
``tcp/127.0.0.1:<port>`` into one sink, started first and stopped (SIGINT) after the
publisher is done:

* ``ours``: ``sensorvault record --source zenoh`` (HDF5 project file);
* ``mcap sink``: a minimal MCAP recorder defined here (``python scripts/bench_live.py
  --mcap-sink ...``), built on the same subscription (:class:`recorder.zenoh_source.
  ZenohSource`) and the same 512 MiB byte-bounded ingest queue, with one writer thread writing
  the raw CDR messages with Python mcap, chunked and uncompressed (its fastest indexed mode).
  A baseline for this benchmark, not a product feature.

The sink has the recorder's durability policy: it fsyncs every ``--fsync-interval`` seconds
(1 s, the recorder's default flush interval), so both are bounded by the same disk.

A rate passes when every published message was received and stored (no drop in the queue,
no sequence gap upstream). The two sinks run side by side: at each rate ours, then the MCAP
sink, and each stops climbing at its first failure. The offered rate is checked too:
``publish MiB/s`` is what the simulator achieved (on 2 cores the publisher competes with the
sink for CPU), and a rate whose simulator published less than 95 % of the offered image
MiB/s is not a pass ("no drops, publisher behind"): the sink was not offered that rate.

The ladder keeps Lero's 640x480 rgb8 images and adds cameras (see :func:`ladder`).

The sinks alternate which goes first at each rate. This VM (Firecracker, virtio-balloon
free page reporting) hands guest memory that stayed free for more than a few seconds back
to the host, and touching it again costs ~8-9 ms per MiB (3 GiB: 24.6 s cold, 0.69 s when
touched again at once, 28.5 s after 30 s idle; 2026-12-15). A sink writing 119 MiB/s of
new page cache (3 x Lero) therefore needs about all of that refill rate, unless it reuses
pages the previous run freed moments ago.

Each ladder runs once per storage: ``disk`` (the benchmark's work folder, the disk a robot
would record to) and ``tmpfs`` (``/dev/shm``: no disk below, so the software's own limit).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bench_report import Table

MIB = 1 << 20
LERO_MIB_S = 3 * 15 * 640 * 480 * 3 / MIB
PACED_SHARE = 0.95  # a rate counts only if the simulator published >= 95 % of its images' MiB/s


def ladder(multiple: float) -> tuple[int, float, int, int]:
    """(cameras, Hz, width, height) for ``multiple`` x the Lero image load.

    Lero's own images (640x480 rgb8) throughout: up to 2 x the three cameras run faster (up
    to 30 Hz), above that more cameras at <= 30 Hz carry the load (5 x: 8 cameras x 28.1 Hz).
    Images per second = 45 x ``multiple`` exactly.
    """
    if multiple <= 2:
        return 3, 15.0 * multiple, 640, 480
    cameras = math.ceil(1.5 * multiple)
    return cameras, 45.0 * multiple / cameras, 640, 480


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


# ---------------------------------------------------------------- the MCAP sink process
@dataclass(slots=True)
class _Item:
    topic: str
    msgtype: str
    payload: bytes
    log_ns: int
    nbytes: int


def mcap_sink_main(connect: str, out: Path, fsync_interval: float = 1.0) -> int:
    """Record every topic into ``out`` until SIGINT/SIGTERM; print counters as JSON.

    Like the recorder, the sink makes what it wrote durable every ``fsync_interval`` seconds
    (``<= 0``: only at the end)."""
    from mcap.writer import CompressionType
    from mcap.writer import Writer as McapWriter

    from recorder.byte_queue import ByteQueue
    from recorder.envelope import Envelope
    from recorder.zenoh_session import ZenohConfig
    from recorder.zenoh_source import ZenohSource

    queue: ByteQueue[_Item] = ByteQueue()
    stop = threading.Event()

    class Ingest:
        def offer(self, env: Envelope) -> bool:
            payload = env.payload
            assert isinstance(payload, bytes | bytearray | memoryview)
            data = bytes(payload)
            return queue.try_put(_Item(env.topic, env.msgtype, data, env.recv_ns, len(data)))

        async def put(self, env: Envelope) -> bool:  # the file-source path; unused here
            return self.offer(env)

    written = 0
    nbytes = 0

    def writer() -> None:
        nonlocal written, nbytes
        with open(out, "wb") as f:
            w = McapWriter(f, compression=CompressionType.NONE)
            w.start(profile="ros2", library="bench mcap sink")
            channels: dict[str, int] = {}
            next_sync = time.monotonic() + fsync_interval
            while True:
                if fsync_interval > 0 and time.monotonic() >= next_sync:
                    f.flush()
                    os.fsync(f.fileno())
                    next_sync = time.monotonic() + fsync_interval
                item = queue.get(timeout=0.2)
                if item is None:
                    if queue.drained():
                        break
                    continue
                ch = channels.get(item.topic)
                if ch is None:
                    sid = w.register_schema(item.msgtype, "ros2msg", b"")
                    ch = channels[item.topic] = w.register_channel(item.topic, "cdr", sid)
                w.add_message(ch, item.log_ns, item.payload, item.log_ns)
                written += 1
                nbytes += item.nbytes
            w.finish()
            f.flush()
            os.fsync(f.fileno())

    source = ZenohSource(ZenohConfig.of(connect=[connect]))
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    thread = threading.Thread(target=writer)
    thread.start()
    source.start(Ingest())
    print(json.dumps({"ready": True}), flush=True)
    stop.wait()
    source.stop()
    queue.close()
    thread.join()
    source.close()
    topics = {t: {"received": c.received, "dropped": c.dropped, "missed": c.missed}
              for t, c in source.counters.items()}
    print(json.dumps({"written": written, "bytes": nbytes, "topics": topics,
                      "queue_high_water_bytes": queue.high_water}), flush=True)
    return 0


# ---------------------------------------------------------------- one rate, one sink
def _start_sink(sink: str, endpoint: str, out: Path) -> subprocess.Popen[str]:
    if sink == "ours":
        cmd = ["sensorvault", "record", "--source", "zenoh", "--connect", endpoint, "--out",
               str(out), "--json", "--duration", "3600"]
    else:
        cmd = [sys.executable, str(Path(__file__).resolve()), "--mcap-sink", "--connect",
               endpoint, "--out", str(out / "sink.mcap")]
        out.mkdir(parents=True, exist_ok=True)
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def run_rate(sink: str, multiple: float, seconds: float, base: Path) -> dict[str, Any]:
    cams, hz, width, height = ladder(multiple)
    port = _free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    out = base / f"{sink}_{multiple:g}"
    sim = subprocess.Popen(
        ["sensorvault", "simulate", "--listen", endpoint, "--cameras", str(cams), "--rate",
         str(hz), "--width", str(width), "--height", str(height), "--no-lidar",
         "--no-detections", "--duration", str(seconds), "--wait-subscribers", "15",
         "--linger", "1.0", "--json"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(0.3)
    proc = _start_sink(sink, endpoint, out)
    try:
        sim_out, sim_err = sim.communicate(timeout=seconds + 120)
        if sim.returncode != 0:
            raise SystemExit(f"simulate failed: {sim_err.strip()[-400:]}")
        time.sleep(0.5)
        proc.send_signal(signal.SIGINT)
        rec_out, rec_err = proc.communicate(timeout=300)
    finally:
        for p in (sim, proc):
            if p.poll() is None:
                p.kill()
                p.wait()
        shutil.rmtree(out, ignore_errors=True)
    published = json.loads(sim_out)
    lines = [ln for ln in rec_out.splitlines() if ln.strip().startswith("{")]
    if not lines:
        raise SystemExit(f"{sink} printed no result: {rec_err.strip()[-400:]}")
    rec = json.loads(lines[-1])
    pub_topics = {t: v["messages"] for t, v in published["topics"].items()}
    got = {t: v.get("received", 0) for t, v in rec["topics"].items()}
    dropped = sum(v.get("dropped", 0) + v.get("missed", 0) for v in rec["topics"].values())
    lost = sum(max(0, n - got.get(t, 0)) for t, n in pub_topics.items())
    if sink == "ours":
        stored_ok = rec.get("dropped", 0) == 0 and rec.get("bad", 0) == 0
    else:
        stored_ok = rec["written"] == sum(got.values())
    image_mib = cams * hz * width * height * 3 / MIB
    return {
        "sink": sink,
        "multiple": multiple,
        "config": f"{cams} x {hz:g} Hz x {width}x{height}",
        "offered_mib_s": image_mib,
        "published_mib_s": published["bytes"] / MIB / max(published["elapsed_s"], 1e-9),
        "max_late_s": published.get("max_late_s", float("nan")),
        "published": sum(pub_topics.values()),
        "lost": lost + dropped,
        "queue_peak_mib": rec.get("queue_high_water_bytes", 0) / MIB,
        "ok": lost == 0 and dropped == 0 and stored_ok,
        # A publisher that fell behind offered less than the rate claims: not a pass.
        "paced": published["bytes"] / MIB / max(published["elapsed_s"], 1e-9)
        >= PACED_SHARE * image_mib,
    }


def _verdict(r: dict[str, Any]) -> str:
    if not r["ok"]:
        return "no"
    return "yes" if r["paced"] else "no drops, publisher behind"


def disk_probe(folder: Path, mib: int = 256) -> float:
    """MiB/s of writing ``mib`` MiB and fsyncing it (the disk, not the page cache)."""
    path = folder / "probe.bin"
    block = os.urandom(1 << 20)
    t0 = time.perf_counter()
    with open(path, "wb") as f:
        for _ in range(mib):
            f.write(block)
        f.flush()
        os.fsync(f.fileno())
    seconds = time.perf_counter() - t0
    path.unlink()
    return mib / seconds


STORAGES = ("disk", "tmpfs")
SINKS = ("ours", "mcap sink")


def _storage_dir(storage: str, workdir: Path | None) -> Path:
    if storage == "tmpfs":
        shm = Path("/dev/shm")
        if not shm.is_dir():
            raise SystemExit("bench_live: /dev/shm is not available for the tmpfs ladder")
        return Path(tempfile.mkdtemp(prefix="bench_live_", dir=shm))
    return Path(tempfile.mkdtemp(prefix="bench_live_", dir=workdir))


def run(
    multiples: tuple[float, ...] = (1, 2, 5, 8, 10, 15),
    seconds: float = 30.0,
    workdir: Path | None = None,
    log: Callable[[str], None] = print,
    storages: tuple[str, ...] = STORAGES,
    disk_multiples: tuple[float, ...] | None = None,
) -> tuple[list[Table], list[object]]:
    """Climb the ladder per storage, ours and the MCAP sink side by side at each rate.

    ``disk_multiples`` (default: ``multiples``) is the ladder on the disk, which a throttled
    VM disk usually ends early."""
    table = Table(
        "live_recording",
        f"Live recording over Zenoh (loopback, {seconds:g} s per rate): Lero load = 3 x 15 Hz "
        f"x 640x480 rgb8 = {LERO_MIB_S:.0f} MiB/s of images (+ CameraInfo, /tf 50 Hz); both "
        "sinks fsync every second",
        ["storage", "sink", "x Lero", "cameras x rate x resolution", "offered MiB/s",
         "published MiB/s", "publisher max late s", "messages", "lost", "queue peak MiB",
         "zero drops"],
    )
    summary: list[str] = []
    for storage in storages:
        base = _storage_dir(storage, workdir)
        ladder_here = disk_multiples if storage == "disk" and disk_multiples else multiples
        best = {sink: 0.0 for sink in SINKS}
        failed: set[str] = set()
        try:
            disk = disk_probe(base)
            for step, m in enumerate(ladder_here):
                # alternate which sink goes first: on this VM, memory freed seconds ago is
                # fast to reuse and memory idle for longer is slow to touch again (see
                # module docstring), so always going second would favour one sink
                for sink in SINKS if step % 2 == 0 else SINKS[::-1]:
                    if sink in failed:
                        continue
                    r = run_rate(sink, m, seconds, base)
                    table.add(storage, sink, m, r["config"], r["offered_mib_s"],
                              r["published_mib_s"], r["max_late_s"], r["published"], r["lost"],
                              r["queue_peak_mib"], _verdict(r))
                    log(f"  live {storage} {sink} {m:g} x: published "
                        f"{r['published_mib_s']:.0f} MiB/s, lost {r['lost']}")
                    if r["ok"] and r["paced"]:
                        best[sink] = m
                    else:
                        failed.add(sink)
                if len(failed) == len(SINKS):
                    break
        finally:
            shutil.rmtree(base, ignore_errors=True)
        ours, other = best["ours"], best["mcap sink"]
        top = "" if len(failed) == len(SINKS) else f" (the ladder ended at {ladder_here[-1]:g} x)"
        summary.append(
            f"{storage}: write+fsync probe {disk:.0f} MiB/s (256 MiB); highest zero-drop rate: "
            f"ours {ours:g} x Lero ({ours * LERO_MIB_S:.0f} MiB/s), MCAP sink {other:g} x "
            f"({other * LERO_MIB_S:.0f} MiB/s){top}; targets: ours >= 5 x Lero "
            f"({'met' if ours >= 5 else 'MISSED'}; aim 10 x: "
            f"{'met' if ours >= 10 else 'not reached'}), ours >= MCAP sink "
            f"({'met' if ours >= other else 'MISSED'})")
    table.notes.extend(summary)
    table.notes.append(
        "both sinks fsync every second (ours: its flush interval, the crash-safety promise; the "
        "sink: the same policy, --fsync-interval 1). On the disk ours writes the pixels with "
        "direct I/O (record's default --direct-io auto, recorder/directio.py), the sink through "
        "the page cache; on tmpfs both write into memory pages (direct I/O is off there), so "
        "tmpfs shows the software with this VM's page refill (see the Benchmarks section)")
    return [table], []


def main() -> int:
    ap = argparse.ArgumentParser(description="the minimal MCAP sink of bench_live")
    ap.add_argument("--mcap-sink", action="store_true", required=True)
    ap.add_argument("--connect", required=True)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--fsync-interval", type=float, default=1.0)
    args = ap.parse_args()
    return mcap_sink_main(args.connect, args.out, args.fsync_interval)


if __name__ == "__main__":
    sys.exit(main())
