"""Sub-dataset export figures: MiB/s and peak client memory per format, for two sizes.

Usage: ``python scripts/bench_export.py [--images N] [--width W] [--height H]``

Writes a project of N and 4N rgb8 images (plus tf) with the recorder's ProjectWriter, serves
it with a ``sensorvault serve`` subprocess on 127.0.0.1, and exports everything as h5, MCAP
and folder through :meth:`server.client.Client.export` in this process, sampling this
process's resident memory. Bounded memory shows as the same peak for both sizes.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path

import numpy as np

from recorder import layout
from recorder.h5writer import ProjectWriter
from recorder.model import CameraIntrinsics, Header, Image, Transform
from server.client import Client
from server.query import Query

NS = 1_000_000_000
T0 = 1_700_000_000 * NS
MIB = 1 << 20


def rss() -> int:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


class PeakRss:
    def __init__(self) -> None:
        self.peak = rss()
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            self.peak = max(self.peak, rss())
            time.sleep(0.005)

    def __enter__(self) -> PeakRss:
        self._t.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._t.join()


def write_project(folder: Path, n: int, width: int, height: int) -> str:
    project = str(uuid.uuid4())
    intr = str(uuid.uuid4())
    with ProjectWriter(folder / layout.file_name(project), project_uuid=project, name="bench",
                       frame_id="map") as w:
        w.write_transform(Transform(T0, "map", "base", (0, 0, 0), (0, 0, 0, 1), static=True))
        w.write_transform(Transform(T0, "base", "cam", (0, 0, 1), (0, 0, 0, 1), static=True))
        w.write_intrinsics(CameraIntrinsics(
            intr, Header(T0, "cam"), height, width, "plumb_bob", np.zeros(5),
            np.array([width / 2, 0, width / 2, 0, width / 2, height / 2, 0, 0, 1.0]),
            np.eye(3).reshape(-1), np.zeros(12)))
        rng = np.random.default_rng(0)
        base = rng.integers(0, 256, size=height * width * 3, dtype=np.uint8)
        for i in range(n):
            data = np.roll(base, i)
            w.write_image(Image(str(uuid.uuid4()), Header(T0 + i * NS // 10, "cam"), height,
                                width, "rgb8", False, width * 3, data, intr))
            if i % 100 == 99:
                w.flush()
    return project


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--images", type=int, default=100)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        for n in (args.images, 4 * args.images):
            data = root / f"data{n}"
            data.mkdir()
            project = write_project(data, n, args.width, args.height)
            srv = subprocess.Popen(
                [sys.executable, "-m", "recorder.cli", "serve", "--data", str(data), "--listen",
                 "127.0.0.1:0", "--json-ready"], stdout=subprocess.PIPE, text=True)
            try:
                assert srv.stdout is not None
                address = json.loads(srv.stdout.readline())["address"]
                with Client(address) as client:
                    for out in (f"{root}/o{n}.h5", f"{root}/o{n}.mcap", f"{root}/o{n}/"):
                        base = rss()
                        with PeakRss() as peak:
                            rep = client.export(Query(projects=(project,)), out)
                        print(
                            f"{n:5d} images ({n * args.width * args.height * 3 / MIB:7.1f} MiB) "
                            f"-> {rep['format']:6s}: {rep['seconds']:6.2f} s, "
                            f"{rep['mib_per_s']:7.1f} MiB/s, RSS {base / MIB:6.1f} MiB before, "
                            f"peak {peak.peak / MIB:6.1f} MiB"
                        )
            finally:
                srv.terminate()
                srv.wait(10)
    return 0


if __name__ == "__main__":
    sys.exit(main())
