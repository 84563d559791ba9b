"""Crash safety of ProjectWriter and `sensorvault recover`, checked with real crashes.

Writers run in subprocesses that die by SIGKILL, by os._exit (no close) or hit the file size
limit (RLIMIT_FSIZE with SIGXFSZ ignored); the parent then opens, recovers and checks the
file, also with Debian's libhdf5 1.10 tools.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import uuid
from pathlib import Path

import h5py
import numpy as np
import pytest
from h5py import h5f, h5o
from hypothesis import given, settings
from hypothesis import strategies as st

from recorder.cli import main as cli_main
from recorder.errors import LayoutError, RecoverError
from recorder.h5reader import ProjectReader
from recorder.h5writer import ProjectWriter
from recorder.model import Header, Image, Transform
from recorder.recover import recover
from recorder.superblock import (
    checksum_ok,
    lookup3,
    parse_superblock,
    read_superblock,
    with_flags_cleared,
)

WRITER = textwrap.dedent(
    """
    import os, sys, uuid
    import numpy as np
    from recorder.h5writer import ProjectWriter
    from recorder.model import (CameraIntrinsics, Header, Image, PointCloud, PointField,
                                Transform)
    path, size, loops, every, kinds, journal = sys.argv[1:7]
    size, loops, every = int(size), int(loops), int(every)
    # pack_below=0: these tests damage and inspect the SEEREP groups of the images
    w = ProjectWriter(path, project_uuid=os.path.basename(path)[:-3], name="crash",
                      frame_id="map", pack_below=0, journal=journal == "journal")
    ci = CameraIntrinsics(str(uuid.uuid4()), Header(1, "cam"), 480, 640, "plumb_bob",
                          np.zeros(5), np.array([500., 0, 320, 0, 500, 240, 0, 0, 1]),
                          np.eye(3).ravel(), np.zeros(12))
    if kinds == "all":
        w.write_intrinsics(ci)
    data = np.random.default_rng(1).integers(0, 256, size, dtype=np.uint8)
    i = 0
    while loops < 0 or i < loops:
        stamp = (1_700_000_000 + i) * 10**9
        w.write_image(Image(str(uuid.uuid4()), Header(stamp, "cam"), 1, size, "mono8",
                            False, size, data, ci.uuid))
        if kinds == "all":
            w.write_pointcloud(PointCloud(str(uuid.uuid4()), Header(stamp, "lidar"), 1, 2,
                [PointField("x", 0, 7, 1)], False, 4, 8, np.zeros(8, np.uint8), True,
                np.zeros(6, np.float32)))
            w.write_transform(Transform(stamp, "map", "base", (i, 0, 0), (0, 0, 0, 1)))
        i += 1
        if i % every == 0:
            w.flush()
            print(w.messages_written, flush=True)
    os._exit(0)  # die without close, like a crash
    """
)


def writer_cmd(
    tmp_path: Path, path: Path, size: int, loops: int, every: int, kinds: str, journal: bool = False
) -> list:
    """The crash writer; without its journal by default (these tests check the repair in
    place; ``tests/test_journal.py`` covers recover with a journal)."""
    script = tmp_path / "crash_writer.py"
    script.write_text(WRITER)
    return [sys.executable, str(script), str(path), str(size), str(loops), str(every), kinds,
            "journal" if journal else "-"]  # fmt: skip


def new_file(tmp_path: Path) -> Path:
    return tmp_path / f"{uuid.uuid4()}.h5"


def kill_after(tmp_path: Path, min_flushed: int, size: int = 64 * 1024) -> tuple[Path, int]:
    """Run the writer forever, SIGKILL it once ``min_flushed`` messages are flushed."""
    path = new_file(tmp_path)
    cmd = writer_cmd(tmp_path, path, size, -1, 2, "all")
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
    flushed = 0
    try:
        assert proc.stdout is not None
        for line in proc.stdout:
            flushed = int(line)
            if flushed >= min_flushed:
                break
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
        if proc.stdout is not None:
            proc.stdout.close()
    assert proc.returncode == -signal.SIGKILL
    assert flushed >= min_flushed
    return path, flushed


def h5tools_ok(path: Path) -> None:
    for tool, flag in (("h5dump", "-H"), ("h5ls", "-r")):
        exe = shutil.which(tool)
        assert exe is not None, f"{tool} (hdf5-tools) must be installed"
        done = subprocess.run([exe, flag, str(path)], capture_output=True, timeout=60)
        assert done.returncode == 0, done.stderr


def message_count(path: Path) -> int:
    with ProjectReader(path) as r:
        tf_rows = sum(len(s.stamps_ns) for s in r.transforms())
        images = len(r.image_uuids()) + len(r.packed_image_uuids())
        return images + len(r.pointcloud_uuids()) + len(r.intrinsics_uuids()) + tf_rows


def sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


# ---------------------------------------------------------------- the writer's settings
def test_file_settings_are_the_crash_safe_ones(tmp_path: Path) -> None:
    path = new_file(tmp_path)
    w = ProjectWriter(path, project_uuid=path.stem, name="s", frame_id="map")
    w.close()
    sb = read_superblock(path)
    assert sb is not None and sb.version == 2  # <= v110 bound: libhdf5 1.10 reads it
    with h5py.File(path, "r") as f:
        strategy, persist, threshold = f.id.get_create_plist().get_file_space_strategy()
    assert (strategy, persist, threshold) == (h5f.FSPACE_STRATEGY_NONE, False, 1)
    h5tools_ok(path)


def test_no_metadata_reaches_the_disk_between_flushes(tmp_path: Path) -> None:
    """A copy taken between flushes is exactly the last flush (with libhdf5's default
    metadata cache, a copy after these 3000 unflushed messages does not even open)."""
    path = new_file(tmp_path)
    w = ProjectWriter(path, project_uuid=path.stem, name="s", frame_id="map", pack_below=0)
    data = np.ones(1000, np.uint8)

    def img(i: int) -> Image:
        return Image(str(uuid.uuid4()), Header(i, "cam"), 1, 1000, "mono8", False, 1000, data, "")

    for i in range(50):
        w.write_image(img(i))
    w.flush()
    for i in range(3000):
        w.write_image(img(i))
        w.write_transform(Transform(i, "a", "b", (0, 0, 0), (0, 0, 0, 1)))
    snapshot = tmp_path / f"{uuid.uuid4()}.h5"
    shutil.copy(path, snapshot)
    w.close()
    with ProjectReader(snapshot) as r:
        assert len(r.image_uuids()) == 50
        assert r.transforms() == []
    h5tools_ok(snapshot)
    assert message_count(path) == 6050


# ---------------------------------------------------------------- kill -9
def test_kill9_then_recover_keeps_every_flushed_message(tmp_path: Path) -> None:
    path, flushed = kill_after(tmp_path, 60)
    # the settings' claim: the file opens as it is, holding at least the flushed messages
    assert message_count(path) >= flushed
    result = recover(path)
    assert result.needed_repair
    assert result.messages_kept >= flushed
    assert result.messages_kept == message_count(path)
    assert result.quarantined == [] and result.dropped == []
    h5tools_ok(path)
    with ProjectReader(path) as r:
        assert r.has_summary()
        assert r.root_attr("sensorvault_recovered") is not None
        assert bool(r.root_attr("sensorvault_recovered"))
        assert not r.info().closed_cleanly
        summary = r.index_tables()
        scanned = r.scan_tables()
    assert summary.from_summary_tables
    assert sorted(summary.images["uuid"].tolist()) == sorted(scanned[0]["uuid"].tolist())
    assert len(summary.intrinsics) == 1
    # a second run finds nothing to do and changes nothing
    before = sha(path)
    again = recover(path)
    assert not again.needed_repair and again.message.startswith("nothing to recover")
    assert sha(path) == before


def test_truncated_to_the_last_flush_recovers(tmp_path: Path) -> None:
    path, flushed = kill_after(tmp_path, 40)
    sb = read_superblock(path)
    assert sb is not None and path.stat().st_size >= sb.stored_eof
    os.truncate(path, sb.stored_eof)  # the unflushed tail is gone
    result = recover(path)
    assert result.messages_kept >= flushed
    h5tools_ok(path)


def test_truncation_into_flushed_raw_data_sets_that_message_aside(tmp_path: Path) -> None:
    path = new_file(tmp_path)
    size = 32 * 1024
    subprocess.run(writer_cmd(tmp_path, path, size, 10, 1, "images"), check=True, timeout=120)
    sb = read_superblock(path)
    assert sb is not None
    with h5py.File(path, "r") as f:
        ends = {name: f["images"][name]["rawdata"].id.get_offset() + size for name in f["images"]}
    last = max(ends, key=lambda n: ends[n])
    assert ends[last] == sb.stored_eof  # the last flushed image's pixels end the file
    os.truncate(path, sb.stored_eof - size // 2)
    with pytest.raises(LayoutError, match="truncated"):
        ProjectReader(path)
    result = recover(path)
    assert result.quarantined == [f"/images/{last}"]
    assert result.padded_bytes == size // 2
    assert result.images == 9
    h5tools_ok(path)
    with ProjectReader(path) as r:
        assert last not in r.image_uuids()
        for uid in r.image_uuids():
            assert len(r.read_image(uid).data) == size
    with h5py.File(path, "r") as f:
        assert last in f["sensorvault/quarantine/images"]  # set aside, not deleted


def test_unreadable_groups_are_set_aside_and_the_rest_kept(tmp_path: Path) -> None:
    path = new_file(tmp_path)
    subprocess.run(writer_cmd(tmp_path, path, 1024, 6, 1, "all"), check=True, timeout=120)
    with h5py.File(path, "r+") as f:
        names = sorted(f["images"])
        del f["images"][names[0]]["rawdata"]
        del f["images"][names[1]].attrs["camera_intrinsics_uuid"]
        pcs = sorted(f["pointclouds"])
        del f["pointclouds"][pcs[0]].attrs["boundingbox"]
    result = recover(path)
    assert sorted(result.quarantined) == sorted(
        [f"/images/{names[0]}", f"/images/{names[1]}", f"/pointclouds/{pcs[0]}"]
    )
    assert (result.images, result.pointclouds, result.intrinsics) == (4, 5, 1)
    assert result.transforms == 6
    h5tools_ok(path)
    with ProjectReader(path) as r:
        assert r.image_uuids() == names[2:]
        assert r.pointcloud_uuids() == pcs[1:]
        for uid in names[2:]:
            r.read_image(uid)
        assert len(r.index_tables().images) == 4


def test_groups_with_damaged_headers_are_dropped_and_tools_still_read_the_file(
    tmp_path: Path,
) -> None:
    """What a kill in the middle of a metadata flush can leave: headers that do not parse."""
    path = new_file(tmp_path)
    subprocess.run(writer_cmd(tmp_path, path, 1024, 6, 1, "all"), check=True, timeout=120)
    with h5py.File(path, "r") as f:
        names = sorted(f["images"])
        group_addr = h5o.get_info(f["images"][names[1]].id).addr
        dataset_addr = h5o.get_info(f["images"][names[3]]["rawdata"].id).addr
    with open(path, "r+b") as fh:
        for addr in (group_addr, dataset_addr):
            fh.seek(addr)
            fh.write(b"\xff" * 16)
    result = recover(path)
    assert result.dropped == [f"/images/{names[1]}", f"/images/{names[3]}"]
    assert result.quarantined == []
    assert (result.images, result.pointclouds, result.transforms) == (4, 6, 6)
    h5tools_ok(path)
    with ProjectReader(path) as r:
        assert r.image_uuids() == [n for i, n in enumerate(names) if i not in (1, 3)]
        for uid in r.image_uuids():
            assert len(r.read_image(uid).data) == 1024
        assert len(r.index_tables().images) == 4
    assert not recover(path).needed_repair


def test_open_for_write_flags_of_a_v3_superblock_are_cleared(tmp_path: Path) -> None:
    """A libhdf5 writer with libver='latest' (superblock v3) killed while open."""
    path = new_file(tmp_path)
    script = textwrap.dedent(
        f"""
        import h5py, numpy as np, time
        f = h5py.File({str(path)!r}, "w", libver="latest")
        f.attrs["projectname"] = "other writer"
        f.attrs["projectframeid"] = "map"
        g = f.create_group("cameraintrinsics/{uuid.uuid4()}")
        for name, value in (("stamp_seconds", np.int64(5)), ("stamp_nanos", np.int32(0)),
                            ("frame_id", "cam"), ("height", np.uint32(4)),
                            ("width", np.uint32(4)), ("intrinsic_matrix", np.ones(9))):
            g.attrs[name] = value
        f.flush()
        print("ready", flush=True)
        time.sleep(60)
        """
    )
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline().strip() == "ready"
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
        if proc.stdout is not None:
            proc.stdout.close()
    sb = read_superblock(path)
    assert sb is not None and sb.version == 3 and sb.status_flags != 0
    with pytest.raises(LayoutError, match="open for writing"):
        ProjectReader(path)
    result = recover(path)
    assert result.flags_cleared and result.intrinsics == 1
    head = path.read_bytes()[:4096]
    sb2 = parse_superblock(head)
    assert sb2 is not None and sb2.status_flags == 0 and checksum_ok(head, sb2)
    with ProjectReader(path) as r:
        assert r.info().name == "other writer"
        assert len(r.index_tables().intrinsics) == 1


def test_superblock_checksum_is_libhdf5s_lookup3(tmp_path: Path) -> None:
    assert lookup3(b"") == 0xDEADBEEF
    path = new_file(tmp_path)
    ProjectWriter(path, project_uuid=path.stem, name="s", frame_id="map").close()
    head = path.read_bytes()[:4096]
    sb = parse_superblock(head)
    assert sb is not None and sb.status_flags == 0
    assert checksum_ok(head, sb)
    assert with_flags_cleared(head, sb) == head[: 12 + 4 * 8 + 4]
    corrupted = bytearray(head)
    corrupted[20] ^= 0xFF
    assert not checksum_ok(bytes(corrupted), sb)


def test_a_file_still_being_written_is_not_touched(tmp_path: Path) -> None:
    path = new_file(tmp_path)
    proc = subprocess.Popen(
        writer_cmd(tmp_path, path, 1024, -1, 2, "all"), stdout=subprocess.PIPE, text=True
    )
    try:
        assert proc.stdout is not None
        assert int(proc.stdout.readline()) > 0  # open, written and flushed once
        with pytest.raises(RecoverError, match="in use by another process"):
            recover(path)
        with pytest.raises(LayoutError, match="in use by another process"):
            ProjectReader(path)
        sb = read_superblock(path)
        assert sb is not None and sb.status_flags != 0  # the live writer's mark, untouched
    finally:
        proc.kill()
        proc.wait(timeout=30)
        if proc.stdout is not None:
            proc.stdout.close()
    assert recover(path).needed_repair
    h5tools_ok(path)


@settings(max_examples=200, deadline=None)
@given(
    eof=st.integers(min_value=0, max_value=2**63 - 1),
    root=st.integers(min_value=0, max_value=2**63 - 1),
    flags=st.integers(min_value=0, max_value=255),
    version=st.sampled_from([2, 3]),
    userblock=st.sampled_from([0, 512, 1024]),
)
def test_clearing_flags_keeps_a_valid_checksum(
    eof: int, root: int, flags: int, version: int, userblock: int
) -> None:
    body = (
        b"\x89HDF\r\n\x1a\n"
        + bytes([version, 8, 8, flags])
        + (0).to_bytes(8, "little")  # base address
        + (2**64 - 1).to_bytes(8, "little")  # no superblock extension
        + eof.to_bytes(8, "little")
        + root.to_bytes(8, "little")
    )
    head = b"\0" * userblock + body + lookup3(body).to_bytes(4, "little") + b"\0" * 64
    sb = parse_superblock(head)
    assert sb is not None
    assert (sb.offset, sb.version, sb.status_flags, sb.eof_address) == (
        userblock,
        version,
        flags,
        eof,
    )
    assert checksum_ok(head, sb)
    cleared = with_flags_cleared(head, sb)
    patched = head[:userblock] + cleared + head[userblock + len(cleared) :]
    again = parse_superblock(patched)
    assert again is not None and again.status_flags == 0 and checksum_ok(patched, again)
    assert again.eof_address == eof


# ---------------------------------------------------------------- clean files, bad input
def test_a_cleanly_closed_file_is_left_unchanged(tmp_path: Path) -> None:
    path = new_file(tmp_path)
    w = ProjectWriter(path, project_uuid=path.stem, name="s", frame_id="map")
    w.write_transform(Transform(1, "map", "base", (0, 0, 0), (0, 0, 0, 1)))
    w.close()
    before = sha(path)
    result = recover(path)
    assert not result.needed_repair
    assert result.message.startswith("nothing to recover")
    assert result.transforms == 1
    assert sha(path) == before


def test_recover_refuses_bad_input(tmp_path: Path) -> None:
    with pytest.raises(LayoutError, match="no such file"):
        recover(tmp_path / "missing.h5")
    text = tmp_path / "notes.h5"
    text.write_text("not hdf5\n" * 50)
    with pytest.raises(LayoutError, match="not an HDF5 file"):
        recover(text)
    foreign = tmp_path / "foreign.h5"
    with h5py.File(foreign, "w") as f:
        f["x"] = np.arange(3)
    with pytest.raises(LayoutError, match="not a SEEREP project"):
        recover(foreign)


# ---------------------------------------------------------------- disk full
FULL_WRITER = textwrap.dedent(
    """
    import json, resource, signal, sys, uuid
    import numpy as np
    from recorder.errors import DiskFullError
    from recorder.h5writer import ProjectWriter
    from recorder.model import Header, Image
    path, reserve, payload = sys.argv[1], sys.argv[2], sys.argv[3]
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (3 << 20, 3 << 20))
    w = ProjectWriter(path, project_uuid=str(uuid.uuid4()), name="full", frame_id="map",
                      disk_reserve=None if reserve == "none" else 1 << 20,
                      pack_below=0 if payload == "direct" else 256 << 10,
                      direct_io=True if payload == "direct" else None)
    data = np.ones(100 * 1024, np.uint8)
    if payload == "direct":  # immutable and in groups: written behind with O_DIRECT
        data = np.frombuffer(bytes(range(256)) * 400 + b"xyz", np.uint8)
    flushed, error, direct = 0, "", w.direct_io
    try:
        for i in range(1000):
            w.write_image(Image(str(uuid.uuid4()), Header(i, "cam"), 1, data.size, "mono8",
                                False, data.size, data, ""))
            if i % 5 == 4:
                w.flush()
                flushed = w.messages_written
    except DiskFullError as err:
        error = str(err)
    accepted = w.messages_written
    w.close({"/cam": {"written": accepted}})
    print(json.dumps({"flushed": flushed, "accepted": accepted, "error": error,
                      "direct": direct}))
    """
)


@pytest.mark.parametrize("payload", ["mutable", "direct"])
@pytest.mark.parametrize("reserve", ["default", "none"])
def test_disk_full_keeps_what_was_flushed(tmp_path: Path, reserve: str, payload: str) -> None:
    path = new_file(tmp_path)
    script = tmp_path / "full_writer.py"
    script.write_text(FULL_WRITER)
    done = subprocess.run(
        [sys.executable, str(script), str(path), reserve, payload],
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    )
    out = json.loads(done.stdout)
    assert "disk full" in out["error"]
    assert out["direct"] or payload != "direct"  # the writer's direct I/O was on
    assert out["flushed"] >= 5
    with ProjectReader(path) as r:
        kept = len(r.image_uuids()) + len(r.packed_image_uuids())
        closed = r.info().closed_cleanly
    if reserve == "default":
        # refused before writing: the file was closed cleanly with every accepted message
        assert "file size limit" in out["error"]
        assert closed and kept == out["accepted"]
        assert not recover(path).needed_repair
    else:
        # the system refused a write: the file holds the last flush; recover completes it
        assert not closed and kept >= out["flushed"]
        result = recover(path)
        assert result.needed_repair and result.images >= out["flushed"]
    h5tools_ok(path)


# ---------------------------------------------------------------- the commands
def test_recover_and_info_commands(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path, flushed = kill_after(tmp_path, 20, size=4096)
    assert cli_main(["info", str(path), "--json"]) == 0
    before = json.loads(capsys.readouterr().out)
    assert before["closed_cleanly"] is False and before["recovered"] is False
    assert before["journal"] is False  # this writer ran without its journal
    assert before["summary_tables"] is False
    assert cli_main(["recover", str(path), "--json"]) == 0
    rec = json.loads(capsys.readouterr().out)
    assert rec["needed_repair"] and rec["messages_kept"] >= flushed
    assert cli_main(["recover", str(path)]) == 0
    assert capsys.readouterr().out.startswith("nothing to recover")
    assert cli_main(["info", str(path), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["recovered"] is True and info["summary_tables"] is True
    counts = info["counts"]
    assert (
        counts["images"] + counts["pointclouds"] + counts["cameraintrinsics"] + counts["transforms"]
        == rec["messages_kept"]
    )
    assert info["frames"] == ["base", "cam", "lidar", "map"]
    assert info["time_range"]["start_ns"] == 1_700_000_000 * 10**9
    assert cli_main(["info", str(path)]) == 0
    text = capsys.readouterr().out
    assert "NOT closed cleanly, recovered" in text and f"{counts['images']} images" in text

    assert cli_main(["info", str(tmp_path / "missing.h5")]) == 1
    assert "no such file" in capsys.readouterr().err
    assert cli_main(["recover", str(tmp_path / "missing.h5")]) == 1
    err = capsys.readouterr().err
    assert "no such file" in err and len(err.strip().splitlines()) == 1
