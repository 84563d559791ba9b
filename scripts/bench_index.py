#!/usr/bin/env python3
"""Benchmark server.index at scale: build rate and query latency beside brute-force scans.

Builds N synthetic data (default 1,000,000: half images, half point clouds) of a robot
driving a loop over a 2 km square for ~3 hours (dynamic odom -> base_link tf, static sensor
mounts, two cameras, one lidar, labels with a skewed vocabulary, some instances), indexes them
with :meth:`ProjectIndex.build`, then times metadata-only queries of four kinds:

* spatial:   a random non-convex polygon (~20 m across) on the robot's path, z in [-5, 5]
* temporal:  two random 20 s intervals
* semantic:  one label (category, name) drawn from the skewed vocabulary, max_results 0
* combined:  a ~120 m polygon + a 30 min interval + any of two labels (drawn like the data)

Each query runs through the index (``query_rows``: candidate generation, filters, exact test;
and ``query``: plus DatumRecord creation) and through a brute-force numpy scan of the same
columnar data in the same run (mask over every row, then the same exact geometric test on
the rows whose bounding box passes). Results are checked to be equal. Prints a table.

    python scripts/bench_index.py [--n 1000000] [--queries 200] [--seed 1]
"""

from __future__ import annotations

import argparse
import math
import os
import time
import uuid as uuid_mod

import numpy as np

from recorder import layout
from recorder.model import ProjectInfo, Summary, TransformSeries
from server import geometry
from server.index import ProjectIndex
from server.query import LabelFilter, Polygon, Query, TimeInterval

S = 1_000_000_000
CATS = ("detections", "segmentation")
NAMES = tuple(f"class{i:03d}" for i in range(200))


def uuids(rng: np.random.Generator, n: int) -> np.ndarray:
    raw = rng.integers(0, 2**63, size=(n, 2), dtype=np.int64).astype(np.uint64)
    return np.array([str(uuid_mod.UUID(int=(int(a) << 64) | int(b))).encode()
                     for a, b in raw.tolist()], dtype=layout.UUID_DTYPE)


def synthetic_summary(n: int, rng: np.random.Generator) -> tuple[Summary, float]:
    duration = 3 * 3600.0
    # robot path: a lissajous loop over +-1 km, sampled at 10 Hz
    tt = np.arange(0, duration + 0.1, 0.1)
    x = 1000 * np.sin(2 * math.pi * tt / 2400)
    y = 1000 * np.sin(2 * math.pi * tt / 1700)
    yaw = np.arctan2(np.gradient(y), np.gradient(x))
    base = TransformSeries(
        "odom", "base_link", False, (tt * S).astype(np.int64),
        np.column_stack([x, y, np.zeros_like(x)]),
        np.column_stack([np.zeros_like(yaw), np.zeros_like(yaw), np.sin(yaw / 2),
                         np.cos(yaw / 2)]))
    ident = np.array([[0.0, 0.0, 0.0, 1.0]])
    optical = np.array([[-0.5, 0.5, -0.5, 0.5]])  # z forward -> x forward
    tfs = [
        TransformSeries("map", "odom", True, np.zeros(1, np.int64), np.zeros((1, 3)), ident),
        base,
        TransformSeries("base_link", "cam_front", True, np.zeros(1, np.int64),
                        np.array([[0.5, 0, 1.2]]), optical),
        TransformSeries("base_link", "cam_left", True, np.zeros(1, np.int64),
                        np.array([[0.0, 0.3, 1.2]]), optical),
        TransformSeries("base_link", "lidar", True, np.zeros(1, np.int64),
                        np.array([[0.0, 0, 1.8]]), ident),
    ]
    ni = n // 2
    npc = n - ni
    ids = uuids(rng, n)
    intr = np.zeros(2, dtype=layout.SUMMARY_INTRINSICS_DTYPE)
    intr_ids = uuids(rng, 2)
    for i in range(2):
        intr[i] = (intr_ids[i], "cam", 480, 640, [500.0, 0, 320, 0, 500, 240, 0, 0, 1],
                   15.0 + 5 * i)
    stamps = np.sort(rng.integers(0, int(duration * S), size=n))
    order = rng.permutation(n)  # images and clouds interleaved in time
    img_st, pc_st = stamps[order[:ni]], stamps[order[ni:]]
    images = np.zeros(ni, dtype=layout.SUMMARY_IMAGE_DTYPE)
    images["uuid"] = ids[:ni]
    images["stamp_seconds"], images["stamp_nanos"] = img_st // S, img_st % S
    cam = rng.integers(0, 2, size=ni)
    images["frame_id"] = np.where(cam == 0, "cam_front", "cam_left").astype(object)
    images["intrinsics_uuid"] = intr_ids[cam]
    images["height"], images["width"], images["encoding"] = 480, 640, "rgb8"
    clouds = np.zeros(npc, dtype=layout.SUMMARY_POINTCLOUD_DTYPE)
    clouds["uuid"] = ids[ni:]
    clouds["stamp_seconds"], clouds["stamp_nanos"] = pc_st // S, pc_st % S
    clouds["frame_id"] = "lidar"
    half = rng.uniform(5, 30, size=(npc, 1))
    clouds["boundingbox"] = np.hstack([-half, -half, np.full((npc, 1), -2.0), half, half,
                                       np.full((npc, 1), 3.0)]).astype(np.float32)
    clouds["num_points"] = 10000
    # labels: 0-2 per datum, Zipf-like vocabulary; 10 % carry an instance uuid
    per = rng.integers(0, 3, size=n)
    rows = np.repeat(np.arange(n), per)
    nl = rows.size
    labels = np.zeros(nl, dtype=layout.SUMMARY_LABEL_DTYPE)
    labels["data_uuid"] = ids[rows]
    labels["data_kind"] = np.where(rows < ni, layout.SUMMARY_KIND_IMAGE,
                                   layout.SUMMARY_KIND_POINTCLOUD)
    labels["category"] = np.asarray(CATS, dtype=object)[rng.integers(0, 2, size=nl)]
    zipf = np.minimum(rng.zipf(1.3, size=nl) - 1, len(NAMES) - 1)
    labels["label"] = np.asarray(NAMES, dtype=object)[zipf]
    inst = np.full(nl, "", dtype=object)
    has = rng.random(nl) < 0.1
    inst[has] = [u.decode() for u in uuids(rng, int(has.sum()))]
    labels["instance_uuid"] = inst
    labels["confidence"] = rng.random(nl).astype(np.float32)
    info = ProjectInfo(str(uuid_mod.UUID(int=1)), "bench", "map")
    return Summary(info, images, clouds, intr, labels, tfs, True), duration


def star(rng: np.random.Generator, cx: float, cy: float, r: float) -> Polygon:
    n = int(rng.integers(5, 10))
    ang = np.linspace(0, 2 * math.pi, n, endpoint=False) + rng.uniform(0, 0.3, n)
    rad = r * rng.uniform(0.35, 1.0, n)
    verts = tuple((float(cx + a * math.cos(t)), float(cy + a * math.sin(t)))
                  for a, t in zip(rad, ang, strict=True))
    return Polygon(verts, -5.0, 10.0).validate()


class Brute:
    """Brute-force scans over the index's columnar arrays (every row, every time)."""

    def __init__(self, ix: ProjectIndex) -> None:
        self.ix = ix
        off = ix._lab_off
        self.lab_row = np.repeat(np.arange(ix.n), np.diff(off))
        self.lab_cat = ix._lab_cat
        self.lab_name = ix._lab_name
        self.cat_code = {c: i for i, c in enumerate(ix._cat_names)}
        self.name_code = {c: i for i, c in enumerate(ix._name_names)}
        # every datum's world extent, made once here (the index makes only those it tests)
        self.extents = {layout.SUMMARY_KIND_IMAGE: ix.pyramids,
                        layout.SUMMARY_KIND_POINTCLOUD: ix.boxes}

    def rows(self, q: Query) -> np.ndarray:
        ix = self.ix
        m = np.ones(ix.n, dtype=bool)
        if q.intervals:
            t = np.zeros(ix.n, dtype=bool)
            for iv in q.intervals:
                t |= (ix.stamp >= iv.start_ns) & (ix.stamp <= iv.end_ns)
            m &= t
        if q.labels:
            lm = np.zeros(ix.n, dtype=bool)
            for lf in q.labels:
                hit = (self.lab_cat == self.cat_code.get(lf.category, -1)) & (
                    self.lab_name == self.name_code.get(lf.name, -1))
                lm[self.lab_row[hit]] = True
            m &= lm
        if q.polygon is not None:
            b = geometry.prism_of(q.polygon).bounds
            m &= ix.has_extent & np.all(ix.aabb[:, :3] <= b[3:], axis=1) & np.all(
                ix.aabb[:, 3:] >= b[:3], axis=1)
        rows = np.flatnonzero(m)
        if q.polygon is not None and rows.size:
            keep = np.zeros(rows.size, dtype=bool)
            for code, kind in ((layout.SUMMARY_KIND_IMAGE, "pyramid"),
                               (layout.SUMMARY_KIND_POINTCLOUD, "box")):
                arr = self.extents[code]
                sel = np.flatnonzero(ix.kind[rows] == code)
                if sel.size:
                    keep[sel] = geometry.solids_intersect_prism(arr[ix.kidx[rows[sel]]],
                                                                q.polygon, kind)
            rows = rows[keep]
        return rows


def pct(values: list[float], p: float) -> float:
    return float(np.percentile(np.asarray(values) * 1000.0, p))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1_000_000)
    ap.add_argument("--queries", type=int, default=200)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    t0 = time.perf_counter()
    summary, duration = synthetic_summary(args.n, rng)
    t_gen = time.perf_counter() - t0
    t0 = time.perf_counter()
    ix = ProjectIndex.build(summary, "map")
    t_build = time.perf_counter() - t0
    st = ix.stats()
    print(f"synthetic data: {args.n:,} ({st.image_count:,} images, {st.pointcloud_count:,} "
          f"clouds, {len(summary.labels):,} labels) generated in {t_gen:.1f} s")
    print(f"build: {t_build:.2f} s = {args.n / t_build:,.0f} data/s "
          f"(missing tf: {st.missing_tf_count})")
    brute = Brute(ix)
    base = summary.transforms[1]
    names = np.asarray(summary.labels["label"], dtype=object)
    vocab = sorted(set(names[: 200_000].tolist()))

    def on_path() -> tuple[float, float]:
        k = int(rng.integers(0, base.stamps_ns.size))
        return float(base.translations[k, 0]), float(base.translations[k, 1])

    def interval(length_s: float) -> TimeInterval:
        a = int(rng.uniform(0, duration - length_s) * S)
        return TimeInterval(a, a + int(length_s * S))

    label_rows = np.asarray(summary.labels["category"], dtype=object), names

    def frequent_label() -> LabelFilter:  # drawn like the data: frequent labels more often
        k = int(rng.integers(0, names.size))
        return LabelFilter(str(label_rows[0][k]), str(names[k]))

    def make(kind: str) -> Query:
        if kind == "spatial":
            return Query(polygon=star(rng, *on_path(), 10.0))
        if kind == "temporal":
            return Query(intervals=(interval(20.0), interval(20.0)))
        if kind == "semantic":
            return Query(labels=(LabelFilter(str(rng.choice(CATS)), str(rng.choice(vocab))),))
        return Query(polygon=star(rng, *on_path(), 60.0), intervals=(interval(1800.0),),
                     labels=(frequent_label(), frequent_label()))

    print()
    header = (f"{'query':<10} {'n':>5} {'results':>9} | {'index p50':>9} {'p99':>8} "
              f"{'cpu p50':>8} | {'+records':>9} {'p99':>8} | {'brute p50':>9} {'p99':>8} | "
              f"{'speedup':>7}")
    print(header)
    print("-" * len(header))
    for kind in ("spatial", "temporal", "semantic", "combined"):
        t_ix, t_cpu, t_rec, t_bf, counts = [], [], [], [], []
        for _ in range(args.queries):
            q = make(kind).validate()
            a, ca = time.perf_counter(), time.process_time()
            rows = ix.query_rows(q)
            b, cb = time.perf_counter(), time.process_time()
            recs = ix.query_validated(q)
            c = time.perf_counter()
            bf = brute.rows(q)
            d = time.perf_counter()
            if not np.array_equal(np.sort(rows), bf) or len(recs) != rows.size:
                raise SystemExit(f"index and brute force disagree on {q}")
            t_ix.append(b - a)
            t_cpu.append(cb - ca)
            t_rec.append(c - b)
            t_bf.append(d - c)
            counts.append(rows.size)
        print(f"{kind:<10} {len(counts):>5} {np.mean(counts):>9.1f} | "
              f"{pct(t_ix, 50):>7.2f}ms {pct(t_ix, 99):>6.2f}ms {pct(t_cpu, 50):>6.2f}ms | "
              f"{pct(t_rec, 50):>7.2f}ms {pct(t_rec, 99):>6.2f}ms | "
              f"{pct(t_bf, 50):>7.2f}ms {pct(t_bf, 99):>6.2f}ms | "
              f"{pct(t_bf, 50) / pct(t_ix, 50):>6.1f}x")
    print(f"\nload average during the run: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    print("(index = query_rows: candidates, filters, exact test; +records = query incl. "
          "DatumRecord creation; brute = numpy mask over all rows + the same exact test; "
          "results verified equal)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
