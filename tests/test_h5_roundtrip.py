"""ProjectWriter -> ProjectReader round trips of every record type, labels, summary tables."""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import uuid
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest
from seerep_fixture import CLOUD, IMAGE_1, IMAGE_2, INTRINSICS, write_seerep_file

from recorder import h5writer
from recorder import layout as L
from recorder.errors import LayoutError, WriterError
from recorder.h5reader import ProjectReader
from recorder.h5summary import read_table
from recorder.h5writer import ProjectWriter, add_labels_to_file
from recorder.model import (
    CameraIntrinsics,
    Header,
    Image,
    Label,
    PointCloud,
    PointField,
    Transform,
)

T0 = 1_700_000_000 * 10**9


def new_path(tmp_path: Path) -> tuple[Path, str]:
    pid = str(uuid.uuid4())
    return tmp_path / f"{pid}.h5", pid


def make_writer(tmp_path: Path, **kw: Any) -> ProjectWriter:
    """A writer of SEEREP's layout only (the packed small-image store: test_h5_packed.py)."""
    path, pid = new_path(tmp_path)
    kw.setdefault("pack_below", 0)
    return ProjectWriter(path, project_uuid=pid, name="proj", frame_id="/map", **kw)


def intrinsics(frame: str = "cam") -> CameraIntrinsics:
    return CameraIntrinsics(
        uuid=str(uuid.uuid4()),
        header=Header(T0 + 123, f"/{frame}", seq=4),
        height=480,
        width=640,
        distortion_model="rational_polynomial",
        distortion=np.arange(8, dtype=np.float64) / 10,
        k=np.array([500.0, 0, 320, 0, 501, 240, 0, 0, 1]),
        r=np.eye(3).reshape(-1),
        p=np.arange(12, dtype=np.float64),
        binning_x=1,
        binning_y=2,
        roi_x_offset=3,
        roi_y_offset=4,
        roi_height=5,
        roi_width=6,
        roi_do_rectify=True,
        max_viewing_distance=42.5,
        estimated=True,
    )


def image(ci_uuid: str, i: int = 0, labels: list[Label] | None = None, **kw: Any) -> Image:
    data = (np.arange(2 * 9, dtype=np.uint16) * (i + 1) % 256).astype(np.uint8)
    fields: dict[str, Any] = {
        "uuid": str(uuid.uuid4()),
        "header": Header(T0 + i * 10**8 + 17, "/cam", seq=i),
        "height": 2,
        "width": 3,
        "encoding": "rgb8",
        "is_bigendian": False,
        "step": 9,
        "data": data,
        "camera_intrinsics_uuid": ci_uuid,
        "labels": labels or [],
    }
    fields.update(kw)
    return Image(**fields)


def cloud(i: int = 0, labels: list[Label] | None = None) -> PointCloud:
    pts = np.array([[1, 2, 3], [-1, 5, 0.5]], dtype=np.float32) * (i + 1)
    return PointCloud(
        uuid=str(uuid.uuid4()),
        header=Header(T0 + i * 10**8 + 9, "lidar", seq=i),
        height=1,
        width=2,
        fields=[PointField("x", 0, 7, 1), PointField("y", 4, 7, 1), PointField("z", 8, 7, 1)],
        is_bigendian=False,
        point_step=12,
        row_step=24,
        data=memoryview(pts.tobytes()),
        is_dense=True,
        boundingbox=np.concatenate([pts.min(0), pts.max(0)]),
        labels=labels or [],
    )


def same_labels(got: list[Label], want: list[Label]) -> None:
    assert len(got) == len(want)
    for g, w in zip(got, want, strict=True):
        assert (g.category, g.name, g.instance_uuid) == (w.category, w.name, w.instance_uuid)
        assert (g.id_datumaro, g.instance_id_datumaro) == (w.id_datumaro, w.instance_id_datumaro)
        if math.isnan(w.confidence):
            assert math.isnan(g.confidence)
        else:
            assert g.confidence == pytest.approx(w.confidence, rel=1e-6)


def assert_h5tools_read(path: Path) -> None:
    """Debian's libhdf5 1.10 tools must read the file (fails, never skips, when missing)."""
    for tool, flag in (("h5ls", "-r"), ("h5dump", "-H")):
        exe = shutil.which(tool)
        assert exe is not None, f"{tool} (hdf5-tools) must be installed"
        done = subprocess.run([exe, flag, str(path)], capture_output=True, timeout=60)
        assert done.returncode == 0, done.stderr


def rows(table: np.ndarray) -> list[tuple[Any, ...]]:
    """Table rows as sortable tuples (arrays to tuples, NaN to a marker)."""
    out = []
    for row in table.tolist():
        items = []
        for v in row:
            if isinstance(v, np.ndarray):
                v = tuple(v.tolist())
            if isinstance(v, float) and math.isnan(v):
                v = "NaN"
            items.append(v)
        out.append(tuple(items))
    return sorted(out, key=repr)


# ---------------------------------------------------------------- round trips
def test_every_type_round_trips(tmp_path: Path) -> None:
    ci = intrinsics()
    det = [
        Label("detections", "car", str(uuid.uuid4()), 0.75, 3, 8),
        Label("detections", "person", str(uuid.uuid4()), 0.5, 4, 9),
        Label("scene", "street"),
    ]
    img = image(ci.uuid, labels=det)
    jpeg = image(
        ci.uuid,
        i=1,
        encoding="rgb8",
        data=b"\xff\xd8\xff\xe0fakejpeg",
        compressed_format="jpeg",
    )
    pc = cloud(labels=[Label("ground", "grass", confidence=0.25)])
    w = make_writer(tmp_path, mission="mission-7", part=2)
    w.write_intrinsics(ci)
    w.write_image(img)
    w.write_image(jpeg)
    w.write_pointcloud(pc)
    assert w.messages_written == 4
    assert w.bytes_written == 18 + len(b"\xff\xd8\xff\xe0fakejpeg") + 24
    w.close({"/cam/image": {"received": 2, "written": 2, "dropped": 0}})
    assert w.file_size() > 0
    assert_h5tools_read(w.path)
    with ProjectReader(w.path) as r:
        info = r.info()
        assert (info.uuid, info.name, info.frame_id) == (w.project_uuid, "proj", "map")
        assert (info.mission, info.part, info.closed_cleanly) == ("mission-7", 2, True)
        assert info.stats == {"/cam/image": {"received": 2, "written": 2, "dropped": 0}}
        assert r.has_summary()
        assert r.image_uuids() == sorted([img.uuid, jpeg.uuid])

        got = r.read_image(img.uuid)
        assert got.header == Header(img.header.stamp_ns, "cam", 0)
        assert (got.height, got.width, got.step, got.encoding) == (2, 3, 9, "rgb8")
        assert got.is_bigendian is False
        assert got.camera_intrinsics_uuid == ci.uuid
        assert got.compressed_format == ""
        assert bytes(got.data) == bytes(np.asarray(img.data))
        same_labels(got.labels, det)
        assert len(r.read_image(img.uuid, with_data=False).data) == 0

        gj = r.read_image(jpeg.uuid)
        assert gj.compressed_format == "jpeg"
        assert bytes(gj.data) == b"\xff\xd8\xff\xe0fakejpeg"
        assert gj.labels == []

        gc = r.read_intrinsics(ci.uuid)
        assert gc.header == Header(T0 + 123, "cam", 4)
        assert (gc.height, gc.width, gc.distortion_model) == (480, 640, "rational_polynomial")
        for name in ("distortion", "k", "r", "p"):
            np.testing.assert_array_equal(getattr(gc, name), getattr(ci, name))
        assert (gc.binning_x, gc.binning_y) == (1, 2)
        assert (gc.roi_x_offset, gc.roi_y_offset, gc.roi_height, gc.roi_width) == (3, 4, 5, 6)
        assert gc.roi_do_rectify is True
        assert gc.max_viewing_distance == 42.5
        assert gc.estimated is True
        assert gc.content_key()[1:] == ci.content_key()[1:]  # frame id normalized

        gp = r.read_pointcloud(pc.uuid)
        assert gp.header == pc.header
        assert gp.fields == pc.fields
        assert (gp.point_step, gp.row_step, gp.height, gp.width) == (12, 24, 1, 2)
        assert gp.is_dense is True
        assert bytes(gp.data) == bytes(pc.data)
        np.testing.assert_array_equal(gp.boundingbox, pc.boundingbox.astype(np.float32))
        same_labels(gp.labels, pc.labels)


def test_payload_buffer_kinds_are_stored_unchanged(tmp_path: Path) -> None:
    ci = intrinsics()
    payloads = [
        bytes(range(18)),
        memoryview(bytes(range(100, 118))),
        np.arange(18, dtype=np.uint8)[::-1],  # non-contiguous view
        np.arange(9, dtype=np.uint16),  # viewed as 18 bytes
    ]
    w = make_writer(tmp_path)
    imgs = [image(ci.uuid, i=i, data=p) for i, p in enumerate(payloads)]
    for im in imgs:
        w.write_image(im)
    w.close()
    with ProjectReader(w.path) as r:
        for im, p in zip(imgs, payloads, strict=True):
            want = p.tobytes() if isinstance(p, np.ndarray) else bytes(p)
            assert bytes(r.read_image(im.uuid).data) == want


def test_transforms_sorted_batched_and_colliding_names_kept_apart(tmp_path: Path) -> None:
    w = make_writer(tmp_path)
    stamps = [5, 1, 3, 2, 4]
    for n, s in enumerate(stamps):
        w.write_transform(Transform(T0 + s, "/map", "odom", (float(s), 0.0, 0.0), (0, 0, 0, 1)))
        if n == 2:
            w.flush()  # rows reach the file in two batches
    w.write_transform(Transform(T0, "a_b", "c", (1.0, 0, 0), (0, 0, 0, 1), static=True))
    w.write_transform(Transform(T0, "a", "b_c", (2.0, 0, 0), (0, 0, 0, 1), static=True))
    w.write_transform(Transform(T0, "a_b", "c", (3.0, 0, 0), (0, 0, 0, 1), static=False))
    w.close()
    assert_h5tools_read(w.path)
    with ProjectReader(w.path) as r:
        series = {(s.parent, s.child, s.static): s for s in r.transforms()}
    assert set(series) == {
        ("map", "odom", False),
        ("a_b", "c", True),
        ("a", "b_c", True),
        ("a_b", "c", False),
    }
    odom = series[("map", "odom", False)]
    assert odom.stamps_ns.tolist() == [T0 + s for s in sorted(stamps)]
    assert odom.translations[:, 0].tolist() == [float(s) for s in sorted(stamps)]
    np.testing.assert_array_equal(odom.rotations, np.tile([0.0, 0, 0, 1], (5, 1)))
    assert series[("a_b", "c", True)].translations[0, 0] == 1.0
    assert series[("a", "b_c", True)].translations[0, 0] == 2.0
    assert series[("a_b", "c", False)].translations[0, 0] == 3.0


def test_labels_added_during_and_after_writing(tmp_path: Path) -> None:
    ci = intrinsics()
    first = [Label("det", "car", confidence=0.9, id_datumaro=1)]
    img = image(ci.uuid, labels=first)
    pc = cloud()
    w = make_writer(tmp_path)
    w.write_image(img)
    w.write_pointcloud(pc)
    w.add_labels(img.uuid, "image", [Label("det", "bus"), Label("/weather/", "rain")])
    with pytest.raises(WriterError, match="no pointcloud"):
        w.add_labels(img.uuid, "pointcloud", [Label("x", "y")])
    with pytest.raises(WriterError, match="kind"):
        w.add_labels(img.uuid, "video", [Label("x", "y")])
    w.close()

    assert add_labels_to_file(w.path, pc.uuid, [Label("seg", "tree", str(uuid.uuid4()))]) == (
        "pointcloud"
    )
    assert add_labels_to_file(w.path, img.uuid, [Label("det", "truck", confidence=0.1)]) == (
        "image"
    )
    with pytest.raises(LayoutError, match="no image or point cloud"):
        add_labels_to_file(w.path, str(uuid.uuid4()), [Label("det", "x")])

    assert_h5tools_read(w.path)
    with ProjectReader(w.path) as r:
        got = r.read_image(img.uuid).labels
        assert [(lb.category, lb.name) for lb in got] == [
            ("det", "car"),
            ("det", "bus"),
            ("det", "truck"),
            ("weather", "rain"),
        ]
        assert got[0].id_datumaro == 1
        assert [lb.name for lb in r.read_pointcloud(pc.uuid).labels] == ["tree"]
        summary = r.index_tables()
        assert summary.from_summary_tables
        assert rows(summary.labels) == rows(r.scan_tables()[3])
        assert len(summary.labels) == 5
        names = [name for name in h5py.File(w.path, "r")["images"][img.uuid]]
        assert not [n for n in names if n.startswith(".")]  # no temp datasets left


def test_summary_tables_equal_a_scan(tmp_path: Path) -> None:
    w = make_writer(tmp_path)
    cis = [intrinsics("cam0"), intrinsics("cam1")]
    for ci in cis:
        w.write_intrinsics(ci)
    for i in range(6):
        lab = [Label(f"cat{i % 2}", f"n{i}", confidence=0.1 * i)] if i % 3 else []
        w.write_image(image(cis[i % 2].uuid, i=i, labels=lab))
        w.write_pointcloud(cloud(i, labels=[Label("g", "x")] if i == 4 else []))
        w.write_transform(Transform(T0 + i, "map", "base", (i, 0, 0), (0, 0, 0, 1)))
    w.close()
    with ProjectReader(w.path) as r:
        from_summary = r.index_tables()
        scanned = r.scan_tables()
    assert from_summary.from_summary_tables
    for got, want in zip(
        (from_summary.images, from_summary.pointclouds, from_summary.intrinsics),
        scanned[:3],
        strict=True,
    ):
        assert got.dtype == want.dtype
        assert rows(got) == rows(want)
    assert rows(from_summary.labels) == rows(scanned[3])
    assert len(from_summary.images) == 6 and len(from_summary.labels) == 5

    # the same file without its summary group gives identical tables
    with h5py.File(w.path, "r+") as f:
        del f["sensorvault/summary"]
    with ProjectReader(w.path) as r:
        assert not r.has_summary()
        scan = r.index_tables()
    assert not scan.from_summary_tables
    for a, b in (
        (scan.images, from_summary.images),
        (scan.pointclouds, from_summary.pointclouds),
        (scan.intrinsics, from_summary.intrinsics),
        (scan.labels, from_summary.labels),
    ):
        assert rows(a) == rows(b)
    assert [s.stamps_ns.tolist() for s in scan.transforms] == [
        s.stamps_ns.tolist() for s in from_summary.transforms
    ]


# ---------------------------------------------------------------- SEEREP's own files
def test_reads_a_seerep_written_file(tmp_path: Path) -> None:
    path = tmp_path / f"{uuid.uuid4()}.h5"
    want = write_seerep_file(path)
    with ProjectReader(path) as r:
        info = r.info()
        assert (info.name, info.frame_id, info.closed_cleanly) == (want["name"], "map", False)
        assert info.uuid == path.stem
        assert not r.has_summary()
        assert r.image_uuids() == sorted([IMAGE_1, IMAGE_2])
        for uid, w in want["images"].items():
            got = r.read_image(uid)
            assert got.header == Header(w["stamp_ns"], w["frame_id"], w["seq"])
            assert (got.height, got.width, got.step, got.encoding) == (4, 5, 15, "rgb8")
            assert got.camera_intrinsics_uuid == INTRINSICS
            assert bytes(got.data) == w["data"]
            assert [
                (lb.category, lb.name, lb.instance_uuid, lb.id_datumaro, lb.instance_id_datumaro)
                for lb in got.labels
            ] == w["labels"]
            assert all(math.isnan(lb.confidence) for lb in got.labels)
        ci = r.read_intrinsics(INTRINSICS)
        np.testing.assert_array_equal(ci.k, want["intrinsics"][INTRINSICS]["k"])
        assert ci.max_viewing_distance == 10.0  # layout default when absent
        pc = r.read_pointcloud(CLOUD)
        assert bytes(pc.data) == want["pointclouds"][CLOUD]["data"]
        np.testing.assert_array_equal(pc.boundingbox, want["pointclouds"][CLOUD]["bbox"])
        assert [f.name for f in pc.fields] == ["x", "y", "z"]
        series = r.transforms()
        got_tf = [
            (s.parent, s.child, s.static, s.stamps_ns.tolist(), s.translations[:, 0].tolist())
            for s in series
        ]
        assert got_tf == [
            (t["parent"], t["child"], t["static"], t["stamps_ns"], t["x"])
            for t in want["transforms"]
        ]
        summary = r.index_tables()
        assert not summary.from_summary_tables
        assert len(summary.images) == 2 and len(summary.labels) == 4
        assert sorted(summary.images["stamp_seconds"].tolist()) == [1_600_000_001, 1_600_000_002]


# ---------------------------------------------------------------- errors
def test_writer_refuses_bad_use(tmp_path: Path) -> None:
    w = make_writer(tmp_path)
    with pytest.raises(WriterError, match="exists"):
        ProjectWriter(w.path, project_uuid=w.project_uuid, name="x", frame_id="map")
    ci = intrinsics()
    w.write_intrinsics(ci)
    with pytest.raises(WriterError, match="already written"):
        w.write_intrinsics(ci)
    w.close()
    w.close()  # idempotent
    with pytest.raises(WriterError, match="closed"):
        w.write_image(image(ci.uuid))
    with pytest.raises(WriterError, match="not a UUID"):
        ProjectWriter(tmp_path / "y.h5", project_uuid="nope", name="x", frame_id="m")
    w2 = ProjectWriter(
        tmp_path / f"{uuid.uuid4()}.h5", project_uuid=w.project_uuid, name="x", frame_id="m",
        pack_below=0,
    )
    with pytest.raises(WriterError, match="cannot write image"):
        w2.write_image(image(ci.uuid, uuid="not-a-uuid"))
    w2.close()
    with ProjectReader(w2.path) as r:
        assert r.image_uuids() == []
    with pytest.raises(WriterError, match="cannot create"):
        ProjectWriter(
            tmp_path / "missing-dir" / "x.h5", project_uuid=w.project_uuid, name="x", frame_id="m"
        )


def test_reader_errors_are_specific(tmp_path: Path) -> None:
    with pytest.raises(LayoutError, match="no such file"):
        ProjectReader(tmp_path / "nope.h5")
    text = tmp_path / "text.h5"
    text.write_text("hello, not hdf5\n" * 100)
    with pytest.raises(LayoutError, match="not an HDF5 file"):
        ProjectReader(text)
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as f:
        f["x"] = 1
    with pytest.raises(LayoutError, match="not a SEEREP project file"):
        ProjectReader(other)

    ci = intrinsics()
    img = image(ci.uuid)
    w = make_writer(tmp_path)
    w.write_image(img)
    w.close()
    with h5py.File(w.path, "r+") as f:
        del f["images"][img.uuid].attrs["camera_intrinsics_uuid"]
    with ProjectReader(w.path) as r, pytest.raises(LayoutError) as exc:
        r.read_image(img.uuid)
    assert f"camera_intrinsics_uuid on /images/{img.uuid}" in str(exc.value)
    with ProjectReader(w.path) as r, pytest.raises(LayoutError, match="no image"):
        r.read_image(str(uuid.uuid4()))

    size = w.path.stat().st_size
    os.truncate(w.path, size // 2)
    with pytest.raises(LayoutError, match="truncated"):
        ProjectReader(w.path)


def test_add_labels_to_file_failure_before_commit_keeps_old_labels(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    ci = intrinsics()
    img = image(ci.uuid, labels=[Label("det", "car")])
    w = make_writer(tmp_path)
    w.write_image(img)
    w.close()

    def boom(*_a: object, **_k: object) -> None:
        raise OSError("simulated I/O failure")

    before = w.path.read_bytes()
    monkeypatch.setattr(h5writer, "commit_staged", boom)
    with pytest.raises(WriterError, match="simulated"):
        add_labels_to_file(w.path, img.uuid, [Label("det", "bus")])
    # nothing of the old file was overwritten (new raw data may only extend its tail)
    assert w.path.read_bytes()[: len(before)] == before
    with ProjectReader(w.path) as r:
        assert [lb.name for lb in r.read_image(img.uuid).labels] == ["car"]
        assert len(r.index_tables().labels) == 1
    with h5py.File(w.path, "r") as f:
        assert not [n for n in f["images"][img.uuid] if n.startswith(".")]


@pytest.mark.parametrize("where", ["after_staging", "after_commit"])
def test_add_labels_to_file_killed_leaves_old_labels(tmp_path: Path, where: str) -> None:
    """kill -9 while adding labels (before the final flush): the file keeps the old labels."""
    ci = intrinsics()
    img = image(ci.uuid, labels=[Label("det", "car")])
    w = make_writer(tmp_path)
    w.write_image(img)
    w.close()
    script = textwrap.dedent(
        f"""
        import os, signal
        from recorder import h5writer
        from recorder.model import Label
        real_commit = h5writer.commit_staged
        def commit(group, moves):
            if {where!r} == "after_staging":
                os.kill(os.getpid(), signal.SIGKILL)
            real_commit(group, moves)
            if {where!r} == "after_commit":
                os.kill(os.getpid(), signal.SIGKILL)
        h5writer.commit_staged = commit
        h5writer.add_labels_to_file({str(w.path)!r}, {img.uuid!r}, [Label("det", "bus")])
        """
    )
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, timeout=60)
    assert done.returncode == -signal.SIGKILL
    with ProjectReader(w.path) as r:
        assert [lb.name for lb in r.read_image(img.uuid).labels] == ["car"]
    # and the label path still works on that file afterwards
    add_labels_to_file(w.path, img.uuid, [Label("det", "bus")])
    with ProjectReader(w.path) as r:
        assert [lb.name for lb in r.read_image(img.uuid).labels] == ["car", "bus"]
        assert len(r.index_tables().labels) == 2


def test_info_command_on_a_seerep_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from recorder.cli import main as cli_main

    path = tmp_path / f"{uuid.uuid4()}.h5"
    write_seerep_file(path)
    assert cli_main(["info", str(path), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["name"] == "seerep-project" and info["closed_cleanly"] is False
    assert info["counts"]["images"] == 2 and info["counts"]["pointclouds"] == 1
    assert info["counts"]["labels"] == 4 and info["counts"]["transforms"] == 4
    assert info["topics"] == {} and info["summary_tables"] is False
    assert info["frames"] == ["base_link", "camera", "lidar", "map"]
    assert info["time_range"]["start_ns"] == 10 * 10**9 + 500  # earliest tf row
    assert info["time_range"]["end_ns"] == 1_600_000_003 * 10**9
    assert cli_main(["info", str(path)]) == 0
    assert "2 images, 1 point clouds" in capsys.readouterr().out
    text = tmp_path / "plain.txt"
    text.write_text("x" * 600)
    assert cli_main(["info", str(text)]) == 1
    assert capsys.readouterr().err.strip().endswith("not an HDF5 file")


def test_add_labels_to_file_grows_the_summary_table_in_place(tmp_path: Path) -> None:
    """Free space is never reused, so a copied summary table would leak its size per call."""
    ci = intrinsics()
    crowded = image(ci.uuid, 0, labels=[Label("det", f"c{i % 50}") for i in range(20_000)])
    target = image(ci.uuid, 1)
    w = make_writer(tmp_path)
    w.write_intrinsics(ci)
    w.write_image(crowded)
    w.write_image(target)
    w.close()
    with h5py.File(w.path, "r") as f:
        table_bytes = f[L.GROUP_SUMMARY][L.SUMMARY_LABELS].id.get_storage_size()
    assert table_bytes > 500_000
    size0 = w.path.stat().st_size
    for i in range(5):
        add_labels_to_file(w.path, target.uuid, [Label("seg", f"s{i}")])
    assert w.path.stat().st_size - size0 < table_bytes  # was > 5 * table_bytes
    with ProjectReader(w.path) as r:
        assert [lb.name for lb in r.read_image(target.uuid).labels] == [f"s{i}" for i in range(5)]
        rows = r.index_tables().labels
    assert len(rows) == 20_005


@pytest.mark.parametrize("old_format", [True, False])
def test_add_labels_to_file_turns_a_fixed_size_summary_table_resizable(
    tmp_path: Path, old_format: bool
) -> None:
    """old_format: a format-1 table (variable-length string columns, no string table), as
    files written before the dictionary-coded summary hold; else a coded one."""
    ci = intrinsics()
    img = image(ci.uuid, labels=[Label("det", "car")])
    w = make_writer(tmp_path)
    w.write_intrinsics(ci)
    w.write_image(img)
    w.close()
    with h5py.File(w.path, "r+") as f:
        summary = f[L.GROUP_SUMMARY]
        old = summary[L.SUMMARY_LABELS]
        attrs = dict(old.attrs)
        if old_format:
            got = read_table(summary, L.SUMMARY_LABELS, L.SUMMARY_LABEL_DTYPE)
            assert got is not None
            rows, attrs = got[0], {}
            del summary[L.summary_strings_name(L.SUMMARY_LABELS)]
        else:
            rows = old[()]
        del summary[L.SUMMARY_LABELS]
        new = summary.create_dataset(L.SUMMARY_LABELS, data=rows)  # contiguous, fixed size
        new.attrs.update(attrs)
    with ProjectReader(w.path) as r:
        summary_tables = r.index_tables()
        assert summary_tables.from_summary_tables
        assert [str(n) for n in summary_tables.labels[L.COL_LABEL]] == ["car"]
    add_labels_to_file(w.path, img.uuid, [Label("det", "bus")])
    add_labels_to_file(w.path, img.uuid, [Label("det", "van")])
    with h5py.File(w.path, "r") as f:
        assert f[L.GROUP_SUMMARY][L.SUMMARY_LABELS].maxshape == (None,)
    with ProjectReader(w.path) as r:
        assert [lb.name for lb in r.read_image(img.uuid).labels] == ["car", "bus", "van"]
        assert len(r.index_tables().labels) == 3
