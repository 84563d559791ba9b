"""Benchmark: load + index rate (data/s) of a project with and without the summary tables.

Writes one project of N data (images and point clouds, a moving base with tf) with the
recorder's ProjectWriter, copies it and removes the copy's ``/sensorvault/summary`` group (so
the reader must scan every group, as for a SEEREP-written file), then loads each folder with
``server.loader.load_directory`` ``--repeat`` times and prints the best and median figures.

    python scripts/bench_load.py [--data 10000] [--repeat 3] [--keep DIR]
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import sys
import tempfile
import time
import uuid as uuid_mod
from pathlib import Path

import h5py
import numpy as np

from recorder import layout
from recorder.h5lock import H5_LOCK
from recorder.h5writer import ProjectWriter
from recorder.model import CameraIntrinsics, Header, Image, Label, PointCloud, PointField, Transform
from server.loader import load_directory

SEC = 1_000_000_000
T0 = 1_700_000_000 * SEC


def build(folder: Path, n_data: int) -> Path:
    project = str(uuid_mod.uuid4())
    path = folder / layout.file_name(project)
    rng = np.random.default_rng(1)
    intr = str(uuid_mod.uuid4())
    img_bytes = np.zeros(16 * 16, np.uint8)
    fields = [PointField(n, 4 * k, 7, 1) for k, n in enumerate("xyz")]
    pts = np.zeros((4, 3), np.float32).tobytes()
    with ProjectWriter(path, project_uuid=project, name="bench", frame_id="map") as w:
        w.write_transform(Transform(T0, "base_link", "camera", (0, 0, 1), (0, 0, 0, 1), True))
        w.write_transform(Transform(T0, "base_link", "lidar", (0, 0, 0.5), (0, 0, 0, 1), True))
        for i in range(n_data // 10 + 2):  # 10 Hz odometry over the whole mission
            w.write_transform(
                Transform(T0 + i * SEC // 10, "map", "base_link", (0.1 * i, 0, 0), (0, 0, 0, 1))
            )
        w.write_intrinsics(
            CameraIntrinsics(
                uuid=intr, header=Header(T0, "camera"), height=16, width=16,
                distortion_model="plumb_bob", distortion=np.zeros(5),
                k=np.array([20.0, 0, 8, 0, 20.0, 8, 0, 0, 1]), r=np.eye(3).reshape(9),
                p=np.zeros(12), max_viewing_distance=10.0,
            )
        )
        for i in range(n_data):
            stamp = T0 + i * SEC // 100  # 100 data/s
            label = [Label("objects", ["car", "person", "tree"][int(rng.integers(3))])]
            if i % 4 == 3:
                w.write_pointcloud(
                    PointCloud(
                        uuid=str(uuid_mod.uuid4()), header=Header(stamp, "lidar"), height=1,
                        width=4, fields=fields, is_bigendian=False, point_step=12, row_step=48,
                        data=pts, is_dense=True,
                        boundingbox=np.array([-1, -1, -1, 1, 1, 1], np.float32), labels=label,
                    )
                )
            else:
                w.write_image(
                    Image(
                        uuid=str(uuid_mod.uuid4()), header=Header(stamp, "camera"), height=16,
                        width=16, encoding="mono8", is_bigendian=False, step=16,
                        data=img_bytes, camera_intrinsics_uuid=intr, labels=label,
                    )
                )
    return path


def strip_summary(src: Path, folder: Path) -> Path:
    dst = folder / src.name
    shutil.copyfile(src, dst)
    with H5_LOCK, h5py.File(dst, "r+") as f:
        del f[layout.GROUP_SUMMARY]
    return dst


def measure(folder: Path, repeat: int) -> tuple[list[float], int, str]:
    rates: list[float] = []
    data = 0
    used = ""
    for _ in range(repeat):
        t0 = time.perf_counter()
        report = load_directory(folder)
        elapsed = time.perf_counter() - t0
        assert not report.skipped, report.skipped
        data = report.data_count
        used = report.summary_tables
        rates.append(data / elapsed)
    return rates, data, used


def grpc_latency(folder: Path, n: int) -> tuple[float, float, int]:
    """p50 / p99 (ms) of a metadata-only time + label query through a real grpc.aio server."""
    import asyncio

    import grpc

    from server import app
    from server.api.v1 import common_pb2, query_pb2, query_pb2_grpc
    from server.vault import Vault

    vault, _ = Vault.open(folder)
    [stats] = vault.projects()
    assert stats.time_range is not None
    start, end = stats.time_range
    window = (end - start) // 20

    async def run() -> tuple[list[float], int]:
        running = await app.start(vault, "127.0.0.1:0")
        times: list[float] = []
        count = 0
        try:
            async with grpc.aio.insecure_channel(running.address) as channel:
                stub = query_pb2_grpc.QueryServiceStub(channel)
                for i in range(n):
                    lo = start + (i * 7919 % 19) * window
                    q = query_pb2.Query(
                        intervals=[common_pb2.TimeInterval(from_ns=lo, to_ns=lo + window)],
                        labels=[query_pb2.LabelFilter(category="objects", name="car")],
                        sort_by_time=True,
                    )
                    t0 = time.perf_counter()
                    got = [r async for r in stub.Query(q)]
                    times.append((time.perf_counter() - t0) * 1e3)
                    count += len(got)
        finally:
            await running.stop(0)
        return times, count

    times, count = asyncio.run(run())
    arr = np.asarray(times)
    return float(np.percentile(arr, 50)), float(np.percentile(arr, 99)), count // max(n, 1)


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=int, default=10_000)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--keep", type=Path, default=None, help="build in DIR and keep it")
    args = parser.parse_args(argv[1:])
    base = args.keep or Path(tempfile.mkdtemp(prefix="sv-bench-load-"))
    with_dir, without_dir = base / "with_summary", base / "without_summary"
    with_dir.mkdir(parents=True, exist_ok=True)
    without_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    src = build(with_dir, args.data)
    print(f"wrote {args.data} data in {time.perf_counter() - t0:.1f} s "
          f"({src.stat().st_size / 1e6:.1f} MB): {src}")
    strip_summary(src, without_dir)
    print(f"{'variant':<22} {'data':>7} {'summary':>8} {'best data/s':>12} {'median data/s':>14}")
    for name, folder in (("with summary tables", with_dir), ("without (group scan)", without_dir)):
        rates, data, used = measure(folder, args.repeat)
        print(f"{name:<22} {data:>7} {used:>8} {max(rates):>12,.0f} "
              f"{statistics.median(rates):>14,.0f}")
    p50, p99, per_query = grpc_latency(with_dir, 200)
    print(f"gRPC time+label query (metadata only, ~{per_query} results each, loopback): "
          f"p50 {p50:.2f} ms, p99 {p99:.2f} ms")
    if args.keep is None:
        shutil.rmtree(base)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
