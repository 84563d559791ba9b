"""Raw data written behind (recorder.writebehind): an immutable payload of
``h5writer._BEHIND_MIN`` bytes or more goes out with pwrite on a background thread while the
next message's metadata is made; the file is the one the synchronous path writes."""

from __future__ import annotations

import errno
import os
import shutil
import signal
import subprocess
import sys
import threading
import uuid
from pathlib import Path

import h5py
import numpy as np
import pytest

from recorder import h5writer as W
from recorder import layout as L
from recorder import writebehind
from recorder.errors import DiskFullError, LayoutError, WriterError
from recorder.h5reader import ProjectReader
from recorder.model import Header, Image, PointCloud, PointField
from recorder.recover import recover
from recorder.superblock import read_superblock
from tests.test_recover import WRITER, h5tools_ok, message_count

SIZE = 100 * 1024
# the crash writer of tests/test_recover.py with an immutable (bytes) payload
BYTES_WRITER = WRITER.replace(
    "data = np.random.default_rng(1).integers(0, 256, size, dtype=np.uint8)",
    "data = np.random.default_rng(1).integers(0, 256, size, dtype=np.uint8).tobytes()",
)


def _cmd(tmp_path: Path, path: Path, loops: int, every: int, kinds: str, journal: bool
         ) -> list[str]:
    script = tmp_path / "bytes_writer.py"
    script.write_text(BYTES_WRITER)
    return [sys.executable, str(script), str(path), str(SIZE), str(loops), str(every), kinds,
            "journal" if journal else "-"]  # fmt: skip


def _image(i: int, data: bytes | np.ndarray) -> Image:
    n = len(data)
    return Image(str(uuid.uuid4()), Header(10**18 + i, "cam", i), 1, n, "mono8", False, n, data)


def _behind_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name == "sensorvault-rawdata"]


def _new(tmp_path: Path, direct_io: bool | None = None) -> W.ProjectWriter:
    path = tmp_path / f"{uuid.uuid4()}.h5"
    return W.ProjectWriter(path, project_uuid=path.stem, name="b", frame_id="map",
                           pack_below=0, direct_io=direct_io)  # fmt: skip


def test_the_crash_writer_payload_is_written_behind() -> None:
    assert W._FAST and SIZE >= W._BEHIND_MIN
    assert "tobytes()" in BYTES_WRITER  # the replacement above took place


def test_raw_bytes_end_the_file_and_truncation_into_them_sets_the_message_aside(
    tmp_path: Path,
) -> None:
    path = tmp_path / f"{uuid.uuid4()}.h5"
    subprocess.run(_cmd(tmp_path, path, 10, 1, "images", False), check=True, timeout=120)
    sb = read_superblock(path)
    assert sb is not None
    with h5py.File(path, "r") as f:
        ends = {n: f[L.GROUP_IMAGES][n][L.DATASET_RAWDATA].id.get_offset() + SIZE
                for n in f[L.GROUP_IMAGES]}
    last = max(ends, key=lambda n: ends[n])
    # the metadata (group, symbol-table node, dataset header) was allocated before the
    # pixels, as a full H5Dwrite allocates them: the last flushed image's pixels end the file
    assert ends[last] == sb.stored_eof
    os.truncate(path, sb.stored_eof - SIZE // 2)
    with pytest.raises(LayoutError, match="truncated"):
        ProjectReader(path)
    result = recover(path)
    assert result.quarantined == [f"/{L.GROUP_IMAGES}/{last}"]
    assert result.images == 9
    want = np.random.default_rng(1).integers(0, 256, SIZE, dtype=np.uint8).tobytes()
    with ProjectReader(path) as r:
        assert len(r.image_uuids()) == 9
        for uid in r.image_uuids():
            assert bytes(r.read_image(uid).data) == want
    h5tools_ok(path)


@pytest.mark.parametrize("journal", [False, True])
def test_kill9_while_writing_behind_keeps_every_flushed_message(
    tmp_path: Path, journal: bool
) -> None:
    path = tmp_path / f"{uuid.uuid4()}.h5"
    proc = subprocess.Popen(_cmd(tmp_path, path, -1, 3, "all", journal), stdout=subprocess.PIPE,
                            text=True)  # fmt: skip
    flushed = 0
    try:
        assert proc.stdout is not None
        for line in proc.stdout:
            flushed = int(line)
            if flushed >= 60:
                break
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
        if proc.stdout is not None:
            proc.stdout.close()
    assert flushed >= 60
    result = recover(path)
    assert result.messages_kept >= flushed
    assert result.messages_kept == message_count(path)
    assert result.quarantined == [] and result.dropped == []
    want = np.random.default_rng(1).integers(0, 256, SIZE, dtype=np.uint8).tobytes()
    with ProjectReader(path) as r:
        uids = r.image_uuids()
        assert len(uids) >= flushed // 3
        for uid in uids:
            assert bytes(r.read_image(uid).data) == want
    h5tools_ok(path)


@pytest.mark.parametrize("direct_io", [None, False])  # None: direct I/O where it helps
def test_payloads_written_behind_are_in_the_file_after_flush(tmp_path: Path,
                                                             direct_io: bool | None) -> None:
    w = _new(tmp_path, direct_io)
    assert w._behind is not None
    # buffered payloads go to the C library's AIO thread, direct ones to Python threads
    assert w._behind.queue.uses_aio == (not w.direct_io)
    rng = np.random.default_rng(3)
    sizes = [SIZE + 1, 3 * SIZE + 7, 256 << 10, (4 << 20) + 3, SIZE]
    datas = [rng.integers(0, 256, n, dtype=np.uint8).tobytes() for n in sizes]
    imgs = [_image(i, d) for i, d in enumerate(datas)]
    for img in imgs:
        w.write_image(img)
    w.flush()
    snapshot = tmp_path / f"{uuid.uuid4()}.h5"
    shutil.copy(w.path, snapshot)  # what the flush made durable, before close
    w.close()
    with ProjectReader(snapshot) as r:
        assert sorted(r.image_uuids()) == sorted(img.uuid for img in imgs)
        for img in imgs:
            assert bytes(r.read_image(img.uuid).data) == img.data
    assert _behind_threads() == []  # the thread ended with the writer


def test_a_mutable_payload_is_written_before_write_image_returns(tmp_path: Path) -> None:
    w = _new(tmp_path)
    buf = np.full(SIZE, 7, np.uint8)  # the caller reuses this buffer
    first = _image(0, buf)
    w.write_image(first)
    buf[:] = 9
    second = _image(1, buf)
    w.write_image(second)
    w.close()
    with h5py.File(w.path, "r") as f:
        assert set(f[L.GROUP_IMAGES][first.uuid][L.DATASET_RAWDATA][()].tolist()) == {7}
        assert set(f[L.GROUP_IMAGES][second.uuid][L.DATASET_RAWDATA][()].tolist()) == {9}


def test_a_failed_write_behind_is_raised_by_the_next_call_and_the_flush_is_kept(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    w = _new(tmp_path)
    kept = _image(0, b"k" * SIZE)
    w.write_image(kept)
    w.flush()

    def full(fd: int, data: object, offset: int, piece: int) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(writebehind, "pwrite_full", full)
    w.write_image(_image(1, b"x" * SIZE))  # accepted; its bytes fail on the thread
    with pytest.raises(DiskFullError, match="disk full"):  # once it waits for them
        for i in range(2, 3 + W._BEHIND_DEPTH):
            w.write_image(_image(i, b"y" * SIZE))
    assert w.closed
    assert _behind_threads() == []
    w.close()  # nothing more to do
    recover(w.path)
    with ProjectReader(w.path) as r:
        assert r.image_uuids() == [kept.uuid]
        assert bytes(r.read_image(kept.uuid).data) == kept.data


def test_a_failed_write_behind_is_raised_by_flush(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    w = _new(tmp_path)

    def broken(fd: int, data: object, offset: int, piece: int) -> None:
        raise OSError(errno.EIO, "Input/output error")

    monkeypatch.setattr(writebehind, "pwrite_full", broken)
    w.write_image(_image(0, b"x" * SIZE))
    with pytest.raises(WriterError, match="Input/output error"):
        w.flush()
    assert w.closed and _behind_threads() == []


def test_a_large_point_cloud_is_written_behind_like_an_image(tmp_path: Path) -> None:
    w = _new(tmp_path)
    pts = np.arange(3 * SIZE // 12 * 3, dtype=np.float32)  # 3 floats per point
    pc = PointCloud(str(uuid.uuid4()), Header(5, "lidar", 1), 1, len(pts) // 3,
                    [PointField("x", 0, 7, 1), PointField("y", 4, 7, 1),
                     PointField("z", 8, 7, 1)], False, 12, len(pts) * 4, pts.tobytes(), True,
                    np.zeros(6, np.float32))  # fmt: skip
    assert len(pc.data) >= W._BEHIND_MIN
    img = _image(0, b"i" * SIZE)
    w.write_pointcloud(pc)
    w.write_image(img)  # made while the point cloud's bytes are written
    w.close()
    with h5py.File(w.path, "r") as f:
        assert f[L.GROUP_POINTCLOUDS][pc.uuid][L.DATASET_POINTS][()].tobytes() == pc.data
        assert f[L.GROUP_IMAGES][img.uuid][L.DATASET_RAWDATA][()].tobytes() == img.data


def test_a_failed_aio_write_behind_is_raised_by_the_next_call_and_the_flush_is_kept(
    tmp_path: Path,
) -> None:
    w = _new(tmp_path, direct_io=False)
    assert w._behind is not None and w._behind.queue.uses_aio
    kept = _image(0, b"k" * SIZE)
    w.write_image(kept)
    w.flush()
    full = os.open("/dev/full", os.O_WRONLY)
    os.dup2(full, w._behind.own)  # the payloads' descriptor now refuses every write: ENOSPC
    os.close(full)
    w.write_image(_image(1, b"x" * SIZE))  # accepted; its bytes fail in the C library
    with pytest.raises(DiskFullError, match="disk full"):  # once it waits for them
        for i in range(2, 3 + W._BEHIND_DEPTH):
            w.write_image(_image(i, b"y" * SIZE))
    assert w.closed
    w.close()
    recover(w.path)
    with ProjectReader(w.path) as r:
        assert r.image_uuids() == [kept.uuid]
        assert bytes(r.read_image(kept.uuid).data) == kept.data
