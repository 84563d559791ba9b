"""Live Zenoh recording on loopback: loss per run, and the highest zero-drop camera load.

Both modes run ``sensorvault simulate`` and ``sensorvault record --source zenoh`` as real
processes on a free ``tcp/127.0.0.1`` port (peer mode, multicast scouting off), with
``simulate --wait-subscribers`` and ``--linger 0``; the recorder is interrupted (SIGINT) as
soon as the robot exits, so a message still in flight would count as lost.

* ``--loss N``: N runs of each start order (recorder first / robot first) x listening side
  (recorder listens / robot listens), small images; prints the messages lost per run.
* ``--ladder``: cameras x Hz at 640x480 rgb8 (default 3x15 3x30 6x30 8x30 10x30), ``--seconds``
  each, recorder first; prints offered / published / recorded MiB/s, lost and dropped
  messages, and the load average (the CPU may be shared).

Example::

    python scripts/bench_zenoh_loss.py --loss 5
    python scripts/bench_zenoh_loss.py --ladder --seconds 10
"""

from __future__ import annotations

import argparse
import json
import os
import selectors
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

MIB = 1 << 20
SMALL = ["--cameras", "2", "--width", "64", "--height", "48", "--duration", "2"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "recorder.cli", *args]


def _first_line(proc: subprocess.Popen[str], timeout_s: float = 60.0) -> dict[str, Any]:
    assert proc.stdout is not None
    with selectors.DefaultSelector() as sel:
        sel.register(proc.stdout, selectors.EVENT_READ)
        if not sel.select(timeout_s):
            raise SystemExit("record printed no ready line")
    return dict(json.loads(proc.stdout.readline()))


def run_once(sim_args: list[str], recorder_first: bool, recorder_listens: bool) -> dict[str, Any]:
    """One mission; published and received counts per topic, drops, throughput."""
    ep = f"tcp/127.0.0.1:{_free_port()}"
    out = Path(tempfile.mkdtemp(prefix="bench-zenoh-loss-"))
    rec_net = ["--listen", ep] if recorder_listens else ["--connect", ep]
    sim_net = ["--connect", ep] if recorder_listens else ["--listen", ep]
    rec_cmd = _cmd("record", "--source", "zenoh", *rec_net, "--all", "--out", str(out),
                   "--json", "--json-ready")  # fmt: skip
    sim_cmd = _cmd("simulate", *sim_net, *sim_args, "--wait-subscribers", "60", "--linger", "0",
                   "--json")  # fmt: skip
    pipes: dict[str, Any] = {"stdout": subprocess.PIPE, "stderr": subprocess.PIPE, "text": True}
    procs: list[subprocess.Popen[str]] = []
    try:
        if recorder_first:
            rec = subprocess.Popen(rec_cmd, **pipes)
            procs.append(rec)
            if recorder_listens:  # dialing out, it is ready only once the robot is up
                _first_line(rec)
            sim = subprocess.Popen(sim_cmd, **pipes)
            procs.append(sim)
        else:
            sim = subprocess.Popen(sim_cmd, **pipes)
            procs.append(sim)
            rec = subprocess.Popen(rec_cmd, **pipes)
            procs.append(rec)
        sim_out, sim_err = sim.communicate(timeout=600)
        if sim.returncode != 0:
            raise SystemExit(f"simulate failed: {sim_err.strip()[-400:]}")
        rec.send_signal(signal.SIGINT)
        rec_out, rec_err = rec.communicate(timeout=300)
        if rec.returncode != 0:
            raise SystemExit(f"record failed: {rec_err.strip()[-400:]}")
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
        shutil.rmtree(out, ignore_errors=True)
    pub = json.loads(sim_out)
    res = json.loads(rec_out.strip().splitlines()[-1])
    lost = {
        t: v["messages"] - res["topics"].get(t, {}).get("received", 0)
        for t, v in pub["topics"].items()
    }
    return {
        "published": pub["messages"],
        "published_mib_s": pub["bytes"] / MIB / max(pub["elapsed_s"], 1e-9),
        "max_late_s": pub["max_late_s"],
        "received": sum(v.get("received", 0) for v in res["topics"].values()),
        "lost": {t: n for t, n in lost.items() if n},
        "dropped": res["dropped"],
        "recorded_mib_s": res["mib_per_s"],
        "queue_peak_mib": res["queue_high_water_bytes"] / MIB,
    }


def loss_loop(n: int) -> int:
    bad = 0
    for recorder_first in (True, False):
        for recorder_listens in (True, False):
            for i in range(n):
                r = run_once(SMALL, recorder_first, recorder_listens)
                lost = sum(r["lost"].values())
                bad += bool(lost or r["dropped"])
                order = "recorder first" if recorder_first else "robot first"
                side = "recorder" if recorder_listens else "robot"
                print(f"{order:14s} {side:8s} listens  run {i}: published {r['published']} "
                      f"received {r['received']} lost {lost} dropped {r['dropped']}",
                      flush=True)  # fmt: skip
    print(f"runs with loss: {bad} of {4 * n}; load average {os.getloadavg()[0]:.2f}")
    return 1 if bad else 0


def ladder(steps: list[tuple[int, float]], seconds: float) -> int:
    print("| cameras x Hz (640x480 rgb8) | offered MiB/s | published MiB/s | recorded MiB/s "
          "| published | lost | dropped | queue peak MiB | load avg |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|")
    for cams, hz in steps:
        args = ["--cameras", str(cams), "--rate", f"{hz:g}", "--width", "640", "--height",
                "480", "--no-lidar", "--no-detections", "--duration", f"{seconds:g}"]  # fmt: skip
        load = os.getloadavg()[0]
        r = run_once(args, recorder_first=True, recorder_listens=True)
        offered = cams * hz * 640 * 480 * 3 / MIB
        print(f"| {cams} x {hz:g} | {offered:.1f} | {r['published_mib_s']:.1f} | "
              f"{r['recorded_mib_s']:.1f} | {r['published']} | {sum(r['lost'].values())} | "
              f"{r['dropped']} | {r['queue_peak_mib']:.0f} | {load:.2f} |", flush=True)  # fmt: skip
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--loss", type=int, metavar="N", help="N runs per order and side")
    parser.add_argument("--ladder", action="store_true", help="zero-drop camera ladder")
    parser.add_argument("--seconds", type=float, default=10.0, help="ladder duration per step")
    parser.add_argument(
        "--steps", default="3x15,3x30,6x30,8x30,10x30", help="ladder steps, CAMERASxHZ,..."
    )
    args = parser.parse_args(argv)
    code = 0
    if args.loss:
        code |= loss_loop(args.loss)
    if args.ladder:
        steps = [(int(c), float(h)) for c, h in (s.split("x") for s in args.steps.split(","))]
        code |= ladder(steps, args.seconds)
    if not args.loss and not args.ladder:
        parser.error("give --loss N and/or --ladder")
    return code


if __name__ == "__main__":
    raise SystemExit(main())
