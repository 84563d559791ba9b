"""Recording throughput through ``sensorvault record --source synthetic`` (prints figures).

Two runs of the Lero load (3 cameras x 15 Hz x 640x480 rgb8, ~900 KiB per image, plus /tf
at 50 Hz and CameraInfo):

- ``realtime``: messages offered at their stamps, as a live robot would (drops possible);
  the sustained rate the recorder keeps up with, and the CPU it needs for it;
- ``fast``: ``--no-realtime``, generated as fast as the writer takes them (never drops), to
  see the headroom.

Usage: ``python scripts/bench_record.py [--duration 10] [--fast-duration 30] [--out DIR]``.
Output files are deleted after each run.
"""

from __future__ import annotations

import argparse
import json
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

MIB = 1024 * 1024


def run_once(out: Path, duration: float, realtime: bool) -> dict[str, Any]:
    args = [
        sys.executable, "-m", "recorder.cli", "record", "--source", "synthetic",
        "--cameras", "3", "--rate", "15", "--width", "640", "--height", "480",
        "--duration", str(duration), "--out", str(out), "--json",
    ]  # fmt: skip
    if not realtime:
        args.append("--no-realtime")
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.monotonic()
    proc = subprocess.run(args, capture_output=True, text=True, check=False)
    wall = time.monotonic() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        raise SystemExit(f"record failed: {proc.stderr.strip()}")
    result: dict[str, Any] = json.loads(proc.stdout)
    result["cpu_s"] = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    result["process_wall_s"] = wall
    result["max_rss_mib"] = after.ru_maxrss / 1024
    return result


def report(name: str, r: dict[str, Any]) -> None:
    images = sum(c["written"] for t, c in r["topics"].items() if t.endswith("/image_raw"))
    size = sum(f["file_size"] for f in r["files"])
    print(
        f"{name:9s} {r['duration_s']:6.2f} s  {r['messages_per_s']:7.1f} msg/s  "
        f"{images / r['duration_s']:6.1f} images/s  {r['mib_per_s']:7.1f} MiB/s  "
        f"dropped {r['dropped']}  queue peak {r['queue_high_water_bytes'] / MIB:6.1f} MiB  "
        f"cpu {r['cpu_s']:5.1f} s ({100 * r['cpu_s'] / r['process_wall_s']:3.0f}% of one core)  "
        f"file {size / MIB:7.1f} MiB"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=10.0, help="realtime run, seconds")
    parser.add_argument("--fast-duration", type=float, default=30.0, help="robot seconds")
    parser.add_argument("--out", type=Path, default=None, help="scratch directory")
    args = parser.parse_args()
    base = args.out or Path(tempfile.mkdtemp(prefix="sv-bench-record-"))
    try:
        for name, duration, realtime in (
            ("realtime", args.duration, True),
            ("fast", args.fast_duration, False),
        ):
            out = base / name
            report(name, run_once(out, duration, realtime))
            shutil.rmtree(out, ignore_errors=True)
    finally:
        if args.out is None:
            shutil.rmtree(base, ignore_errors=True)


if __name__ == "__main__":
    main()
