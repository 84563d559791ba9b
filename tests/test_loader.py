"""server.loader and server.vault loading: recorder files, real bags, SEEREP files, bad files."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from recorder import layout
from recorder.h5reader import ProjectReader
from server.errors import InvalidArgument, LoadFailed, PermissionDenied
from server.loader import load_directory, project_files
from server.query import DataKind, Query
from server.tf import quat_to_matrix
from server.vault import Vault, matrix_to_quaternion
from tests.seerep_fixture import write_seerep_file
from tests.server_data import write_scene
from tests.testdata import TESTDATA

BAGS = ["embag_luminar_pointcloud.bag", "plotjuggler_tilt_laser.bag"]
SEEREP_UUID = "9d3b5e0a-1c2f-4a6b-8e7d-0f1a2b3c4d5e"


def sensorvault(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "recorder.cli", *args],
        capture_output=True,
        text=True,
        timeout=240,
        cwd=cwd,
    )


def test_recorder_file_from_summary_tables(tmp_path: Path) -> None:
    scene = write_scene(tmp_path, "rec")
    report = load_directory(tmp_path)
    assert not report.skipped
    [project] = report.projects
    assert project.uuid == scene.project
    assert project.info.name == "scene rec"
    assert (project.image_count, project.pointcloud_count) == (6, 3)
    assert project.from_summary_tables
    assert report.summary_tables == "all"
    assert report.data_count == 9 and report.data_per_second > 0
    d = report.to_dict()
    assert d["projects"] == 1 and d["data"] == 9 and d["summary_tables"] == "all"


def test_seerep_file_without_summary_tables(tmp_path: Path) -> None:
    written = write_seerep_file(tmp_path / f"{SEEREP_UUID}.h5")
    vault, report = Vault.open(tmp_path)
    assert not report.skipped
    [project] = report.projects
    assert not project.from_summary_tables and report.summary_tables == "none"
    assert project.image_count == len(written["images"])
    assert project.pointcloud_count == len(written["pointclouds"])
    [stats] = vault.projects()
    assert (stats.uuid, stats.name, stats.frame_id) == (SEEREP_UUID, written["name"], "map")
    records = vault.select(Query())
    assert {r.uuid for r in records} == set(written["images"]) | set(written["pointclouds"])
    frame, frames = vault.frames(SEEREP_UUID)
    assert frame == "map" and {"map", "base_link", "camera"} <= set(frames)


def test_corrupt_and_truncated_files_are_skipped(tmp_path: Path) -> None:
    good = write_scene(tmp_path, "good")
    other = write_scene(tmp_path, "victim")
    data = other.path.read_bytes()
    other.path.write_bytes(data[: len(data) // 3])  # truncated
    garbage = tmp_path / layout.file_name("6f1c1d62-8a3e-4d2b-9b41-3e5a7c9d0f12")
    garbage.write_bytes(b"\x89HDF not really" * 100)
    empty = tmp_path / layout.file_name("1a2b3c4d-0000-4000-8000-00000000abcd")
    empty.write_bytes(b"")
    (tmp_path / "notes.h5").write_bytes(b"ignored: not a uuid name")
    twin = tmp_path / f"{good.project.upper()}.h5"  # same uuid, upper case: a duplicate
    twin.write_bytes(good.path.read_bytes())
    (tmp_path / ".incoming").mkdir()
    (tmp_path / ".incoming" / layout.file_name(good.project)).write_bytes(b"half")
    vault, report = Vault.open(tmp_path)
    assert [p.uuid for p in report.projects] == [good.project]
    skipped = {s.path.name: s.reason for s in report.skipped}
    assert set(skipped) == {other.path.name, garbage.name, empty.name, twin.name}
    assert all(reason for reason in skipped.values())
    assert skipped[twin.name] == f"duplicate of project {good.project} ({good.path.name})"
    assert "truncated" in skipped[other.path.name]
    assert [p.uuid for p in vault.projects()] == [good.project]
    assert len(vault.select(Query())) == 9


def test_symlink_outside_the_folder_is_refused(tmp_path: Path) -> None:
    data = tmp_path / "data"
    outside = tmp_path / "outside"
    data.mkdir()
    outside.mkdir()
    foreign = write_scene(outside, "foreign")
    inner = write_scene(data, "inner")
    link = data / layout.file_name("7e0a3f1c-5b2d-4c8e-a1f0-9d8c7b6a5e4f")
    link.symlink_to(foreign.path)
    files, skipped = project_files(data)
    assert [u for u, _ in files] == [inner.project]
    assert [(s.path.name, s.reason) for s in skipped] == [
        (link.name, "symlink points outside the data folder")
    ]
    vault, _ = Vault.open(data)
    with pytest.raises(PermissionDenied):
        vault.add_project(foreign.path)
    with pytest.raises(InvalidArgument):
        vault.add_project(data / "notes.h5")


def test_missing_folder_is_load_failed(tmp_path: Path) -> None:
    with pytest.raises(LoadFailed, match="does not exist"):
        load_directory(tmp_path / "nope")


def test_add_project_at_runtime(tmp_path: Path) -> None:
    first = write_scene(tmp_path, "first")
    vault, _ = Vault.open(tmp_path)
    assert vault.project_summary(first.project) is not None
    second = write_scene(tmp_path, "second")
    assert vault.project_summary(second.project) is None
    stats = vault.add_project(second.path)
    assert stats.uuid == second.project and stats.image_count == 6
    assert {p.uuid for p in vault.projects()} == {first.project, second.project}
    found = vault.select(Query(projects=(second.project,), kind=DataKind.POINTCLOUD))
    assert sorted(r.uuid for r in found) == sorted(second.clouds)


@pytest.mark.parametrize("bag", BAGS)
def test_files_imported_from_the_real_bags(tmp_path: Path, bag: str) -> None:
    out = tmp_path / "data"
    proc = sensorvault("import", str(TESTDATA / bag), "--out", str(out), "--json")
    assert proc.returncode == 0, proc.stderr
    files = sorted(out.glob("*.h5"))
    assert files, "import wrote no project file"
    vault, report = Vault.open(out)
    assert not report.skipped
    assert len(report.projects) == len(files)
    with ProjectReader(files[0]) as reader:
        n_clouds = len(reader.pointcloud_uuids())
        n_images = len(reader.image_uuids())
    if bag.startswith("embag"):
        assert sum(p.pointcloud_count for p in report.projects) == 5
        records = vault.select(Query(kind=DataKind.POINTCLOUD, sort_by_time=True))
        assert len(records) == 5
        assert all(r.frame_id == "luminar_lidar" for r in records)
        payload = vault.load(records[0]).payload
        assert payload is not None and len(bytes(payload.data)) > 100_000
    else:
        # The tilt-laser bag holds only tf among the stored types (LaserScan is not stored).
        assert (n_clouds, n_images) == (0, 0)
        uuid = report.projects[0].uuid
        _, frames = vault.frames(uuid)
        assert {"tilt_base", "tilt_axis", "camera", "laser"} <= set(frames)
    assert json.dumps([p.uuid for p in report.projects])


def test_recorded_synthetic_file(tmp_path: Path) -> None:
    out = tmp_path / "data"
    proc = sensorvault(
        "record",
        "--source",
        "synthetic",
        "--duration",
        "2",
        "--out",
        str(out),
        "--cameras",
        "1",
        "--width",
        "64",
        "--height",
        "48",
        "--lidar",
        "--detections",
        "--no-realtime",
    )
    assert proc.returncode == 0, proc.stderr
    vault, report = Vault.open(out)
    assert not report.skipped and report.projects
    assert report.summary_tables == "all"
    [stats, *_] = vault.projects()
    assert stats.image_count > 0 and stats.pointcloud_count > 0
    records = vault.select(Query(kind=DataKind.IMAGE))
    assert len(records) == sum(s.image_count for s in vault.projects())
    assert os.path.getsize(report.projects[0].path) > 0


def test_payload_reads_stay_inside_the_folder(tmp_path: Path) -> None:
    data = tmp_path / "data"
    data.mkdir()
    scene = write_scene(data, "swap")
    vault, _ = Vault.open(data)
    [record] = vault.select(Query(uuids=(scene.clouds[0],)))
    assert vault.load(record).payload is not None
    # The file is swapped for a symlink to a copy outside the folder after loading.
    outside = tmp_path / "outside.h5"
    scene.path.rename(outside)
    scene.path.symlink_to(outside)
    with pytest.raises(PermissionDenied, match="outside the data folder"):
        vault.load(record)


def test_matrix_to_quaternion_round_trip() -> None:
    rng = np.random.default_rng(3)
    quats = rng.normal(size=(200, 4))
    quats = np.vstack([quats, [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1],
                               [0.7071068, 0, 0, 0.7071068]]])
    for q in quats:
        q = q / np.linalg.norm(q)
        if q[3] < 0:
            q = -q
        got = np.array(matrix_to_quaternion(quat_to_matrix(q)))
        assert np.allclose(got, q, atol=1e-9) or np.allclose(got, -q, atol=1e-9)
