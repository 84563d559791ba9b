"""The writer's direct libhdf5 path (recorder.h5capi) writes the same file as h5py's API."""

from __future__ import annotations

import re
import shutil
import subprocess
import uuid as uuid_mod
from pathlib import Path

import h5py
import numpy as np
import pytest

from recorder import h5capi, layout
from recorder import h5writer as W
from recorder.model import Header, Image, Label, PointCloud, PointField

KIB = 1024


def _messages() -> tuple[list[Image], PointCloud]:
    images = [
        Image(
            uuid=str(uuid_mod.UUID(int=i + 1)),
            header=Header(1_700_000_000 * 10**9 + i * 7, "/cam é", 2**32 + i),  # seq wraps
            height=1,
            width=size,
            encoding="mono8",
            is_bigendian=bool(i % 2),
            step=size,
            data=bytes((i + j) % 256 for j in range(size)),
            camera_intrinsics_uuid=str(uuid_mod.UUID(int=99)) if i else "",
            compressed_format="png" if i == 2 else "",
            labels=[Label("objects", "car")] if i == 3 else [],
        )
        for i, size in enumerate((0, 300 * KIB, 17, 5, 600 * KIB))
    ]
    pts = np.arange(30, dtype=np.float32)
    pc = PointCloud(
        uuid=str(uuid_mod.UUID(int=50)),
        header=Header(1_700_000_000 * 10**9, "lidar", 3),
        height=1,
        width=10,
        fields=[PointField("x", 0, 7, 1), PointField("y", 4, 7, 1), PointField("z", 8, 7, 1)],
        is_bigendian=False,
        point_step=12,
        row_step=120,
        data=pts.tobytes(),
        is_dense=True,
        boundingbox=np.zeros(6, np.float32),
    )
    return images, pc


def _write(path: Path) -> None:
    images, pc = _messages()
    with W.ProjectWriter(path, project_uuid=str(uuid_mod.UUID(int=7)), name="p",
                         frame_id="map", pack_below=0) as w:  # fmt: skip
        for img in images:
            w.write_image(img)
        w.write_pointcloud(pc)


def h5dump_text(path: Path) -> str:
    exe = shutil.which("h5dump")
    assert exe is not None, "h5dump (Debian hdf5-tools) must be installed"
    out = subprocess.run([exe, "-p", "-H", str(path)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    text = out.stdout.replace(str(path), "FILE")
    # the only difference allowed: the wall-clock root attributes
    return re.sub(r'(ATTRIBUTE "sensorvault_(started|closed)_ns".*?\n\s*\}\n)', "", text,
                  flags=re.S)  # fmt: skip


@pytest.mark.parametrize("templates", [False, True])
def test_direct_calls_write_what_h5py_writes(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, templates: bool
) -> None:
    """Byte for byte where image groups are made attribute by attribute; with templates
    (h5capi.GroupTemplates, the default) the same but for the raw data's addresses (a
    copied group's object header is laid out in one piece, tests/test_h5_template.py)."""
    assert h5capi.LIB is not None  # h5py's libhdf5 is found in this process
    assert W._FAST and W._TEMPLATES
    monkeypatch.setattr(W, "_TEMPLATES", templates)
    fast = tmp_path / "fast" / layout.file_name(str(uuid_mod.UUID(int=7)))
    slow = tmp_path / "slow" / layout.file_name(str(uuid_mod.UUID(int=7)))
    fast.parent.mkdir()
    slow.parent.mkdir()
    _write(fast)
    monkeypatch.setattr(W, "_FAST", False)
    _write(slow)
    if templates:
        assert (re.sub(r"OFFSET \d+", "OFFSET x", h5dump_text(fast))
                == re.sub(r"OFFSET \d+", "OFFSET x", h5dump_text(slow)))  # fmt: skip
    else:
        assert h5dump_text(fast) == h5dump_text(slow)
    images, pc = _messages()
    for path in (fast, slow):
        with h5py.File(path, "r") as f:
            for img in images:
                g = f[f"{layout.GROUP_IMAGES}/{img.uuid}"]
                assert g[layout.DATASET_RAWDATA][()].tobytes() == img.data
                assert g.attrs[layout.ATTR_FRAME_ID] == "cam é"
                assert int(g.attrs[layout.ATTR_HEADER_SEQ]) == img.header.seq & 0xFFFFFFFF
                assert bool(g.attrs[layout.ATTR_IS_BIGENDIAN]) == img.is_bigendian
                assert (layout.ATTR_FORMAT in g.attrs) == bool(img.compressed_format)
            g = f[f"{layout.GROUP_POINTCLOUDS}/{pc.uuid}"]
            assert g[layout.DATASET_POINTS][()].tobytes() == pc.data


def test_a_failing_libhdf5_call_raises_and_the_writer_reports_it(tmp_path: Path) -> None:
    path = tmp_path / "x.h5"
    with h5py.File(path, "w") as f:
        gid = f.create_group("g").id
        h5capi.scalar_attr(gid.id, b"a", h5capi.I64, 5)
        with pytest.raises(h5capi.H5CallError, match="'a'"):
            h5capi.scalar_attr(gid.id, b"a", h5capi.I64, 6)  # exists already
        assert int(f["g"].attrs["a"]) == 5


def _open_ids(f: h5py.File) -> int:
    return int(h5py.h5f.get_obj_count(f.id, h5py.h5f.OBJ_ALL))


def test_a_failing_attribute_closes_the_new_group_and_raises(tmp_path: Path) -> None:
    with h5py.File(tmp_path / "x.h5", "w") as f:
        before = _open_ids(f)
        attrs = [(b"a", h5capi.I64, 1), (b"s", h5capi.STR, "é".encode()), (b"a", h5capi.I64, 2)]
        with pytest.raises(h5capi.H5CallError, match="'a'"):  # the second "a" exists
            h5capi.group_with_attrs(f.id.id, b"g", W._GCPL.id, attrs)
        assert _open_ids(f) == before  # the group's handle was closed
        assert int(f["g"].attrs["a"]) == 1 and f["g"].attrs["s"] == "é"
        gid = h5capi.group_with_attrs(f.id.id, b"h", W._GCPL.id, attrs[:2])
        assert _open_ids(f) == before + 1
        h5capi.close_group(gid)
        assert _open_ids(f) == before
        assert dict(f["h"].attrs) == {"a": 1, "s": "é"}


def test_datasets_made_one_after_another_get_their_own_extent(tmp_path: Path) -> None:
    """The writer reuses one dataspace for every raw dataset (set to each one's size)."""
    rng = np.random.default_rng(5)
    sizes = [5, 0, 100_000, 1, 70_000]
    datas = [rng.integers(0, 256, n, dtype=np.uint8) for n in sizes]
    with h5py.File(tmp_path / "x.h5", "w") as f:
        group = f.create_group("g")  # kept: its handle is the location
        loc = group.id.id
        before = _open_ids(f)
        for i, d in enumerate(datas):
            name = f"d{i}".encode()
            if i == 4:  # the write-behind allocation: first byte only, the rest is ours
                did, offset = h5capi.raw_dataset_allocated(loc, name, d.size, W._DCPL.id,
                                                           int(d[0]))  # fmt: skip
                h5capi.close_dataset(did)
                f.flush()
                with open(f.filename, "r+b") as fh:
                    fh.seek(offset)
                    fh.write(d.tobytes())
            else:
                offset = h5capi.raw_dataset(loc, name, d.size, W._DCPL.id,
                                            d.ctypes.data if d.size else 0)  # fmt: skip
                assert (offset is None) == (d.size == 0)
        assert _open_ids(f) == before
    with h5py.File(tmp_path / "x.h5", "r") as f:
        for i, d in enumerate(datas):
            ds = f["g"][f"d{i}"]
            assert ds.shape == (d.size,) and ds.maxshape == (d.size,)
            assert ds[()].tobytes() == d.tobytes()
