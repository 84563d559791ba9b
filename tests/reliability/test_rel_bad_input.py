"""Case 4: bad input, many times, against real processes: garbage CDR over live Zenoh to a
running recorder, bad HDF5 uploads via the handoff, random protobuf requests and random
bytes on the gRPC port. (The router-level CDR fuzzing of every type is in
tests/test_fuzz_cdr.py; this extends it to the live path.)"""

from __future__ import annotations

import random
from collections.abc import Iterator
from pathlib import Path

import pytest
from faults import (
    BAD_UPLOAD_KINDS,
    Procs,
    bad_queries,
    bad_upload,
    bad_uploads,
    random_bytes_on_port,
    serve,
    write_project,
    zenoh_garbage,
)

from recorder.errors import LayoutError
from server.upload_check import check_upload


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, Path, Path]]:
    data = tmp_path_factory.mktemp("data")
    write_project(data, images=6, seed=3)
    write_project(data, images=4, seed=4)
    with Procs() as procs:
        proc, address, _ = serve(procs, data)
        yield address, data, tmp_path_factory.mktemp("work")
        assert proc.popen.poll() is None, "the server died"


def test_garbage_cdr_over_live_zenoh_30_per_type(tmp_path: Path) -> None:
    out = zenoh_garbage(tmp_path, 30, seed=21)
    print(out.line())
    assert out.details["problems"] == []
    assert out.details["bad"] > 0 and out.details["written"] > 0


def test_36_bad_hdf5_uploads_are_refused_and_change_nothing(
    server: tuple[str, Path, Path],
) -> None:
    address, data, work = server
    out = bad_uploads(address, data, work / "uploads", 36, seed=22)
    print(out.line())
    assert out.details["accepted"] == [] and out.details["unclear"] == []
    assert out.lost == 0


def test_300_random_protobuf_requests_get_clear_codes(server: tuple[str, Path, Path]) -> None:
    address, _, _ = server
    out = bad_queries(address, 300, seed=23)
    print(out.line())
    assert out.details["unclear"] == []
    assert out.details["codes"].get("OK", 0) > 0
    assert out.details["codes"].get("INVALID_ARGUMENT", 0) > 0
    assert out.lost == 0


def test_40_random_byte_streams_on_the_grpc_port(server: tuple[str, Path, Path]) -> None:
    address, _, _ = server
    out = random_bytes_on_port(address, 40, seed=24)
    print(out.line())
    assert out.lost == 0


@pytest.mark.parametrize("kind", BAD_UPLOAD_KINDS)
def test_upload_check_refuses_each_bad_kind(tmp_path: Path, kind: str) -> None:
    good = write_project(tmp_path, images=3, seed=9)
    assert len(check_upload(good).images) == 3
    bad = bad_upload(good, kind, random.Random(kind), tmp_path / "bad.h5")
    with pytest.raises(LayoutError):
        check_upload(bad)


def test_upload_check_samples_large_files(tmp_path: Path) -> None:
    good = write_project(tmp_path, images=12, seed=10)
    # every group is read when the file is small enough, a sample of them otherwise
    assert len(check_upload(good, max_deep=4).images) == 12


def test_upload_check_accepts_packed_small_images(tmp_path: Path) -> None:
    import uuid

    import numpy as np

    from recorder.h5writer import ProjectWriter
    from recorder.model import Header, Image

    project = str(uuid.uuid4())
    path = tmp_path / f"{project}.h5"
    with ProjectWriter(path, project_uuid=project, name="p", frame_id="map", pack_below=1000) as w:
        for i in range(5):
            data = np.full(16, i, np.uint8)
            w.write_image(
                Image(str(uuid.uuid4()), Header(i + 1, "cam"), 4, 4, "mono8", False, 4, data)
            )
    assert len(check_upload(path).images) == 5


def test_a_nul_in_a_text_field_refuses_that_message_only(tmp_path: Path) -> None:
    import uuid

    import numpy as np

    from recorder.h5reader import ProjectReader
    from recorder.h5writer import ProjectWriter
    from recorder.model import Header, Image, Label, PointCloud, PointField, Transform

    project = str(uuid.uuid4())
    path = tmp_path / f"{project}.h5"
    pixels = np.zeros(16, np.uint8)
    with ProjectWriter(path, project_uuid=project, name="p", frame_id="map") as w:
        bad = [
            lambda: w.write_image(Image(str(uuid.uuid4()), Header(1, "c\x00m"), 4, 4, "mono8",
                                        False, 4, pixels)),
            lambda: w.write_image(Image(str(uuid.uuid4()), Header(1, "cam"), 4, 4, "mono8",
                                        False, 4, pixels, labels=[Label("c", "x\x00")])),
            lambda: w.write_pointcloud(PointCloud(str(uuid.uuid4()), Header(1, "lidar"), 1, 1,
                [PointField("x\x00", 0, 7, 1)], False, 4, 4, np.zeros(4, np.uint8), True,
                np.zeros(6, np.float32))),
            lambda: w.write_transform(Transform(1, "map", "b\x00ase", (0, 0, 0), (0, 0, 0, 1))),
        ]  # fmt: skip
        for call in bad:
            with pytest.raises(ValueError, match="NUL"):
                call()
        w.write_image(Image(str(uuid.uuid4()), Header(2, "cam"), 4, 4, "mono8", False, 4, pixels))
    with ProjectReader(path) as r:
        assert r.info().closed_cleanly
        assert len(r.image_uuids()) + len(r.packed_image_uuids()) == 1  # 16 B: packed
        assert r.pointcloud_uuids() == [] and r.transforms() == []
