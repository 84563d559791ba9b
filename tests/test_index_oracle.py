"""ProjectIndex / Catalog against a brute-force oracle on randomized scenes.

Scenes: a tf chain map -> odom -> base_link -> {cam0, cam1, lidar} with 1-3 dynamic samples
per dynamic link (or static ones), a frame without any tf path, images with random K /
width / height / max viewing distance, point clouds with random bounding boxes, labels with
instances. Queries: non-convex polygons with negative coordinates (intersect / fully
inside), sensor polygons, intervals whose bounds are data stamps, labels (any / all), uuids,
instances, kinds, max_results, sort_by_time.

The oracle is written here, apart from ``server``: it resolves each datum's tf by walking the
known chain with scalar quaternion arithmetic, builds the extent itself and compares it with
the index's, then decides every filter directly on every datum (the geometric ones exactly,
in rational arithmetic, ``tests/exact_geometry.py``). Data without tf must be listed in
``missing_tf``, never match a spatial filter, and match non-spatial queries. Near-touching
cases whose answer flips under a 1e-7 translation are reported "unstable" and only then
excluded from the comparison.
"""

from __future__ import annotations

import math
import sys
import uuid as uuid_mod
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from recorder import layout
from recorder.model import Label, ProjectInfo, Summary, TransformSeries
from server import index as index_mod
from server.errors import InvalidArgument, NotFound
from server.index import Catalog, DatumRecord, ProjectIndex, WorkBound
from server.query import DataKind, LabelFilter, Polygon, Query, TimeInterval
from tests.exact_geometry import robust_inside, robust_intersects, robust_point_in_prism

MS = 1_000_000
CATS = ("det", "seg")
NAMES = ("car", "tree", "person")


# ---------------------------------------------------------------- scalar quaternion oracle
def qmul(a: tuple[float, ...], b: tuple[float, ...]) -> tuple[float, float, float, float]:
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz)


def qnorm(q: tuple[float, ...]) -> tuple[float, float, float, float]:
    n = math.sqrt(sum(c * c for c in q))
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def qrot(q: tuple[float, ...], v: tuple[float, ...]) -> tuple[float, float, float]:
    r = qmul(qmul(q, (*v, 0.0)), (-q[0], -q[1], -q[2], q[3]))
    return (r[0], r[1], r[2])


def qslerp(a: tuple[float, ...], b: tuple[float, ...], t: float) -> tuple[float, ...]:
    d = sum(x * y for x, y in zip(a, b, strict=True))
    if d < 0:
        b, d = tuple(-x for x in b), -d
    if d > 0.9995:
        return qnorm(tuple(x + t * (y - x) for x, y in zip(a, b, strict=True)))
    th = math.acos(min(1.0, d))
    s0, s1 = math.sin((1 - t) * th) / math.sin(th), math.sin(t * th) / math.sin(th)
    return qnorm(tuple(s0 * x + s1 * y for x, y in zip(a, b, strict=True)))


Pose = tuple[tuple[float, float, float, float], tuple[float, float, float]]  # q, t


@dataclass
class Link:
    parent: str
    child: str
    static: bool
    stamps: list[int]
    trans: list[tuple[float, float, float]]
    rots: list[tuple[float, float, float, float]]

    def at(self, s: int) -> Pose | None:
        if self.static:
            return qnorm(self.rots[-1]), self.trans[-1]
        if s < self.stamps[0] or s > self.stamps[-1]:
            return None
        for j in range(len(self.stamps)):
            if self.stamps[j] == s:
                return qnorm(self.rots[j]), self.trans[j]
            if self.stamps[j] < s < self.stamps[j + 1]:
                f = (s - self.stamps[j]) / (self.stamps[j + 1] - self.stamps[j])
                t0, t1 = self.trans[j], self.trans[j + 1]
                q = qslerp(qnorm(self.rots[j]), qnorm(self.rots[j + 1]), f)
                return q, tuple(a + f * (b - a) for a, b in zip(t0, t1, strict=True))  # type: ignore[return-value]
        raise AssertionError("unreachable")


@dataclass
class Datum:
    uuid: str
    kind: DataKind
    stamp: int
    frame: str
    intr: int = -1  # index into scene.intrinsics
    bbox: tuple[float, ...] = ()
    labels: list[tuple[str, str, str]] = field(default_factory=list)  # cat, name, instance


@dataclass
class Intr:
    uuid: str
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    dist: float


@dataclass
class Scene:
    project: str
    links: list[Link]
    intrinsics: list[Intr]
    data: list[Datum]

    def pose(self, frame: str, s: int) -> Pose | None:
        """Pose of ``frame`` in map by walking the known chain up to the root."""
        by_child = {lk.child: lk for lk in self.links}
        q: tuple[float, ...] = (0.0, 0.0, 0.0, 1.0)
        t: tuple[float, ...] = (0.0, 0.0, 0.0)
        f = frame
        while f != "map":
            lk = by_child.get(f)
            if lk is None:
                return None
            p = lk.at(s)
            if p is None:
                return None
            # parent <- f: x_parent = qp x + tp, then apply what we already have on top
            qp, tp = p
            t = tuple(a + b for a, b in zip(qrot(qp, t), tp, strict=True))
            q = qmul(qp, q)
            f = lk.parent
        return qnorm(q), t  # type: ignore[return-value]

    def local_extent(self, d: Datum) -> list[tuple[float, float, float]]:
        if d.kind is DataKind.IMAGE:
            k = self.intrinsics[d.intr]
            out = [(0.0, 0.0, 0.0)]
            for u, v in ((0, 0), (k.width, 0), (k.width, k.height), (0, k.height)):
                out.append(((u - k.cx) / k.fx * k.dist, (v - k.cy) / k.fy * k.dist, k.dist))
            return out
        b = d.bbox
        return [(x, y, z) for x in (b[0], b[3]) for y in (b[1], b[4]) for z in (b[2], b[5])]

    def summary(self) -> Summary:
        imgs = [d for d in self.data if d.kind is DataKind.IMAGE]
        pcs = [d for d in self.data if d.kind is DataKind.POINTCLOUD]
        images = np.zeros(len(imgs), dtype=layout.SUMMARY_IMAGE_DTYPE)
        for i, d in enumerate(imgs):
            k = self.intrinsics[d.intr]
            images[i] = (d.uuid.encode(), d.stamp // 10**9, d.stamp % 10**9, d.frame,
                         k.uuid.encode(), k.height, k.width, "rgb8")
        clouds = np.zeros(len(pcs), dtype=layout.SUMMARY_POINTCLOUD_DTYPE)
        for i, d in enumerate(pcs):
            clouds[i] = (d.uuid.encode(), d.stamp // 10**9, d.stamp % 10**9, d.frame,
                         np.asarray(d.bbox, dtype=np.float32), 10)
        intr = np.zeros(len(self.intrinsics), dtype=layout.SUMMARY_INTRINSICS_DTYPE)
        for i, k in enumerate(self.intrinsics):
            intr[i] = (k.uuid.encode(), "cam", k.height, k.width,
                       np.array([k.fx, 0, k.cx, 0, k.fy, k.cy, 0, 0, 1.0]), k.dist)
        rows = [(d.uuid.encode(), layout.SUMMARY_KIND_IMAGE if d.kind is DataKind.IMAGE else
                 layout.SUMMARY_KIND_POINTCLOUD, c, n, inst, 0.5)
                for d in self.data for c, n, inst in d.labels]
        labels = np.array(rows, dtype=layout.SUMMARY_LABEL_DTYPE)
        series = [TransformSeries(lk.parent, lk.child, lk.static,
                                  np.asarray(lk.stamps, dtype=np.int64),
                                  np.asarray(lk.trans, dtype=float),
                                  np.asarray(lk.rots, dtype=float)) for lk in self.links]
        return Summary(ProjectInfo(self.project, "scene", "map"), images, clouds, intr, labels,
                       series, True)

    def bbox32(self, d: Datum) -> tuple[float, ...]:
        return tuple(float(v) for v in np.asarray(d.bbox, dtype=np.float32))


# ---------------------------------------------------------------- strategies
def uuid_of(draw: st.DrawFn) -> str:
    return str(uuid_mod.UUID(int=draw(st.integers(0, 2**128 - 1))))


coord = st.floats(-12, 12, allow_nan=False)
stamp_grid = st.integers(0, 40).map(lambda k: k * 25 * MS)  # shared grid: exact hits likely


@st.composite
def rotations(draw: st.DrawFn) -> tuple[float, float, float, float]:
    yaw = draw(st.floats(-math.pi, math.pi))
    if draw(st.booleans()):
        return (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))
    v = draw(st.tuples(*[st.floats(-1, 1)] * 4))
    n = math.sqrt(sum(c * c for c in v))
    return (0.0, 0.0, 0.0, 1.0) if n < 0.1 else (v[0] / n, v[1] / n, v[2] / n, v[3] / n)


@st.composite
def links(draw: st.DrawFn, parent: str, child: str, can_be_static: bool) -> Link:
    static = can_be_static and draw(st.booleans())
    n = 1 if static else draw(st.integers(1, 3))
    stamps = sorted(draw(st.lists(stamp_grid, min_size=n, max_size=n, unique=True)))
    trans = [draw(st.tuples(coord, coord, st.floats(-1, 1))) for _ in range(n)]
    rots = [draw(rotations()) for _ in range(n)]
    return Link(parent, child, static, stamps, trans, rots)


@st.composite
def scenes(draw: st.DrawFn) -> Scene:
    lks = [draw(links("map", "odom", True)), draw(links("odom", "base_link", True))]
    for sensor in ("cam0", "cam1", "lidar"):
        lk = draw(links("base_link", sensor, True))
        lk.trans = [(x / 10, y / 10, z) for x, y, z in lk.trans]
        lk.static, lk.stamps, lk.trans, lk.rots = True, lk.stamps[:1], lk.trans[:1], lk.rots[:1]
        lks.append(lk)
    intrinsics: list[Intr] = []
    for _ in range(draw(st.integers(1, 2))):
        w, h = draw(st.integers(8, 800)), draw(st.integers(8, 600))
        iu = uuid_of(draw)
        while iu in {i.uuid for i in intrinsics}:  # a file's intrinsics: a group each
            iu = uuid_of(draw)
        intrinsics.append(Intr(iu, draw(st.floats(50, 900)),
                               draw(st.floats(50, 900)), w * draw(st.floats(0.2, 0.8)),
                               h * draw(st.floats(0.2, 0.8)), w, h, draw(st.floats(0.5, 9))))
    n = draw(st.integers(1, 14))
    uuids = set()
    while len(uuids) < n:
        uuids.add(uuid_of(draw))
    data = []
    stamps = sorted({s for lk in lks for s in lk.stamps})
    instances = [uuid_of(draw) for _ in range(3)]
    for u in sorted(uuids):
        kind = draw(st.sampled_from(list(DataKind)))
        stamp = draw(st.one_of(st.sampled_from(stamps), stamp_grid,
                               st.integers(stamps[0], stamps[-1]), st.integers(0, 1000 * MS)))
        if kind is DataKind.IMAGE:
            frame = draw(st.sampled_from(["cam0", "cam1", "/cam0", "nowhere"]))
            d = Datum(u, kind, stamp, frame, intr=draw(st.integers(0, len(intrinsics) - 1)))
        else:
            frame = draw(st.sampled_from(["lidar", "base_link", "map", "nowhere"]))
            lo = draw(st.tuples(st.floats(-6, 3), st.floats(-6, 3), st.floats(-2, 1)))
            size = draw(st.tuples(*[st.sampled_from([0.0, 0.5, 2.0, 5.0])] * 3))
            d = Datum(u, kind, stamp, frame,
                      bbox=(*lo, *(a + s for a, s in zip(lo, size, strict=True))))
        for _ in range(draw(st.integers(0, 3))):
            d.labels.append((draw(st.sampled_from(CATS)), draw(st.sampled_from(NAMES)),
                             draw(st.sampled_from(["", *instances]))))
        data.append(d)
    return Scene(uuid_of(draw), lks, intrinsics, data)


@st.composite
def polygons(draw: st.DrawFn, centres: list[tuple[float, float, float]]) -> Polygon:
    n = draw(st.integers(3, 8))
    cx, cy = draw(coord), draw(coord)
    z = draw(st.floats(-4, 2))
    if centres and draw(st.integers(0, 3)) > 0:
        c = draw(st.sampled_from(centres))
        cx, cy = c[0] + draw(st.floats(-3, 3)), c[1] + draw(st.floats(-3, 3))
        z = c[2] + draw(st.floats(-3, 1))
    gaps = draw(st.lists(st.floats(0.6, 1.0), min_size=n, max_size=n))
    radii = draw(st.lists(st.floats(0.5, 14.0), min_size=n, max_size=n))
    ang, verts = draw(st.floats(0, 2 * math.pi)), []
    for gap, r in zip(gaps, radii, strict=True):
        ang += 2 * math.pi * gap / sum(gaps)
        verts.append((cx + r * math.cos(ang), cy + r * math.sin(ang)))
    return Polygon(tuple(verts), z, draw(st.sampled_from([0.0, 1.0, 3.0, 10.0]))).validate()


@st.composite
def queries(draw: st.DrawFn, scene: Scene, index: ProjectIndex) -> Query:
    stamps = sorted({d.stamp for d in scene.data})
    recs = [index.get(d.uuid) for d in scene.data]
    centres = [tuple(float(v) for v in (r.aabb[:3] + r.aabb[3:]) / 2)
               for r in recs if r is not None and r.aabb is not None]
    kw: dict[str, object] = {}
    if draw(st.integers(0, 3)) > 0:
        kw["polygon"] = draw(polygons(centres))
        kw["fully_inside"] = draw(st.booleans())
    if draw(st.integers(0, 3)) == 0:
        kw["sensor_polygon"] = draw(polygons(centres))
    if draw(st.booleans()):
        ivs = []
        for _ in range(draw(st.integers(1, 3))):
            a, b = sorted((draw(st.sampled_from(stamps)), draw(st.sampled_from(stamps))))
            ivs.append(TimeInterval(a, b))
        kw["intervals"] = tuple(ivs)
    if draw(st.integers(0, 2)) == 0:
        kw["labels"] = tuple(
            LabelFilter(draw(st.sampled_from(["", *CATS])), draw(st.sampled_from(NAMES)))
            for _ in range(draw(st.integers(1, 2)))
        )
        kw["must_have_all_labels"] = draw(st.booleans())
    if draw(st.integers(0, 3)) == 0:
        pool = [d.uuid for d in scene.data] + [str(uuid_mod.UUID(int=7))]
        kw["uuids"] = tuple(draw(st.lists(st.sampled_from(pool), min_size=1, max_size=4)))
    if draw(st.integers(0, 3)) == 0:
        pool = sorted({i for d in scene.data for _, _, i in d.labels if i}) or [
            str(uuid_mod.UUID(int=9))]
        kw["instance_uuids"] = tuple(draw(st.lists(st.sampled_from(pool), min_size=1,
                                                   max_size=2)))
    if draw(st.booleans()):
        kw["kind"] = draw(st.sampled_from(list(DataKind)))
    kw["max_results"] = draw(st.sampled_from([0, 0, 1, 3]))
    kw["sort_by_time"] = draw(st.booleans())
    return Query(**kw).validate()  # type: ignore[arg-type]


# ---------------------------------------------------------------- the oracle
@dataclass
class Expected:
    ids: list[str]  # ordered, untruncated, excluding unstable data
    unstable: set[str]


def oracle(scene: Scene, index: ProjectIndex, q: Query) -> Expected:
    keep: list[Datum] = []
    unstable: set[str] = set()
    for d in scene.data:
        if q.kind is not None and d.kind is not q.kind:
            continue
        if q.intervals and not any(iv.start_ns <= d.stamp <= iv.end_ns for iv in q.intervals):
            continue
        if q.uuids and d.uuid not in q.uuids:
            continue
        if q.instance_uuids and not any(i in q.instance_uuids for _, _, i in d.labels):
            continue
        if q.labels:
            hits = [any(n == lf.name and (not lf.category or c == lf.category)
                        for c, n, _ in d.labels) for lf in q.labels]
            if not (all(hits) if q.must_have_all_labels else any(hits)):
                continue
        pose = scene.pose(d.frame.lstrip("/"), d.stamp)
        rec = index.get(d.uuid)
        assert rec is not None
        if q.polygon is not None or q.sensor_polygon is not None:
            if pose is None:
                continue
            ok, stable = True, True
            if q.sensor_polygon is not None:
                sp = q.sensor_polygon
                assert rec.sensor_position is not None
                a, s = robust_point_in_prism(rec.sensor_position.tolist(), sp.vertices, sp.z,
                                             sp.height)
                ok, stable = ok and a, stable and s
            if q.polygon is not None:
                pg = q.polygon
                assert rec.extent is not None
                fn = robust_inside if q.fully_inside else robust_intersects
                a, s = fn(rec.extent.tolist(), pg.vertices, pg.z, pg.height)
                ok, stable = ok and a, stable and s
            if not stable:
                unstable.add(d.uuid)
                continue
            if not ok:
                continue
        keep.append(d)
    if q.sort_by_time:
        keep.sort(key=lambda d: (d.stamp, d.uuid))
    else:
        keep.sort(key=lambda d: d.uuid)
    return Expected([d.uuid for d in keep], unstable)


def check_extents(scene: Scene, index: ProjectIndex) -> None:
    """Missing tf exactly as the oracle says; extents and sensor positions as it computes."""
    expect_missing = []
    for d in scene.data:
        pose = scene.pose(d.frame.lstrip("/"), d.stamp)
        rec = index.get(d.uuid)
        assert rec is not None and rec.stamp_ns == d.stamp
        assert sorted((lb.category, lb.name, lb.instance_uuid) for lb in rec.labels) == sorted(
            d.labels)
        if pose is None:
            expect_missing.append(d.uuid)
            assert rec.extent is None and rec.sensor_position is None
            continue
        q, t = pose
        local = scene.local_extent(d) if d.kind is DataKind.IMAGE else [
            (x, y, z) for x in (scene.bbox32(d)[0], scene.bbox32(d)[3])
            for y in (scene.bbox32(d)[1], scene.bbox32(d)[4])
            for z in (scene.bbox32(d)[2], scene.bbox32(d)[5])]
        world = np.array([[a + b for a, b in zip(qrot(q, p), t, strict=True)] for p in local])
        assert rec.extent is not None and rec.sensor_position is not None
        assert np.allclose(rec.sensor_position, t, atol=1e-9)
        if d.kind is DataKind.IMAGE:
            assert np.allclose(rec.extent, world, atol=1e-6)
        else:  # same corner set (order per the layout's bit convention)
            got = sorted(map(tuple, np.round(rec.extent, 6).tolist()))
            assert np.allclose(got, sorted(map(tuple, np.round(world, 6).tolist())), atol=1e-5)
        assert rec.aabb is not None
        assert np.allclose(rec.aabb, [*world.min(axis=0), *world.max(axis=0)], atol=1e-6)
    assert index.missing_tf == sorted(expect_missing)


@settings(max_examples=100, deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(scene=scenes(), data=st.data())
def test_index_matches_the_oracle(scene: Scene, data: st.DataObject) -> None:
    index = ProjectIndex.build(scene.summary(), "map")
    check_extents(scene, index)
    event(f"missing_tf={bool(index.missing_tf)}")
    # data without tf still match a query without spatial filter
    assert [r.uuid for r in index.query(Query())] == sorted(d.uuid for d in scene.data)
    for batched in index.query(Query()):  # records built in one batch equal one-row records
        single = index.get(batched.uuid)
        assert single is not None and same_record(batched, single)
    for _ in range(4):
        q = data.draw(queries(scene, index))
        # both plans: a non-spatial filter generates candidates, or the R-tree always does
        index_mod._SPATIAL_FIRST = data.draw(st.sampled_from([20_000, -1]))
        try:
            check_query(scene, index, q)
        finally:
            index_mod._SPATIAL_FIRST = 20_000
        if q.polygon is not None:  # the spatial filter alone, too
            alone = Query(polygon=q.polygon, fully_inside=q.fully_inside).validate()
            hits = check_query(scene, index, alone)
            event(f"polygon alone fully_inside={q.fully_inside} hits={min(hits, 2)}")


def same_record(a: DatumRecord, b: DatumRecord) -> bool:
    def arr(x: np.ndarray | None, y: np.ndarray | None) -> bool:
        return (x is None and y is None) or (
            x is not None and y is not None and np.array_equal(x, y, equal_nan=True))

    return ((a.uuid, a.project, a.kind, a.stamp_ns, a.frame_id, a.labels, a.intrinsics_uuid,
             a.has_tf) == (b.uuid, b.project, b.kind, b.stamp_ns, b.frame_id, b.labels,
                           b.intrinsics_uuid, b.has_tf)
            and arr(a.extent, b.extent) and arr(a.aabb, b.aabb)
            and arr(a.sensor_position, b.sensor_position))


def check_query(scene: Scene, index: ProjectIndex, q: Query) -> int:
    exp = oracle(scene, index, q)
    full = [r.uuid for r in index.query(Query(**{**_fields(q), "max_results": 0}))]
    event(f"results={min(len(full), 3)} unstable={bool(exp.unstable)}")
    assert [u for u in full if u not in exp.unstable] == exp.ids
    got = [r.uuid for r in index.query(q)]
    assert got == (full[: q.max_results] if q.max_results else full)
    if q.polygon is not None or q.sensor_polygon is not None:
        assert not set(got) & set(index.missing_tf)
    check_work_bound(index, q, got)
    return len(exp.ids)


UNBOUNDED = WorkBound(1 << 62, 1 << 62, 1 << 62)


def check_work_bound(index: ProjectIndex, q: Query, got: list[str]) -> None:
    """Catalog.query_within answers like query when the work is within its limit, and
    nothing (None) when a bound exceeds it; the bounds hold (results, tree candidates)."""
    vq = q.validate()
    cat = Catalog()
    cat.add(index.project, index)
    if q.sensor_polygon is not None:
        index._sensor_tree()  # planning would build it: query_within declines first
    unbounded = cat.query_within(vq, UNBOUNDED)
    assert unbounded is not None and [r.uuid for r in unbounded] == got
    plan = index._plan(vq, index.planning_rows(vq) or 0)
    assert plan is not None
    work = index._work(plan, UNBOUNDED)
    assert len(got) <= work.results
    if plan.gen is not None and plan.gen.bound is not None:
        assert plan.gen.produce().size <= plan.gen.bound(UNBOUNDED.rows)[1]
    at_bound = cat.query_within(vq, work)
    assert at_bound is not None and [r.uuid for r in at_bound] == got
    for tighter in (WorkBound(work.rows - 1, work.exact, work.results),
                    WorkBound(work.rows, work.exact - 1, work.results),
                    WorkBound(work.rows, work.exact, work.results - 1)):
        if min(tighter.rows, tighter.exact, tighter.results) >= 0:
            assert cat.query_within(vq, tighter) is None
            # planned again (as in a worker thread), from the leaves the refused bound found
            assert [r.uuid for r in cat.query(vq)] == got


def _fields(q: Query) -> dict[str, object]:
    return {f: getattr(q, f) for f in Query.__dataclass_fields__}


# ---------------------------------------------------------------- fixed cases
def _fixed_scene() -> Scene:
    lk = [
        Link("map", "odom", True, [0], [(0.0, 0.0, 0.0)], [(0.0, 0.0, 0.0, 1.0)]),
        Link("odom", "base_link", False, [100 * MS, 200 * MS],
             [(0.0, 0.0, 0.0), (10.0, 0.0, 0.0)], [(0.0, 0.0, 0.0, 1.0)] * 2),
        Link("base_link", "lidar", True, [0], [(0.0, 0.0, 0.0)], [(0.0, 0.0, 0.0, 1.0)]),
    ]
    data = [
        Datum(str(uuid_mod.UUID(int=i + 1)), DataKind.POINTCLOUD, s, "lidar",
              bbox=(-0.5, -0.5, 0.0, 0.5, 0.5, 1.0), labels=labels)
        for i, (s, labels) in enumerate([
            (100 * MS, [("det", "car", "")]),
            (150 * MS, [("det", "tree", ""), ("seg", "car", str(uuid_mod.UUID(int=99)))]),
            (200 * MS, []),
            (250 * MS, [("det", "car", "")]),  # after the last tf sample: missing tf
        ])
    ]
    return Scene(str(uuid_mod.UUID(int=1000)), lk, [], data)


def test_interpolated_extent_and_exact_bounds() -> None:
    scene = _fixed_scene()
    index = ProjectIndex.build(scene.summary())
    u = [d.uuid for d in scene.data]
    assert index.missing_tf == [u[3]]
    rec = index.get(u[1])
    assert rec is not None and rec.aabb is not None
    assert np.allclose(rec.aabb, [4.5, -0.5, 0.0, 5.5, 0.5, 1.0])  # halfway: x = 5
    square = Polygon(((4.8, -1.0), (6.0, -1.0), (6.0, 1.0), (4.8, 1.0)), 0.0, 1.0)
    assert [r.uuid for r in index.query(Query(polygon=square))] == [u[1]]
    assert [r.uuid for r in index.query(Query(polygon=square, fully_inside=True))] == []
    tight = Polygon(((4.5, -0.5), (5.5, -0.5), (5.5, 0.5), (4.5, 0.5)), 0.0, 1.0)
    assert [r.uuid for r in index.query(Query(polygon=tight, fully_inside=True))] == [u[1]]
    iv = Query(intervals=(TimeInterval(150 * MS, 250 * MS),), sort_by_time=True)
    assert [r.uuid for r in index.query(iv)] == [u[1], u[2], u[3]]  # both bounds inclusive
    two = Query(intervals=(TimeInterval(100 * MS, 100 * MS), TimeInterval(250 * MS, 300 * MS)))
    assert [r.uuid for r in index.query(two)] == [u[0], u[3]]
    car_any = Query(labels=(LabelFilter("", "car"),))
    assert [r.uuid for r in index.query(car_any)] == [u[0], u[1], u[3]]
    car_det = Query(labels=(LabelFilter("det", "car"), LabelFilter("det", "tree")),
                    must_have_all_labels=True)
    assert [r.uuid for r in index.query(car_det)] == []
    both = Query(labels=(LabelFilter("seg", "car"), LabelFilter("det", "tree")),
                 must_have_all_labels=True)
    assert [r.uuid for r in index.query(both)] == [u[1]]
    inst = Query(instance_uuids=(str(uuid_mod.UUID(int=99)),))
    assert [r.uuid for r in index.query(inst)] == [u[1]]
    latest = Query(sort_by_time=True, max_results=2)
    assert [r.uuid for r in index.query(latest)] == [u[0], u[1]]
    st_ = index.stats()
    assert st_.pointcloud_count == 4 and st_.missing_tf_count == 1
    assert st_.time_range == (100 * MS, 250 * MS)
    assert st_.categories == {"det": {"car", "tree"}, "seg": {"car"}}
    assert st_.bbox is not None and np.allclose(st_.bbox, [-0.5, -0.5, 0, 10.5, 0.5, 1])


def test_added_labels_are_queryable_at_once() -> None:
    scene = _fixed_scene()
    index = ProjectIndex.build(scene.summary())
    u = scene.data[2].uuid
    q = Query(labels=(LabelFilter("manual", "bicycle"),))
    assert index.query(q) == []
    inst = str(uuid_mod.UUID(int=5))
    index.add_labels(u, [Label("manual", "bicycle", instance_uuid=inst)])
    assert [r.uuid for r in index.query(q)] == [u]
    assert [r.uuid for r in index.query(Query(instance_uuids=(inst,)))] == [u]
    rec = index.get(u)
    assert rec is not None and [lb.name for lb in rec.labels] == ["bicycle"]
    assert index.stats().categories["manual"] == {"bicycle"}
    with pytest.raises(NotFound):
        index.add_labels(str(uuid_mod.UUID(int=12345)), [Label("manual", "x")])


def test_catalog_merges_projects_in_order_and_rejects_unknown_ones() -> None:
    a = _fixed_scene()
    b = _fixed_scene()
    b.project = str(uuid_mod.UUID(int=2000))
    for i, d in enumerate(b.data):
        d.uuid = str(uuid_mod.UUID(int=500 + i))
        d.stamp += 1
    cat = Catalog()
    cat.add(a.project, ProjectIndex.build(a.summary()))
    cat.add(b.project, ProjectIndex.build(b.summary()))
    got = cat.query(Query(sort_by_time=True, max_results=5))
    assert [(r.stamp_ns, r.project) for r in got] == [
        (100 * MS, a.project), (100 * MS + 1, b.project), (150 * MS, a.project),
        (150 * MS + 1, b.project), (200 * MS, a.project),
    ]
    by_uuid = cat.query(Query())
    assert [r.uuid for r in by_uuid] == sorted(r.uuid for r in by_uuid) and len(by_uuid) == 8
    only_b = cat.query(Query(projects=(b.project.upper(),)))
    assert {r.project for r in only_b} == {b.project}
    with pytest.raises(NotFound, match="unknown project"):
        cat.query(Query(projects=(str(uuid_mod.UUID(int=3)),)))
    with pytest.raises(InvalidArgument):
        cat.query(Query(intervals=(TimeInterval(5, 4),)))


def test_images_without_intrinsics_have_no_extent_but_a_sensor_position() -> None:
    scene = _fixed_scene()
    summary = scene.summary()
    images = np.zeros(1, dtype=layout.SUMMARY_IMAGE_DTYPE)
    uid = str(uuid_mod.UUID(int=77))
    images[0] = (uid.encode(), 0, 150 * MS, "lidar", b"", 480, 640, "rgb8")
    summary.images = images
    index = ProjectIndex.build(summary)
    assert index.no_extent == [uid]
    rec = index.get(uid)
    assert rec is not None and rec.extent is None and rec.sensor_position is not None
    big = Polygon(((-100.0, -100.0), (100.0, -100.0), (100.0, 100.0), (-100.0, 100.0)),
                  -100.0, 200.0)
    assert uid not in {r.uuid for r in index.query(Query(polygon=big))}
    assert uid in {r.uuid for r in index.query(Query(sensor_polygon=big))}
    assert uid in {r.uuid for r in index.query(Query(kind=DataKind.IMAGE))}


def test_image_referring_to_absent_intrinsics_has_no_extent() -> None:
    summary = _fixed_scene().summary()
    intr = np.zeros(1, dtype=layout.SUMMARY_INTRINSICS_DTYPE)
    known = str(uuid_mod.UUID(int=4242))
    intr[0] = (known.encode(), "cam", 480, 640, [500.0, 0, 320, 0, 500, 240, 0, 0, 1], 5.0)
    images = np.zeros(2, dtype=layout.SUMMARY_IMAGE_DTYPE)
    good, bad = str(uuid_mod.UUID(int=81)), str(uuid_mod.UUID(int=82))
    images[0] = (good.encode(), 0, 150 * MS, "lidar", known.encode(), 0, 0, "jpeg")  # size 0
    images[1] = (bad.encode(), 0, 150 * MS, "lidar", str(uuid_mod.UUID(int=1)).encode(), 480,
                 640, "rgb8")
    summary.images, summary.intrinsics = images, intr
    index = ProjectIndex.build(summary)
    assert index.no_extent == [bad]
    rec = index.get(good)
    assert rec is not None and rec.intrinsics_uuid == known and rec.extent is not None
    assert np.isclose(rec.extent[:, 2].max() - rec.extent[:, 2].min(), 5.0)  # far plane
    bad_rec = index.get(bad)
    assert bad_rec is not None and bad_rec.intrinsics_uuid == "" and bad_rec.extent is None


def test_uuid_sort_and_dedup_equal_numpy_unique() -> None:
    rng = np.random.default_rng(5)
    random_ids = [str(uuid_mod.UUID(bytes=rng.bytes(16))) for _ in range(300)]
    cases = {
        "distinct high words": random_ids,
        "duplicates": random_ids + random_ids[:40],
        "equal high words": [str(uuid_mod.UUID(int=k)) for k in rng.permutation(300)] * 2,
        "not canonical": [u.upper() for u in random_ids[:50]] + ["short", "x" * 36],
    }
    for what, ids in cases.items():
        arr = np.asarray([u.encode() for u in ids], dtype=layout.UUID_DTYPE)
        order, key = index_mod._first_sorted(arr)
        assert order.tolist() == np.unique(arr, return_index=True)[1].tolist(), what
        assert (key is not None) == (what == "distinct high words"), what
        if key is not None:  # the integer keys order like the strings
            assert bool(np.all(key[0][1:] > key[0][:-1]))


def test_uuids_from_integer_keys_equal_the_strings() -> None:
    """With canonical uuids the index keeps only their integer keys: the strings it makes
    from them (all rows, some rows, records) and its uuid lookups equal those of the
    strings themselves."""
    rng = np.random.default_rng(8)
    ids = [str(uuid_mod.UUID(bytes=rng.bytes(16))) for _ in range(500)]
    arr = np.asarray([u.encode() for u in ids], dtype=layout.UUID_DTYPE)
    key = index_mod._uuid_key(arr)
    assert key is not None
    assert index_mod._uuid_strings(*key).tolist() == arr.tolist()
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
    from bench_index import synthetic_summary

    summary = synthetic_summary(400, rng)[0]
    ix = ProjectIndex.build(summary, "map")
    assert ix._ukey is not None and ix._uuids is None  # keys only
    given = np.concatenate([np.asarray(summary.images["uuid"]),
                            np.asarray(summary.pointclouds["uuid"])]).astype(layout.UUID_DTYPE)
    rows = rng.choice(ix.n, 50, replace=False)
    assert [r.uuid for r in ix.records(rows)] == [
        bytes(u).decode() for u in np.unique(given)[rows]]
    assert ix.record(int(rows[0])).uuid == np.unique(given)[rows[0]].decode()
    probes = [u.decode() for u in given[:20].tolist()]
    probes += [probes[0].upper(), probes[1] + "x", probes[2][:-1], "not-a-uuid", ""]
    want = [int(np.searchsorted(np.unique(given), p.encode()[:36]))
            if p.encode()[:36] in set(given.tolist()) else None for p in probes]
    assert [ix.row_of(p) for p in probes] == want  # S36 semantics: longer ones truncated
    assert ix._rows_of_uuids(probes).tolist() == sorted({w for w in want if w is not None})
    assert ix.uuids.tolist() == np.unique(given).tolist()  # all of them, made on demand
