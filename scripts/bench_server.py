"""Experiment 4: server load + index rate, and query latency beside brute-force scans.

Load + index (``server.loader.load_directory``, data/s, median of repeats; the previous
repeat's index is released before the next load, as in a server that loads once):

* N = the smallest size: a real project file written with the recorder's ProjectWriter
  (:func:`bench_load.build`: images and clouds with labels, a moving base), loaded with its
  summary tables and, from a copy without them, by scanning every group;
* larger N: a "summary-only" file: real root attributes, intrinsics and tf (written with
  ProjectWriter) plus summary tables of N synthetic data (:func:`bench_index.synthetic_summary`:
  a robot driving a 2 km loop for 3 h, two cameras and a lidar, Zipf labels); the data groups
  themselves are absent, which the summary path never reads. Scanning groups is only measured
  at the smallest N (it reads every group; see the table for its rate).

Query latency at the largest N (in this process): the index (``ProjectIndex.query_rows``)
beside a brute-force numpy scan of the same columnar arrays (:class:`bench_index.Brute`,
results checked equal), for spatial, temporal, semantic and combined queries; then the same
queries through gRPC to a ``sensorvault serve`` subprocess with 1 and 8 concurrent clients
(metadata only, ``max_results`` capped so the stream size does not dominate), with the
client's default rpc (``QueryBatched``) and the original one (``Query``, one result per
message) side by side in alternating blocks.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import uuid as uuid_mod
from collections.abc import Callable
from pathlib import Path

import h5py
import numpy as np
from bench_index import CATS, Brute, star, synthetic_summary
from bench_load import build, strip_summary
from bench_report import Spread, Table, markdown

from recorder import layout
from recorder.h5lock import H5_LOCK
from recorder.h5writer import ProjectWriter, write_summary_table
from recorder.model import CameraIntrinsics, Header, Summary, Transform
from server.index import ProjectIndex
from server.loader import load_directory, read_summary
from server.query import LabelFilter, Query, TimeInterval

S = 1_000_000_000
KINDS = ("spatial", "temporal", "semantic", "combined")


def summary_only_file(folder: Path, summary: Summary) -> Path:
    """A project file holding ``summary``'s tf and intrinsics plus its summary tables."""
    project = str(uuid_mod.UUID(int=1))
    path = folder / layout.file_name(project)
    with ProjectWriter(path, project_uuid=project, name="bench", frame_id="map") as w:
        for ts in summary.transforms:
            for k in range(ts.stamps_ns.size):
                w.write_transform(Transform(int(ts.stamps_ns[k]), ts.parent, ts.child,
                                            tuple(ts.translations[k]), tuple(ts.rotations[k]),
                                            ts.static))
        for row in summary.intrinsics:
            w.write_intrinsics(CameraIntrinsics(
                uuid=row["uuid"].decode(), header=Header(0, str(row["frame_id"])),
                height=int(row["height"]), width=int(row["width"]),
                distortion_model="plumb_bob", distortion=np.zeros(5),
                k=np.asarray(row["intrinsic_matrix"]), r=np.eye(3).reshape(9), p=np.zeros(12),
                max_viewing_distance=float(row["max_viewing_distance"])))
    with H5_LOCK, h5py.File(path, "r+") as f:
        grp = f[layout.GROUP_SUMMARY]
        for name, table in ((layout.SUMMARY_IMAGES, summary.images),
                            (layout.SUMMARY_POINTCLOUDS, summary.pointclouds),
                            (layout.SUMMARY_INTRINSICS, summary.intrinsics),
                            (layout.SUMMARY_LABELS, summary.labels)):
            write_summary_table(grp, name, table)
    return path


# data count -> median data per CPU second of the last summary-table load of that size
CPU_RATES: dict[int, float] = {}


def load_rate(folder: Path, repeats: int) -> tuple[Spread, int, str, ProjectIndex]:
    rates: list[float] = []
    cpu_rates: list[float] = []
    data, used, index = 0, "", None
    for _ in range(repeats):
        # a server loads into a process that holds no other index: let the last one go
        index = report = None
        gc.collect()
        t0, c0 = time.perf_counter(), time.process_time()
        report = load_directory(folder)
        elapsed = time.perf_counter() - t0
        cpu_rates.append(report.data_count / max(time.process_time() - c0, 1e-9))
        if report.skipped:
            raise SystemExit(f"load skipped files: {report.skipped}")
        data, used = report.data_count, report.summary_tables
        index = report.projects[0].index
        rates.append(data / elapsed)
    assert index is not None
    if used == "all":  # the summary-table loads only
        CPU_RATES[data] = float(np.median(cpu_rates))
    return Spread.of(rates), data, used, index


def load_split(folder: Path, repeats: int) -> tuple[float, float]:
    """Median seconds of reading the summary (``read_summary``) and of ``ProjectIndex.build``
    for the one project of ``folder`` (where the load time goes, measured)."""
    path = next(folder.glob("*" + layout.FILE_SUFFIX))
    reads, builds = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        summary = read_summary(path)
        t1 = time.perf_counter()
        ProjectIndex.build(summary, summary.info.frame_id)
        reads.append(t1 - t0)
        builds.append(time.perf_counter() - t1)
    return float(np.median(reads)), float(np.median(builds))


class Queries:
    """Random queries of the four kinds over a synthetic summary (like bench_index's)."""

    def __init__(self, summary: Summary, duration: float, seed: int) -> None:
        self.rng = np.random.default_rng(seed)
        self.base = summary.transforms[1]
        self.duration = duration
        self.cat = np.asarray(summary.labels["category"], dtype=object)
        self.names = np.asarray(summary.labels["label"], dtype=object)
        self.vocab = sorted(set(self.names[:200_000].tolist()))

    def _on_path(self) -> tuple[float, float]:
        k = int(self.rng.integers(0, self.base.stamps_ns.size))
        return float(self.base.translations[k, 0]), float(self.base.translations[k, 1])

    def _interval(self, length_s: float) -> TimeInterval:
        a = int(self.rng.uniform(0, max(self.duration - length_s, 1.0)) * S)
        return TimeInterval(a, a + int(length_s * S))

    def _frequent(self) -> LabelFilter:
        k = int(self.rng.integers(0, self.names.size))
        return LabelFilter(str(self.cat[k]), str(self.names[k]))

    def make(self, kind: str) -> Query:
        rng = self.rng
        if kind == "spatial":
            return Query(polygon=star(rng, *self._on_path(), 20.0))
        if kind == "temporal":
            return Query(intervals=(self._interval(20.0), self._interval(20.0)))
        if kind == "semantic":
            return Query(labels=(LabelFilter(str(rng.choice(CATS)),
                                             str(rng.choice(self.vocab))),))
        return Query(polygon=star(rng, *self._on_path(), 60.0),
                     intervals=(self._interval(1800.0),),
                     labels=(self._frequent(), self._frequent()))


def _ms(values: list[float], p: float) -> float:
    return float(np.percentile(np.asarray(values) * 1e3, p))


# The query rpcs compared side by side: the client's default, QueryBatched (several results
# per message), and the original Query (one result per message), which old clients use.
RPCS = ("batched", "stream")
ROOT = Path(__file__).resolve().parent.parent


def _clients(address: str, qs: list[Query], clients: int, *, batched: bool) -> list[float]:
    """Seconds per query of `clients` threads, each running all of `qs` (from its own
    offset) with its own Client, connected (an untimed health check) before the first."""
    from server.client import Client

    times: list[float] = []
    lock = threading.Lock()

    def worker(offset: int) -> None:
        with Client(address, batched=batched) as c:
            c.health()
            local = []
            for i in range(len(qs)):
                q = qs[(i + offset) % len(qs)]
                t0 = time.perf_counter()
                for _ in c.query(q):
                    pass
                local.append(time.perf_counter() - t0)
        with lock:
            times.extend(local)

    threads = [threading.Thread(target=worker, args=(k * 7,)) for k in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return times


def grpc_latency(folder: Path, queries: dict[str, list[Query]], clients: int, cap: int,
                 rounds: int = 4) -> dict[str, dict[str, list[float]]]:
    """Seconds per query through a `sensorvault serve` subprocess with `clients` threads,
    per kind and rpc (:data:`RPCS`). The rpcs alternate in blocks (A B B A ...): in each of
    `rounds` blocks every client runs its share of the queries with one rpc, so a figure is
    that of all clients using that rpc, and both see the same machine state."""
    from dataclasses import replace

    proc = subprocess.Popen(
        [sys.executable, "-m", "recorder.cli", "serve", "--data", str(folder), "--listen",
         "127.0.0.1:0", "--json-ready"], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
        text=True, cwd=ROOT)
    out: dict[str, dict[str, list[float]]] = {}
    try:
        assert proc.stdout is not None
        address = json.loads(proc.stdout.readline())["address"]
        for kind, qs in queries.items():
            capped = [replace(q, max_results=cap) for q in qs]
            times: dict[str, list[float]] = {rpc: [] for rpc in RPCS}
            step = max(1, -(-len(capped) // rounds))
            for r, lo in enumerate(range(0, len(capped), step)):
                for rpc in (RPCS if r % 2 == 0 else RPCS[::-1]):
                    times[rpc].extend(_clients(address, capped[lo:lo + step], clients,
                                               batched=rpc == "batched"))
            out[kind] = times
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=30)
    return out


def run(
    sizes: tuple[int, ...] = (10_000, 100_000, 1_000_000),
    repeats: int = 3,
    n_queries: int = 100,
    grpc_queries: int = 40,
    cap: int = 100,
    workdir: Path | None = None,
    log: Callable[[str], None] = print,
) -> tuple[list[Table], list[object]]:
    base = Path(tempfile.mkdtemp(prefix="bench_server_", dir=workdir))
    load = Table(
        "server_load",
        f"Server load + index rate (load_directory, data/s, median of {repeats})",
        ["data", "file", "summary tables", "data/s", "min", "max", "seconds"],
    )
    try:
        # smallest size: a real file, with and without the summary tables
        n0 = sizes[0]
        with_dir, without_dir = base / "real_with", base / "real_without"
        with_dir.mkdir()
        without_dir.mkdir()
        t0 = time.perf_counter()
        src = build(with_dir, n0)
        log(f"  server: real file of {n0} data written in {time.perf_counter() - t0:.1f} s")
        strip_summary(src, without_dir)
        for folder, what in ((with_dir, "yes"), (without_dir, "no (group scan)")):
            sp, data, _, _ = load_rate(folder, repeats if what == "yes" else 1)
            load.add(data, "real (ProjectWriter)", what, sp.median, sp.lo, sp.hi,
                     data / sp.median)
        shutil.rmtree(without_dir)
        # larger sizes: summary-only files of synthetic data
        index = summary = None
        duration = 0.0
        split = (0, 0.0, 0.0)
        for n in sizes[1:] or sizes[:1]:
            rng = np.random.default_rng(1)
            summary, duration = synthetic_summary(n, rng)
            folder = base / f"synthetic_{n}"
            folder.mkdir()
            summary_only_file(folder, summary)
            sp, data, _, index = load_rate(folder, repeats)
            load.add(data, "summary-only (synthetic)", "yes", sp.median, sp.lo, sp.hi,
                     data / sp.median)
            log(f"  server: {n} data loaded at {sp.median:,.0f} data/s")
            if n == sizes[-1]:
                split = (n, *load_split(folder, repeats))
            if n != sizes[-1]:
                shutil.rmtree(folder)
        assert index is not None and summary is not None
        top = sizes[-1]
        rates = {r[0]: r[3] for r in load.rows if r[2] == "yes"}
        load.notes.append(
            "target >= 200,000 data/s with summary tables: " + ", ".join(
                f"{n:,} data: {v:,.0f} ({'met' if v >= 200_000 else 'MISSED'})"
                for n, v in sorted(rates.items())))
        n_split, t_read, t_build = split
        if t_read + t_build > 0:
            share = 100 * t_read / (t_read + t_build)
            load.notes.append(
                f"where load time goes at {n_split:,} data (medians): reading the "
                f"dictionary-coded summary tables {t_read:.2f} s ({share:.0f} %), "
                f"ProjectIndex.build {t_build:.2f} s ({100 - share:.0f} %: tf per datum, "
                f"extents, uuid sort and label join, packed R-tree); a group scan reads every "
                f"group's attributes (~ms per datum), which is why summary tables exist")
        load.notes.append(
            "per CPU second of the loading process (less sensitive to other processes on "
            "the shared cores): " + ", ".join(f"{k:,} data: {v:,.0f} data/s"
                                              for k, v in sorted(CPU_RATES.items())))
        load.notes.append(f"load average at the end: {os.getloadavg()[0]:.1f} on "
                          f"{os.cpu_count()} cores (the machine is shared; figures are noisy)")

        # query latency at the largest size
        qgen = Queries(summary, duration, seed=2)
        queries = {k: [qgen.make(k).validate() for _ in range(n_queries)] for k in KINDS}
        brute = Brute(index)
        lat = Table(
            "server_queries",
            f"Query latency at {top:,} data (ms): index vs brute-force numpy scan in this "
            f"process ({n_queries} queries per kind, results checked equal), and through "
            f"gRPC to `sensorvault serve` with 1 and 8 concurrent clients (metadata only, "
            f"max_results {cap})",
            ["query", "results (mean)", "index p50", "index p99", "brute p50", "brute p99",
             "speedup p50", "gRPC 1 client p50", "p99", "gRPC 8 clients p50", "p99",
             "old rpc 1 client p50", "p99", "old rpc 8 clients p50", "p99"],
        )
        inproc: dict[str, tuple[float, float, float, float, float]] = {}
        for kind, qs in queries.items():
            t_ix, t_bf, counts = [], [], []
            for q in qs:
                a = time.perf_counter()
                rows = index.query_rows(q)
                b = time.perf_counter()
                bf = brute.rows(q)
                c = time.perf_counter()
                if not np.array_equal(np.sort(rows), bf):
                    raise SystemExit(f"index and brute force disagree on {q}")
                t_ix.append(b - a)
                t_bf.append(c - b)
                counts.append(rows.size)
            inproc[kind] = (float(np.mean(counts)), _ms(t_ix, 50), _ms(t_ix, 99),
                            _ms(t_bf, 50), _ms(t_bf, 99))
        grpc_qs = {k: v[:grpc_queries] for k, v in queries.items()}
        g1 = grpc_latency(base / f"synthetic_{top}", grpc_qs, 1, cap)
        g8 = grpc_latency(base / f"synthetic_{top}", grpc_qs, 8, cap)

        def pcts(g: dict[str, dict[str, list[float]]], kind: str, rpc: str) -> tuple[float, ...]:
            return _ms(g[kind][rpc], 50), _ms(g[kind][rpc], 99)

        for kind in KINDS:
            mean, ix50, ix99, bf50, bf99 = inproc[kind]
            lat.add(kind, mean, ix50, ix99, bf50, bf99, bf50 / ix50,
                    *pcts(g1, kind, "batched"), *pcts(g8, kind, "batched"),
                    *pcts(g1, kind, "stream"), *pcts(g8, kind, "stream"))
        comb = inproc["combined"]
        speedup = comb[3] / comb[1]
        c1 = _ms(g1["combined"]["batched"], 50)
        lat.notes.append(
            f"targets at {top:,} data: combined p50 <= 5 ms: index {comb[1]:.2f} ms, gRPC 1 client "
            f"{c1:.2f} ms ({'met' if c1 <= 5 else 'MISSED'}); "
            f">= 20 x brute force: {speedup:.1f} x ({'met' if speedup >= 20 else 'MISSED'})")
        lat.notes.append(
            "gRPC columns: the client's default rpc QueryBatched (several results per message); "
            "old rpc: Query (one result per message, what older clients use), same server, "
            "run in alternating blocks (A B B A) in this run. Spread (p25-p75 ms) of combined: "
            + "; ".join(
                f"{label} {rpc} {_ms(g['combined'][rpc], 25):.2f}-{_ms(g['combined'][rpc], 75):.2f}"
                for label, g in (("1 client", g1), ("8 clients", g8)) for rpc in RPCS))
        return [load, lat], []
    finally:
        shutil.rmtree(base, ignore_errors=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="10000,100000,1000000",
                    help="comma-separated data counts (the first: a real file; the last: "
                         "the query size)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--queries", type=int, default=100, help="in-process queries per kind")
    ap.add_argument("--grpc-queries", type=int, default=40, help="gRPC queries per kind")
    ap.add_argument("--workdir", type=Path, default=None)
    args = ap.parse_args(argv)
    sizes = tuple(int(v) for v in args.sizes.split(",") if v.strip())
    tables, _ = run(sizes=sizes, repeats=args.repeats, n_queries=args.queries,
                    grpc_queries=args.grpc_queries, workdir=args.workdir)
    for table in tables:
        assert isinstance(table, Table)
        print(markdown(table))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
