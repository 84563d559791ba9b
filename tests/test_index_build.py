"""ProjectIndex.build's extents against a per-datum reference, on real and synthetic tf.

The build transforms every datum's local extent with the tf at its stamp in batches (one
frame at a time, static edges composed once, boxes of transformed boxes without their
corners) and keeps only each datum's axis-aligned box and sensor origin; the extents
themselves are made again for the rows a query tests or returns. Checked here, datum by
datum, against a reference written apart from ``server.tf`` (scalar quaternions, 4x4
matrices, one datum at a time):

* the real tf of ``plotjuggler_tilt_laser.bag`` (imported with ``sensorvault import``: two
  moving links in a chain) under added static edges (one of them an exact identity), with
  data at sample stamps, between samples, outside the tf's range and in a frame without tf;
* the synthetic robot recording of ``scripts/bench_index.py`` (moving base, static mounts).

Also: the box kept for the R-tree is exactly the min/max of the extent a record carries, a
batch of stamps gives bit-identical poses for any subset, and polygon queries equal a
brute-force exact test of every datum's reference extent.
"""

from __future__ import annotations

import math
import subprocess
import sys
import uuid as uuid_mod
from pathlib import Path

import numpy as np
import pytest

from recorder import layout
from recorder.h5reader import ProjectReader
from recorder.model import ProjectInfo, Summary, TransformSeries
from server import boxtree, geometry
from server import index as index_mod
from server.index import ProjectIndex
from server.query import DataKind, LabelFilter, Polygon, Query, TimeInterval
from server.tf import TfTree
from tests.testdata import TILT

S = 1_000_000_000
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
from bench_index import star, synthetic_summary  # noqa: E402  (the benchmark's recording)


# ---------------------------------------------------------------- scalar reference
def _quat_matrix(q: np.ndarray) -> np.ndarray:
    x, y, z, w = (float(v) for v in q / math.sqrt(float(np.dot(q, q))))
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def _slerp(a: np.ndarray, b: np.ndarray, f: float) -> np.ndarray:
    d = float(np.dot(a, b))
    if d < 0:
        b, d = -b, -d
    if d > 0.9995:
        q = a + f * (b - a)
    else:
        th = math.acos(min(1.0, d))
        q = (math.sin((1 - f) * th) * a + math.sin(f * th) * b) / math.sin(th)
    return np.asarray(q / math.sqrt(float(np.dot(q, q))))


def _edge_matrix(s: TransformSeries, stamp: int) -> np.ndarray | None:
    st = np.asarray(s.stamps_ns, dtype=np.int64)
    tr = np.asarray(s.translations, dtype=np.float64).reshape(-1, 3)
    rot = np.asarray(s.rotations, dtype=np.float64).reshape(-1, 4)
    m = np.eye(4)
    if s.static:
        m[:3, :3], m[:3, 3] = _quat_matrix(rot[-1]), tr[-1]
        return m
    if stamp < st[0] or stamp > st[-1]:
        return None
    j = int(np.searchsorted(st, stamp, side="right")) - 1
    if st[j] == stamp or j == st.size - 1:
        m[:3, :3], m[:3, 3] = _quat_matrix(rot[j]), tr[j]
        return m
    f = (stamp - int(st[j])) / (int(st[j + 1]) - int(st[j]))
    m[:3, :3] = _quat_matrix(_slerp(rot[j], rot[j + 1], f))
    m[:3, 3] = tr[j] + f * (tr[j + 1] - tr[j])
    return m


def reference_pose(tf: TfTree, frame: str, stamp: int) -> np.ndarray | None:
    """project frame <- frame at stamp, one edge matrix at a time; None without tf."""
    chain = tf.chain(frame)
    if chain is None:
        return None
    m, cur = np.eye(4), layout.normalize_frame(frame)
    for s in chain:
        e = _edge_matrix(s, stamp)
        if e is None:
            return None
        if layout.normalize_frame(s.child) == cur:
            m, cur = e @ m, layout.normalize_frame(s.parent)
        else:
            m, cur = np.linalg.inv(e) @ m, layout.normalize_frame(s.child)
    return m


def reference_extents(ix: ProjectIndex, summary: Summary) -> list[np.ndarray | None]:
    """Per row: the world extent from the summary's own columns, or None."""
    intr = {bytes(r["uuid"]): r for r in summary.intrinsics}
    local: dict[bytes, tuple[str, np.ndarray | None]] = {}
    for r in summary.images:
        ir = intr.get(bytes(r["intrinsics_uuid"]))
        pyr = None
        if ir is not None:
            w = float(r["width"]) or float(ir["width"])
            h = float(r["height"]) or float(ir["height"])
            pyr = geometry.view_pyramid(np.asarray(ir["intrinsic_matrix"]), w, h,
                                        float(ir["max_viewing_distance"]))
        local[bytes(r["uuid"])] = (str(r["frame_id"]), pyr)
    for r in summary.pointclouds:
        bb = np.asarray(r["boundingbox"], dtype=np.float64)
        ok = bool(np.all(np.isfinite(bb)) and np.all(bb[:3] <= bb[3:]))
        local[bytes(r["uuid"])] = (str(r["frame_id"]), geometry.box_corners(bb) if ok else None)
    out: list[np.ndarray | None] = []
    for row in range(ix.n):
        frame, ext = local[bytes(ix.uuids[row])]
        m = reference_pose(ix.tf, frame, int(ix.stamp[row]))
        out.append(None if m is None or ext is None else geometry.apply(m, ext))
    return out


# ---------------------------------------------------------------- scenes
def _uuids(rng: np.random.Generator, n: int) -> np.ndarray:
    return np.array([str(uuid_mod.UUID(int=int(v))).encode()
                     for v in rng.integers(0, 2**62, size=n)], dtype=layout.UUID_DTYPE)


@pytest.fixture(scope="module")
def tilt_summary(tmp_path_factory: pytest.TempPathFactory) -> Summary:
    """The tilt bag's real tf (tilt_base -> tilt_axis -> camera / laser, all moving) under
    map -> odom (identity) -> tilt_base (static), with images and clouds on its frames."""
    out = tmp_path_factory.mktemp("tilt")
    proc = subprocess.run([sys.executable, "-m", "recorder.cli", "import", str(TILT),
                           "--out", str(out)], capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr
    with ProjectReader(next(out.glob("*.h5"))) as reader:
        real = reader.index_tables().transforms
    assert {(t.parent, t.child) for t in real} >= {("tilt_base", "tilt_axis"),
                                                    ("tilt_axis", "laser")}
    ident = np.array([[0.0, 0.0, 0.0, 1.0]])
    tfs = [*real,
           TransformSeries("map", "odom", True, np.zeros(1, np.int64), np.zeros((1, 3)), ident),
           TransformSeries("odom", "tilt_base", True, np.zeros(1, np.int64),
                           np.array([[3.0, -2.0, 0.5]]), np.array([[0.0, 0.0, 0.38268343,
                                                                    0.92387953]]))]
    stamps_all = np.concatenate([np.asarray(t.stamps_ns) for t in real])
    lo, hi = int(stamps_all.min()), int(stamps_all.max())
    rng = np.random.default_rng(5)
    n_img, n_pc = 300, 300
    laser = next(t for t in real if t.child == "laser")
    stamps = np.concatenate([
        rng.integers(lo, hi, size=n_img + n_pc - 40),
        np.asarray(laser.stamps_ns)[rng.integers(0, laser.stamps_ns.size, 30)],  # at samples
        [lo - 1, lo - S, hi + 1, hi + S, lo, hi, 0, 2**62, lo + 5, hi - 5],  # range edges
    ]).astype(np.int64)
    rng.shuffle(stamps)
    ids = _uuids(rng, n_img + n_pc)
    intr = np.zeros(2, dtype=layout.SUMMARY_INTRINSICS_DTYPE)
    intr_ids = _uuids(rng, 2)
    for i in range(2):
        intr[i] = (intr_ids[i], "camera", 48, 64, [40.0 + i, 0, 32, 0, 41, 24, 0, 0, 1],
                   8.0 + i)
    images = np.zeros(n_img, dtype=layout.SUMMARY_IMAGE_DTYPE)
    images["uuid"] = ids[:n_img]
    st = stamps[:n_img]
    images["stamp_seconds"], images["stamp_nanos"] = st // S, st % S
    images["frame_id"] = rng.choice(np.array(["camera", "/camera", "tilt_axis", "nowhere"],
                                             dtype=object), size=n_img)
    images["intrinsics_uuid"] = np.where(rng.random(n_img) < 0.9, intr_ids[rng.integers(0, 2,
                                         n_img)], _uuids(rng, n_img))  # some unknown K
    images["height"], images["width"] = 48, np.where(rng.random(n_img) < 0.5, 64, 0)
    clouds = np.zeros(n_pc, dtype=layout.SUMMARY_POINTCLOUD_DTYPE)
    clouds["uuid"] = ids[n_img:]
    st = stamps[n_img:]
    clouds["stamp_seconds"], clouds["stamp_nanos"] = st // S, st % S
    clouds["frame_id"] = rng.choice(np.array(["laser", "tilt_axis", "tilt_base", "nowhere"],
                                             dtype=object), size=n_pc)
    lo3 = rng.uniform(-5, 1, size=(n_pc, 3))
    bb = np.hstack([lo3, lo3 + rng.uniform(0, 6, size=(n_pc, 3))])
    bb[:5] = np.nan  # no extent, but a sensor position
    clouds["boundingbox"] = bb.astype(np.float32)
    info = ProjectInfo(str(uuid_mod.UUID(int=7)), "tilt", "map")
    empty = np.zeros(0, dtype=layout.SUMMARY_LABEL_DTYPE)
    return Summary(info, images, clouds, intr, empty, tfs, True)


def _synthetic() -> Summary:
    return synthetic_summary(3000, np.random.default_rng(3))[0]


def _check_against_reference(summary: Summary) -> ProjectIndex:
    ix = ProjectIndex.build(summary, summary.info.frame_id)
    ref = reference_extents(ix, summary)
    records = ix.records(np.arange(ix.n))
    for row, (rec, want) in enumerate(zip(records, ref, strict=True)):
        frame = ix.frame_names[int(ix.frame_code[row])]
        pose = reference_pose(ix.tf, frame, rec.stamp_ns)
        assert rec.has_tf == (pose is not None), (rec.uuid, frame, rec.stamp_ns)
        if pose is None:
            assert rec.sensor_position is None and rec.extent is None
            continue
        assert rec.sensor_position is not None
        assert np.allclose(rec.sensor_position, pose[:3, 3], rtol=0, atol=1e-9)
        if want is None:
            assert rec.extent is None and rec.aabb is None
            continue
        assert rec.extent is not None and rec.aabb is not None
        assert np.allclose(rec.extent, want, rtol=1e-12, atol=1e-9)
        # the R-tree's box is exactly the box of the extent the query tests and returns
        assert rec.aabb.tolist() == [*rec.extent.min(axis=0), *rec.extent.max(axis=0)]
        single = ix.record(row)
        assert single.extent is not None and np.array_equal(single.extent, rec.extent)
    assert ix.missing_tf == sorted(r.uuid for r, w in zip(records, ref, strict=True)
                                   if not r.has_tf)
    assert ix.no_extent == sorted(r.uuid for r, w in zip(records, ref, strict=True)
                                  if r.has_tf and w is None)
    return ix


def _brute_polygon(ix: ProjectIndex, ref: list[np.ndarray | None], poly: Polygon) -> list[int]:
    out = []
    for row, ext in enumerate(ref):
        if ext is None:
            continue
        kind = "pyramid" if ext.shape[0] == 5 else "box"
        if geometry.solids_intersect_prism(ext[None], poly, kind)[0]:
            out.append(row)
    return out


def test_tilt_bag_tf_extents_equal_the_reference(tilt_summary: Summary) -> None:
    ix = _check_against_reference(tilt_summary)
    assert 0 < len(ix.missing_tf) < ix.n  # both kinds are present
    assert ix.no_extent  # NaN boxes and unknown intrinsics


def test_synthetic_recording_extents_equal_the_reference() -> None:
    _check_against_reference(_synthetic())


def test_polygon_queries_equal_brute_force_on_the_reference(tilt_summary: Summary) -> None:
    ix = ProjectIndex.build(tilt_summary, "map")
    ref = reference_extents(ix, tilt_summary)
    centres = np.array([(e.min(axis=0) + e.max(axis=0)) / 2 for e in ref if e is not None])
    rng = np.random.default_rng(11)
    hits = 0
    for _ in range(40):
        cx, cy = centres[int(rng.integers(0, len(centres)))][:2]
        shape = star(rng, float(cx), float(cy), float(rng.uniform(0.5, 4.0)))  # non-convex
        poly = Polygon(shape.vertices, float(rng.uniform(-3, 1)),
                       float(rng.uniform(0, 4))).validate()
        got = ix.query_rows(Query(polygon=poly).validate()).tolist()
        assert got == _brute_polygon(ix, ref, poly)
        hits += len(got)
    assert hits > 0


def test_pose_batches_are_bit_identical_for_any_subset(tilt_summary: Summary) -> None:
    tf = TfTree(tilt_summary.transforms, "map")
    stamps = layout.summary_stamps_ns(tilt_summary.pointclouds)
    for frame in ("laser", "camera", "tilt_base", "odom"):
        r, t, ok = tf.pose_at(frame, stamps)
        rb, tb = np.broadcast_to(r, (stamps.size, 3, 3)), np.broadcast_to(t, (stamps.size, 3))
        sub = np.random.default_rng(1).permutation(stamps.size)[:37]
        r2, t2, ok2 = tf.pose_at(frame, stamps[sub])
        n2 = sub.size
        assert np.array_equal(ok2, ok[sub])
        assert np.array_equal(np.broadcast_to(r2, (n2, 3, 3))[ok2], rb[sub][ok2])
        assert np.array_equal(np.broadcast_to(t2, (n2, 3))[ok2], tb[sub][ok2])
        rr, tt, okr = tf.rt_at(frame, stamps)  # per-row arrays of the same values
        assert rr.shape == (stamps.size, 3, 3) and np.array_equal(rr[okr], rb[ok])
        assert np.array_equal(tt[okr], tb[ok])
    r, t, ok = tf.pose_at("tilt_base", stamps)
    assert r.shape == (3, 3) and ok.all()  # a static chain: one pose for every stamp
    r[0, 0] = 99.0  # the caller's copy: the tree's cached matrices are untouched
    assert tf.pose_at("tilt_base", stamps[:1])[0][0, 0] != 99.0


# ---------------------------------------------------------------- plans vs brute force
def _brute_rows(ix: ProjectIndex, q: Query) -> np.ndarray:
    """Every row tested against every filter (no tree, no candidate generation)."""
    m = np.ones(ix.n, dtype=bool)
    if q.kind is not None:
        m &= ix.kind == index_mod.KIND_CODE[q.kind]
    if q.intervals:
        t = np.zeros(ix.n, dtype=bool)
        for iv in q.intervals:
            t |= (ix.stamp >= iv.start_ns) & (ix.stamp <= iv.end_ns)
        m &= t
    if q.labels:
        lab_row = np.repeat(np.arange(ix.n), np.diff(ix._lab_off))
        per = []
        for lf in q.labels:
            hit = np.zeros(ix.n, dtype=bool)
            for k, (c, nm) in enumerate(zip(ix._lab_cat.tolist(), ix._lab_name.tolist(),
                                            strict=True)):
                if ix._name_names[nm] == lf.name and lf.category in ("", ix._cat_names[c]):
                    hit[lab_row[k]] = True
            per.append(hit)
        m &= np.logical_and.reduce(per) if q.must_have_all_labels else np.logical_or.reduce(per)
    if q.polygon is not None:
        m &= ix.has_extent
        rows = np.flatnonzero(m)
        keep = np.zeros(rows.size, dtype=bool)
        for code, kind, arr in ((layout.SUMMARY_KIND_IMAGE, "pyramid", ix.pyramids),
                                (layout.SUMMARY_KIND_POINTCLOUD, "box", ix.boxes)):
            sel = np.flatnonzero(ix.kind[rows] == code)
            if sel.size:
                keep[sel] = geometry.solids_intersect_prism(arr[ix.kidx[rows[sel]]], q.polygon,
                                                            kind)
        m[:] = False
        m[rows[keep]] = True
    rows = np.flatnonzero(m)
    if q.sort_by_time:
        rows = rows[np.lexsort((rows, ix.stamp[rows]))]
    return rows[: q.max_results] if q.max_results else rows


@pytest.mark.parametrize("spatial_first", [20_000, -1, 10**9])
def test_combined_queries_equal_brute_force_under_every_plan(spatial_first: int) -> None:
    """Polygon + intervals (+ labels, kind, limits) over more data than one stamp group of
    the R-tree, with each plan: the tree with stamp spans generating candidates, or a
    non-spatial filter generating them and the tree's box test checking them."""
    summary, duration = synthetic_summary(3 * boxtree.GROUP + 5000, np.random.default_rng(7))
    ix = ProjectIndex.build(summary, "map")
    assert ix._rt.has_stamps
    rng = np.random.default_rng(spatial_first % 1000)
    base = summary.transforms[1]
    names = np.asarray(summary.labels["label"], dtype=object)
    cats = np.asarray(summary.labels["category"], dtype=object)
    old = index_mod._SPATIAL_FIRST
    index_mod._SPATIAL_FIRST = spatial_first
    try:
        hits = 0
        for _ in range(25):
            k = int(rng.integers(0, base.stamps_ns.size))
            poly = star(rng, float(base.translations[k, 0]), float(base.translations[k, 1]),
                        float(rng.uniform(10, 80)))
            ivs = []
            for _ in range(int(rng.integers(1, 4))):
                a = int(rng.uniform(-60, duration) * S)
                ivs.append(TimeInterval(a, a + int(rng.uniform(0, 1200) * S)))
            labels = tuple(LabelFilter(str(cats[j]) if rng.random() < 0.7 else "",
                                       str(names[j]))
                           for j in rng.integers(0, names.size, int(rng.integers(0, 3))))
            q = Query(polygon=poly, intervals=tuple(ivs), labels=labels,
                      must_have_all_labels=bool(rng.random() < 0.3),
                      kind=[None, DataKind.IMAGE, DataKind.POINTCLOUD][int(rng.integers(0, 3))],
                      max_results=int(rng.choice([0, 0, 5])),
                      sort_by_time=bool(rng.random() < 0.5)).validate()
            want = _brute_rows(ix, q)
            assert np.array_equal(ix.query_rows(q), want), q
            hits += want.size
        assert hits > 0  # the queries do find data
    finally:
        index_mod._SPATIAL_FIRST = old


def test_records_of_many_rows_equal_single_records() -> None:
    """records() gathers the label columns of all rows at once; each record equals the
    one record() builds alone, labels added after the build included."""
    from recorder.model import Label

    ix = ProjectIndex.build(_synthetic(), "map")
    rng = np.random.default_rng(11)
    rows = rng.choice(ix.n, 300, replace=False)
    extra = Label(category="added", name="late", instance_uuid="", confidence=0.5)
    ix.add_labels(ix.uuids[rows[3]].decode(), [extra])
    many = ix.records(rows)
    assert sum(len(r.labels) for r in many) > len(rows)  # rows with several labels
    assert extra in many[3].labels
    for rec, row in zip(many, rows.tolist(), strict=True):
        one = ix.record(row)
        assert (rec.uuid, rec.kind, rec.stamp_ns, rec.frame_id, rec.labels,
                rec.intrinsics_uuid, rec.has_tf) == (one.uuid, one.kind, one.stamp_ns,
                                                     one.frame_id, one.labels,
                                                     one.intrinsics_uuid, one.has_tf)
        for a, b in ((rec.extent, one.extent), (rec.aabb, one.aabb),
                     (rec.sensor_position, one.sensor_position)):
            assert (a is None) == (b is None) and (a is None or np.array_equal(a, b))
    assert ix.records(np.zeros(0, dtype=np.int64)) == []


def test_release_tables_builds_the_same_index_and_lets_the_tables_go(tmp_path: Path) -> None:
    """The loader's build (``release_tables``) from a dictionary-coded file equals the plain
    build of the same file, and leaves the summary's tables empty and its codes dropped."""
    from bench_server import summary_only_file

    from server.loader import read_summary

    path = summary_only_file(tmp_path, _synthetic())
    kept, freed = read_summary(path), read_summary(path)
    assert freed.coded  # the codes of the coded string columns (views of the tables)
    a = ProjectIndex.build(kept, kept.info.frame_id)
    b = ProjectIndex.build(freed, freed.info.frame_id, release_tables=True)
    assert len(kept.images) + len(kept.pointclouds) == 3000 and len(kept.labels) > 0
    assert (len(freed.images), len(freed.pointclouds), len(freed.intrinsics),
            len(freed.labels), freed.coded) == (0, 0, 0, 0, {})
    for name in ("uuids", "kind", "stamp", "frame_code", "intr_code", "kidx", "aabb",
                 "sensor", "has_tf", "has_extent", "_quat", "_lab_off", "_lab_cat",
                 "_lab_name", "_lab_inst", "_lab_conf", "_t_order"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert (a.frame_names, a.intr_names, a._inst_names) == (b.frame_names, b.intr_names,
                                                             b._inst_names)
    rng = np.random.default_rng(2)
    base = kept.transforms[1]
    for k in rng.integers(0, base.stamps_ns.size, 10).tolist():
        poly = star(rng, float(base.translations[k, 0]), float(base.translations[k, 1]), 60.0)
        q = Query(polygon=poly, labels=(LabelFilter("", "class000"),)).validate()
        assert np.array_equal(a.query_rows(q), b.query_rows(q))
    rows = np.arange(0, a.n, 7)
    assert [r.labels for r in a.records(rows)] == [r.labels for r in b.records(rows)]
