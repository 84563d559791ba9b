"""The packed small-image layout: buffer rules (pure), writer -> reader -> server loader."""

from __future__ import annotations

import os
import subprocess
import uuid as uuid_mod
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest

from recorder import layout as L
from recorder.errors import WriterError
from recorder.h5lock import H5_LOCK
from recorder.h5reader import ProjectReader
from recorder.h5writer import KIND_IMAGE, ProjectWriter
from recorder.model import Header, Image, Label
from recorder.packing import PackBuffer, should_pack, summary_rows

NS = 1_000_000_000
T0 = 1_700_000_000 * NS


def _add(buf: PackBuffer, uid: str, payload: bytes | np.ndarray, seq: int = 0,
         frame: str = "cam") -> None:
    n = len(payload)
    buf.add(uid.encode(), payload, 1, 2, seq, 1, n, n, False, frame, "mono8", "", "")


# ---------------------------------------------------------------- pure
def test_mutable_payloads_are_copied_immutable_ones_referenced() -> None:
    buf = PackBuffer()
    src = bytes(range(10))
    mutable = np.arange(5, dtype=np.uint8)
    _add(buf, "a", np.frombuffer(src, np.uint8)[2:6])  # a read-only view of bytes
    _add(buf, "b", mutable)
    mutable[:] = 99  # the caller reuses its buffer after write_image returned
    block = buf.take()
    assert block is not None
    assert block.parts[0].base is not None  # kept by reference, not copied
    assert block.payload == bytes([2, 3, 4, 5, 0, 1, 2, 3, 4])


def test_read_only_views_of_bytes_or_a_read_only_mmap_are_immutable(tmp_path: Path) -> None:
    import mmap

    from recorder.packing import immutable

    path = tmp_path / "bag.bin"
    path.write_bytes(bytes(range(256)) * 64)
    with open(path, "rb") as f:
        ro = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)  # as rosbag1_raw maps a bag
    rw = mmap.mmap(-1, 4096)
    arr = bytearray(100)
    assert immutable(b"abc")
    assert immutable(np.frombuffer(memoryview(b"abcdef")[1:4], np.uint8))
    assert immutable(np.frombuffer(memoryview(ro)[100:2000], np.uint8).reshape(-1)[5:])
    assert not immutable(np.frombuffer(memoryview(rw)[:100], np.uint8))
    assert not immutable(np.frombuffer(memoryview(arr).toreadonly(), np.uint8))  # a bytearray
    assert not immutable(np.zeros(10, np.uint8))
    ro_view = np.zeros(10, np.uint8)
    ro_view.flags.writeable = False  # read-only, but its owner can still change it
    assert not immutable(ro_view)


def test_pwrite_all_writes_mixed_part_sizes_back_to_back(tmp_path: Path) -> None:
    # small parts go out copied into a staging buffer, large ones in a pwrite each: the bytes
    # must land back to back at the offset either way, with empty parts skipped
    from recorder.h5packed import pwrite_all

    rng = np.random.default_rng(7)
    sizes = [1, 10 << 10, 0, 100 << 10, 40 << 10, 5, 32 << 10, (32 << 10) - 1, 1 << 20, 3]
    parts: list[bytes | np.ndarray] = [rng.integers(0, 256, n, dtype=np.uint8) for n in sizes]
    parts[1] = bytes(parts[1])
    path = tmp_path / "blob.bin"
    path.write_bytes(b"x" * 4096)
    fd = os.open(path, os.O_RDWR)
    try:
        pwrite_all(fd, parts, 100)
    finally:
        os.close(fd)
    want = b"".join(bytes(p) for p in parts)
    got = path.read_bytes()
    assert got[:100] == b"x" * 100 and got[100:] == want


def test_pwrite_all_stages_runs_longer_than_its_buffer_and_resumes_short_writes(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # 2.5 MiB of odd-sized small parts (several staging buffers' worth, split between parts)
    # around one large part, through a pwrite that writes at most 7000 bytes per call
    from recorder import h5packed

    rng = np.random.default_rng(11)
    sizes = [int(n) for n in rng.integers(1, 32 << 10, 150)]
    sizes.insert(70, 200 << 10)
    parts: list[bytes | np.ndarray] = [bytes(rng.integers(0, 256, n, dtype=np.uint8))
                                       for n in sizes]
    real = os.pwrite
    calls = []

    def short(fd: int, data: Any, offset: int) -> int:
        calls.append(len(data))
        return real(fd, memoryview(data)[:7000], offset)

    monkeypatch.setattr(os, "pwrite", short)  # the one os module h5packed writes through
    path = tmp_path / "blob.bin"
    path.write_bytes(b"")
    fd = os.open(path, os.O_RDWR)
    try:
        h5packed.pwrite_all(fd, parts, 3)
    finally:
        os.close(fd)
    assert path.read_bytes() == b"\0" * 3 + b"".join(bytes(p) for p in parts)
    assert max(calls) <= h5packed._STAGING_BYTES  # small parts went out via the buffer
    assert max(calls) > 32 << 10


def test_should_pack_only_small_unlabelled_images_when_enabled() -> None:
    assert should_pack(100, 1000, False)
    assert not should_pack(1000, 1000, False)  # the threshold itself goes to a group
    assert not should_pack(100, 1000, True)  # labels live in the data group
    assert not should_pack(100, 0, False)  # off


def test_pack_buffer_offsets_blocks_and_string_codes() -> None:
    buf = PackBuffer()
    assert buf.take() is None
    _add(buf, "a", b"xyz")
    _add(buf, "b", np.frombuffer(b"hello", np.uint8), seq=2**32 + 5)
    assert (buf.pending_rows, buf.pending_bytes) == (2, 8)
    block = buf.take()
    assert block is not None and block.block == 0
    assert block.payload == b"xyzhello" and block.nbytes == 8
    assert block.rows["offset"].tolist() == [0, 3] and block.rows["nbytes"].tolist() == [3, 5]
    assert block.rows["uuid"].tolist() == [b"a", b"b"] and block.rows["header_seq"][1] == 5
    assert block.first_code == 0 and block.new_strings == ("cam", "mono8", "")
    assert block.rows["frame_id"].tolist() == [0, 0] and block.rows["format"].tolist() == [2, 2]
    _add(buf, "c", b"!", frame="lidar")
    _add(buf, "d", b"?")
    second = buf.take()
    assert second is not None and second.block == 1 and second.rows["offset"].tolist() == [0, 1]
    assert second.first_code == 3 and second.new_strings == ("lidar",)
    assert second.rows["frame_id"].tolist() == [3, 0]
    assert block.payload == b"xyzhello"
    table = summary_rows(np.concatenate([block.rows, second.rows]), buf.strings)
    assert table["frame_id"].tolist() == ["cam", "cam", "lidar", "cam"]
    assert table["uuid"].tolist() == [b"a", b"b", b"c", b"d"]
    assert table["encoding"].tolist() == ["mono8"] * 4 and table["width"].tolist() == [3, 5, 1, 1]


# ---------------------------------------------------------------- file round trip
def _image(i: int, size: int, labels: list[Label] | None = None) -> Image:
    rng = np.random.default_rng(i)
    return Image(
        uuid=str(uuid_mod.uuid4()),
        header=Header(T0 + i * NS // 10, "/camera", i),
        height=1,
        width=size,
        encoding="mono8",
        is_bigendian=False,
        step=size,
        data=rng.integers(0, 256, size, dtype=np.uint8),
        camera_intrinsics_uuid=str(uuid_mod.UUID(int=7)),
        compressed_format="png" if i % 3 == 0 else "",
        labels=labels or [],
    )


def _write(path: Path, images: list[Image], pack_below: int, flush_every: int = 0) -> str:
    pid = str(uuid_mod.uuid4())
    with ProjectWriter(path / L.file_name(pid), project_uuid=pid, name="p", frame_id="map",
                       pack_below=pack_below) as w:
        for i, img in enumerate(images, 1):
            w.write_image(img)
            if flush_every and i % flush_every == 0:
                w.flush()
    return pid


def _same(a: Image, b: Image) -> None:
    assert (a.uuid, a.header, a.height, a.width, a.encoding, a.step, a.is_bigendian) == (
        b.uuid, b.header, b.height, b.width, b.encoding, b.step, b.is_bigendian)
    assert a.camera_intrinsics_uuid == b.camera_intrinsics_uuid
    assert a.compressed_format == b.compressed_format
    assert np.asarray(a.data).tobytes() == np.asarray(b.data).tobytes()


def _normalized(img: Image) -> Image:
    return Image(img.uuid, Header(img.header.stamp_ns, "camera", img.header.seq), img.height,
                 img.width, img.encoding, img.is_bigendian, img.step, img.data,
                 img.camera_intrinsics_uuid, img.compressed_format, img.labels)


def test_small_images_are_packed_large_ones_keep_their_group(tmp_path: Path) -> None:
    small = [_image(i, 100 + i) for i in range(30)]
    large = [_image(100 + i, 5000) for i in range(3)]
    labelled = _image(200, 50, [Label("objects", "car")])
    images = small[:10] + large[:1] + small[10:] + large[1:] + [labelled]
    pid = _write(tmp_path, images, pack_below=1000, flush_every=7)
    path = tmp_path / L.file_name(pid)
    with ProjectReader(path) as r:
        assert r.image_uuids() == sorted([i.uuid for i in large] + [labelled.uuid])
        assert r.packed_image_uuids() == sorted(i.uuid for i in small)
        for img in images:
            _same(r.read_image(img.uuid), _normalized(img))
        assert [lb.name for lb in r.read_image(labelled.uuid).labels] == ["car"]
        meta = r.read_image(small[0].uuid, with_data=False)
        assert meta.header.stamp_ns == small[0].header.stamp_ns and np.asarray(meta.data).size == 0
        summary = r.index_tables()
        assert summary.from_summary_tables
        assert sorted(u.decode() for u in summary.images["uuid"]) == sorted(i.uuid for i in images)
    with H5_LOCK, h5py.File(path, "r") as f:
        blocks = [n for n in f[L.PACKED_IMAGES] if n.startswith(L.PACKED_BLOB_PREFIX)]
        assert len(blocks) >= 4  # one block per flush that had packed images pending


def test_reader_scans_packed_images_without_summary(tmp_path: Path) -> None:
    images = [_image(i, 64) for i in range(12)] + [_image(50, 4096)]
    pid = _write(tmp_path, images, pack_below=1024)
    path = tmp_path / L.file_name(pid)
    with ProjectReader(path) as r:
        with_summary = r.index_tables().images
    with H5_LOCK, h5py.File(path, "r+") as f:
        del f[L.GROUP_SUMMARY]
    with ProjectReader(path) as r:
        scanned = r.index_tables()
    assert not scanned.from_summary_tables
    key = lambda t: sorted(t.tolist())  # noqa: E731
    assert key(scanned.images) == key(with_summary)


def test_many_small_images_span_several_blocks(tmp_path: Path) -> None:
    size = 200_000
    n = L.PACKED_BLOCK_BYTES // size * 2 + 3
    images = [_image(i, size) for i in range(n)]
    pid = _write(tmp_path, images, pack_below=size + 1)
    with ProjectReader(tmp_path / L.file_name(pid)) as r:
        assert len(r.packed_image_uuids()) == n
        for img in (images[0], images[n // 2], images[-1]):
            _same(r.read_image(img.uuid), _normalized(img))
    with H5_LOCK, h5py.File(tmp_path / L.file_name(pid), "r") as f:
        assert len([k for k in f[L.PACKED_IMAGES] if k.startswith(L.PACKED_BLOB_PREFIX)]) >= 3


def test_labels_for_a_packed_image_move_it_to_its_group(tmp_path: Path) -> None:
    pid = str(uuid_mod.uuid4())
    img = _image(1, 10)
    with ProjectWriter(tmp_path / L.file_name(pid), project_uuid=pid, name="p", frame_id="map",
                       pack_below=100) as w:
        w.write_image(img)
        w.add_labels(img.uuid, KIND_IMAGE, [Label("objects", "car")])
        with pytest.raises(WriterError, match="already written"):
            w.write_image(img)
    with ProjectReader(tmp_path / L.file_name(pid)) as r:
        assert r.packed_image_uuids() == [] and r.image_uuids() == [img.uuid]
        got = r.read_image(img.uuid)
        _same(got, _normalized(img))
        assert [lb.name for lb in got.labels] == ["car"]
        assert len(r.index_tables().labels) == 1


def test_server_loads_and_serves_packed_images(tmp_path: Path) -> None:
    from server.loader import load_directory
    from server.query import Query, TimeInterval

    images = [_image(i, 32) for i in range(20)] + [_image(40, 3000)]
    _write(tmp_path, images, pack_below=1000)
    report = load_directory(tmp_path)
    [project] = report.projects
    assert project.image_count == 21
    window = Query(intervals=(TimeInterval(T0, T0 + 5 * NS // 10),)).validate()
    got = sorted(rec.uuid for rec in project.index.query(window))
    assert got == sorted(i.uuid for i in images[:6])


def test_libhdf5_110_reads_the_packed_store(tmp_path: Path) -> None:
    pid = _write(tmp_path, [_image(i, 16) for i in range(5)], pack_below=100)
    out = subprocess.run(["h5dump", "-d", f"/{L.PACKED_IMAGES}/{L.PACKED_INDEX}", "-d",
                          f"/{L.PACKED_IMAGES}/{L.PACKED_STRINGS}",
                          str(tmp_path / L.file_name(pid))], capture_output=True, text=True,
                         check=False)
    assert out.returncode == 0, out.stderr
    assert "camera_intrinsics_uuid" in out.stdout and '"mono8"' in out.stdout


def test_disk_space_is_never_overcommitted_between_measurements(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The writer re-measures free space only every few hundred KiB, but accounts for its own
    writes (and its pending packed images) in between: a device with 3 MiB beyond the reserve
    gets less than that."""
    import os
    from types import SimpleNamespace

    from recorder.errors import DiskFullError

    pid = str(uuid_mod.uuid4())
    path = tmp_path / L.file_name(pid)
    calls = []
    budget = (1 << 20) + (3 << 20)  # the default reserve + 3 MiB

    def fake_statvfs(where: object) -> object:  # the device fills as the file grows
        calls.append(where)
        return SimpleNamespace(f_frsize=1, f_bavail=budget - path.stat().st_size)

    accepted = 0
    with ProjectWriter(path, project_uuid=pid, name="p", frame_id="map",
                       pack_below=1 << 20) as w:
        monkeypatch.setattr(os, "statvfs", fake_statvfs)
        with pytest.raises(DiskFullError):
            for i in range(1000):
                w.write_image(_image(i, 10_000))
                accepted += 10_000
        monkeypatch.undo()
    assert 0 < accepted < 3 << 20
    assert len(calls) < accepted // 10_000  # not measured for every message
    with ProjectReader(path) as r:
        assert len(r.packed_image_uuids()) == accepted // 10_000


def test_vault_returns_packed_payloads_with_data(tmp_path: Path) -> None:
    from server.query import Query
    from server.vault import Vault

    images = [_image(i, 48 + i) for i in range(6)] + [_image(9, 2048)]
    _write(tmp_path, images, pack_below=1000)
    vault, _ = Vault.open(tmp_path)
    records = vault.select(Query().validate())
    assert len(records) == len(images)
    by_uuid = {img.uuid: img for img in images}
    for rec in records:
        got = vault.load(rec).payload
        assert isinstance(got, Image)
        _same(got, _normalized(by_uuid[rec.uuid]))


_KILLED_WRITER = r"""
import os, sys, uuid
import numpy as np
from recorder.h5writer import ProjectWriter
from recorder.model import Header, Image
path, pid = sys.argv[1], sys.argv[2]
w = ProjectWriter(path, project_uuid=pid, name="p", frame_id="map", pack_below=1000)
for i in range(20):
    w.write_image(Image(str(uuid.UUID(int=i + 1)), Header(10**18 + i, "cam"), 1, 100, "mono8",
                        False, 100, np.full(100, i, np.uint8)))
    if i == 11:
        w.flush()
os._exit(0)  # killed: no close, images 12..19 never flushed
"""


def test_recover_keeps_the_packed_images_of_the_last_flush(tmp_path: Path) -> None:
    import sys

    from recorder.recover import recover

    pid = str(uuid_mod.uuid4())
    path = tmp_path / L.file_name(pid)
    subprocess.run([sys.executable, "-c", _KILLED_WRITER, str(path), pid], check=True,
                   timeout=60)
    recover(path)
    with ProjectReader(path) as r:
        assert r.packed_image_uuids() == [str(uuid_mod.UUID(int=i + 1)) for i in range(12)]
        img = r.read_image(str(uuid_mod.UUID(int=12)))
        assert np.asarray(img.data).tolist() == [11] * 100
        summary = r.index_tables()
        assert len(summary.images) == 12
