"""The HDF5 project writer: the one component that owns an open file for writing.

One :class:`ProjectWriter` writes one SEEREP-layout project file (spec:
``shared/docs/seerep-hdf5-layout.md``, names in :mod:`recorder.layout`). Every h5py call runs
under :data:`recorder.h5lock.H5_LOCK`.

Crash safety (checked by ``tests/test_recover.py``): the file is created with

* libver bounds (earliest, v110), so libhdf5 1.10 (Debian h5dump, SEEREP) reads it;
* file space strategy NONE: freed space is never reused, so the metadata of the last flush
  never points at space that was overwritten afterwards;
* metadata cache evictions disabled: no metadata reaches the disk between two flushes.

So after ``kill -9`` the file opens and holds exactly what the last :meth:`ProjectWriter.flush`
wrote. A flush itself is not atomic: a kill during the few milliseconds libhdf5 spends writing
metadata can leave the newest group(s) pointing beyond the superblock's end-of-file (seen in
2 of 150 random kills with a flush after every message), or tear an in-place B-tree /
symbol-table rewrite so a whole group no longer lists. Therefore the writer keeps a sidecar
journal (``recorder.journal``, ``<file>.journal``): after each flush's fsync it appends the
metadata and raw-data offsets of what that flush made durable; ``sensorvault recover``
rebuilds the file from it when the repair in place misses a journaled message.

Per-message groups, datasets and attributes go straight to libhdf5 (``recorder.h5capi``,
ctypes; h5py's low-level API when that library is not found), and the raw bytes of large
immutable payloads are written behind (``recorder.writebehind``, see :func:`_raw_dataset`):
the same file, with the pixels of message N going out while the metadata of message N+1 is
made. Every flush and close first waits for them.

Disk full: before each payload write the writer checks the free space and the process file
size limit against the payload plus a reserve for the metadata and summary tables. When it
does not fit it raises :class:`DiskFullError` without writing; :meth:`ProjectWriter.close`
then still closes the file cleanly with everything written so far. If the system refuses a
write anyway (ENOSPC / EFBIG from libhdf5), the writer detaches the file descriptor so libhdf5
can write nothing more, releases the file and raises :class:`DiskFullError`: the file then
holds exactly the last flushed state (run ``sensorvault recover`` to add the summary).
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import re
import resource
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final, TypeVar

import h5py
import numpy as np
from h5py import h5a, h5d, h5f, h5g, h5p, h5s, h5t

from recorder import directio
from recorder import h5capi as C
from recorder import layout as L
from recorder.errors import DiskFullError, LayoutError, WriterError
from recorder.h5lock import H5_LOCK
from recorder.h5packed import PackedImages, append_block, append_superseded
from recorder.journal import (
    JournalAppender,
    block_record,
    image_record,
    intrinsics_record,
    labels_record,
    pointcloud_record,
    stats_record,
    tf_record,
)
from recorder.model import CameraIntrinsics, Header, Image, Label, PointCloud, Transform
from recorder.packing import PackBuffer, immutable, should_pack, summary_rows
from recorder.superblock import clear_status_flags, read_superblock
from recorder.writebehind import WriteBehind

_T = TypeVar("_T")

KIND_IMAGE: Final = "image"
KIND_POINTCLOUD: Final = "pointcloud"
_KIND_PACKED_IMAGE: Final = "packed image"  # an image in the packed small-image store
_KIND_GROUP: Final = {KIND_IMAGE: L.GROUP_IMAGES, KIND_POINTCLOUD: L.GROUP_POINTCLOUDS}
_KIND_CODE: Final = {KIND_IMAGE: L.SUMMARY_KIND_IMAGE, KIND_POINTCLOUD: L.SUMMARY_KIND_POINTCLOUD}

DEFAULT_DISK_RESERVE: Final = 1 << 20  # bytes kept free for metadata + summary at close
_META_PER_MESSAGE: Final = 4096  # generous estimate of unflushed metadata per message
_SUMMARY_PER_ROW: Final = 512
# free space / file size are measured again once this many payload bytes were accepted since
# the last measurement (our own writes in between are accounted for exactly; a refusal is
# always decided on a fresh measurement): 1/16 of the room left, between 256 KiB (nearly
# full) and 64 MiB (statvfs can take ~0.3 ms while the kernel writes back dirty pages)
_SPACE_RECHECK_BYTES: Final = 256 * 1024
_SPACE_RECHECK_MAX: Final = 64 << 20
_TF_ROW_BYTES: Final = 9 * 8
_DISK_FULL_ERRNOS: Final = (errno.ENOSPC, errno.EFBIG, errno.EDQUOT)
_ERRNO_RE: Final = re.compile(r"errno = (\d+)")


# ---------------------------------------------------------------- low-level helpers
class _Types:
    """HDF5 file types, created once."""

    I64 = h5t.STD_I64LE
    I32 = h5t.STD_I32LE
    U32 = h5t.STD_U32LE
    U64 = h5t.STD_U64LE
    U8 = h5t.STD_U8LE
    F32 = h5t.IEEE_F32LE
    F64 = h5t.IEEE_F64LE
    STR = h5t.py_create(L.STR_DTYPE, logical=True)
    BOOL = h5t.py_create(L.BOOL_DTYPE, logical=True)


_SCALAR = h5s.create(h5s.SCALAR)


def _np_str(value: str) -> np.ndarray:
    return np.array(value, dtype=L.STR_DTYPE)


def _attr(gid: Any, name: bytes, tid: Any, value: np.ndarray) -> None:
    """Create attribute ``name`` of type ``tid`` on object ``gid`` and write ``value``.

    For numbers ``value``'s dtype matches ``tid`` (little-endian), which is then also the
    memory type: no per-call type lookup. Strings go through h5py's own conversion.
    """
    space = _SCALAR if value.ndim == 0 else h5s.create_simple(value.shape)
    attr = h5a.create(gid, name, tid, space)
    attr.write(value, mtype=None if tid is _Types.STR else tid)


def _a_i64(gid: Any, name: str, v: int) -> None:
    _attr(gid, name.encode(), _Types.I64, np.array(v, np.int64))


def _a_i32(gid: Any, name: str, v: int) -> None:
    _attr(gid, name.encode(), _Types.I32, np.array(v, np.int32))


def _a_u32(gid: Any, name: str, v: int) -> None:
    _attr(gid, name.encode(), _Types.U32, np.array(int(v) & 0xFFFFFFFF, np.uint32))


def _a_f64(gid: Any, name: str, v: float) -> None:
    _attr(gid, name.encode(), _Types.F64, np.array(v, np.float64))


def _a_str(gid: Any, name: str, v: str) -> None:
    _attr(gid, name.encode(), _Types.STR, _np_str(v))


def _a_bool(gid: Any, name: str, v: bool) -> None:
    _attr(gid, name.encode(), _Types.BOOL, np.array(bool(v)))


def _a_arr(gid: Any, name: str, tid: Any, v: np.ndarray) -> None:
    _attr(gid, name.encode(), tid, np.ascontiguousarray(v).reshape(-1))


def _as_u8(data: np.ndarray | bytes | memoryview) -> np.ndarray:
    """A 1-D uint8 view of a payload buffer (no copy for bytes/memoryview/contiguous arrays)."""
    if isinstance(data, np.ndarray):
        arr = data if data.dtype == np.uint8 else data.view(np.uint8)
        return np.ascontiguousarray(arr).reshape(-1)
    return np.frombuffer(data, dtype=np.uint8)


def _untimed(kind: Any) -> Any:
    plist = h5p.create(kind)
    plist.set_obj_track_times(False)
    return plist


_DCPL = _untimed(h5p.DATASET_CREATE)  # contiguous (the default), no filters, no mtime
_GCPL = _untimed(h5p.GROUP_CREATE)


# the per-message calls go straight to libhdf5 (recorder.h5capi) when it is found
_FAST: bool = C.LIB is not None
_N_STAMP_SECONDS: Final = L.ATTR_STAMP_SECONDS.encode()
_N_STAMP_NANOS: Final = L.ATTR_STAMP_NANOS.encode()
_N_FRAME_ID: Final = L.ATTR_FRAME_ID.encode()
_N_HEADER_SEQ: Final = L.ATTR_HEADER_SEQ.encode()
_N_HEIGHT: Final = L.ATTR_HEIGHT.encode()
_N_WIDTH: Final = L.ATTR_WIDTH.encode()
_N_STEP: Final = L.ATTR_STEP.encode()
_N_ENCODING: Final = L.ATTR_ENCODING.encode()
_N_IS_BIGENDIAN: Final = L.ATTR_IS_BIGENDIAN.encode()
_N_INTRINSICS: Final = L.ATTR_CAMERA_INTRINSICS_UUID.encode()
_N_FORMAT: Final = L.ATTR_FORMAT.encode()
_N_POINT_STEP: Final = L.ATTR_POINT_STEP.encode()
_N_ROW_STEP: Final = L.ATTR_ROW_STEP.encode()
_N_IS_DENSE: Final = L.ATTR_IS_DENSE.encode()


_LIBVER: Final = (h5f.LIBVER_EARLIEST, h5f.LIBVER_V110)  # the files' format (module docstring)
_BEHIND_MIN: int = 64 << 10  # raw datasets from this size on are written behind (below)
# payloads being written behind at most, and the most bytes they and the next hold (unless
# one alone is pending): a queue of four absorbs the moments when one of the two threads
# stalls (the other core busy for a while, a slow page refill). Interleaved on /dev/shm, 8
# runs of 250 MiB, ours / write() with two vs four pending, two runs of 2026-12-15: 600 KiB
# 0.78 vs 0.94 and 0.59 vs 0.84 (eight: 0.94 in the first), 1 MiB 0.98 vs 0.98 and 0.72 vs
# 0.81, 6 MiB 1.00 vs 1.08, 10 MiB 0.97 vs 1.04. The payloads are held by reference
# (immutable: nothing is copied).
_BEHIND_DEPTH: Final = 4
_BEHIND_BYTES: Final = 16 << 20
_BEHIND_PIECE: Final = 1 << 62  # bytes per buffered pwrite there: all (see _raw_dataset)
_SIEVE_BYTES: Final = 1  # the file's data sieve buffer (see _raw_dataset)
# buffered payloads written behind by the C library's AIO thread (recorder.writebehind), not
# a Python thread; False: the Python thread (scripts/bench_fig4.py --ab-behind compares them)
_BEHIND_AIO: bool = True


@dataclass(slots=True)
class _Behind:
    """Where a writer's raw bytes go when written behind: its file's descriptors and the
    write-behind thread(s)."""

    fd: int  # libhdf5's descriptor of the file
    own: int  # a duplicate of it: the write-behind threads write through this one
    null: int  # /dev/null, write-only (see close_allocated)
    queue: WriteBehind
    direct: list[directio.DirectWriter]  # payloads' aligned middles with O_DIRECT (or none)

    def close_allocated(self, did: int) -> None:
        """Close a dataset made by ``h5capi.raw_dataset_allocated`` whose payload the
        write-behind thread writes whole. Closing writes the first byte held in the sieve
        buffer (one 1-byte pwrite, seen with strace); that write would wait for the file's
        inode lock while a background write holds it, so libhdf5's descriptor points at
        /dev/null meanwhile and the byte goes there (the payload's own write carries it)."""
        os.dup2(self.null, self.fd, inheritable=False)
        try:
            C.close_dataset(did)
        finally:
            os.dup2(self.own, self.fd, inheritable=False)

    def close(self) -> None:
        """Wait for the pending writes (errors dropped), end the threads, close the
        descriptors this made."""
        self.queue.close()
        for w in self.direct:
            w.close()
        for fd in (self.own, self.null):
            with contextlib.suppress(OSError):
                os.close(fd)


def _raw_dataset(gid: Any, name: str, data: np.ndarray, behind: _Behind | None = None
                 ) -> int | None:
    """A contiguous, unfiltered uint8 1-D dataset holding ``data``; returns the file offset
    of its raw bytes (None when empty), which the journal records.

    The space is allocated when the bytes are written (H5Dwrite, straight from ``data``), so a
    message's raw bytes follow its metadata in the file (allocating at creation instead would
    put the group's symbol-table node, allocated when ``rawdata`` is linked into the group,
    behind them). With ``behind``, an immutable payload of ``_BEHIND_MIN`` bytes or more is
    written behind: H5Dwrite writes its first byte only (allocating the same space at the same
    point), and the whole payload goes out with one pwrite behind the caller while it creates
    the next message's metadata (the metadata calls keep the GIL, ``recorder.h5capi``; buffered
    payloads are written by glibc's AIO thread, which never needs the GIL, see
    ``recorder.writebehind``). Up to ``_BEHIND_DEPTH`` payloads are pending, and (unless one
    alone is) at most ``_BEHIND_BYTES`` with the next (the writer waits for the older ones
    first; every flush waits for all). That first byte sits in the file's
    1-byte sieve buffer (``_SIEVE_BYTES``; with libhdf5's default of 64 KiB closing would write
    64 KiB of the byte and zeros) and is written to /dev/null when the dataset is closed
    (:meth:`_Behind.close_allocated`: a write to the file would wait for its inode lock held by
    a background write); a buffered background write is one pwrite of the whole payload
    (``_BEHIND_PIECE``: a Python write-behind thread -- without glibc AIO -- takes the GIL once
    per payload, not once per piece, while the writer holds it for the metadata), or it goes out
    with direct I/O (``recorder.directio``). Measured on /dev/shm (60 MiB runs, 8 interleaved,
    median GiB/s at 600 KiB / 1 MiB / 4 MiB; write() 2.93 / 2.65 / 2.85): depth 1 with the 64
    KiB sieve 1.97 / 1.82 / 2.38, depth 2 with a 1-byte sieve and 256 KiB pieces 2.44 / 2.38 /
    2.86; with the metadata calls keeping the GIL, ours / write() per run at 600 KiB (150 MiB
    runs, load 1.2-2.3: the other core mostly busy) 256 KiB pieces 0.44 (0.43-0.47) / whole
    payloads 0.77 (0.72-0.79) in one in-process A/B, 0.34 (0.31-0.36) / 0.46 (0.34-0.73) in
    another, equal (0.47) when the other core was fully busy; 4 MiB 0.82 / 0.85."""
    if _FAST:
        return _raw_dataset_at(gid.id, name, data, behind)
    n = int(data.size)
    dset = h5d.create(gid, name.encode(), _Types.U8, h5s.create_simple((n,)), dcpl=_DCPL)
    if n:
        dset.write(h5s.ALL, h5s.ALL, data)
        return dset.get_offset()
    return None


def _raw_dataset_at(loc: int, name: str, data: np.ndarray, behind: _Behind | None) -> int | None:
    """:func:`_raw_dataset` under the group handle ``loc`` (direct libhdf5 calls)."""
    n = int(data.size)
    if behind is not None and n >= _BEHIND_MIN and immutable(data):
        did, offset = C.raw_dataset_allocated(loc, name.encode(), n, _DCPL.id, int(data[0]))
        try:  # older payloads were written while the metadata above was made
            behind.queue.make_room(n)
        finally:
            behind.close_allocated(did)
        behind.queue.submit(behind.own, data, offset)
        return offset
    return C.raw_dataset(loc, name.encode(), n, _DCPL.id, data.ctypes.data if n else 0)


def _image_attrs(img: Image) -> list[C.Attr]:
    """An image group's attributes, in SEEREP's order (header first); with direct libhdf5
    calls every image group gets exactly these (:func:`_image_body`, ``group_with_attrs``)."""
    seconds, nanos, seq = _image_changed(img)
    attrs: list[C.Attr] = [
        seconds,
        nanos,
        (_N_FRAME_ID, C.STR, L.normalize_frame(img.header.frame_id).encode()),
        seq,
        (_N_HEIGHT, C.U32, int(img.height) & 0xFFFFFFFF),
        (_N_WIDTH, C.U32, int(img.width) & 0xFFFFFFFF),
        (_N_STEP, C.U32, int(img.step) & 0xFFFFFFFF),
        (_N_ENCODING, C.STR, img.encoding.encode()),
        (_N_IS_BIGENDIAN, C.BOOL, 1 if img.is_bigendian else 0),
        (_N_INTRINSICS, C.STR, img.camera_intrinsics_uuid.encode()),
    ]
    if img.compressed_format:
        attrs.append((_N_FORMAT, C.STR, img.compressed_format.encode()))
    return attrs


# image groups are copies of a cached template per stream (h5capi.GroupTemplates) with the
# stamp and seq written; False: made attribute by attribute (group_with_attrs)
_TEMPLATES: bool = True


def _image_key(img: Image) -> tuple[Any, ...]:
    """What an image group's attributes other than stamp and seq depend on (the template
    key); :func:`_image_changed` are the others."""
    return (img.header.frame_id, int(img.height), int(img.width), int(img.step), img.encoding,
            bool(img.is_bigendian), img.camera_intrinsics_uuid, img.compressed_format)


def _image_changed(img: Image) -> tuple[C.Attr, C.Attr, C.Attr]:
    """The attributes of :func:`_image_attrs` that are not in :func:`_image_key`."""
    h = img.header
    sec, nsec = L.ns_to_stamp(h.stamp_ns)
    return ((_N_STAMP_SECONDS, C.I64, sec), (_N_STAMP_NANOS, C.I32, nsec),
            (_N_HEADER_SEQ, C.U32, int(h.seq) & 0xFFFFFFFF))


def _header_attrs(gid: Any, stamp_ns: int, frame_id: str, seq: int) -> None:
    sec, nsec = L.ns_to_stamp(stamp_ns)
    if _FAST:
        loc, attr = gid.id, C.scalar_attr
        attr(loc, _N_STAMP_SECONDS, C.I64, sec)
        attr(loc, _N_STAMP_NANOS, C.I32, nsec)
        attr(loc, _N_FRAME_ID, C.STR, L.normalize_frame(frame_id).encode())
        attr(loc, _N_HEADER_SEQ, C.U32, int(seq) & 0xFFFFFFFF)
        return
    _a_i64(gid, L.ATTR_STAMP_SECONDS, sec)
    _a_i32(gid, L.ATTR_STAMP_NANOS, nsec)
    _a_str(gid, L.ATTR_FRAME_ID, L.normalize_frame(frame_id))
    _a_u32(gid, L.ATTR_HEADER_SEQ, seq)


def is_disk_full(err: BaseException) -> bool:
    """Whether an OSError (from os or from libhdf5 via h5py) or a RuntimeError (h5py's error
    for a failed H5Fflush, errno in its text) means "no space / too large"."""
    if not isinstance(err, OSError | RuntimeError):
        return False
    if isinstance(err, OSError) and err.errno in _DISK_FULL_ERRNOS:
        return True
    text = str(err)
    for match in _ERRNO_RE.finditer(text):
        if int(match.group(1)) in _DISK_FULL_ERRNOS:
            return True
    return "No space left" in text or "File too large" in text or "Disk quota" in text


# ---------------------------------------------------------------- labels (shared with the
# post-mission label path; high-level h5py, rare)
def _decode(value: object) -> str:
    if isinstance(value, bytes):
        return value.decode("utf-8", "replace")
    return str(value)


def read_category(group: h5py.Group, category: str) -> list[Label]:
    """The labels of one category of a data group (missing optional datasets tolerated)."""
    names, ids, inst, inst_ids, _ = L.label_dataset_names(category)
    label_names = [_decode(v) for v in np.asarray(group[names][()]).reshape(-1)]
    n = len(label_names)

    def ints(ds: str) -> list[int]:
        if ds not in group:
            return []
        return [int(v) for v in np.asarray(group[ds][()]).reshape(-1)]

    id_vals = ints(ids)
    inst_vals = (
        [_decode(v) for v in np.asarray(group[inst][()]).reshape(-1)] if inst in group else []
    )
    inst_id_vals = ints(inst_ids)
    conf_name = L.LABEL_CONFIDENCE_PREFIX + category
    conf_vals = (
        [float(v) for v in np.asarray(group[conf_name][()]).reshape(-1)]
        if conf_name in group
        else []
    )
    out = []
    for i in range(n):
        out.append(
            Label(
                category=category,
                name=label_names[i],
                instance_uuid=inst_vals[i] if i < len(inst_vals) else "",
                confidence=conf_vals[i] if i < len(conf_vals) else float("nan"),
                id_datumaro=id_vals[i] if i < len(id_vals) else -1,
                instance_id_datumaro=inst_id_vals[i] if i < len(inst_id_vals) else -1,
            )
        )
    return out


def _category_datasets(labels: list[Label]) -> dict[str, np.ndarray]:
    """prefix -> array for the five SEEREP label datasets plus our confidence extra."""
    with_instances = any(lb.instance_uuid or lb.instance_id_datumaro != -1 for lb in labels)
    n_inst = len(labels) if with_instances else 0
    return {
        L.LABEL_PREFIX: np.array([lb.name for lb in labels], dtype=L.STR_DTYPE).reshape(-1),
        L.LABEL_ID_DATUMARO_PREFIX: np.array(
            [lb.id_datumaro for lb in labels], dtype=L.DTYPE_LABEL_ID
        ).reshape(-1),
        L.LABEL_INSTANCES_PREFIX: np.array(
            [lb.instance_uuid for lb in labels[:n_inst]], dtype=L.STR_DTYPE
        ).reshape(-1),
        L.LABEL_INSTANCES_ID_DATUMARO_PREFIX: np.array(
            [lb.instance_id_datumaro for lb in labels[:n_inst]], dtype=L.DTYPE_LABEL_ID
        ).reshape(-1),
        L.LABEL_DATUMARO_JSON_PREFIX: np.array("{}", dtype=L.STR_DTYPE),
        L.LABEL_CONFIDENCE_PREFIX: np.array(
            [lb.confidence for lb in labels], dtype=L.DTYPE_LABEL_CONFIDENCE
        ).reshape(-1),
    }


_TMP_PREFIX: Final = ".sv_tmp_"
_ALL_LABEL_PREFIXES: Final = (*L.LABEL_PREFIXES, L.LABEL_CONFIDENCE_PREFIX)


def stage_labels(group: h5py.Group, labels: Iterable[Label]) -> list[tuple[str, str]]:
    """Write merged label datasets under temporary names; return (temp, final) link pairs.

    Existing labels of a category are kept and the new ones appended. Nothing visible changes
    until :func:`commit_staged` moves the links.
    """
    moves: list[tuple[str, str]] = []
    for cat, new in by_category(labels).items():
        old = read_category(group, cat) if (L.LABEL_PREFIX + cat) in group else []
        for prefix, arr in _category_datasets(old + new).items():
            final = prefix + cat
            tmp = _TMP_PREFIX + final
            if tmp in group:
                del group[tmp]
            group.create_dataset(tmp, data=arr)
            moves.append((tmp, final))
    return moves


def by_category(labels: Iterable[Label]) -> dict[str, list[Label]]:
    """Labels grouped by their sanitized category (``layout.label_category_name``)."""
    out: dict[str, list[Label]] = {}
    for lb in labels:
        cat = L.label_category_name(lb.category)
        out.setdefault(cat, []).append(lb if lb.category == cat else _with_category(lb, cat))
    return out


def _write_category(gid: Any, cat: str, labels: list[Label]) -> None:
    """The label datasets of one category, low-level (the writer's hot path)."""
    for prefix, arr in _category_datasets(labels).items():
        if arr.dtype.kind == "O":
            tid, mtype = _Types.STR, None
        elif arr.dtype == L.DTYPE_LABEL_ID:
            tid = mtype = _Types.I32
        else:
            tid = mtype = _Types.F32
        space = _SCALAR if arr.ndim == 0 else h5s.create_simple(arr.shape)
        dset = h5d.create(gid, (prefix + cat).encode(), tid, space, dcpl=_DCPL)
        if arr.size:
            dset.write(h5s.ALL, h5s.ALL, arr, mtype=mtype)


def commit_staged(group: h5py.Group, moves: list[tuple[str, str]]) -> None:
    for tmp, final in moves:
        if final in group:
            del group[final]
        group.move(tmp, final)


def _with_category(lb: Label, cat: str) -> Label:
    return Label(
        category=cat,
        name=lb.name,
        instance_uuid=lb.instance_uuid,
        confidence=lb.confidence,
        id_datumaro=lb.id_datumaro,
        instance_id_datumaro=lb.instance_id_datumaro,
    )


def label_rows(data_uuid: str, kind: str, labels: Iterable[Label]) -> list[tuple[Any, ...]]:
    """Summary label-table rows (SUMMARY_LABEL_DTYPE order) for labels of one data group."""
    code = _KIND_CODE[kind]
    return [
        (
            data_uuid.encode(),
            code,
            L.label_category_name(lb.category),
            lb.name,
            lb.instance_uuid,
            np.float32(lb.confidence),
        )
        for lb in labels
    ]


def write_summary_table(parent: h5py.Group, name: str, table: np.ndarray) -> None:
    """(Re)write one summary table from in-memory rows, dictionary-coded (summary format 2,
    ``recorder.h5summary``): new datasets under temp names first, then the links swapped."""
    from recorder.h5summary import write_table

    write_table(parent, name, table)


def rows_to_table(rows: list[tuple[Any, ...]], dtype: np.dtype) -> np.ndarray:
    try:  # one C pass; rows with odd shapes (a bbox of the wrong length) go row by row
        return np.array(rows, dtype=dtype).reshape(len(rows))
    except (ValueError, TypeError):
        pass
    table = np.empty(len(rows), dtype=dtype)
    for i, row in enumerate(rows):
        table[i] = row
    return table


def refuse_nul(what: str, texts: Iterable[str]) -> None:
    """ValueError (a bad message, nothing written) when a text field holds a NUL character:
    HDF5 variable-length strings cannot store one, and failing inside the write would stop
    the whole recording."""
    for text in texts:
        if "\x00" in text:
            raise ValueError(f"{what}: text {text[:40]!r} contains a NUL character; refused")


def _label_texts(labels: Iterable[Label]) -> list[str]:
    return [t for lb in labels for t in (lb.category, lb.name, lb.instance_uuid)]


def _image_body(gid: Any, img: Image, data: np.ndarray) -> int | None:
    """The attributes and raw dataset of an image group; returns the raw bytes' offset."""
    if _FAST:
        for name, kind, value in _image_attrs(img):
            C.scalar_attr(gid.id, name, kind, value)
    else:
        h = img.header
        _header_attrs(gid, h.stamp_ns, h.frame_id, h.seq)
        _a_u32(gid, L.ATTR_HEIGHT, img.height)
        _a_u32(gid, L.ATTR_WIDTH, img.width)
        _a_u32(gid, L.ATTR_STEP, img.step)
        _a_str(gid, L.ATTR_ENCODING, img.encoding)
        _a_bool(gid, L.ATTR_IS_BIGENDIAN, img.is_bigendian)
        _a_str(gid, L.ATTR_CAMERA_INTRINSICS_UUID, img.camera_intrinsics_uuid)
        if img.compressed_format:
            _a_str(gid, L.ATTR_FORMAT, img.compressed_format)
    return _raw_dataset(gid, L.DATASET_RAWDATA, data)


def _packed_as_image(uid: str, row: dict[str, Any], strings: Sequence[str], data: Any) -> Image:
    """The Image of a packed index row (``layout.PACKED_IMAGE_DTYPE`` fields by name)."""
    stamp_ns = int(row[L.COL_STAMP_SECONDS]) * 1_000_000_000 + int(row[L.COL_STAMP_NANOS])
    return Image(
        uuid=uid,
        header=Header(stamp_ns, strings[int(row[L.COL_FRAME_ID])], int(row[L.COL_HEADER_SEQ])),
        height=int(row[L.COL_HEIGHT]),
        width=int(row[L.COL_WIDTH]),
        encoding=strings[int(row[L.COL_ENCODING])],
        is_bigendian=bool(row[L.COL_IS_BIGENDIAN]),
        step=int(row[L.COL_STEP]),
        data=data,
        camera_intrinsics_uuid=strings[int(row[L.COL_CAMERA_INTRINSICS_UUID])],
        compressed_format=strings[int(row[L.COL_FORMAT])],
    )


def _unpack_in_file(f: h5py.File, uid: str) -> bool:
    """Move packed image ``uid`` of a closed file into its SEEREP group (payload copied, uuid
    listed as superseded); False when the file has no such packed image."""
    packed = PackedImages(f)
    if uid not in packed:
        return False
    row = packed.row(uid)
    assert row.dtype.names is not None
    fields = {name: row[name] for name in row.dtype.names}
    data = packed.payload(uid)
    img = _packed_as_image(uid, fields, packed.strings, data)
    gid = h5g.create(f[L.GROUP_IMAGES].id, uid.encode(), gcpl=_GCPL)
    _image_body(gid, img, data)
    append_superseded(f, [uid.encode()])
    return True


# ---------------------------------------------------------------- the writer
@dataclass(slots=True)
class _TfSeries:
    parent: str
    child: str
    static: bool
    group_name: str
    created: bool = False
    size: int = 0
    pending: list[tuple[int, int, float, float, float, float, float, float, float]] = field(
        default_factory=list
    )


def _open_crash_safe(path: str, *, create: bool, align: bool = False) -> h5py.File:
    """Open/create ``path`` with the crash-safe settings described in the module docstring;
    ``align``: raw data of ``directio.ALIGN_MIN`` bytes or more starts on ``directio.ALIGN``
    boundaries (for direct I/O; file addresses only)."""
    fapl = h5p.create(h5p.FILE_ACCESS)
    fapl.set_libver_bounds(*_LIBVER)
    fapl.set_sieve_buf_size(_SIEVE_BYTES)
    if align:
        fapl.set_alignment(directio.ALIGN_MIN, directio.ALIGN)
    if create:
        fcpl = h5p.create(h5p.FILE_CREATE)
        fcpl.set_file_space_strategy(h5f.FSPACE_STRATEGY_NONE, False, 1)
        fid = h5f.create(path.encode(), h5f.ACC_EXCL, fcpl=fcpl, fapl=fapl)
    else:
        fid = h5f.open(path.encode(), h5f.ACC_RDWR, fapl=fapl)
    f = h5py.File(fid)
    try:
        cfg = f.id.get_mdc_config()
        cfg.evictions_enabled = False
        cfg.incr_mode = 0
        cfg.flash_incr_mode = 0
        cfg.decr_mode = 0
        f.id.set_mdc_config(cfg)
    except Exception:
        f.close()
        raise
    return f


def open_crash_safe(path: str | os.PathLike[str]) -> h5py.File:
    """Open an existing file r+ with metadata evictions disabled (nothing reaches the disk
    before the next flush/close). Call under H5_LOCK."""
    return _open_crash_safe(os.fspath(path), create=False)


class ProjectWriter:
    """Writes one project file; see the module docstring for the crash-safety guarantees."""

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        project_uuid: str,
        name: str,
        frame_id: str,
        mission: str = "",
        part: int = 0,
        disk_reserve: int | None = DEFAULT_DISK_RESERVE,
        pack_below: int = L.DEFAULT_PACK_BELOW,
        journal: bool = True,
        direct_io: bool | None = None,
    ) -> None:
        """``direct_io``: write the aligned middle of payloads written behind with
        ``O_DIRECT`` (``recorder.directio``): None = when the file system is not memory
        (tmpfs) and accepts it; True = always (WriterError where it cannot); False = never.

        ``pack_below``: images without labels whose payload is smaller than this many
        bytes go to the packed small-image store (``recorder.layout``); 0 = off.

        ``journal``: keep the sidecar journal ``<path>.journal`` (``recorder.journal``) from
        which ``sensorvault recover`` rebuilds every flushed message even when a kill tore
        the file's metadata inside a flush; removed at clean close."""
        self._path = Path(path)
        self._pack_below = max(0, int(pack_below))
        self._pack = PackBuffer()
        self._packed_rows: list[np.ndarray] = []  # index rows of the blocks written
        self._packed_count = 0
        self._superseded: list[bytes] = []  # packed images moved to a group, not yet listed
        self._gone: set[bytes] = set()  # every packed image moved to a group after its block
        try:
            self._project_uuid = L.canonical_uuid(project_uuid)
        except ValueError as err:
            raise WriterError(f"project uuid {project_uuid!r} is not a UUID") from err
        self._disk_reserve = disk_reserve
        self._bytes = 0
        self._messages = 0
        self._since_flush = 0
        self._closed = False
        self._broken = False  # a write failed: never let libhdf5 write again
        self._full = False
        self._kinds: dict[str, str] = {}  # data uuid -> "image" | "pointcloud" | "intrinsics"
        self._image_rows: list[tuple[Any, ...]] = []
        self._pc_rows: list[tuple[Any, ...]] = []
        self._ci_rows: list[tuple[Any, ...]] = []
        self._label_rows: list[tuple[Any, ...]] = []
        self._tf: dict[tuple[str, str, bool], _TfSeries] = {}
        self._tf_taken: dict[bool, set[str]] = {False: set(), True: set()}
        self._devnull_fd: int | None = None
        self._space: tuple[int, int, int, int] | None = None  # size, free, limit, at _bytes
        self._journal: JournalAppender | None = None
        self._jpending: list[bytes] = []  # journal records of messages since the last flush
        self._jblocks = 0  # packed blocks journaled
        self._jstrings = 0  # packed-store strings journaled
        self._raw_at: int | None = None  # file offset of the last raw dataset written
        self._behind: _Behind | None = None  # raw data written behind (_raw_dataset)
        self._templates: C.GroupTemplates | None = None  # image groups copied (_TEMPLATES)
        if self._path.exists():
            raise WriterError(f"{self._path}: file exists; the writer never overwrites a file")
        # aligned whether or not write-behind runs (h5py-only path), so the file's addresses
        # depend on the setting and the file system only
        direct = directio.wanted(self._path) if direct_io is None else direct_io
        with H5_LOCK:
            try:
                self._f = _open_crash_safe(os.fspath(self._path), create=True, align=direct)
            except (OSError, ValueError) as err:
                if is_disk_full(err):
                    raise DiskFullError(f"{self._path}: no space to create the file") from err
                raise WriterError(f"{self._path}: cannot create HDF5 file: {err}") from err
            try:
                self._fd = int(self._f.id.get_vfd_handle())
                if _FAST:
                    self._behind = self._start_behind(direct, strict=bool(direct_io))
                    if _TEMPLATES:
                        self._templates = C.GroupTemplates(_GCPL.id, _LIBVER)
                root = self._f.id
                _a_str(root, L.ATTR_PROJECT_NAME, name)
                _a_str(root, L.ATTR_PROJECT_FRAME, L.normalize_frame(frame_id))
                _a_str(root, L.ATTR_VERSION, L.LAYOUT_VERSION)
                _a_str(root, L.ATTR_MISSION, mission)
                _a_i64(root, L.ATTR_PART, int(part))
                _a_i64(root, L.ATTR_STARTED_NS, time.time_ns())
                _a_bool(root, L.ATTR_CLOSED_CLEANLY, False)
                self._g: dict[str, Any] = {}
                for gname in (
                    L.GROUP_IMAGES,
                    L.GROUP_POINTCLOUDS,
                    L.GROUP_INTRINSICS,
                    L.GROUP_TF,
                    L.GROUP_TF_STATIC,
                ):
                    self._g[gname] = h5g.create(root, gname.encode())
                self._flush_locked()
                if journal:
                    self._journal = JournalAppender(
                        L.journal_path(self._path),
                        {
                            "project_uuid": self._project_uuid,
                            "name": name,
                            "frame_id": frame_id,
                            "mission": mission,
                            "part": int(part),
                            "pack_below": self._pack_below,
                            "started_ns": int(np.asarray(self._f.attrs[L.ATTR_STARTED_NS])),
                            "file": self._path.name,
                            "layout": L.LAYOUT_VERSION,
                        },
                    )
            except BaseException as err:
                self._abandon()
                with contextlib.suppress(OSError):
                    self._path.unlink()
                if self._journal is not None:
                    self._journal.remove()
                if isinstance(err, OSError) and is_disk_full(err):
                    raise DiskFullError(f"{self._path}: no space to create the file") from err
                if isinstance(err, (OSError, ValueError)):
                    raise WriterError(f"{self._path}: cannot create HDF5 file: {err}") from err
                raise

    # ------------------------------------------------------------ properties
    @property
    def path(self) -> Path:
        return self._path

    @property
    def project_uuid(self) -> str:
        return self._project_uuid

    @property
    def bytes_written(self) -> int:
        """Payload bytes accepted: image/point cloud data plus 72 bytes per transform row."""
        return self._bytes

    @property
    def messages_written(self) -> int:
        """Images, point clouds, intrinsics and transform rows accepted so far."""
        return self._messages

    @property
    def closed(self) -> bool:
        return self._closed

    def file_size(self) -> int:
        try:
            return self._path.stat().st_size
        except OSError:
            return 0

    # ------------------------------------------------------------ guards
    def _ensure_open(self) -> None:
        if self._closed:
            raise WriterError(f"{self._path}: writer is closed")
        if self._full:
            raise DiskFullError(f"{self._path}: disk full; close the writer")

    def _check_space(self, nbytes: int) -> None:
        """Raise DiskFullError (nothing written) if ``nbytes`` plus the reserve do not fit."""
        if self._disk_reserve is None:
            return
        need = (
            nbytes
            + self._disk_reserve
            + _META_PER_MESSAGE * (self._since_flush + 1)
            + _SUMMARY_PER_ROW
            * (len(self._image_rows) + self._packed_count + len(self._pc_rows) + len(self._tf))
            + self._pack.pending_bytes  # packed images not yet in the file
        )
        if self._space is not None:  # fast path: the last measurement still leaves room
            size0, free0, limit0, at = self._space
            since = self._bytes - at
            window = min(max(_SPACE_RECHECK_BYTES, (free0 - need) // 16), _SPACE_RECHECK_MAX)
            if since + nbytes < window:
                over = limit0 != resource.RLIM_INFINITY and size0 + since + need > limit0
                if not over and need <= free0 - since:
                    return
        try:
            size = os.fstat(self._fd).st_size
            limit = resource.getrlimit(resource.RLIMIT_FSIZE)[0]
            st = os.statvfs(self._path.parent)
        except OSError:
            return
        free = st.f_bavail * st.f_frsize
        self._space = (size, free, limit, self._bytes)
        too_big = limit != resource.RLIM_INFINITY and size + need > limit
        if too_big or need > free:
            self._full = True
            what = f"file size limit {limit} B" if too_big else f"{free} B free on the device"
            raise DiskFullError(
                f"{self._path}: disk full ({what}; {nbytes} B message refused); "
                f"{self._messages} messages kept, close the writer"
            )

    def _guard(self, what: str, fn: Callable[[], _T]) -> _T:
        """Run an h5py operation; map disk-full and other failures to writer errors."""
        try:
            return fn()
        except (OSError, ValueError, KeyError, RuntimeError, TypeError) as err:
            if is_disk_full(err):
                self._detach_and_release()
                raise DiskFullError(
                    f"{self._path}: disk full while writing {what}; the file keeps the "
                    f"messages of the last flush (run `sensorvault recover`)"
                ) from err
            if isinstance(err, OSError):
                self._detach_and_release()
                raise WriterError(
                    f"{self._path}: write of {what} failed: {err}; the file keeps the "
                    f"messages of the last flush"
                ) from err
            raise WriterError(f"{self._path}: cannot write {what}: {err}") from err

    def _detach_and_release(self) -> None:
        """After a failed write: point libhdf5's fd at /dev/null (read-only) so it cannot
        change the file any more, then release the handle. The file keeps its last flush."""
        self._broken = True
        self._stop_behind()
        with contextlib.suppress(OSError):
            self._devnull_fd = os.open(os.devnull, os.O_RDONLY)
            os.dup2(self._devnull_fd, self._fd)
        self._abandon()
        with contextlib.suppress(OSError):
            clear_status_flags(self._path)  # the open-for-write mark of our own open

    def _start_behind(self, direct: bool, *, strict: bool) -> _Behind:
        """The write-behind thread, with direct I/O when ``direct`` and the file system
        takes it (``strict``: WriterError when it does not)."""
        own = os.dup(self._fd)
        try:
            null = os.open(os.devnull, os.O_WRONLY | os.O_CLOEXEC)
        except OSError:
            os.close(own)
            raise
        writers: list[directio.DirectWriter] = []
        try:
            if direct:
                for _ in range(directio.WRITERS):
                    writers.append(directio.DirectWriter(own, directio.open_direct(self._path)))
        except directio.DirectIOError as err:
            for w in writers:
                w.close()
            writers = []
            if strict:
                os.close(own)
                os.close(null)
                raise WriterError(str(err)) from err
        return _Behind(self._fd, own, null, WriteBehind(_BEHIND_DEPTH, _BEHIND_PIECE, writers,
                                                         _BEHIND_AIO, _BEHIND_BYTES),
                       writers)  # fmt: skip

    @property
    def direct_io(self) -> bool:
        """Whether payloads written behind go out with direct I/O."""
        return self._behind is not None and bool(self._behind.direct)

    def _close_templates(self) -> None:
        if self._templates is not None:
            templates, self._templates = self._templates, None
            with contextlib.suppress(Exception):
                templates.close()

    def _stop_behind(self) -> None:
        """Wait for the raw data still being written (errors dropped) and end the thread."""
        if self._behind is not None:
            self._behind.close()
            self._behind = None

    def _abandon(self) -> None:
        self._closed = True
        self._stop_behind()
        self._close_templates()
        if self._journal is not None:
            self._journal.close()  # kept: the file did not close cleanly
        with contextlib.suppress(Exception):
            for gid in getattr(self, "_g", {}).values():
                gid.close()
        with contextlib.suppress(Exception):
            self._f.close()
        if self._devnull_fd is not None:
            with contextlib.suppress(OSError):
                os.close(self._devnull_fd)
            self._devnull_fd = None

    def _new_data_group(self, top: str, uuid: str, kind: str) -> Any:
        uid = L.canonical_uuid(uuid)
        if uid in self._kinds:
            raise WriterError(f"{self._path}: uuid {uid} already written ({self._kinds[uid]})")
        gid = h5g.create(self._g[top], uid.encode(), gcpl=_GCPL)
        self._kinds[uid] = kind
        return gid

    # ------------------------------------------------------------ messages
    def write_intrinsics(self, ci: CameraIntrinsics) -> None:
        refuse_nul("camera intrinsics", (ci.header.frame_id, ci.distortion_model))
        with H5_LOCK:
            self._ensure_open()
            self._check_space(1024)
            self._guard("camera intrinsics", lambda: self._write_intrinsics(ci))
            if self._journal is not None:
                self._jpending.append(intrinsics_record(ci))
            self._messages += 1
            self._since_flush += 1

    def _write_intrinsics(self, ci: CameraIntrinsics) -> None:
        gid = self._new_data_group(L.GROUP_INTRINSICS, ci.uuid, "intrinsics")
        h = ci.header
        _header_attrs(gid, h.stamp_ns, h.frame_id, h.seq)
        _a_u32(gid, L.ATTR_HEIGHT, ci.height)
        _a_u32(gid, L.ATTR_WIDTH, ci.width)
        _a_str(gid, L.ATTR_DISTORTION_MODEL, ci.distortion_model)
        _a_arr(gid, L.ATTR_DISTORTION, _Types.F64, np.asarray(ci.distortion, np.float64))
        k = np.asarray(ci.k, np.float64)
        _a_arr(gid, L.ATTR_INTRINSIC_MATRIX, _Types.F64, k)
        _a_arr(gid, L.ATTR_RECTIFICATION_MATRIX, _Types.F64, np.asarray(ci.r, np.float64))
        _a_arr(gid, L.ATTR_PROJECTION_MATRIX, _Types.F64, np.asarray(ci.p, np.float64))
        _a_u32(gid, L.ATTR_BINNING_X, ci.binning_x)
        _a_u32(gid, L.ATTR_BINNING_Y, ci.binning_y)
        _a_u32(gid, L.ATTR_ROI_X_OFFSET, ci.roi_x_offset)
        _a_u32(gid, L.ATTR_ROI_Y_OFFSET, ci.roi_y_offset)
        _a_u32(gid, L.ATTR_ROI_HEIGHT, ci.roi_height)
        _a_u32(gid, L.ATTR_ROI_WIDTH, ci.roi_width)
        _a_bool(gid, L.ATTR_ROI_DO_RECTIFY, ci.roi_do_rectify)
        _a_f64(gid, L.ATTR_MAX_VIEWING_DISTANCE, float(ci.max_viewing_distance))
        if ci.estimated:
            _a_bool(gid, L.ATTR_INTRINSICS_ESTIMATED, True)
        k9 = np.zeros(9, np.float64)
        k9[: min(9, k.size)] = k.reshape(-1)[:9]
        self._ci_rows.append(
            (
                L.canonical_uuid(ci.uuid).encode(),
                L.normalize_frame(h.frame_id),
                ci.height,
                ci.width,
                k9,
                float(ci.max_viewing_distance),
            )
        )

    def write_image(self, img: Image) -> None:
        refuse_nul(
            "image",
            (img.header.frame_id, img.encoding, img.compressed_format,
             img.camera_intrinsics_uuid, *(_label_texts(img.labels) if img.labels else ())),
        )  # fmt: skip
        raw = img.data
        # bytes are kept by reference (no array view needed unless written as a dataset)
        payload: bytes | np.ndarray = raw if type(raw) is bytes else _as_u8(raw)
        nbytes = len(payload) if isinstance(payload, bytes) else int(payload.size)
        packed = should_pack(nbytes, self._pack_below, bool(img.labels))
        with H5_LOCK:
            self._ensure_open()
            self._check_space(nbytes)
            if packed:
                self._guard("image", lambda: self._pack_image(img, payload))
            else:
                data = _as_u8(payload)
                self._guard("image", lambda: self._write_image(img, data))
                if self._journal is not None:
                    self._jpending.append(image_record(img, self._raw_at, nbytes))
            self._messages += 1
            self._since_flush += 1
            self._bytes += nbytes

    def _pack_image(self, img: Image, data: bytes | np.ndarray) -> None:
        """Buffer a small image for the packed store; a full block is written at once."""
        uid = L.canonical_uuid(img.uuid)
        if uid in self._kinds:
            raise WriterError(f"{self._path}: uuid {uid} already written ({self._kinds[uid]})")
        h = img.header
        sec, nsec = L.ns_to_stamp(h.stamp_ns)
        self._pack.add(
            uid.encode(),
            data,  # bytes or an array view: kept by reference when immutable
            sec,
            nsec,
            int(h.seq),
            int(img.height),
            int(img.width),
            int(img.step),
            bool(img.is_bigendian),
            L.normalize_frame(h.frame_id),
            img.encoding,
            img.camera_intrinsics_uuid,
            img.compressed_format,
        )
        self._kinds[uid] = _KIND_PACKED_IMAGE
        self._packed_count += 1
        if self._pack.pending_bytes >= L.PACKED_BLOCK_BYTES:
            self._write_pending_packed()

    def _write_pending_packed(self) -> None:
        block = self._pack.take()
        if block is not None:
            append_block(self._f, block)
            self._packed_rows.append(block.rows)
        if self._superseded:
            append_superseded(self._f, self._superseded)
            self._superseded = []

    def _unpack_image(self, uid: str) -> None:
        """Move a packed image into its SEEREP group (so labels can be added to it): a
        pending one leaves the buffer; one whose block is in the file already is copied and
        its uuid listed as superseded (``layout.PACKED_SUPERSEDED``)."""
        key = uid.encode()
        taken = self._pack.remove(key)
        if taken is not None:
            row, part = taken
            data = _as_u8(part)
        else:
            found = None
            for rows in self._packed_rows:
                hit = np.flatnonzero(rows[L.COL_UUID] == key)
                if hit.size:
                    found = rows[int(hit[0])]
                    break
            if found is None:
                raise WriterError(f"{self._path}: packed image {uid} not found")
            row = tuple(found.item())
            blob = self._f[L.PACKED_IMAGES][L.packed_blob_name(int(found[L.COL_BLOCK]))]
            start = int(found[L.COL_OFFSET])
            data = np.asarray(blob[start : start + int(found[L.COL_NBYTES])], dtype=np.uint8)
            self._superseded.append(key)
            self._gone.add(key)
        names = L.PACKED_IMAGE_DTYPE.names
        assert names is not None
        img = _packed_as_image(uid, dict(zip(names, row, strict=True)), self._pack.strings, data)
        del self._kinds[uid]
        self._packed_count -= 1
        self._write_image(img, data)
        if self._journal is not None:
            self._jpending.append(image_record(img, self._raw_at, int(data.size)))

    def _write_image(self, img: Image, data: np.ndarray) -> None:
        uid = L.canonical_uuid(img.uuid)
        h = img.header
        gid: Any = None
        if _FAST:  # group and attributes in one call, the group closed here
            if uid in self._kinds:
                raise WriterError(f"{self._path}: uuid {uid} already written "
                                  f"({self._kinds[uid]})")
            loc = self._g[L.GROUP_IMAGES].id
            if self._templates is not None:
                g = self._templates.group(loc, uid.encode(), _image_key(img),
                                          lambda: _image_attrs(img), _image_changed(img))
            else:
                g = C.group_with_attrs(loc, uid.encode(), _GCPL.id, _image_attrs(img))
            self._kinds[uid] = KIND_IMAGE
            try:
                self._raw_at = _raw_dataset_at(g, L.DATASET_RAWDATA, data, self._behind)
            finally:
                C.close_group(g)
        else:
            gid = self._new_data_group(L.GROUP_IMAGES, uid, KIND_IMAGE)
            self._raw_at = _image_body(gid, img, data)
        intr = img.camera_intrinsics_uuid
        self._image_rows.append(
            (
                uid.encode(),
                h.stamp_seconds,
                h.stamp_nanos,
                L.normalize_frame(h.frame_id),
                intr.encode("ascii", "replace")[:36],
                img.height,
                img.width,
                img.encoding,
            )
        )
        if img.labels:
            self._add_labels_locked(uid, KIND_IMAGE, img.labels, gid)

    def write_pointcloud(self, pc: PointCloud) -> None:
        refuse_nul(
            "point cloud",
            (pc.header.frame_id, *(f.name for f in pc.fields), *_label_texts(pc.labels)),
        )
        data = _as_u8(pc.data)
        with H5_LOCK:
            self._ensure_open()
            self._check_space(data.size)
            self._guard("point cloud", lambda: self._write_pointcloud(pc, data))
            if self._journal is not None:
                self._jpending.append(pointcloud_record(pc, self._raw_at, int(data.size)))
            self._messages += 1
            self._since_flush += 1
            self._bytes += int(data.size)

    def _write_pointcloud(self, pc: PointCloud, data: np.ndarray) -> None:
        uid = L.canonical_uuid(pc.uuid)
        gid = self._new_data_group(L.GROUP_POINTCLOUDS, uid, KIND_POINTCLOUD)
        h = pc.header
        _header_attrs(gid, h.stamp_ns, h.frame_id, h.seq)
        if _FAST:
            loc, attr = gid.id, C.scalar_attr
            attr(loc, _N_HEIGHT, C.U32, int(pc.height) & 0xFFFFFFFF)
            attr(loc, _N_WIDTH, C.U32, int(pc.width) & 0xFFFFFFFF)
            attr(loc, _N_POINT_STEP, C.U32, int(pc.point_step) & 0xFFFFFFFF)
            attr(loc, _N_ROW_STEP, C.U32, int(pc.row_step) & 0xFFFFFFFF)
            attr(loc, _N_IS_BIGENDIAN, C.BOOL, 1 if pc.is_bigendian else 0)
            attr(loc, _N_IS_DENSE, C.BOOL, 1 if pc.is_dense else 0)
        else:
            _a_u32(gid, L.ATTR_HEIGHT, pc.height)
            _a_u32(gid, L.ATTR_WIDTH, pc.width)
            _a_u32(gid, L.ATTR_POINT_STEP, pc.point_step)
            _a_u32(gid, L.ATTR_ROW_STEP, pc.row_step)
            _a_bool(gid, L.ATTR_IS_BIGENDIAN, pc.is_bigendian)
            _a_bool(gid, L.ATTR_IS_DENSE, pc.is_dense)
        _a_arr(
            gid,
            L.ATTR_FIELD_NAME,
            _Types.STR,
            np.array([f.name for f in pc.fields], dtype=L.STR_DTYPE).reshape(-1),
        )
        _a_arr(
            gid, L.ATTR_FIELD_OFFSET, _Types.U32, np.array([f.offset for f in pc.fields], np.uint32)
        )
        _a_arr(
            gid,
            L.ATTR_FIELD_DATATYPE,
            _Types.U8,
            np.array([f.datatype for f in pc.fields], L.DTYPE_FIELD_DATATYPE),
        )
        _a_arr(
            gid, L.ATTR_FIELD_COUNT, _Types.U32, np.array([f.count for f in pc.fields], np.uint32)
        )
        bbox = np.asarray(pc.boundingbox, L.DTYPE_BOUNDINGBOX).reshape(-1)
        if bbox.size != 6:
            raise WriterError(f"point cloud {uid}: boundingbox needs 6 values, got {bbox.size}")
        _a_arr(gid, L.ATTR_BOUNDINGBOX, _Types.F32, bbox)
        self._raw_at = _raw_dataset(gid, L.DATASET_POINTS, data, self._behind)
        self._pc_rows.append(
            (
                uid.encode(),
                h.stamp_seconds,
                h.stamp_nanos,
                L.normalize_frame(h.frame_id),
                bbox,
                int(pc.height) * int(pc.width),
            )
        )
        if pc.labels:
            self._add_labels_locked(uid, KIND_POINTCLOUD, pc.labels, gid)

    def write_transform(self, tf: Transform) -> None:
        """Buffer one transform row; rows reach the file at the next flush (or close)."""
        refuse_nul("transform", (tf.parent, tf.child))
        parent = L.normalize_frame(tf.parent)
        child = L.normalize_frame(tf.child)
        key = (parent, child, bool(tf.static))
        sec, nsec = L.ns_to_stamp(tf.stamp_ns)
        tx, ty, tz = (float(v) for v in tf.translation)
        rx, ry, rz, rw = (float(v) for v in tf.rotation)
        with H5_LOCK:
            self._ensure_open()
            series = self._tf.get(key)
            if series is None:
                taken = self._tf_taken[key[2]]
                gname = L.tf_group_name_unique(parent, child, taken)
                taken.add(gname)
                series = _TfSeries(parent, child, key[2], gname)
                self._tf[key] = series
            series.pending.append((sec, nsec, tx, ty, tz, rx, ry, rz, rw))
            self._messages += 1
            self._since_flush += 1
            self._bytes += _TF_ROW_BYTES

    def _write_pending_tf(self) -> None:
        for series in self._tf.values():
            if not series.pending:
                continue
            rows = np.array(series.pending, dtype=np.float64)
            times = np.array([(r[0], r[1]) for r in series.pending], dtype=L.DTYPE_TF_TIME)
            top = self._f[L.GROUP_TF_STATIC if series.static else L.GROUP_TF]
            if not series.created:
                grp = top.create_group(series.group_name)
                _a_str(grp.id, L.ATTR_PARENT_FRAME, series.parent)
                _a_str(grp.id, L.ATTR_CHILD_FRAME, series.child)
                _attr(grp.id, L.ATTR_TF_SIZE.encode(), _Types.U64, np.array(0, np.uint64))
                for name, width, dt in (
                    (L.DATASET_TF_TIME, 2, L.DTYPE_TF_TIME),
                    (L.DATASET_TF_TRANSLATION, 3, L.DTYPE_FLOAT64),
                    (L.DATASET_TF_ROTATION, 4, L.DTYPE_FLOAT64),
                ):
                    grp.create_dataset(
                        name,
                        shape=(0, width),
                        maxshape=(None, width),
                        chunks=(L.TF_CHUNK_ROWS, width),
                        dtype=dt,
                    )
                series.created = True
            grp = top[series.group_name]
            n0, n = series.size, len(series.pending)
            for name, block in (
                (L.DATASET_TF_TIME, times),
                (L.DATASET_TF_TRANSLATION, rows[:, 2:5]),
                (L.DATASET_TF_ROTATION, rows[:, 5:9]),
            ):
                ds = grp[name]
                ds.resize((n0 + n, ds.shape[1]))
                ds[n0 : n0 + n] = block
            grp.attrs.modify(L.ATTR_TF_SIZE, np.uint64(n0 + n))
            series.size = n0 + n
            series.pending.clear()

    # ------------------------------------------------------------ labels
    def add_labels(self, data_uuid: str, kind: str, labels: Sequence[Label]) -> None:
        """Append labels to an image or point cloud written earlier in this file."""
        if kind not in _KIND_GROUP:
            raise WriterError(f"label kind must be 'image' or 'pointcloud', got {kind!r}")
        refuse_nul("labels", _label_texts(labels))
        with H5_LOCK:
            self._ensure_open()
            uid = L.canonical_uuid(data_uuid)
            if self._kinds.get(uid) == _KIND_PACKED_IMAGE and kind == KIND_IMAGE and labels:
                # labels live in SEEREP's label datasets: the image moves to its group
                self._guard("labels", lambda: self._unpack_image(uid))
            if self._kinds.get(uid) != kind:
                raise WriterError(f"{self._path}: no {kind} {uid} in this file")
            self._guard("labels", lambda: self._add_labels_locked(uid, kind, labels))
            if self._journal is not None and labels:
                self._jpending.append(labels_record(uid, kind, labels))

    def _add_labels_locked(
        self, uid: str, kind: str, labels: Sequence[Label], gid: Any = None
    ) -> None:
        """Merge labels into a data group of this file (written before the next flush, so
        no temp-name dance is needed: nothing reaches the disk in between)."""
        if not labels:
            return
        if gid is None:
            gid = h5g.open(self._g[_KIND_GROUP[kind]], uid.encode())
        for cat, new in by_category(labels).items():
            names = [(prefix + cat).encode() for prefix in _ALL_LABEL_PREFIXES]
            merged = new
            if names[0] in gid:
                merged = read_category(h5py.Group(gid), cat) + new
                for name in names:
                    if name in gid:
                        gid.unlink(name)
            _write_category(gid, cat, merged)
        self._label_rows.extend(label_rows(uid, kind, labels))

    # ------------------------------------------------------------ flush / close
    def flush(self, stats: dict[str, Any] | None = None) -> None:
        """Make everything written so far durable: raw data, pending tf rows, metadata.

        ``stats``: the session's counters so far (as for :meth:`close`); journaled, so a
        file recovered after a crash keeps them."""
        with H5_LOCK:
            self._ensure_open()
            self._guard("flush", lambda: self._flush_locked(stats))

    def _flush_locked(self, stats: dict[str, Any] | None = None) -> None:
        tf_records = self._journal_tf()  # before the pending rows are written (and cleared)
        if self._behind is not None:
            self._behind.queue.drain()  # raw data written behind is in the file
        self._write_pending_packed()
        self._write_pending_tf()
        os.fsync(self._fd)  # raw data first
        self._f.flush()
        os.fsync(self._fd)
        self._since_flush = 0
        if self._journal is not None:
            # after the fsync: every journaled message's raw bytes are durable, and a kill
            # inside a later H5Fflush cannot touch them (the file never reuses space)
            records = self._jpending
            self._jpending = []
            records.extend(self._journal_blocks())
            records.extend(tf_records)
            if stats is not None:
                records.append(stats_record(stats))
            self._journal.append(records)

    def _journal_tf(self) -> list[bytes]:
        if self._journal is None:
            return []
        series = [s for s in self._tf.values() if s.pending]
        return [tf_record(s.parent, s.child, s.static, s.pending) for s in series]

    def _journal_blocks(self) -> list[bytes]:
        """Records of the packed blocks written since the last flush (per block, not per
        image: rows, new strings and the block payload's offset in the file)."""
        out = []
        strings = self._pack.strings
        while self._jblocks < len(self._packed_rows):
            rows = self._packed_rows[self._jblocks]
            self._jblocks += 1
            block = int(rows[L.COL_BLOCK][0])
            grp = h5g.open(self._f.id, L.PACKED_IMAGES.encode())
            dset = h5d.open(grp, L.packed_blob_name(block).encode())
            nbytes = int(dset.get_space().get_simple_extent_dims()[0])
            codes = [int(rows[c].max()) for c in L.PACKED_STRING_FIELDS]
            first = self._jstrings
            last = max(first, max(codes) + 1)
            self._jstrings = last
            out.append(
                block_record(block, dset.get_offset() if nbytes else None, nbytes, first, rows,
                             strings[first:last])
            )  # fmt: skip
        return out

    def close(self, stats: dict[str, Any] | None = None) -> None:
        """Write the summary tables and root attributes, flush and close. Idempotent."""
        with H5_LOCK:
            if self._closed:
                return
            self._guard("summary at close", lambda: self._close_locked(stats))

    def _close_locked(self, stats: dict[str, Any] | None) -> None:
        self._jpending.extend(self._journal_tf())  # journaled by the flush below
        self._write_pending_packed()
        self._write_pending_tf()
        summary = self._f.require_group(L.GROUP_SUMMARY)
        for name, rows, dtype in (
            (L.SUMMARY_IMAGES, self._image_rows, L.SUMMARY_IMAGE_DTYPE),
            (L.SUMMARY_POINTCLOUDS, self._pc_rows, L.SUMMARY_POINTCLOUD_DTYPE),
            (L.SUMMARY_INTRINSICS, self._ci_rows, L.SUMMARY_INTRINSICS_DTYPE),
            (L.SUMMARY_LABELS, self._label_rows, L.SUMMARY_LABEL_DTYPE),
        ):
            table = rows_to_table(rows, dtype)
            if name == L.SUMMARY_IMAGES and self._packed_rows:
                packed = summary_rows(np.concatenate(self._packed_rows), self._pack.strings)
                if self._gone:  # moved to their groups (rows above)
                    packed = packed[~np.isin(packed[L.COL_UUID], list(self._gone))]
                table = np.concatenate([table, packed])
            write_summary_table(summary, name, table)
        attrs = self._f.attrs
        attrs.create(L.ATTR_STATS, json.dumps(stats or {}, sort_keys=True), dtype=L.STR_DTYPE)
        attrs.create(L.ATTR_CLOSED_NS, time.time_ns(), dtype=np.int64)
        attrs.create(L.ATTR_CLOSED_CLEANLY, True, dtype=L.BOOL_DTYPE)
        self._flush_locked()
        for gid in self._g.values():
            gid.close()
        self._g = {}
        self._close_templates()
        self._f.close()
        self._closed = True
        self._stop_behind()
        if self._journal is not None:
            self._journal.remove()  # the file is complete and fsynced (by _flush_locked)

    def __enter__(self) -> ProjectWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ---------------------------------------------------------------- after the mission
def find_data_kind(f: h5py.File, data_uuid: str) -> str:
    """Return "image" or "pointcloud" for a data uuid in an open file; LayoutError when absent."""
    for kind, top in _KIND_GROUP.items():
        if top in f and data_uuid in f[top]:
            return kind
    raise LayoutError(f"no image or point cloud {data_uuid} in {f.filename}")


def discard_changes(f: h5py.File) -> None:
    """Close a file opened with :func:`open_crash_safe` WITHOUT writing its cached metadata.

    libhdf5's descriptor is pointed at /dev/null (read-only) first, so the flush inside
    close fails and the file on disk keeps the state of its last flush. Call under H5_LOCK.
    """
    fd = int(f.id.get_vfd_handle())
    null = os.open(os.devnull, os.O_RDONLY)
    try:
        os.dup2(null, fd)
        with contextlib.suppress(Exception):
            f.close()
    finally:
        os.close(null)


def add_labels_to_file(
    path: str | os.PathLike[str], data_uuid: str, labels: Sequence[Label]
) -> str:
    """Add labels to an image or point cloud of a closed file; returns its kind.

    Labels are merged (appended) per category, and the summary labels table, when present,
    gets the new rows, so a reload sees them: a resizable table grows in place (only the new
    rows are written; the file's free space is never reused, so copying the table would leak
    its size per call), an older fixed-size one is copied once into a resizable one.

    Guarantee: the file is opened with metadata evictions disabled, and all new datasets
    (merged label datasets and the new summary table) are first written under temporary
    names into fresh space; only then are the old links replaced. Nothing reaches the disk
    before the final flush, so an interruption (kill) before it leaves the old labels, and
    an exception before it closes the file without writing anything (see
    :func:`discard_changes`). An interruption during the final metadata flush itself
    (milliseconds) is not covered; on a sensorvault file, whose free space is never reused,
    the old objects stay intact on disk even then, but the links may be half updated.
    """
    uid = L.canonical_uuid(data_uuid)
    with H5_LOCK:
        try:
            sb = read_superblock(path)
            f = open_crash_safe(path)
        except FileNotFoundError as err:
            raise LayoutError(f"{path}: no such file") from err
        except OSError as err:
            raise LayoutError(f"{path}: cannot open for writing: {err}") from err
        try:
            try:
                kind = find_data_kind(f, uid)
            except LayoutError:  # a packed small image: labels need its SEEREP group
                if not (labels and _unpack_in_file(f, uid)):
                    raise
                kind = KIND_IMAGE
            group = f[_KIND_GROUP[kind]][uid]
            moves = stage_labels(group, labels)
            summary: h5py.Group | None = None
            if L.GROUP_SUMMARY in f and L.SUMMARY_LABELS in f[L.GROUP_SUMMARY]:
                summary = f[L.GROUP_SUMMARY]
                new = rows_to_table(label_rows(uid, kind, labels), L.SUMMARY_LABEL_DTYPE)
                from recorder.h5summary import append_rows, read_table

                if append_rows(summary, L.SUMMARY_LABELS, new):
                    summary = None  # appended in place, nothing to swap
                else:  # fixed size or unreadable: rewritten (coded, resizable) below
                    got = read_table(summary, L.SUMMARY_LABELS, L.SUMMARY_LABEL_DTYPE)
                    if got is None:
                        raise WriterError(f"{path}: unreadable summary labels table")
                    pending = np.concatenate([got[0], new])
            commit_staged(group, moves)
            if summary is not None:
                write_summary_table(summary, L.SUMMARY_LABELS, pending)
        except BaseException as err:
            discard_changes(f)
            if sb is not None and sb.status_flags == 0:
                clear_status_flags(path)  # the open-for-write mark our open left
            if isinstance(err, OSError) and is_disk_full(err):
                raise DiskFullError(f"{path}: disk full while adding labels") from err
            if isinstance(err, (OSError, ValueError, KeyError)):
                raise WriterError(f"{path}: cannot add labels to {uid}: {err}") from err
            raise
        try:
            f.flush()
            f.close()
        except OSError as err:
            if is_disk_full(err):
                raise DiskFullError(f"{path}: disk full while adding labels") from err
            raise WriterError(f"{path}: cannot add labels to {uid}: {err}") from err
    return kind
