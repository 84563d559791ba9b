#!/usr/bin/env python3
"""Soak: the long versions of the reliability cases (tests/reliability runs the quick ones).

Real processes on 127.0.0.1 only, bounded in count and time; every process started is
stopped. Prints ONE line per case -- what was tried, how many times, what survived, what was
lost (0 expected) -- and exits 1 when anything was lost.

    python scripts/soak.py                  # all cases, ~10-15 min on 2 cores
    python scripts/soak.py --quick          # small counts (a smoke run, ~2 min)
    python scripts/soak.py --only kill,load # some cases
    python scripts/soak.py --seed 7 --work /tmp/soak --keep

Cases (the numbers of issue 6): kill (1: kill -9 of a live Zenoh recording x20 at random
moments, x20 at random moments of a recorder that flushes every 5-20 ms (so many kills land
inside a flush; the writer's journal lets recover rebuild a torn one) and x10 right after a
flush, each with power-cut truncations), diskfull (2: recording and handoff), server (3:
kill -9 during handoff, label writes, load), badinput (4: garbage CDR over Zenoh, bad HDF5
uploads, random protobuf requests, random bytes on the port), load (5: 32 clients + handoffs
for 60 s against >= 1M data). Security (6) is fully covered by the quick suite
(tests/reliability/test_rel_security).
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
for folder in (ROOT / "tests", ROOT / "tests" / "reliability", ROOT):
    sys.path.insert(0, str(folder))  # this checkout's code first, whatever is installed

import faults  # noqa: E402  (tests/reliability/faults.py: the case functions)

FULL = {
    "kills": 20,
    "server_kills": 10,
    "uploads": 240,
    "queries": 3000,
    "port": 500,
    "garbage": 200,
    "clients": 32,
    "seconds": 60.0,
    "n_meta": 1_000_000,
}
QUICK = {
    "kills": 3,
    "server_kills": 2,
    "uploads": 24,
    "queries": 200,
    "port": 40,
    "garbage": 20,
    "clients": 8,
    "seconds": 5.0,
    "n_meta": 20_000,
}


def _bad_input_server(work: Path, n: dict[str, Any], seed: int) -> list[faults.Outcome]:
    data = work / "data"
    data.mkdir(parents=True)
    faults.write_project(data, images=6, seed=seed)
    faults.write_project(data, images=4, seed=seed + 1)
    with faults.Procs() as procs:
        proc, address, _ = faults.serve(procs, data)
        out = [
            faults.bad_uploads(address, data, work / "uploads", n["uploads"], seed),
            faults.bad_queries(address, n["queries"], seed),
            faults.random_bytes_on_port(address, n["port"], seed),
        ]
        if proc.popen.poll() is not None:
            out.append(faults.Outcome("server process", "bad input", 1, "died", 1))
    return out


def cases(n: dict[str, Any], seed: int) -> dict[str, list[Callable[[Path], Any]]]:
    k = n["server_kills"]
    return {
        "kill": [
            lambda w: faults.recorder_kills(w, n["kills"], seed, truncations=2),
            lambda w: faults.recorder_kills(
                w, n["kills"], seed + 2, truncations=1, flush_s=(0.005, 0.02)
            ),
            lambda w: faults.recorder_kills(
                w, max(1, n["kills"] // 2), seed + 1, truncations=2, moment="after_flush"
            ),
        ],
        "diskfull": [
            lambda w: faults.disk_full_recording(w, limit=2_000_000 + 100_000 * (seed % 7)),
            lambda w: faults.disk_full_handoff(w),
        ],
        "server": [
            lambda w: faults.server_kill_handoff(w, k, seed),
            lambda w: faults.server_kill_labels(w, k, seed),
            lambda w: faults.server_kill_load(w, k, seed),
        ],
        "badinput": [
            lambda w: faults.zenoh_garbage(w, n["garbage"], seed),
            lambda w: _bad_input_server(w, n, seed),
        ],
        "load": [lambda w: faults.load_case(w, n["clients"], n["seconds"], n["n_meta"], seed)],
    }


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="small counts (smoke run)")
    ap.add_argument("--only", default="", help="comma-separated cases: kill,diskfull,server,...")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--work", type=Path, default=None, help="work folder (default: a temp dir)")
    ap.add_argument("--keep", action="store_true", help="keep the work folder")
    ap.add_argument("--budget", type=float, default=15 * 60, help="seconds; later cases skip")
    args = ap.parse_args(argv)
    counts = QUICK if args.quick else FULL
    table = cases(counts, args.seed)
    wanted = [c for c in args.only.split(",") if c] or list(table)
    unknown = sorted(set(wanted) - set(table))
    if unknown:
        ap.error(f"unknown case(s) {unknown}; choose from {sorted(table)}")
    work = args.work or Path(tempfile.mkdtemp(prefix="sensorvault-soak-"))
    work.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    lost = 0
    step = 0
    try:
        for name in wanted:
            for fn in table[name]:
                step += 1
                if time.monotonic() - t0 > args.budget:
                    print(f"{name}: skipped (time budget of {args.budget:.0f} s used)", flush=True)
                    continue
                folder = work / f"{step:02d}-{name}"
                folder.mkdir()
                t = time.monotonic()
                try:
                    result = fn(folder)
                except Exception as err:  # a case that breaks is a loss, reported in one line
                    tb = traceback.format_exc(limit=3).strip().splitlines()[-1]
                    print(f"{name}: FAILED to run: {type(err).__name__}: {err} ({tb})", flush=True)
                    lost += 1
                    continue
                for out in result if isinstance(result, list) else [result]:
                    print(f"{out.line()} [{time.monotonic() - t:.0f} s]", flush=True)
                    lost += out.lost
    finally:
        if not args.keep and args.work is None:
            shutil.rmtree(work, ignore_errors=True)
    print(f"soak: {step} case groups in {time.monotonic() - t0:.0f} s, lost {lost}", flush=True)
    return 1 if lost else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
