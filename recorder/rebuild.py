"""``sensorvault recover`` for a file with a journal (``recorder.journal``): never lose a
flushed message, even when a kill tore the file's metadata inside a flush.

:func:`recover_with_journal`:

1. The journal is read first; a bad one (not a journal, other version, no header, another
   project) is a :class:`RecoverError` and nothing is changed. A torn tail is ignored.
2. The normal repair in place runs (``recorder.recover.repair``); then every journaled
   message must be present and readable in the repaired file (payload lengths, labels, tf
   rows). If so the journal is removed: done.
3. Otherwise (or when the repair fails) the file is REBUILT: the journal is replayed into a
   fresh file with ``ProjectWriter`` (same project uuid, name, frame, mission, part,
   pack_below), bulk bytes read with ``os.pread`` at the journaled offsets of the damaged
   file (offset + length within its size), plus any image / point cloud / intrinsics the
   repair salvaged beyond the journal. The new file is written under a temp name, fsynced,
   and renamed into place; the damaged original stays beside it as ``<file>.damaged`` (a
   hard link made before the rename, so the file name never disappears) with its journal
   as ``<file>.damaged.journal``.
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np

from recorder import layout as L
from recorder.errors import LayoutError, RecoverError, SensorvaultError
from recorder.fsync import fsync_path
from recorder.h5lock import H5_LOCK
from recorder.h5reader import ProjectReader
from recorder.h5writer import ProjectWriter, open_crash_safe
from recorder.journal import (
    Bulk,
    Entry,
    Journal,
    LabelsEntry,
    PackedBlockEntry,
    TfEntry,
    read_journal,
)
from recorder.model import CameraIntrinsics, Header, Image, Transform
from recorder.recover import RecoverResult, _count, _exclusive

_READ_ERRORS = (LayoutError, OSError, KeyError, ValueError, RuntimeError, TypeError)
_PREAD_MAX = 1 << 30


def _check_project(p: Path, journal: Journal, where: Path) -> None:
    want = L.project_uuid_from_filename(p.name)
    have = str(journal.header.get("project_uuid", ""))
    if want is not None and want != have and journal.header.get("file") != p.name:
        raise RecoverError(
            f"{where}: journal of project {have}, not of {p.name}; nothing was changed "
            f"(move the journal away to recover without it)"
        )
    for key in ("name", "frame_id"):
        if not isinstance(journal.header.get(key), str):
            raise RecoverError(f"{where}: journal header lacks {key!r}; nothing was changed")


def recover_with_journal(p: Path, repair: Callable[[Path], RecoverResult]) -> RecoverResult:
    jpath = L.journal_path(p)
    journal = read_journal(jpath)
    _check_project(p, journal, jpath)
    with _exclusive(p):
        pass  # refuse before anything while a writer still holds the file
    result: RecoverResult | None
    try:
        result = repair(p)
        why = ""
    except SensorvaultError as err:
        result, why = None, f"the repair failed: {err}"
    missing = _missing(p, journal) if result is not None else []
    if result is not None and not missing:
        _restore_stats(p, journal)
        fsync_path(p)
        jpath.unlink()
        fsync_path(p.parent)
        result.journal = "verified"
        result.journal_messages = journal.messages
        result.message += (
            f"; all {journal.messages} journaled messages present, journal removed"
            + _torn_note(journal)
        )
        return result
    if not why:
        why = f"the repair missed {len(missing)} journaled messages (first: {missing[0]})"
    return _rebuild(p, journal, salvage=result is not None, why=why)


def _restore_stats(p: Path, journal: Journal) -> None:
    """Give a repaired file the session's counters of its last journaled flush, unless the
    file has its own (a clean close wrote them)."""
    if not journal.stats:
        return
    with H5_LOCK:
        f = open_crash_safe(p)
        try:
            held = f.attrs.get(L.ATTR_STATS)
            text = held.decode() if isinstance(held, bytes) else str(held or "")
            if text in ("", "{}"):
                f.attrs.create(
                    L.ATTR_STATS, json.dumps(journal.stats, sort_keys=True), dtype=L.STR_DTYPE
                )
                f.flush()
        finally:
            f.close()


def _torn_note(journal: Journal) -> str:
    if not journal.torn_bytes:
        return ""
    return f" (ignored {journal.torn_bytes} torn bytes at the journal's end: {journal.torn_reason})"


# ---------------------------------------------------------------- verification
def _missing(p: Path, journal: Journal) -> list[str]:
    """What of the journal the (repaired) file lacks; [] when it holds everything."""
    out: list[str] = []
    try:
        with ProjectReader(p) as r:
            images = set(r.image_uuids()) | set(r.packed_image_uuids())
            clouds = set(r.pointcloud_uuids())
            intr = set(r.intrinsics_uuids())
            tf_have: dict[tuple[str, str, bool], int] = {}
            for s in r.transforms():
                key = (s.parent, s.child, s.static)
                tf_have[key] = tf_have.get(key, 0) + len(s.stamps_ns)
            tf_need: dict[tuple[str, str, bool], int] = {}
            labels_need: dict[str, int] = {}
            sizes: dict[str, tuple[str, int]] = {}  # uuid -> (kind, payload bytes)
            for e in journal.entries:
                if isinstance(e, tuple):
                    model, bulk = e
                    uid = L.canonical_uuid(model.uuid)
                    kind = "image" if isinstance(model, Image) else "pointcloud"
                    sizes[uid] = (kind, bulk.nbytes)
                    labels_need[uid] = labels_need.get(uid, 0) + len(model.labels)
                elif isinstance(e, PackedBlockEntry):
                    for row in e.rows:
                        sizes[row[L.COL_UUID].decode()] = ("image", int(row[L.COL_NBYTES]))
                elif isinstance(e, CameraIntrinsics):
                    if L.canonical_uuid(e.uuid) not in intr:
                        out.append(f"intrinsics {e.uuid}")
                elif isinstance(e, TfEntry):
                    key = (L.normalize_frame(e.parent), L.normalize_frame(e.child), e.static)
                    tf_need[key] = tf_need.get(key, 0) + len(e.rows)
                elif isinstance(e, LabelsEntry):
                    uid = L.canonical_uuid(e.uuid)
                    labels_need[uid] = labels_need.get(uid, 0) + len(e.labels)
            for uid, (kind, nbytes) in sizes.items():
                present = uid in (images if kind == "image" else clouds)
                if not present:
                    out.append(f"{kind} {uid}")
                    continue
                try:
                    msg = r.read_image(uid, True) if kind == "image" else r.read_pointcloud(uid)
                except _READ_ERRORS as err:
                    out.append(f"{kind} {uid} ({err})")
                    continue
                got = np.asarray(msg.data).size
                if got != nbytes:
                    out.append(f"{kind} {uid} (payload {got} B, not {nbytes})")
                elif len(msg.labels) < labels_need.get(uid, 0):
                    out.append(f"labels of {kind} {uid}")
            for key, n in tf_need.items():
                if tf_have.get(key, 0) < n:
                    out.append(f"{n - tf_have.get(key, 0)} transform rows {key[0]} -> {key[1]}")
    except _READ_ERRORS as err:
        return [f"the file does not read ({err})"]
    return out


# ---------------------------------------------------------------- rebuild
def _pread(fd: int, bulk: Bulk, size: int, delta: int = 0) -> bytes | None:
    """The bytes of ``bulk`` (shifted by ``delta``); None when outside the file."""
    if bulk.nbytes == 0:
        return b""
    if bulk.offset is None:
        return None
    start = bulk.offset + delta
    if start < 0 or start + bulk.nbytes > size:
        return None
    parts = []
    done = 0
    while done < bulk.nbytes:
        chunk = os.pread(fd, min(_PREAD_MAX, bulk.nbytes - done), start + done)
        if not chunk:
            return None
        parts.append(chunk)
        done += len(chunk)
    return b"".join(parts)


def _replay(w: ProjectWriter, entries: list[Entry], fd: int, size: int, lost: list[str]) -> None:
    # a packed image that got labels later was moved to its SEEREP group (and journaled again
    # as an image): replay it once, from its image record
    moved = {L.canonical_uuid(e[0].uuid) for e in entries if isinstance(e, tuple)}
    for e in entries:
        if isinstance(e, tuple):
            model, bulk = e
            data = _pread(fd, bulk, size)
            if data is None:
                lost.append(model.uuid)
                continue
            model.data = data
            if isinstance(model, Image):
                w.write_image(model)
            else:
                w.write_pointcloud(model)
        elif isinstance(e, CameraIntrinsics):
            w.write_intrinsics(e)
        elif isinstance(e, TfEntry):
            for row in e.rows:
                sec, nsec, tx, ty, tz, rx, ry, rz, rw = (float(v) for v in row)
                w.write_transform(
                    Transform(
                        L.stamp_to_ns(int(sec), int(nsec)), e.parent, e.child, (tx, ty, tz),
                        (rx, ry, rz, rw), e.static,
                    )
                )  # fmt: skip
        elif isinstance(e, PackedBlockEntry):
            _replay_block(w, e, fd, size, lost, moved)
        elif isinstance(e, LabelsEntry):
            w.add_labels(e.uuid, e.kind, e.labels)


def _replay_block(
    w: ProjectWriter, e: PackedBlockEntry, fd: int, size: int, lost: list[str], skip: set[str]
) -> None:
    text = e.strings
    for row in e.rows:
        uid = row[L.COL_UUID].decode()
        if uid in skip:
            continue
        start = 0 if e.bulk.offset is None else e.bulk.offset
        data = _pread(fd, Bulk(start, int(row[L.COL_NBYTES])), size, int(row[L.COL_OFFSET]))
        if data is None:
            lost.append(uid)
            continue
        w.write_image(
            Image(
                uuid=uid,
                header=Header(
                    L.stamp_to_ns(int(row[L.COL_STAMP_SECONDS]), int(row[L.COL_STAMP_NANOS])),
                    text[int(row[L.COL_FRAME_ID])],
                    int(row[L.COL_HEADER_SEQ]),
                ),
                height=int(row[L.COL_HEIGHT]),
                width=int(row[L.COL_WIDTH]),
                encoding=text[int(row[L.COL_ENCODING])],
                is_bigendian=bool(row[L.COL_IS_BIGENDIAN]),
                step=int(row[L.COL_STEP]),
                data=data,
                camera_intrinsics_uuid=text[int(row[L.COL_CAMERA_INTRINSICS_UUID])],
                compressed_format=text[int(row[L.COL_FORMAT])],
            )
        )


def _journaled_uuids(journal: Journal) -> set[str]:
    out: set[str] = set()
    for e in journal.entries:
        if isinstance(e, tuple):
            out.add(L.canonical_uuid(e[0].uuid))
        elif isinstance(e, CameraIntrinsics):
            out.add(L.canonical_uuid(e.uuid))
        elif isinstance(e, PackedBlockEntry):
            out.update(u.decode() for u in e.rows[L.COL_UUID].tolist())
    return out


def _salvage(w: ProjectWriter, p: Path, journal: Journal) -> int:
    """Copy images, point clouds and intrinsics the repair kept beyond the journal (the
    messages of the flush a kill interrupted); transform rows are not carried over."""
    known = _journaled_uuids(journal)
    n = 0
    try:
        with ProjectReader(p) as r:
            todo: list[tuple[str, str]] = [("intrinsics", u) for u in r.intrinsics_uuids()]
            todo += [("image", u) for u in r.image_uuids() + r.packed_image_uuids()]
            todo += [("pointcloud", u) for u in r.pointcloud_uuids()]
            for kind, uid in todo:
                if uid in known:
                    continue
                try:
                    if kind == "intrinsics":
                        w.write_intrinsics(r.read_intrinsics(uid))
                    elif kind == "image":
                        w.write_image(r.read_image(uid, True))
                    else:
                        w.write_pointcloud(r.read_pointcloud(uid, True))
                except _READ_ERRORS:
                    continue  # unreadable, or refused by the writer: not salvaged
                known.add(uid)
                n += 1
    except _READ_ERRORS:
        return n
    return n


def _free_name(path: Path) -> Path:
    candidate, k = path, 1
    while candidate.exists() or L.journal_path(candidate).exists():
        candidate = path.with_name(f"{path.name}.{k}")
        k += 1
    return candidate


def _rebuild(p: Path, journal: Journal, *, salvage: bool, why: str) -> RecoverResult:
    h = journal.header
    tmp = p.with_name(p.name + ".rebuild")
    for stale in (tmp, L.journal_path(tmp)):
        stale.unlink(missing_ok=True)
    lost: list[str] = []
    extra = 0
    try:
        fd = os.open(p, os.O_RDONLY)
    except OSError:
        fd = -1  # the file itself is gone or unreadable: every payload counts as lost
    try:
        size = os.fstat(fd).st_size if fd >= 0 else 0
        w = ProjectWriter(
            tmp, project_uuid=str(h["project_uuid"]), name=str(h["name"]),
            frame_id=str(h["frame_id"]), mission=str(h.get("mission", "")),
            part=int(h.get("part", 0)), disk_reserve=None,
            pack_below=int(h.get("pack_below", 0)), journal=False,
        )  # fmt: skip
        try:
            _replay(w, journal.entries, fd, size, lost)
            if salvage:
                extra = _salvage(w, p, journal)
            w.close(stats=journal.stats or {})
        finally:
            if not w.closed:
                with contextlib.suppress(Exception):
                    w.close(stats=journal.stats or {})
        with H5_LOCK:
            f = open_crash_safe(tmp)
            try:
                f.attrs.create(L.ATTR_RECOVERED, True, dtype=L.BOOL_DTYPE)
                f.attrs.create(L.ATTR_CLOSED_CLEANLY, False, dtype=L.BOOL_DTYPE)
                if isinstance(h.get("started_ns"), int):
                    f.attrs.create(L.ATTR_STARTED_NS, int(h["started_ns"]), dtype=np.int64)
                f.flush()
            finally:
                f.close()
        fsync_path(tmp)
    except (SensorvaultError, OSError, ValueError, KeyError) as err:
        for stale in (tmp, L.journal_path(tmp)):
            stale.unlink(missing_ok=True)
        raise RecoverError(
            f"{p}: rebuild from the journal failed: {err}; the file and its journal were "
            f"left as they are"
        ) from err
    finally:
        if fd >= 0:
            os.close(fd)
    damaged = _free_name(p.with_name(p.name + L.DAMAGED_SUFFIX))
    try:
        os.link(p, damaged)  # the damaged original keeps a name through the swap
        os.replace(tmp, p)
        fsync_path(p.parent)
        os.replace(L.journal_path(p), L.journal_path(damaged))
        fsync_path(p.parent)
    except OSError as err:
        raise RecoverError(f"{p}: cannot put the rebuilt file in place: {err}") from err
    result = RecoverResult(path=os.fspath(p), needed_repair=True, message="")
    result.journal = "rebuilt"
    result.journal_messages = journal.messages
    result.damaged_copy = os.fspath(damaged)
    result.salvaged_extra = extra
    result.journal_lost = lost
    with ProjectReader(p) as r:
        _count(r, result)
    parts = [
        f"rebuilt from its journal ({why})",
        f"{journal.messages} journaled messages replayed"
        + (f", {len(lost)} of them lost (raw bytes beyond the file's end)" if lost else "")
        + (f", {extra} more salvaged from the damaged file" if extra else ""),
        f"kept {result.messages_kept} messages ({result.images} images, "
        f"{result.pointclouds} point clouds, {result.intrinsics} intrinsics, "
        f"{result.transforms} transforms)",
        f"damaged original kept as {damaged}",
    ]
    result.message = f"recovered {p}: " + "; ".join(parts) + _torn_note(journal)
    return result
