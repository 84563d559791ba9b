"""The writer's sidecar journal (recorder.journal) and recover's rebuild from it
(recorder.rebuild): a torn in-place metadata rewrite (a kill inside H5Fflush) no longer
costs the messages of earlier flushes."""

from __future__ import annotations

import hashlib
import json
import os
import random
import shutil
import subprocess
import sys
import textwrap
import uuid
from pathlib import Path

import numpy as np
import pytest

from recorder import journal as J
from recorder import layout as L
from recorder.cli import main as cli_main
from recorder.errors import RecoverError
from recorder.h5reader import ProjectReader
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
from recorder.recover import recover
from server.watch import FileFacts, to_hand_off


def sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def h5dump_ok(path: Path) -> bool:
    exe = shutil.which("h5dump")
    assert exe is not None, "h5dump (hdf5-tools) must be installed"
    return subprocess.run([exe, "-H", str(path)], capture_output=True, timeout=60).returncode == 0


class Mission:
    """Writes a mix of every journaled kind and remembers what was flushed."""

    def __init__(self, folder: Path, pack_below: int = 2000, seed: int = 0) -> None:
        self.uuid = str(uuid.uuid4())
        self.path = folder / f"{self.uuid}.h5"
        self.rng = np.random.default_rng(seed)
        self.w = ProjectWriter(self.path, project_uuid=self.uuid, name="torn", frame_id="map",
                               mission="m-1", part=3, pack_below=pack_below)  # fmt: skip
        self.ci = CameraIntrinsics(
            str(uuid.uuid4()), Header(1, "cam"), 30, 40, "plumb_bob", np.arange(5.0),
            np.arange(9.0), np.eye(3).reshape(9), np.arange(12.0), roi_width=7, estimated=True,
        )  # fmt: skip
        self.w.write_intrinsics(self.ci)
        self.payloads: dict[str, bytes] = {}
        self.labels: dict[str, list[str]] = {}
        self.tf_rows = 0
        self.flushed: dict[str, bytes] = {}
        self.flushed_labels: dict[str, list[str]] = {}
        self.flushed_tf = 0
        self.i = 0
        self.first_small = ""

    def write(self, n: int) -> None:
        for _ in range(n):
            i = self.i
            self.i += 1
            small = self.rng.integers(0, 256, 600, dtype=np.uint8)  # packed (< pack_below)
            big = self.rng.integers(0, 256, 3000, dtype=np.uint8)
            a, b, c = (str(uuid.uuid4()) for _ in range(3))
            self.w.write_image(Image(a, Header(10 + i, "cam", i), 20, 30, "mono8", False, 30,
                                     small, self.ci.uuid))  # fmt: skip
            labels = [Label("obj", f"car{i}", confidence=0.5, id_datumaro=i)] if i % 2 else []
            fmt = "png" if i % 3 else ""
            self.w.write_image(Image(b, Header(10 + i, "/cam"), 30, 100, "mono8", False, 100,
                                     big, self.ci.uuid, fmt, labels))  # fmt: skip
            self.w.write_pointcloud(PointCloud(
                c, Header(10 + i, "lidar"), 1, 10, [PointField("x", 0, 7, 1),
                PointField("y", 4, 7, 1)], False, 8, 80, big[:80].copy(), True,
                np.arange(6, dtype=np.float32)))  # fmt: skip
            self.w.write_transform(Transform(10 + i, "map", "base", (i, 0.5, 0), (0, 0, 0, 1)))
            self.w.write_transform(Transform(0, "base", "cam", (0, 0, 1), (0, 0, 0, 1), True))
            self.tf_rows += 2
            self.payloads.update({a: small.tobytes(), b: big.tobytes(), c: big[:80].tobytes()})
            self.labels[b] = [lb.name for lb in labels]
        if self.i >= 2:
            self.w.add_labels(b, "image", [Label("review", "ok")])
            self.labels[b].append("ok")
            # packed images that get labels move to their SEEREP group: one still pending,
            # one from an earlier call (in a block in the file when that call was flushed)
            for u in {a, self.first_small} if self.first_small else {a}:
                self.w.add_labels(u, "image", [Label("review", "moved")])
                self.labels[u] = [*self.labels.get(u, []), "moved"]
        self.first_small = self.first_small or a

    def kill(self) -> None:
        """Like kill -9: libhdf5 gets /dev/null as its file (so closing writes nothing) and
        the writer lets go of the file and journal without finishing either."""
        null = os.open(os.devnull, os.O_RDONLY)
        try:
            os.dup2(null, self.w._fd)
        finally:
            os.close(null)
        self.w._abandon()

    def flush(self) -> None:
        self.w.flush()
        self.flushed = dict(self.payloads)
        self.flushed_labels = {u: list(names) for u, names in self.labels.items()}
        self.flushed_tf = self.tf_rows

    def kept(self, path: Path) -> tuple[int, int]:
        """(flushed images + clouds present with equal bytes and labels, tf rows)."""
        ok = 0
        with ProjectReader(path) as r:
            images = set(r.image_uuids()) | set(r.packed_image_uuids())
            clouds = set(r.pointcloud_uuids())
            for u, data in self.flushed.items():
                if u in images:
                    img = r.read_image(u, True)
                    names = [lb.name for lb in img.labels]
                    same = np.asarray(img.data).tobytes() == data
                    ok += same and names == self.flushed_labels.get(u, [])
                elif u in clouds:
                    ok += np.asarray(r.read_pointcloud(u, True).data).tobytes() == data
            assert self.ci.uuid in r.intrinsics_uuids()
            tf = sum(len(s.stamps_ns) for s in r.transforms())
        return ok, tf


def torn_copy(m: Mission, folder: Path, extra: int = 60) -> tuple[Path, Path]:
    """A file as a kill inside the NEXT flush's H5Fflush leaves it, deterministically:
    after a flush (journal A), ``extra`` more messages and a second flush are written; the
    torn file keeps the second flush's in-place metadata rewrites (B-tree / symbol-table
    nodes and heaps inside the first flush's extent) but none of the new space they point
    to (zeros). Returns (torn file with journal A beside it, the same without journal)."""
    m.flush()
    before = m.path.read_bytes()
    journal = L.journal_path(m.path).read_bytes()
    m.write(extra)
    m.w.flush()  # not m.flush(): the kill landed inside it, nothing more was promised
    after = m.path.read_bytes()
    m.kill()  # the process died: no close
    inplace = sum(before[i : i + 64] != after[i : i + 64] for i in range(0, len(before), 64))
    assert inplace > 0, "the second flush rewrote no metadata in place"
    torn = after[: len(before)] + bytes(len(after) - len(before))
    out = []
    for name, with_journal in (("with", True), ("without", False)):
        d = folder / name
        d.mkdir()
        f = d / m.path.name
        f.write_bytes(torn)
        if with_journal:
            L.journal_path(f).write_bytes(journal)
        out.append(f)
    return out[0], out[1]


# ---------------------------------------------------------------- format (pure)
def test_every_record_kind_round_trips() -> None:
    ci = CameraIntrinsics(str(uuid.uuid4()), Header(-5, "c", 7), 3, 4, "equidistant",
                          np.arange(4.0), np.arange(9.0), np.array([]), np.arange(12.0),
                          1, 2, 3, 4, 5, 6, True, 12.5, True)  # fmt: skip
    lb = [Label("a", "n1", str(uuid.uuid4()), 0.25, 3, 4), Label("b", "", "", float("nan"))]
    img = Image(str(uuid.uuid4()), Header(2**62, "cam", 2**32 - 1), 5, 6, "rgb8", True, 18,
                b"", "cam-intr", "jpeg", lb)  # fmt: skip
    pc = PointCloud(str(uuid.uuid4()), Header(9, "l"), 2, 3, [PointField("x", 0, 7, 1),
                    PointField("intensity", 12, 2, 3)], True, 16, 48, b"", False,
                    np.array([1, 2, 3, 4, 5, 6], np.float32), lb[:1])  # fmt: skip
    rows = np.zeros(2, L.PACKED_IMAGE_DTYPE)
    rows[L.COL_UUID] = [b"u1", b"u2"]
    rows[L.COL_FRAME_ID] = [0, 1]
    data = (
        J.MAGIC
        + J.header_record({"project_uuid": "p", "name": "n", "frame_id": "map"})
        + J.intrinsics_record(ci)
        + J.image_record(img, 1234, 90)
        + J.pointcloud_record(pc, None, 0)
        + J.tf_record("map", "base", True, [(1, 2, 3, 4, 5, 6, 7, 8, 9)] * 3)
        + J.block_record(0, 4096, 77, 0, rows, ["cam", "other"])
        + J.block_record(1, 9000, 5, 2, rows[:1], [])
        + J.labels_record(img.uuid, "image", lb[:1])
    )
    j = J.parse(data)
    assert j.header["name"] == "n" and j.torn_bytes == 0
    e = j.entries
    assert isinstance(e[0], CameraIntrinsics) and e[0].content_key() == ci.content_key()
    assert (e[0].uuid, e[0].header, e[0].estimated) == (ci.uuid, ci.header, True)
    got_img, bulk = e[1]  # type: ignore[misc]
    assert (bulk.offset, bulk.nbytes) == (1234, 90)
    assert (got_img.uuid, got_img.header, got_img.step, got_img.is_bigendian) == (
        img.uuid, img.header, 18, True)  # fmt: skip
    assert (got_img.camera_intrinsics_uuid, got_img.compressed_format) == ("cam-intr", "jpeg")
    assert got_img.labels[0] == lb[0] and got_img.labels[1].name == ""
    got_pc, bulk = e[2]  # type: ignore[misc]
    assert bulk.offset is None and got_pc.fields == pc.fields and got_pc.labels == lb[:1]
    assert got_pc.boundingbox.tolist() == [1, 2, 3, 4, 5, 6] and got_pc.row_step == 48
    assert isinstance(e[3], J.TfEntry) and e[3].rows.shape == (3, 9) and e[3].static
    assert isinstance(e[4], J.PackedBlockEntry) and e[4].strings == ["cam", "other"]
    assert isinstance(e[5], J.PackedBlockEntry) and e[5].bulk.offset == 9000
    assert isinstance(e[6], J.LabelsEntry) and e[6].labels == lb[:1]
    assert j.messages == 1 + 1 + 1 + 3 + 2 + 1


def test_a_torn_tail_is_ignored_and_bad_journals_are_refused() -> None:
    head = J.MAGIC + J.header_record({"project_uuid": "p", "name": "n", "frame_id": "f"})
    rec = J.tf_record("a", "b", False, [(0,) * 9])
    rng = random.Random(6)
    for cut in range(1, len(rec)):
        j = J.parse(head + rec + rec[:cut])
        assert len(j.entries) == 1 and j.torn_bytes == cut
    flipped = bytearray(head + rec + rec)
    flipped[-3] ^= 0xFF
    assert len(J.parse(bytes(flipped)).entries) == 1
    for _ in range(50):  # random bytes after a good header: all ignored as a torn tail
        junk = bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 200)))
        assert J.parse(head + junk).entries == []
    with pytest.raises(RecoverError, match="bad magic"):
        J.parse(b"\x89HDF\r\n\x1a\n" + head)
    with pytest.raises(RecoverError, match="journal version 9"):
        J.parse(b"SVJRNL\x09\x00" + head[8:])
    assert J.parse(b"SVJRNL\x01\x00" + head[8:] + rec).entries[0].parent == "a"  # version 1
    stats = J.stats_record({"/x": {"dropped": 2}})
    assert J.parse(head + rec + stats + J.stats_record({"/x": {"dropped": 5}})).stats == {
        "/x": {"dropped": 5}}  # fmt: skip
    bad_stats = J.frame(bytes([J.K_STATS]) + b"[1, 2]")
    torn = J.parse(head + stats + bad_stats + rec)
    assert torn.stats == {"/x": {"dropped": 2}} and torn.entries == []
    assert torn.torn_bytes == len(bad_stats) + len(rec) and "stats" in torn.torn_reason
    with pytest.raises(RecoverError, match="no header"):
        J.parse(J.MAGIC + rec)
    with pytest.raises(RecoverError, match="no header"):
        J.parse(head[: len(head) - 2])


# ---------------------------------------------------------------- writer
def test_the_journal_lives_while_the_file_is_written_and_goes_at_clean_close(
    tmp_path: Path,
) -> None:
    m = Mission(tmp_path)
    jpath = L.journal_path(m.path)
    assert jpath.name == m.path.name + L.JOURNAL_SUFFIX and jpath.exists()
    m.write(3)
    before = J.read_journal(jpath)
    assert before.messages == 0  # nothing is journaled before a flush
    m.flush()
    j = J.read_journal(jpath)
    assert j.messages == m.w.messages_written
    assert j.header["project_uuid"] == m.uuid and j.header["pack_below"] == 2000
    assert (j.header["mission"], j.header["part"]) == ("m-1", 3)
    m.w.close()
    assert not jpath.exists()
    quiet = ProjectWriter(tmp_path / f"{uuid.uuid4()}.h5", project_uuid=str(uuid.uuid4()),
                          name="x", frame_id="f", journal=False)  # fmt: skip
    assert list(tmp_path.glob("*" + L.JOURNAL_SUFFIX)) == []
    quiet.close()


# ---------------------------------------------------------------- the torn flush
@pytest.mark.parametrize("pack_below", [0, 2000])
def test_torn_flush_lost_every_flushed_message_and_the_journal_keeps_them(
    tmp_path: Path, pack_below: int
) -> None:
    (tmp_path / "w").mkdir()
    m = Mission(tmp_path / "w", pack_below=pack_below, seed=pack_below)
    m.write(15)
    m.flush()
    m.write(10)
    with_j, without_j = torn_copy(m, tmp_path)
    n_flushed = len(m.flushed)
    # before: the repair alone cannot list /images (or keeps fewer than flushed)
    try:
        recover(without_j)
        kept_before = m.kept(without_j)[0]
    except RecoverError as err:
        assert "/images" in str(err) or "B-tree" in str(err) or "symbol" in str(err)
        kept_before = 0
    assert kept_before < n_flushed
    # now: rebuilt from the journal, every flushed message with equal bytes and labels
    result = recover(with_j)
    assert result.journal == "rebuilt", result.message
    assert "rebuilt from its journal" in result.message
    kept, tf = m.kept(with_j)
    assert kept == n_flushed and tf >= m.flushed_tf
    assert result.messages_kept >= n_flushed + m.flushed_tf + 1
    assert h5dump_ok(with_j)
    damaged = Path(result.damaged_copy)
    assert damaged.name == with_j.name + L.DAMAGED_SUFFIX and damaged.exists()
    assert L.journal_path(damaged).exists() and not L.journal_path(with_j).exists()
    with ProjectReader(with_j) as r:
        info = r.info()
        assert (info.name, info.frame_id, info.mission, info.part) == ("torn", "map", "m-1", 3)
        assert r.root_attr(L.ATTR_RECOVERED, False)
    again = recover(with_j)  # a rebuilt file is final: nothing more to do
    assert not again.needed_repair


def test_a_file_destroyed_past_opening_is_rebuilt_from_the_journal(tmp_path: Path) -> None:
    (tmp_path / "w").mkdir()
    m = Mission(tmp_path / "w")
    m.write(8)
    m.flush()
    m.kill()  # killed
    data = bytearray(m.path.read_bytes())
    for sig in (b"SNOD", b"TREE", b"HEAP"):  # every group's metadata torn
        pos = data.find(sig)
        while pos >= 0:
            data[pos : pos + 4] = b"\0\0\0\0"
            pos = data.find(sig, pos + 4)
    m.path.write_bytes(bytes(data))
    result = recover(m.path)
    assert result.journal == "rebuilt" and "repair failed" in result.message
    assert m.kept(m.path) == (len(m.flushed), m.flushed_tf)
    assert h5dump_ok(m.path)


def test_a_complete_repair_is_verified_and_the_journal_removed(tmp_path: Path) -> None:
    m = Mission(tmp_path)
    m.write(6)
    m.flush()
    m.write(2)  # not flushed
    m.kill()  # killed between two flushes
    result = recover(m.path)
    assert result.journal == "verified" and "journaled messages present" in result.message
    assert not L.journal_path(m.path).exists()
    assert m.kept(m.path) == (len(m.flushed), m.flushed_tf)
    assert not list(tmp_path.glob("*" + L.DAMAGED_SUFFIX))


def test_info_tells_a_journal_lies_beside_a_killed_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    m = Mission(tmp_path)
    m.write(4)
    m.flush()
    m.kill()
    assert cli_main(["info", str(m.path), "--json"]) == 0
    before = json.loads(capsys.readouterr().out)
    assert before["journal"] is True and before["closed_cleanly"] is False
    assert cli_main(["info", str(m.path)]) == 0
    assert "its journal lies beside it" in capsys.readouterr().out
    assert L.journal_path(m.path).exists()  # info only reads
    recover(m.path)
    assert cli_main(["info", str(m.path), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["journal"] is False


@pytest.mark.parametrize("torn", [False, True])
def test_the_drop_counts_of_the_last_flush_survive_a_kill(tmp_path: Path, torn: bool) -> None:
    (tmp_path / "w").mkdir()
    m = Mission(tmp_path / "w")
    m.write(5)
    m.w.flush(stats={"/cam": {"received": 5, "dropped": 1}})
    m.write(3)
    counts = {"/cam": {"received": 9, "dropped": 4}, "/tf": {"received": 7, "dropped": 0}}
    m.w.flush(stats=counts)
    m.flush()  # no counters this time: the last journaled ones stay
    m.write(2)
    if torn:  # the repair fails: rebuilt from the journal
        path, _ = torn_copy(m, tmp_path)
    else:  # the repair succeeds, the journal verifies it
        m.kill()
        path = m.path
        with ProjectReader(path) as r:
            assert r.info().stats == {}  # the counters are written at close: not reached
    result = recover(path)
    assert result.journal == ("rebuilt" if torn else "verified")
    with ProjectReader(path) as r:
        assert r.info().stats == counts


def test_a_leftover_journal_of_a_cleanly_closed_file_is_removed(tmp_path: Path) -> None:
    m = Mission(tmp_path)
    m.write(3)
    m.flush()
    saved = L.journal_path(m.path).read_bytes()
    m.w.close()
    L.journal_path(m.path).write_bytes(saved)  # killed between close and unlink
    digest = sha(m.path)
    result = recover(m.path)
    assert not result.needed_repair and result.journal == "verified"
    assert sha(m.path) == digest and not L.journal_path(m.path).exists()


def test_power_cut_past_the_last_flush_keeps_every_flushed_message(tmp_path: Path) -> None:
    (tmp_path / "w").mkdir()
    m = Mission(tmp_path / "w", seed=3)
    m.write(10)
    m.flush()
    m.write(30)  # raw data past the last flush, metadata never flushed
    from recorder.superblock import read_superblock

    sb = read_superblock(m.path)
    assert sb is not None
    size = m.path.stat().st_size
    rng = random.Random(7)
    for k in range(4):
        cut = rng.randint(min(sb.stored_eof, size), size)
        d = tmp_path / f"cut{k}"
        d.mkdir()
        f = d / m.path.name
        f.write_bytes(m.path.read_bytes()[:cut])
        shutil.copy(L.journal_path(m.path), L.journal_path(f))
        recover(f)
        assert m.kept(f) == (len(m.flushed), m.flushed_tf)
        assert h5dump_ok(f)
    m.kill()


def test_bad_journals_are_refused_and_nothing_changes(tmp_path: Path) -> None:
    (tmp_path / "w").mkdir()
    m = Mission(tmp_path / "w")
    m.write(4)
    m.flush()
    m.kill()
    good = L.journal_path(m.path).read_bytes()
    rng = random.Random(1)
    other = J.MAGIC + J.header_record(
        {"project_uuid": str(uuid.uuid4()), "name": "n", "frame_id": "f"}
    )
    cases = {
        "random bytes": bytes(rng.getrandbits(8) for _ in range(300)),
        "empty": b"",
        "truncated header": good[:20],
        "wrong version": b"SVJRNL\x09\x00" + good[8:],
        "another project": other,
    }
    digest = sha(m.path)
    for what, blob in cases.items():
        L.journal_path(m.path).write_bytes(blob)
        with pytest.raises(RecoverError, match="journal") as err:
            recover(m.path)
        assert "\n" not in str(err.value), what
        assert sha(m.path) == digest, what
        assert L.journal_path(m.path).read_bytes() == blob
    L.journal_path(m.path).write_bytes(good + b"\x05\x00\x00\x00garbage")  # torn tail: fine
    result = recover(m.path)
    assert "torn bytes" in result.message
    assert m.kept(m.path) == (len(m.flushed), m.flushed_tf)


def test_recover_command_says_rebuilt(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from recorder.cli import main as cli_main

    (tmp_path / "w").mkdir()
    m = Mission(tmp_path / "w")
    m.write(6)
    with_j, _ = torn_copy(m, tmp_path, extra=40)
    assert cli_main(["recover", str(with_j)]) == 0
    out = capsys.readouterr().out
    assert "rebuilt from its journal" in out and "damaged original kept as" in out


# ---------------------------------------------------------------- a real torn flush
TORN_WRITER = textwrap.dedent(
    """
    import os, resource, signal, sys, uuid
    import numpy as np
    from recorder.h5writer import ProjectWriter
    from recorder.model import Header, Image
    path, n1, n2 = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
    w = ProjectWriter(path, project_uuid=os.path.basename(path)[:-3], name="efbig",
                      frame_id="map", pack_below=0, disk_reserve=None)
    rng = np.random.default_rng(0)
    for i in range(n1):
        w.write_image(Image(str(uuid.UUID(int=i + 1)), Header(i, "cam"), 10, 100, "mono8",
                            False, 100, rng.integers(0, 256, 1000, dtype=np.uint8)))
    w.flush()
    for i in range(n2):  # no raw data: the next flush writes only metadata
        w.write_image(Image(str(uuid.UUID(int=10**6 + i)), Header(i, "cam"), 0, 0, "mono8",
                            False, 0, b""))
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    size = os.path.getsize(path)
    resource.setrlimit(resource.RLIMIT_FSIZE, (size, size))
    try:
        w.flush()  # libhdf5 rewrites /images' B-tree in place, the new nodes fail (EFBIG)
    except Exception as err:
        print("flush failed:", type(err).__name__, flush=True)
    os._exit(0)
    """
)


def test_a_real_flush_torn_by_libhdf5_keeps_every_flushed_image(tmp_path: Path) -> None:
    """No byte simulation: libhdf5 itself tears the flush. The file size limit is the file's
    size, so inside H5Fflush the in-place rewrites (below it) land and the writes of new
    metadata (beyond it) fail: /images then reads "addr overflow", as after a kill there."""
    n1 = 30
    (tmp_path / "w").mkdir()
    path = tmp_path / "w" / f"{uuid.uuid4()}.h5"
    script = tmp_path / "torn_writer.py"
    script.write_text(TORN_WRITER)
    done = subprocess.run([sys.executable, str(script), str(path), str(n1), "300"],
                          capture_output=True, text=True, timeout=120)  # fmt: skip
    assert "flush failed" in done.stdout, done.stderr[-500:]
    assert "flush failed: DiskFullError" in done.stdout  # EFBIG inside H5Fflush is "disk full"
    rng = np.random.default_rng(0)
    want = {str(uuid.UUID(int=i + 1)): rng.integers(0, 256, 1000, np.uint8) for i in range(n1)}
    bare = tmp_path / "bare" / path.name
    bare.parent.mkdir()
    shutil.copy(path, bare)
    with pytest.raises(RecoverError, match="/images"):  # before: every flushed image lost
        recover(bare)
    result = recover(path)
    assert result.journal == "rebuilt" and result.images == n1
    with ProjectReader(path) as r:
        for u, data in want.items():
            assert np.array_equal(np.asarray(r.read_image(u, True).data), data)
    assert h5dump_ok(path)


# ---------------------------------------------------------------- handoff --watch
def test_watch_skips_a_file_with_a_journal(tmp_path: Path) -> None:
    from server.commands.handoff import facts_of

    m = Mission(tmp_path)
    m.write(1)
    m.flush()
    saved = L.journal_path(m.path).read_bytes()
    m.w.close()
    seen = facts_of(m.path)
    assert seen is not None and seen.closed and not seen.journaled
    L.journal_path(m.path).write_bytes(saved)  # killed between close and unlink
    seen = facts_of(m.path)
    assert seen is not None and seen.journaled
    assert to_hand_off([seen], {}, {}, now_ns=seen.mtime_ns + 10**12) == []
    name = f"{uuid.uuid4()}.h5"
    facts = [FileFacts(name, 10, 0, closed=True, journaled=True)]
    assert to_hand_off(facts, {}, {}, now_ns=10**12) == []
    facts = [FileFacts(name, 10, 0, closed=True)]
    assert to_hand_off(facts, {}, {}, now_ns=10**12) == [name]
