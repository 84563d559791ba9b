"""What ProjectWriter puts on disk, checked against seerep-hdf5-layout.md with PLAIN h5py.

Names and types are copied from the spec page (and, for the packed small-image store of the
default mode, from its description in recorder/layout.py) on purpose, not imported from
recorder.layout, so a wrong constant there fails here. Debian's libhdf5 1.10 tools (the line
SEEREP is built with) must read every file; the test fails when they are missing.
"""

from __future__ import annotations

import shutil
import subprocess
import uuid
from collections.abc import Iterator
from pathlib import Path

import h5py
import numpy as np
import pytest
from h5py import h5d, h5s, h5t

from recorder.h5writer import ProjectWriter
from recorder.model import (
    CameraIntrinsics,
    Header,
    Image,
    Label,
    PointCloud,
    PointField,
    Transform,
)

STAMP = 1_700_000_123 * 10**9 + 456


@pytest.fixture(scope="module")
def written(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, object]]:
    tmp = tmp_path_factory.mktemp("spec")
    pid = str(uuid.uuid4())
    path = tmp / f"{pid}.h5"
    ci = CameraIntrinsics(
        uuid=str(uuid.uuid4()),
        header=Header(STAMP, "/camera", 0),
        height=480,
        width=640,
        distortion_model="plumb_bob",
        distortion=np.zeros(5),
        k=np.array([500.0, 0, 320, 0, 500, 240, 0, 0, 1]),
        r=np.eye(3).reshape(-1),
        p=np.zeros(12),
        max_viewing_distance=25.0,
    )
    img = Image(
        uuid=str(uuid.uuid4()),
        header=Header(STAMP, "/camera", 9),
        height=4,
        width=5,
        encoding="mono8",
        is_bigendian=False,
        step=5,
        data=bytes(range(20)),
        camera_intrinsics_uuid=ci.uuid,
        labels=[Label("objects", "car", str(uuid.uuid4()), 0.8, 1, 2), Label("objects", "dog")],
    )
    jpeg = Image(
        uuid=str(uuid.uuid4()),
        header=Header(STAMP + 1, "camera"),
        height=480,
        width=640,
        encoding="rgb8",
        is_bigendian=False,
        step=1920,
        data=b"\xff\xd8\xff\xe0 jpeg bytes",
        camera_intrinsics_uuid=ci.uuid,
        compressed_format="jpeg",
    )
    pts = np.array([[0, 1, 2], [3, 4, 5]], dtype=np.float32)
    pc = PointCloud(
        uuid=str(uuid.uuid4()),
        header=Header(STAMP, "lidar", 1),
        height=1,
        width=2,
        fields=[PointField("x", 0, 7, 1), PointField("y", 4, 7, 1), PointField("z", 8, 7, 1)],
        is_bigendian=False,
        point_step=12,
        row_step=24,
        data=pts.tobytes(),
        is_dense=True,
        boundingbox=np.array([0, 1, 2, 3, 4, 5], dtype=np.float32),
        labels=[Label("ground", "road")],
    )
    # pack_below=0: SEEREP's layout for every image, whatever its size
    w = ProjectWriter(path, project_uuid=pid, name="spec project", frame_id="/map", pack_below=0)
    w.write_intrinsics(ci)
    w.write_image(img)
    w.write_image(jpeg)
    w.write_pointcloud(pc)
    for i in range(300):  # more rows than one chunk
        w.write_transform(Transform(STAMP + i, "map", "robot/base", (i, 0, 0), (0, 0, 0, 1)))
    w.write_transform(Transform(STAMP, "robot/base", "camera", (0, 0, 1), (0, 0, 0, 1), True))
    w.close()
    yield {"path": path, "ci": ci, "img": img, "jpeg": jpeg, "pc": pc}


# ---------------------------------------------------------------- type predicates
def attr_type(obj: h5py.HLObject, name: str) -> h5t.TypeID:
    return obj.attrs.get_id(name).get_type()


def attr_is_scalar(obj: h5py.HLObject, name: str) -> bool:
    return obj.attrs.get_id(name).get_space().get_simple_extent_type() == h5s.SCALAR


def attr_shape(obj: h5py.HLObject, name: str) -> tuple[int, ...]:
    return tuple(obj.attrs.get_id(name).shape)


def is_int(t: h5t.TypeID, size: int, signed: bool) -> bool:
    return (
        t.get_class() == h5t.INTEGER
        and t.get_size() == size
        and t.get_sign() == (h5t.SGN_2 if signed else h5t.SGN_NONE)
        and t.get_order() == h5t.ORDER_LE
    )


def is_float(t: h5t.TypeID, size: int) -> bool:
    return t.get_class() == h5t.FLOAT and t.get_size() == size


def is_vlen_utf8(t: h5t.TypeID) -> bool:
    return t.get_class() == h5t.STRING and t.is_variable_str() and t.get_cset() == h5t.CSET_UTF8


def is_hdf5_bool(t: h5t.TypeID) -> bool:
    if t.get_class() != h5t.ENUM or not is_int(t.get_super(), 1, True):
        return False
    members = {t.get_member_name(i): t.get_member_value(i) for i in range(t.get_nmembers())}
    return members == {b"FALSE": 0, b"TRUE": 1}


def check_header(g: h5py.Group, frame: str) -> None:
    assert is_int(attr_type(g, "stamp_seconds"), 8, True)
    assert is_int(attr_type(g, "stamp_nanos"), 4, True)
    assert is_vlen_utf8(attr_type(g, "frame_id"))
    assert is_int(attr_type(g, "header_seq"), 4, False)
    for name in ("stamp_seconds", "stamp_nanos", "frame_id", "header_seq"):
        assert attr_is_scalar(g, name)
    assert g.attrs["frame_id"] == frame  # leading '/' stripped
    assert int(g.attrs["stamp_seconds"]) == STAMP // 10**9


def check_raw_dataset(ds: h5py.Dataset, nbytes: int) -> None:
    assert ds.dtype == np.uint8 and ds.ndim == 1 and ds.shape == (nbytes,)
    dcpl = ds.id.get_create_plist()
    assert dcpl.get_layout() == h5d.CONTIGUOUS
    assert dcpl.get_nfilters() == 0
    assert is_int(ds.id.get_type(), 1, False)


# ---------------------------------------------------------------- tests
def test_root_attributes_and_groups(written: dict[str, object]) -> None:
    path = written["path"]
    assert isinstance(path, Path)
    uuid.UUID(path.stem)  # <project-uuid>.h5
    with h5py.File(path, "r") as f:
        for name in ("projectname", "projectframeid", "version"):
            assert is_vlen_utf8(attr_type(f, name)) and attr_is_scalar(f, name)
        assert f.attrs["projectname"] == "spec project"
        assert f.attrs["projectframeid"] == "map"
        assert {"images", "pointclouds", "cameraintrinsics", "tf", "tf_static"} <= set(f)


def test_image_groups(written: dict[str, object]) -> None:
    img, jpeg, ci = written["img"], written["jpeg"], written["ci"]
    assert isinstance(img, Image) and isinstance(jpeg, Image) and isinstance(ci, CameraIntrinsics)
    with h5py.File(written["path"], "r") as f:  # type: ignore[arg-type]
        g = f[f"images/{img.uuid}"]
        check_header(g, "camera")
        assert int(g.attrs["stamp_seconds"]) == STAMP // 10**9
        assert int(g.attrs["stamp_nanos"]) == STAMP % 10**9
        assert int(g.attrs["header_seq"]) == 9
        for name in ("height", "width", "step"):
            assert is_int(attr_type(g, name), 4, False)
        assert (g.attrs["height"], g.attrs["width"], g.attrs["step"]) == (4, 5, 5)
        assert is_vlen_utf8(attr_type(g, "encoding")) and g.attrs["encoding"] == "mono8"
        assert is_hdf5_bool(attr_type(g, "is_bigendian"))
        assert is_vlen_utf8(attr_type(g, "camera_intrinsics_uuid"))
        assert g.attrs["camera_intrinsics_uuid"] == ci.uuid
        check_raw_dataset(g["rawdata"], 4 * 5)
        assert g["rawdata"][()].tobytes() == bytes(range(20))
        assert "format" not in g.attrs

        gj = f[f"images/{jpeg.uuid}"]
        assert gj.attrs["format"] == "jpeg" and is_vlen_utf8(attr_type(gj, "format"))
        assert gj.attrs["camera_intrinsics_uuid"] == ci.uuid
        assert (gj.attrs["width"], gj.attrs["height"]) == (640, 480)
        check_raw_dataset(gj["rawdata"], len(b"\xff\xd8\xff\xe0 jpeg bytes"))


def test_label_datasets(written: dict[str, object]) -> None:
    img, pc = written["img"], written["pc"]
    assert isinstance(img, Image) and isinstance(pc, PointCloud)
    with h5py.File(written["path"], "r") as f:  # type: ignore[arg-type]
        g = f[f"images/{img.uuid}"]
        assert is_vlen_utf8(g["label_objects"].id.get_type())
        assert [v.decode() for v in g["label_objects"][()]] == ["car", "dog"]
        assert is_int(g["labelIdDatumaro_objects"].id.get_type(), 4, True)
        assert g["labelIdDatumaro_objects"][()].tolist() == [1, -1]
        assert is_vlen_utf8(g["labelInstances_objects"].id.get_type())
        assert g["labelInstances_objects"].shape == (2,)  # empty or as long as the labels
        assert g["labelInstances_objects"][0].decode() == img.labels[0].instance_uuid
        assert is_int(g["labelInstancesIdDatumaro_objects"].id.get_type(), 4, True)
        ds = g["datumaroJson_objects"]
        assert ds.shape == () and is_vlen_utf8(ds.id.get_type())
        assert g["labelConfidence_objects"].dtype == np.float32  # sensorvault extra

        gp = f[f"pointclouds/{pc.uuid}"]
        for prefix in (
            "label_",
            "labelIdDatumaro_",
            "labelInstances_",
            "labelInstancesIdDatumaro_",
            "datumaroJson_",
        ):
            assert f"{prefix}ground" in gp  # all five, always
        assert gp["labelInstances_ground"].shape == (0,)


def test_camera_intrinsics_group(written: dict[str, object]) -> None:
    ci = written["ci"]
    assert isinstance(ci, CameraIntrinsics)
    with h5py.File(written["path"], "r") as f:  # type: ignore[arg-type]
        g = f[f"cameraintrinsics/{ci.uuid}"]
        check_header(g, "camera")
        for name in ("height", "width", "binning_x", "binning_y"):
            assert is_int(attr_type(g, name), 4, False)
        assert is_vlen_utf8(attr_type(g, "distortion_model"))
        assert g.attrs["distortion_model"] == "plumb_bob"
        for name, n in (
            ("distortion", 5),
            ("intrinsic_matrix", 9),
            ("rectification_matrix", 9),
            ("projection_matrix", 12),
        ):
            assert is_float(attr_type(g, name), 8) and attr_shape(g, name) == (n,)
        assert g.attrs["intrinsic_matrix"].tolist() == [500.0, 0, 320, 0, 500, 240, 0, 0, 1]
        for name in ("x_offset", "y_offset", "height", "width"):
            assert is_int(attr_type(g, f"region_of_interest/{name}"), 4, False)
        assert is_hdf5_bool(attr_type(g, "region_of_interest/do_rectify"))
        assert is_float(attr_type(g, "max_viewing_distance"), 8)
        assert g.attrs["max_viewing_distance"] == 25.0


def test_point_cloud_group(written: dict[str, object]) -> None:
    pc = written["pc"]
    assert isinstance(pc, PointCloud)
    with h5py.File(written["path"], "r") as f:  # type: ignore[arg-type]
        g = f[f"pointclouds/{pc.uuid}"]
        check_header(g, "lidar")
        for name in ("height", "width", "point_step", "row_step"):
            assert is_int(attr_type(g, name), 4, False)
        assert is_hdf5_bool(attr_type(g, "is_bigendian"))
        assert is_hdf5_bool(attr_type(g, "is_dense"))
        assert is_vlen_utf8(attr_type(g, "field_name"))
        assert [str(v) for v in g.attrs["field_name"]] == ["x", "y", "z"]
        assert is_int(attr_type(g, "field_offset"), 4, False)
        assert is_int(attr_type(g, "field_datatype"), 1, False)
        assert g.attrs["field_datatype"].tolist() == [7, 7, 7]
        assert is_int(attr_type(g, "field_count"), 4, False)
        assert is_float(attr_type(g, "boundingbox"), 4) and attr_shape(g, "boundingbox") == (6,)
        check_raw_dataset(g["points"], 24)
        assert g["points"][()].tobytes() == bytes(pc.data)


def test_transform_groups(written: dict[str, object]) -> None:
    with h5py.File(written["path"], "r") as f:  # type: ignore[arg-type]
        g = f["tf/map_robot_base"]  # '/' inside frame ids becomes '_'
        assert g.attrs["PARENT_FRAME"] == "map" and g.attrs["CHILD_FRAME"] == "robot/base"
        assert is_vlen_utf8(attr_type(g, "PARENT_FRAME"))
        assert is_vlen_utf8(attr_type(g, "CHILD_FRAME"))
        assert is_int(attr_type(g, "size"), 8, False) and int(g.attrs["size"]) == 300
        for name, width, check in (
            ("time", 2, lambda t: is_int(t, 8, True)),
            ("translation", 3, lambda t: is_float(t, 8)),
            ("rotation", 4, lambda t: is_float(t, 8)),
        ):
            ds = g[name]
            assert check(ds.id.get_type())
            assert ds.shape == (300, width) and ds.maxshape == (None, width)
            assert ds.chunks is not None
        assert g["time"][5].tolist() == [STAMP // 10**9, STAMP % 10**9 + 5]
        assert g["translation"][7].tolist() == [7.0, 0.0, 0.0]
        assert g["rotation"][7].tolist() == [0.0, 0.0, 0.0, 1.0]
        s = f["tf_static/robot_base_camera"]
        assert s.attrs["PARENT_FRAME"] == "robot/base" and int(s.attrs["size"]) == 1


def _tool(name: str) -> str:
    exe = shutil.which(name)
    assert exe is not None, f"{name} (Debian hdf5-tools, libhdf5 1.10) must be installed"
    return exe


def test_libhdf5_1_10_tools_read_the_file(written: dict[str, object]) -> None:
    path = str(written["path"])
    ls = subprocess.run([_tool("h5ls"), "-r", path], capture_output=True, text=True, timeout=60)
    assert ls.returncode == 0, ls.stderr
    assert "/tf/map_robot_base/time" in ls.stdout
    head = subprocess.run([_tool("h5dump"), "-H", path], capture_output=True, text=True, timeout=60)
    assert head.returncode == 0, head.stderr
    assert 'ATTRIBUTE "region_of_interest/do_rectify"' in head.stdout
    full = subprocess.run([_tool("h5dump"), path], capture_output=True, text=True, timeout=60)
    assert full.returncode == 0, full.stderr
    assert "spec project" in full.stdout
    assert "1700000123" in full.stdout


# ---------------------------------------------------------------- the default mode
KIB = 1024
INDEX_FIELDS = [  # recorder/layout.py, packed small images: PACKED_IMAGE_DTYPE
    ("uuid", "S36"),
    ("block", "<u4"),
    ("offset", "<u8"),
    ("nbytes", "<u8"),
    ("stamp_seconds", "<i8"),
    ("stamp_nanos", "<i4"),
    ("header_seq", "<u4"),
    ("height", "<u4"),
    ("width", "<u4"),
    ("step", "<u4"),
    ("is_bigendian", "|b1"),
    ("frame_id", "<u4"),
    ("encoding", "<u4"),
    ("camera_intrinsics_uuid", "<u4"),
    ("format", "<u4"),
]


def _plain_image(i: int, size: int, **kw: object) -> Image:
    return Image(
        uuid=str(uuid.uuid4()),
        header=Header(STAMP + i, "/camera", i),
        height=1,
        width=size,
        encoding="mono8",
        is_bigendian=False,
        step=size,
        data=bytes((i + j) % 256 for j in range(size)),
        **kw,  # type: ignore[arg-type]
    )


@pytest.fixture(scope="module")
def default_mode(tmp_path_factory: pytest.TempPathFactory) -> dict[str, object]:
    """A file of the writer's default: small images packed, 256 KiB and up in groups."""
    path = tmp_path_factory.mktemp("spec_default") / f"{uuid.uuid4()}.h5"
    small = [_plain_image(i, 10 * KIB) for i in range(3)]
    jpeg = _plain_image(3, 100, compressed_format="jpeg")
    large = _plain_image(4, 256 * KIB)  # the threshold itself keeps its group
    labelled = _plain_image(5, 10 * KIB, labels=[Label("objects", "car")])
    w = ProjectWriter(path, project_uuid=path.stem, name="default", frame_id="map")
    for img in small[:2]:
        w.write_image(img)
    w.flush()  # block 0
    for img in (small[2], jpeg, large, labelled):
        w.write_image(img)
    w.close()  # block 1
    return {"path": path, "packed": [*small, jpeg], "groups": [large, labelled]}


def test_default_mode_packs_small_images_into_the_documented_store(
    default_mode: dict[str, object],
) -> None:
    packed, groups = default_mode["packed"], default_mode["groups"]
    assert isinstance(packed, list) and isinstance(groups, list)
    with h5py.File(default_mode["path"], "r") as f:  # type: ignore[arg-type]
        assert sorted(f["images"]) == sorted(img.uuid for img in groups)
        for img in groups:
            check_raw_dataset(f[f"images/{img.uuid}/rawdata"], len(img.data))
        store = f["sensorvault/packed/images"]
        assert sorted(store) == ["blob_000000", "blob_000001", "index", "strings"]
        index = store["index"]
        assert index.dtype == np.dtype(INDEX_FIELDS)
        assert index.ndim == 1 and index.maxshape == (None,) and index.chunks is not None
        strings = store["strings"]
        assert is_vlen_utf8(strings.id.get_type()) and strings.maxshape == (None,)
        text = [v.decode() for v in strings[()]]
        rows = index[()]
        assert [r["uuid"].decode() for r in rows] == [img.uuid for img in packed]
        for row, img in zip(rows, packed, strict=True):
            blob = store[f"blob_{int(row['block']):06d}"]
            check_raw_dataset(blob, blob.shape[0])
            start, n = int(row["offset"]), int(row["nbytes"])
            assert n == len(img.data) and blob[start : start + n].tobytes() == img.data
            assert (int(row["stamp_seconds"]), int(row["stamp_nanos"])) == divmod(
                img.header.stamp_ns, 10**9
            )
            assert int(row["header_seq"]) == img.header.seq
            assert (int(row["height"]), int(row["width"]), int(row["step"])) == (
                img.height, img.width, img.step
            )
            assert not row["is_bigendian"]
            assert text[row["frame_id"]] == "camera"  # leading '/' stripped
            assert text[row["encoding"]] == "mono8"
            assert text[row["camera_intrinsics_uuid"]] == ""
            assert text[row["format"]] == img.compressed_format
        assert [int(r["block"]) for r in rows] == [0, 0, 1, 1]


def test_libhdf5_1_10_tools_read_the_default_mode_file(default_mode: dict[str, object]) -> None:
    path = str(default_mode["path"])
    ls = subprocess.run([_tool("h5ls"), "-r", path], capture_output=True, text=True, timeout=60)
    assert ls.returncode == 0, ls.stderr
    assert "/sensorvault/packed/images/blob_000001" in ls.stdout
    full = subprocess.run([_tool("h5dump"), path], capture_output=True, text=True, timeout=60)
    assert full.returncode == 0, full.stderr
    assert 'DATASET "index"' in full.stdout and '"mono8"' in full.stdout
