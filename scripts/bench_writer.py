"""Benchmark ProjectWriter: messages/s and MiB/s for 900 KiB images and 10 KiB messages.

Usage::

    python scripts/bench_writer.py [--runs 3] [--dir /tmp] [--flush-every 100]

Each run writes into a fresh file in ``--dir`` (page cache; nothing is fsynced except by
the writer's own flushes). Timed like the paper: only the ``write_image`` calls (and the
flushes, when ``--flush-every`` is set); open/close are reported separately. Medians over
``--runs``. A high-level h5py baseline (group + dataset + attributes per message via
``h5py.Group.create_group``/``create_dataset``/``attrs``) runs beside it for comparison.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
import uuid
from collections.abc import Callable
from pathlib import Path

import h5py
import numpy as np

from recorder.h5writer import ProjectWriter
from recorder.model import Header, Image

MiB = 1024 * 1024


def _images(size: int, n: int) -> list[Image]:
    data = np.random.default_rng(0).integers(0, 256, size, dtype=np.uint8)
    return [
        Image(
            uuid=str(uuid.uuid4()),
            header=Header(1_700_000_000 * 10**9 + i, "camera", i),
            height=1,
            width=size,
            encoding="mono8",
            is_bigendian=False,
            step=size,
            data=data,
            camera_intrinsics_uuid=str(uuid.uuid4()),
        )
        for i in range(n)
    ]


def run_writer(folder: Path, images: list[Image], flush_every: int) -> tuple[float, float]:
    """(seconds in write calls + flushes, seconds for open + close)."""
    pid = str(uuid.uuid4())
    t0 = time.perf_counter()
    w = ProjectWriter(folder / f"{pid}.h5", project_uuid=pid, name="bench", frame_id="map")
    t_open = time.perf_counter() - t0
    busy = 0.0
    for i, img in enumerate(images, 1):
        t = time.perf_counter()
        w.write_image(img)
        if flush_every and i % flush_every == 0:
            w.flush()
        busy += time.perf_counter() - t
    t = time.perf_counter()
    w.close()
    return busy, t_open + time.perf_counter() - t


def run_highlevel(folder: Path, images: list[Image], flush_every: int) -> tuple[float, float]:
    t0 = time.perf_counter()
    f = h5py.File(folder / f"{uuid.uuid4()}.h5", "w")
    grp = f.create_group("images")
    t_open = time.perf_counter() - t0
    busy = 0.0
    for i, img in enumerate(images, 1):
        t = time.perf_counter()
        g = grp.create_group(img.uuid)
        g.attrs["stamp_seconds"] = np.int64(img.header.stamp_seconds)
        g.attrs["stamp_nanos"] = np.int32(img.header.stamp_nanos)
        g.attrs["frame_id"] = img.header.frame_id
        g.attrs["header_seq"] = np.uint32(img.header.seq)
        g.attrs["height"] = np.uint32(img.height)
        g.attrs["width"] = np.uint32(img.width)
        g.attrs["step"] = np.uint32(img.step)
        g.attrs["encoding"] = img.encoding
        g.attrs["is_bigendian"] = img.is_bigendian
        g.attrs["camera_intrinsics_uuid"] = img.camera_intrinsics_uuid
        g.create_dataset("rawdata", data=np.asarray(img.data))
        if flush_every and i % flush_every == 0:
            f.flush()
        busy += time.perf_counter() - t
    t = time.perf_counter()
    f.close()
    return busy, t_open + time.perf_counter() - t


def bench(
    name: str,
    fn: Callable[[Path, list[Image], int], tuple[float, float]],
    folder: Path,
    size: int,
    n: int,
    runs: int,
    flush_every: int,
) -> None:
    busy, other = [], []
    for _ in range(runs):
        images = _images(size, n)
        with tempfile.TemporaryDirectory(dir=folder) as tmp:
            b, o = fn(Path(tmp), images, flush_every)
        busy.append(b)
        other.append(o)
    med = statistics.median(busy)
    print(
        f"{name:<22} {size // 1024:>5} KiB x {n:<5}  {n / med:>9.0f} msg/s  "
        f"{n * size / MiB / med:>8.1f} MiB/s  {med / n * 1e6:>7.1f} us/msg  "
        f"open+close {statistics.median(other) * 1e3:6.1f} ms   (median of {runs})"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--dir", type=Path, default=Path(tempfile.gettempdir()))
    parser.add_argument("--flush-every", type=int, default=0, help="flush every N messages")
    args = parser.parse_args()
    print(f"h5py {h5py.version.version}, libhdf5 {h5py.version.hdf5_version}, dir {args.dir}")
    for size, n in ((900 * 1024, 250), (10 * 1024, 5000)):
        bench("ProjectWriter", run_writer, args.dir, size, n, args.runs, args.flush_every)
        bench("h5py high-level", run_highlevel, args.dir, size, n, args.runs, args.flush_every)


if __name__ == "__main__":
    main()
