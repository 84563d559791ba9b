"""Benchmark: load + index rate (data/s) of a project with and without the summary tables.

Writes one project of N data (images and point clouds, a moving base with tf) with the
recorder's ProjectWriter, copies it and removes the copy's ``/sensorvault/summary`` group (so
the reader must scan every group, as for a SEEREP-written file), then loads each folder with
``server.loader.load_directory`` ``--repeat`` times and prints the best and median figures.

    python scripts/bench_load.py [--data 10000] [--repeat 3] [--keep DIR]

A/B of code trees: ``--ab DIR_A DIR_B ...`` loads the with-summary folder in fresh
processes with ``PYTHONPATH=DIR`` (A B B A ..., ``--repeat`` rounds, ``--loads`` loads per
process, no group scan, no gRPC) and prints each tree's median and p25-p75 of wall data/s,
data per CPU second, minor page faults and max RSS of the process, for the first load of a
process (a server's start: lazy imports, fresh memory) and the later ones apart.
``--synthetic`` loads a summary-only file of N synthetic data instead (``bench_server``'s
larger sizes: real tf and intrinsics, synthetic tables):

    python scripts/bench_load.py --synthetic --data 1000000 --repeat 6 --loads 3 \
        --ab /work/main .
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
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


def synthetic(folder: Path, n_data: int) -> Path:
    """A summary-only file of ``n_data`` synthetic data (as bench_server's larger sizes)."""
    from bench_index import synthetic_summary
    from bench_server import summary_only_file

    summary, _ = synthetic_summary(n_data, np.random.default_rng(1))
    return summary_only_file(folder, summary)


# loads in a fresh process (the first pays the lazy imports; the others load into memory
# the previous index freed): wall and CPU seconds, minor faults, max RSS (KiB), as JSON
_CHILD = """
import gc, json, resource, sys, time
from pathlib import Path
from server.loader import load_directory

def peak_kib():  # VmHWM: this process's own peak (ru_maxrss keeps the parent's across exec)
    try:
        for line in open("/proc/self/status"):
            if line.startswith("VmHWM:"):
                return int(line.split()[1])
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss

out = []
for _ in range(int(sys.argv[2])):
    report = None
    gc.collect()
    t0, c0 = time.perf_counter(), time.process_time()
    f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    report = load_directory(Path(sys.argv[1]))
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    ru = resource.getrusage(resource.RUSAGE_SELF)
    assert not report.skipped, report.skipped
    out.append({"data": report.data_count, "wall": wall, "cpu": cpu,
                "minflt": ru.ru_minflt - f0, "maxrss_kib": peak_kib()})
print(json.dumps(out))
"""


def ab(folder: Path, trees: list[Path], repeat: int, loads: int) -> None:
    """Interleaved loads of ``folder`` by each code tree in fresh processes (A B, B A, ...),
    ``loads`` loads per process; the first load and the later ones are reported apart."""
    runs: dict[Path, list[list[dict[str, float]]]] = {t: [] for t in trees}
    print(os.popen("uptime").read().strip())
    for r in range(repeat):
        for tree in (trees if r % 2 == 0 else trees[::-1]):
            env = dict(os.environ, PYTHONPATH=str(tree.resolve()))
            out = subprocess.run([sys.executable, "-c", _CHILD, str(folder), str(loads)],
                                 env=env, capture_output=True, text=True, check=True,
                                 cwd=tempfile.gettempdir())
            runs[tree].append(json.loads(out.stdout.strip().splitlines()[-1]))
    print(os.popen("uptime").read().strip())

    def spread(values: list[float]) -> str:
        a = np.asarray(values)
        return (f"{np.median(a):>10,.0f} [{np.percentile(a, 25):,.0f}-"
                f"{np.percentile(a, 75):,.0f}]")

    print(f"{'tree':<24} {'loads':<6} {'wall data/s':>26} {'data per CPU s':>26} "
          f"{'minor faults':>24} {'max RSS MiB':>20}")
    for tree, procs in runs.items():
        for what, rs in (("first", [p[0] for p in procs]),
                         ("later", [d for p in procs for d in p[1:]])):
            if rs:
                print(f"{tree!s:<24} {what:<6} "
                      f"{spread([d['data'] / d['wall'] for d in rs]):>26} "
                      f"{spread([d['data'] / d['cpu'] for d in rs]):>26} "
                      f"{spread([d['minflt'] for d in rs]):>24} "
                      f"{spread([d['maxrss_kib'] / 1024 for d in rs]):>20}")


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=int, default=10_000)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--keep", type=Path, default=None, help="build in DIR and keep it")
    parser.add_argument("--synthetic", action="store_true",
                        help="a summary-only file of synthetic data (with summary only)")
    parser.add_argument("--ab", type=Path, nargs="+", default=None, metavar="DIR",
                        help="compare code trees: loads in fresh processes, interleaved")
    parser.add_argument("--loads", type=int, default=1,
                        help="with --ab: loads per process (the first apart)")
    args = parser.parse_args(argv[1:])
    base = args.keep or Path(tempfile.mkdtemp(prefix="sv-bench-load-"))
    with_dir, without_dir = base / "with_summary", base / "without_summary"
    with_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    existing = sorted(with_dir.glob("*" + layout.FILE_SUFFIX)) if args.keep else []
    if existing:  # --keep DIR of an earlier run: load what it holds
        src = existing[0]
    else:
        src = synthetic(with_dir, args.data) if args.synthetic else build(with_dir, args.data)
    print(f"{'found' if existing else 'wrote'} {args.data} data in "
          f"{time.perf_counter() - t0:.1f} s ({src.stat().st_size / 1e6:.1f} MB): {src}")
    if args.ab or args.synthetic:
        if args.ab:
            ab(with_dir, args.ab, args.repeat, args.loads)
        else:
            rates, data, used = measure(with_dir, args.repeat)
            print(f"with summary tables: {data} data, best {max(rates):,.0f} data/s, "
                  f"median {statistics.median(rates):,.0f}")
        if args.keep is None:
            shutil.rmtree(base)
        return 0
    without_dir.mkdir(parents=True, exist_ok=True)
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
