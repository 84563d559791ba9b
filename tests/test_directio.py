"""Direct I/O of large payloads (recorder.directio): the split, the mount lookup, and files
written with it holding exactly what the buffered path writes."""

from __future__ import annotations

import os
import random
import re
import shutil
import uuid
from pathlib import Path

import h5py
import numpy as np
import pytest

from recorder import directio
from recorder import h5writer as W
from recorder import layout as L
from recorder.config import config_from_mapping, parse_direct_io
from recorder.errors import ConfigError, WriterError
from recorder.h5reader import ProjectReader
from recorder.model import Header, Image, PointCloud, PointField
from tests.test_h5_fastpath import h5dump_text
from tests.test_recover import h5tools_ok

A = directio.ALIGN
KIB = 1024


# ---------------------------------------------------------------- plan (pure)
def _check_plan(offset: int, n: int, piece: int) -> list[tuple[int, int, bool]]:
    parts = directio.plan(offset, n, A, piece)
    pos = 0
    for start, stop, direct in parts:
        assert start == pos and stop > start
        pos = stop
        if direct:
            assert (offset + start) % A == 0 and (stop - start) % A == 0
            assert stop - start <= piece
    assert pos == n
    return parts


def test_plan_covers_the_payload_with_aligned_direct_ranges() -> None:
    rng = random.Random(5)
    for _ in range(2000):
        offset = rng.choice([0, A, 7 * A, 123 * A, 5, A + 1])
        n = rng.choice([0, 1, A, 2 * A, 3 * A, 3 * A + 1, 900 * KIB, 921_600, 4 << 20, 10**7,
                        rng.randrange(1, 3 << 20)])
        piece = rng.choice([A, 64 * KIB, 512 * KIB])
        _check_plan(offset, n, piece)


def test_plan_head_and_tail_are_buffered_the_middle_direct() -> None:
    n = 921_600 + 100  # 640 x 480 x 3 (225 blocks) and a tail
    parts = _check_plan(8 * A, n, 512 * KIB)
    assert parts[0] == (0, A, False)
    assert parts[-1] == (n - n % A, n, False)
    direct = sum(b - a for a, b, d in parts if d)
    assert direct == n - n % A - A
    assert all(d for _, _, d in parts[1:-1])


def test_plan_leaves_unaligned_or_small_payloads_buffered() -> None:
    assert directio.plan(A + 8, 1 << 20) == [(0, 1 << 20, False)]
    assert directio.plan(0, 3 * A - 1) == [(0, 3 * A - 1, False)]
    assert directio.plan(0, 0) == []
    assert directio.plan(0, 4 * A, A, A) == [(0, A, False), (A, 2 * A, True),
                                             (2 * A, 3 * A, True), (3 * A, 4 * A, True)]
    with pytest.raises(ValueError, match="multiple"):
        directio.plan(0, 1 << 20, A, A + 1)


# ---------------------------------------------------------------- mount lookup (pure)
MOUNTINFO = [
    "22 1 254:0 / / rw,relatime shared:1 - ext4 /dev/vda rw",
    "23 22 0:21 / /dev/shm rw,nosuid shared:2 - tmpfs tmpfs rw",
    "24 22 0:22 / /data/my\\040disk rw shared:3 - xfs /dev/vdb rw",
    "25 22 0:23 / /data/my\\040disk/ram rw shared:4 - ramfs none rw",
    "garbage line",
]


@pytest.mark.parametrize(("path", "want"), [
    ("/tmp/x", "ext4"),
    ("/", "ext4"),
    ("/dev/shm", "tmpfs"),
    ("/dev/shm/a/b", "tmpfs"),
    ("/dev/shmx/a", "ext4"),  # a prefix of the name is not the mount
    ("/data/my disk/f.h5", "xfs"),
    ("/data/my disk/ram/f.h5", "ramfs"),
])  # fmt: skip
def test_mount_fstype_takes_the_longest_mount_point(path: str, want: str) -> None:
    assert directio.mount_fstype(MOUNTINFO, path) == want


def test_mount_fstype_without_a_mount_is_none() -> None:
    assert directio.mount_fstype(MOUNTINFO[1:], "/tmp/x") is None


def test_memory_file_systems_are_not_wanted(tmp_path: Path) -> None:
    shm = Path("/dev/shm")
    assert directio.fstype(shm / "f.h5") == "tmpfs"
    assert not directio.wanted(shm / "f.h5")
    assert directio.wanted(tmp_path / "f.h5") == (directio.fstype(tmp_path / "f.h5")
                                                  not in directio.MEMORY_FILESYSTEMS)


# ---------------------------------------------------------------- DirectWriter (files)
def _disk_dir(tmp_path: Path) -> Path:
    """tmp_path, which must be on a file system that takes O_DIRECT (it is here: ext4)."""
    fs = directio.fstype(tmp_path / "x")
    assert fs not in directio.MEMORY_FILESYSTEMS, f"tmp_path is on {fs}: use a disk"
    return tmp_path


def test_direct_writer_writes_every_byte_where_asked(tmp_path: Path) -> None:
    path = _disk_dir(tmp_path) / "f.bin"
    path.write_bytes(b"\xee" * (3 * A))  # bytes before the payload must survive
    fd = os.open(path, os.O_RDWR)
    w = directio.DirectWriter(fd, directio.open_direct(path), piece=64 * KIB)
    try:
        rng = np.random.default_rng(2)
        payload = rng.integers(0, 256, 921_700, dtype=np.uint8).tobytes()
        w.write(payload, 3 * A)
        unaligned = rng.integers(0, 256, 200_000, dtype=np.uint8)
        w.write(unaligned, 3 * A + len(payload))  # not on a block: all buffered
    finally:
        w.close()
        os.close(fd)
    want = len(payload) - len(payload) % A - A
    assert w.direct_bytes == want
    data = path.read_bytes()
    assert data[: 3 * A] == b"\xee" * (3 * A)
    assert data[3 * A : 3 * A + len(payload)] == payload
    assert data[3 * A + len(payload) :] == unaligned.tobytes()


def test_a_short_direct_write_off_a_block_is_finished_buffered(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = _disk_dir(tmp_path) / "f.bin"
    path.write_bytes(b"")
    fd = os.open(path, os.O_RDWR)
    w = directio.DirectWriter(fd, directio.open_direct(path))
    real = os.pwrite

    def short(f: int, data: object, offset: int) -> int:
        if f != w.direct_fd:
            return real(f, data, offset)  # type: ignore[arg-type]
        # as at a file size limit that is not on a block boundary: fewer bytes than asked
        return real(fd, memoryview(data)[:5000], offset)  # type: ignore[arg-type]

    monkeypatch.setattr(directio.os, "pwrite", short)
    payload = os.urandom(300_000)
    try:
        w.write(payload, 0)
    finally:
        monkeypatch.undo()
        w.close()
        os.close(fd)
    assert w.direct_bytes == 5000
    assert path.read_bytes() == payload


def test_a_failed_direct_write_raises_oserror(tmp_path: Path) -> None:
    path = _disk_dir(tmp_path) / "f.bin"
    path.write_bytes(b"")
    fd = os.open(path, os.O_RDWR)
    read_only = os.open(path, os.O_RDONLY)
    w = directio.DirectWriter(fd, read_only)
    try:
        with pytest.raises(OSError):
            w.write(b"x" * (1 << 20), 0)
    finally:
        w.close()
        os.close(fd)


# ---------------------------------------------------------------- ProjectWriter
def _messages() -> tuple[list[Image], PointCloud]:
    rng = np.random.default_rng(9)
    sizes = (64 * KIB, 921_600, (1 << 20) + 1, 300 * KIB + 17, 5 * A, 4 << 20)
    images = [
        Image(str(uuid.UUID(int=i + 1)), Header(10**18 + i, "cam", i), 1, n, "mono8", False, n,
              rng.integers(0, 256, n, dtype=np.uint8).tobytes())
        for i, n in enumerate(sizes)
    ]  # fmt: skip
    pts = rng.random(3 * 50_000, dtype=np.float32)
    pc = PointCloud(str(uuid.UUID(int=50)), Header(10**18, "lidar", 3), 1, 50_000,
                    [PointField("x", 0, 7, 1), PointField("y", 4, 7, 1),
                     PointField("z", 8, 7, 1)], False, 12, 600_000, pts.tobytes(), True,
                    np.zeros(6, np.float32))  # fmt: skip
    return images, pc


def _write(path: Path, direct_io: bool | None) -> bool:
    images, pc = _messages()
    w = W.ProjectWriter(path, project_uuid=str(uuid.UUID(int=7)), name="p", frame_id="map",
                        pack_below=0, direct_io=direct_io)  # fmt: skip
    used = w.direct_io
    with w:
        for i, img in enumerate(images):
            w.write_image(img)
            if i == 2:
                w.flush()
        w.write_pointcloud(pc)
    return used


def _dump_without_offsets(path: Path) -> str:
    """test_h5_fastpath's h5dump -p -H text with the raw data offsets blanked."""
    return re.sub(r"OFFSET \d+", "OFFSET x", h5dump_text(path))


def test_direct_io_writes_the_same_file_as_buffered_writes(tmp_path: Path) -> None:
    d = _disk_dir(tmp_path)
    (d / "direct").mkdir()
    (d / "buffered").mkdir()
    direct = d / "direct" / L.file_name(str(uuid.UUID(int=7)))
    buffered = d / "buffered" / L.file_name(str(uuid.UUID(int=7)))
    assert _write(direct, True) is True
    assert _write(buffered, False) is False
    assert _dump_without_offsets(direct) == _dump_without_offsets(buffered)
    images, pc = _messages()
    for path in (direct, buffered):
        with ProjectReader(path) as r:
            for img in images:
                assert bytes(r.read_image(img.uuid).data) == img.data
        with h5py.File(path, "r") as f:
            assert f[f"{L.GROUP_POINTCLOUDS}/{pc.uuid}/{L.DATASET_POINTS}"][()].tobytes() == pc.data
            offsets = [f[f"{L.GROUP_IMAGES}/{img.uuid}/{L.DATASET_RAWDATA}"].id.get_offset()
                       for img in images if len(img.data) >= directio.ALIGN_MIN]
        if path == direct:  # every payload from ALIGN_MIN on starts on a block boundary
            assert len(offsets) == 5 and all(o % A == 0 for o in offsets), offsets
        h5tools_ok(path)


def test_auto_is_direct_on_disk_and_buffered_on_tmpfs(tmp_path: Path) -> None:
    d = _disk_dir(tmp_path)
    assert _write(d / "a.h5", None) is True
    shm = Path("/dev/shm") / f"sv-test-{uuid.uuid4()}"
    shm.mkdir()
    try:
        assert _write(shm / "a.h5", None) is False
    finally:
        shutil.rmtree(shm)


def test_direct_io_on_where_refused_is_a_writer_error_and_leaves_no_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def refuse(path: Path) -> int:
        raise directio.DirectIOError(22, f"{path}: no direct I/O here: Invalid argument")

    monkeypatch.setattr(directio, "open_direct", refuse)
    path = _disk_dir(tmp_path) / "f.h5"
    with pytest.raises(WriterError, match="no direct I/O here"):
        W.ProjectWriter(path, project_uuid=str(uuid.uuid4()), name="p", frame_id="map",
                        direct_io=True)  # fmt: skip
    assert not path.exists()
    assert _write(path, None) is False  # auto falls back to buffered writes


def test_config_direct_io_values() -> None:
    assert parse_direct_io("auto") is None
    assert parse_direct_io("on") is True
    assert parse_direct_io("off") is False
    assert config_from_mapping({"direct_io": "off"}).direct_io is False
    with pytest.raises(ConfigError, match="direct_io"):
        config_from_mapping({"direct_io": "yes"}, origin="r.toml")
    with pytest.raises(ConfigError, match="direct_io"):
        config_from_mapping({"direct_io": True}, origin="r.toml")
