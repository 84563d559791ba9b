"""The append-only sidecar journal of a file being written (``<file>.h5.journal``).

Why: a ``kill -9`` that lands inside ``H5Fflush`` can tear libhdf5's in-place rewrite of a
group's B-tree / symbol-table nodes, and then a whole group (``/images``) is unreadable --
including messages an EARLIER flush had made durable. Their raw bytes are still intact (the
file never reuses space, ``recorder.h5writer._open_crash_safe``), only the metadata that finds
them is gone. The journal keeps that metadata outside the HDF5 file.

Format (little-endian)::

    MAGIC (8 bytes: b"SVJRNL" + u16 version)
    record*:  u32 length | u32 crc32(payload) | payload (length bytes)

The first record is the header (kind ``K_HEADER``, JSON: everything needed to recreate the
file); every other record describes what one flush made durable: an image / point cloud with
its attributes, labels and the (file offset, length) of its raw data in the .h5 file; camera
intrinsics; the transform rows of one series; one packed small-image block (its index rows,
new strings and payload offset); labels added later. Numbers are packed with ``struct``,
strings are NUL-joined (the writer refuses NUL in every text field). ``ProjectWriter`` appends
the records of a flush with one ``write`` + ``fsync`` AFTER the HDF5 flush made their raw data
durable; a torn tail (kill during that write) fails its length/crc check and is ignored.

Encoding / decoding here is pure (no files); :class:`JournalAppender` and
:func:`read_journal` are the two small I/O pieces.
"""

from __future__ import annotations

import contextlib
import json
import os
import struct
import zlib
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import numpy as np

from recorder import layout as L
from recorder.errors import RecoverError
from recorder.fsync import fsync_path
from recorder.model import CameraIntrinsics, Header, Image, Label, PointCloud, PointField

VERSION: Final = 2  # 2 added K_STATS (a version-1 reader refuses it instead of misreading)
READS: Final = (1, 2)
MAGIC: Final = b"SVJRNL" + struct.pack("<H", VERSION)
_MAGIC_STEM: Final = MAGIC[:6]

K_HEADER: Final = 0
K_IMAGE: Final = 1
K_POINTCLOUD: Final = 2
K_INTRINSICS: Final = 3
K_TF: Final = 4
K_PACKED_BLOCK: Final = 5
K_LABELS: Final = 6
K_STATS: Final = 7

_FRAME = struct.Struct("<II")  # length, crc32
_IMAGE = struct.Struct("<BqIIIIBQQHB")
_PC = struct.Struct("<BqIIIIIBB6fQQHHB")
_INTR = struct.Struct("<BqIIIIIIIIIBdBHHHH")
_TF = struct.Struct("<BBI")
_BLOCK = struct.Struct("<BIQQII")
_LABELS = struct.Struct("<BBH")
_LABEL_NUM = np.dtype([("confidence", "<f4"), ("id", "<i4"), ("instance", "<i4")])
_FIELD_NUM = np.dtype([("offset", "<u4"), ("datatype", "u1"), ("count", "<u4")])
_U32 = 0xFFFFFFFF
_NO_OFFSET = 0xFFFFFFFFFFFFFFFF  # an empty payload has no file space
KIND_CODES: Final = {"image": 1, "pointcloud": 2}


# ---------------------------------------------------------------- encoding (pure)
def _strings(texts: Iterable[str]) -> bytes:
    return "\x00".join(texts).encode("utf-8", "surrogatepass")


def _split(blob: bytes, n: int) -> list[str]:
    if n == 0:
        return []
    parts = blob.decode("utf-8", "surrogatepass").split("\x00")
    if len(parts) != n:
        raise ValueError(f"expected {n} strings, found {len(parts)}")
    return parts


def _labels_num(labels: Sequence[Label]) -> bytes:
    if not labels:
        return b""
    values = [v for lb in labels for v in (lb.confidence, lb.id_datumaro, lb.instance_id_datumaro)]
    return struct.pack("<" + "fii" * len(labels), *values)  # == _LABEL_NUM records


def _label_texts(labels: Sequence[Label]) -> list[str]:
    return [t for lb in labels for t in (lb.category, lb.name, lb.instance_uuid)]


def frame(payload: bytes) -> bytes:
    """One journal record: length, crc32, payload."""
    return _FRAME.pack(len(payload), zlib.crc32(payload)) + payload


def header_record(info: dict[str, Any]) -> bytes:
    return frame(bytes([K_HEADER]) + json.dumps(info, sort_keys=True).encode())


def stats_record(stats: dict[str, Any]) -> bytes:
    """The session's per-topic counters at a flush (received, dropped, ...): the last one in
    a journal becomes the recovered file's stats, so a crash does not lose the drop counts."""
    return frame(bytes([K_STATS]) + json.dumps(stats, sort_keys=True).encode())


def _offset(offset: int | None) -> int:
    return _NO_OFFSET if offset is None else int(offset)


def image_record(img: Image, offset: int | None, nbytes: int) -> bytes:
    h = img.header
    labels = img.labels
    fixed = _IMAGE.pack(
        K_IMAGE, int(h.stamp_ns), int(h.seq) & _U32, int(img.height) & _U32,
        int(img.width) & _U32, int(img.step) & _U32, bool(img.is_bigendian),
        _offset(offset), int(nbytes), len(labels), 0,
    )  # fmt: skip
    texts = [img.uuid, h.frame_id, img.encoding, img.camera_intrinsics_uuid,
             img.compressed_format, *_label_texts(labels)]  # fmt: skip
    return frame(fixed + _labels_num(labels) + _strings(texts))


def pointcloud_record(pc: PointCloud, offset: int | None, nbytes: int) -> bytes:
    h = pc.header
    labels = pc.labels
    bbox = np.asarray(pc.boundingbox, np.float32).reshape(-1)[:6].tolist()
    bbox += [0.0] * (6 - len(bbox))
    fixed = _PC.pack(
        K_POINTCLOUD, int(h.stamp_ns), int(h.seq) & _U32, int(pc.height) & _U32,
        int(pc.width) & _U32, int(pc.point_step) & _U32, int(pc.row_step) & _U32,
        bool(pc.is_bigendian), bool(pc.is_dense), *bbox, _offset(offset), int(nbytes),
        len(pc.fields), len(labels), 0,
    )  # fmt: skip
    values = [v for f in pc.fields for v in (f.offset & _U32, f.datatype & 0xFF, f.count & _U32)]
    fields = struct.pack("<" + "IBI" * len(pc.fields), *values)  # == _FIELD_NUM records
    texts = [pc.uuid, h.frame_id, *(f.name for f in pc.fields), *_label_texts(labels)]
    return frame(fixed + fields + _labels_num(labels) + _strings(texts))


def intrinsics_record(ci: CameraIntrinsics) -> bytes:
    h = ci.header
    arrays = [np.asarray(a, "<f8").reshape(-1) for a in (ci.distortion, ci.k, ci.r, ci.p)]
    fixed = _INTR.pack(
        K_INTRINSICS, int(h.stamp_ns), int(h.seq) & _U32, int(ci.height) & _U32,
        int(ci.width) & _U32, int(ci.binning_x) & _U32, int(ci.binning_y) & _U32,
        int(ci.roi_x_offset) & _U32, int(ci.roi_y_offset) & _U32, int(ci.roi_height) & _U32,
        int(ci.roi_width) & _U32, bool(ci.roi_do_rectify), float(ci.max_viewing_distance),
        bool(ci.estimated), *(a.size for a in arrays),
    )  # fmt: skip
    texts = [ci.uuid, h.frame_id, ci.distortion_model]
    return frame(fixed + b"".join(a.tobytes() for a in arrays) + _strings(texts))


def tf_record(parent: str, child: str, static: bool, rows: Sequence[Sequence[float]]) -> bytes:
    """The rows (sec, nsec, tx, ty, tz, rx, ry, rz, rw) of one series written by a flush."""
    arr = np.asarray(rows, "<f8").reshape(-1, 9)
    return frame(_TF.pack(K_TF, bool(static), len(arr)) + arr.tobytes() + _strings([parent, child]))


def block_record(
    block: int, offset: int | None, nbytes: int, first_code: int, rows: np.ndarray,
    new_strings: Sequence[str],
) -> bytes:  # fmt: skip
    """One packed small-image block: index rows (``layout.PACKED_IMAGE_DTYPE``), the strings
    first used by it (codes ``first_code``...), its payload's place in the file."""
    rows = np.ascontiguousarray(rows, dtype=L.PACKED_IMAGE_DTYPE)
    fixed = _BLOCK.pack(K_PACKED_BLOCK, block, _offset(offset), nbytes, first_code, len(rows))
    return frame(fixed + struct.pack("<I", len(new_strings)) + rows.tobytes()
                 + _strings(new_strings))  # fmt: skip


def labels_record(uuid: str, kind: str, labels: Sequence[Label]) -> bytes:
    """Labels added to an image / point cloud written earlier (``ProjectWriter.add_labels``)."""
    fixed = _LABELS.pack(K_LABELS, KIND_CODES[kind], len(labels))
    return frame(fixed + _labels_num(labels) + _strings([uuid, *_label_texts(labels)]))


# ---------------------------------------------------------------- decoding (pure)
@dataclass(slots=True)
class Bulk:
    """Where a message's raw bytes lie in the .h5 file (offset None: empty payload)."""

    offset: int | None
    nbytes: int


@dataclass(slots=True)
class PackedBlockEntry:
    block: int
    bulk: Bulk
    rows: np.ndarray  # PACKED_IMAGE_DTYPE
    strings: list[str]  # the whole string table up to this block (codes index it)


@dataclass(slots=True)
class TfEntry:
    parent: str
    child: str
    static: bool
    rows: np.ndarray  # float64[n, 9]


@dataclass(slots=True)
class LabelsEntry:
    uuid: str
    kind: str
    labels: list[Label]


Entry = (
    tuple[Image, Bulk] | tuple[PointCloud, Bulk] | CameraIntrinsics | TfEntry
    | PackedBlockEntry | LabelsEntry
)  # fmt: skip


@dataclass(slots=True)
class Journal:
    header: dict[str, Any]
    entries: list[Entry] = field(default_factory=list)
    torn_bytes: int = 0  # bytes at the end that did not frame (a write cut by a kill)
    stats: dict[str, Any] | None = None  # the last K_STATS record's counters
    torn_reason: str = ""

    @property
    def messages(self) -> int:
        """Images (packed or not), point clouds, intrinsics and transform rows journaled:
        comparable to ``ProjectWriter.messages_written`` at the last flush."""
        n = 0
        for e in self.entries:
            if isinstance(e, (TfEntry, PackedBlockEntry)):
                n += len(e.rows)
            elif isinstance(e, (tuple, CameraIntrinsics)):
                n += 1
        return n


def _labels_from(num: bytes, texts: list[str]) -> list[Label]:
    arr = np.frombuffer(num, _LABEL_NUM)
    return [
        Label(
            category=texts[3 * i],
            name=texts[3 * i + 1],
            instance_uuid=texts[3 * i + 2],
            confidence=float(arr["confidence"][i]),
            id_datumaro=int(arr["id"][i]),
            instance_id_datumaro=int(arr["instance"][i]),
        )
        for i in range(len(arr))
    ]


def _bulk(offset: int, nbytes: int) -> Bulk:
    return Bulk(None if offset == _NO_OFFSET else offset, nbytes)


_EMPTY = np.empty(0, np.uint8)


def _decode_image(p: bytes) -> tuple[Image, Bulk]:
    (_, stamp, seq, height, width, step, big, off, n, nlab, _) = _IMAGE.unpack_from(p)
    pos = _IMAGE.size
    num = p[pos : pos + nlab * _LABEL_NUM.itemsize]
    texts = _split(p[pos + len(num) :], 5 + 3 * nlab)
    img = Image(
        uuid=texts[0], header=Header(stamp, texts[1], seq), height=height, width=width,
        encoding=texts[2], is_bigendian=bool(big), step=step, data=_EMPTY,
        camera_intrinsics_uuid=texts[3], compressed_format=texts[4],
        labels=_labels_from(num, texts[5:]),
    )  # fmt: skip
    return img, _bulk(off, n)


def _decode_pointcloud(p: bytes) -> tuple[PointCloud, Bulk]:
    vals = _PC.unpack_from(p)
    _, stamp, seq, height, width, pstep, rstep, big, dense = vals[:9]
    bbox = np.array(vals[9:15], np.float32)
    off, n, nfields, nlab = vals[15:19]
    pos = _PC.size
    fnum = np.frombuffer(p[pos : pos + nfields * _FIELD_NUM.itemsize], _FIELD_NUM)
    pos += nfields * _FIELD_NUM.itemsize
    num = p[pos : pos + nlab * _LABEL_NUM.itemsize]
    texts = _split(p[pos + len(num) :], 2 + nfields + 3 * nlab)
    fields = [
        PointField(texts[2 + i], int(fnum["offset"][i]), int(fnum["datatype"][i]),
                   int(fnum["count"][i]))
        for i in range(nfields)
    ]  # fmt: skip
    pc = PointCloud(
        uuid=texts[0], header=Header(stamp, texts[1], seq), height=height, width=width,
        fields=fields, is_bigendian=bool(big), point_step=pstep, row_step=rstep, data=_EMPTY,
        is_dense=bool(dense), boundingbox=bbox, labels=_labels_from(num, texts[2 + nfields :]),
    )  # fmt: skip
    return pc, _bulk(off, n)


def _decode_intrinsics(p: bytes) -> CameraIntrinsics:
    vals = _INTR.unpack_from(p)
    (_, stamp, seq, height, width, bx, by, rx, ry, rh, rw, rect, mvd, est) = vals[:14]
    sizes = vals[14:18]
    pos = _INTR.size
    arrays = []
    for size in sizes:
        arrays.append(np.frombuffer(p[pos : pos + 8 * size], "<f8").astype(np.float64))
        pos += 8 * size
    texts = _split(p[pos:], 3)
    return CameraIntrinsics(
        uuid=texts[0], header=Header(stamp, texts[1], seq), height=height, width=width,
        distortion_model=texts[2], distortion=arrays[0], k=arrays[1], r=arrays[2], p=arrays[3],
        binning_x=bx, binning_y=by, roi_x_offset=rx, roi_y_offset=ry, roi_height=rh,
        roi_width=rw, roi_do_rectify=bool(rect), max_viewing_distance=mvd, estimated=bool(est),
    )  # fmt: skip


def _decode_tf(p: bytes) -> TfEntry:
    _, static, n = _TF.unpack_from(p)
    pos = _TF.size
    rows = np.frombuffer(p[pos : pos + 72 * n], "<f8").reshape(n, 9)
    parent, child = _split(p[pos + 72 * n :], 2)
    return TfEntry(parent, child, bool(static), rows)


def _decode_block(p: bytes, strings: list[str]) -> PackedBlockEntry:
    _, block, off, nbytes, first, nrows = _BLOCK.unpack_from(p)
    pos = _BLOCK.size
    (nstr,) = struct.unpack_from("<I", p, pos)
    pos += 4
    size = nrows * L.PACKED_IMAGE_DTYPE.itemsize
    rows = np.frombuffer(p[pos : pos + size], L.PACKED_IMAGE_DTYPE)
    if len(rows) != nrows:
        raise ValueError("short packed block rows")
    if first != len(strings):
        raise ValueError(f"packed block {block} continues strings at {first}, have {len(strings)}")
    strings.extend(_split(p[pos + size :], nstr))
    return PackedBlockEntry(block, _bulk(off, nbytes), rows, list(strings))


def _decode_labels(p: bytes) -> LabelsEntry:
    _, code, nlab = _LABELS.unpack_from(p)
    pos = _LABELS.size
    num = p[pos : pos + nlab * _LABEL_NUM.itemsize]
    texts = _split(p[pos + len(num) :], 1 + 3 * nlab)
    kind = {v: k for k, v in KIND_CODES.items()}[code]
    return LabelsEntry(texts[0], kind, _labels_from(num, texts[1:]))


def _records(data: bytes, start: int) -> tuple[list[bytes], int, str]:
    """(payloads, end of the last good record, why the rest did not frame)."""
    out: list[bytes] = []
    pos = start
    while pos < len(data):
        if pos + _FRAME.size > len(data):
            return out, pos, "short record frame"
        n, crc = _FRAME.unpack_from(data, pos)
        body = data[pos + _FRAME.size : pos + _FRAME.size + n]
        if len(body) != n:
            return out, pos, "short record"
        if zlib.crc32(body) != crc or n == 0:
            return out, pos, "record checksum mismatch"
        out.append(body)
        pos += _FRAME.size + n
    return out, pos, ""


def parse(data: bytes, where: str = "journal") -> Journal:
    """Decode a journal; RecoverError when it is not one (bad magic, version or header).
    A tail that does not frame or decode is ignored and reported in ``torn_bytes``."""
    if len(data) < len(MAGIC) or data[:6] != _MAGIC_STEM:
        raise RecoverError(f"{where}: not a sensorvault journal (bad magic)")
    (version,) = struct.unpack_from("<H", data, 6)
    if version not in READS:
        raise RecoverError(
            f"{where}: journal version {version}, this sensorvault reads "
            f"{', '.join(map(str, READS))}"
        )
    payloads, end, reason = _records(data, len(MAGIC))
    if not payloads or payloads[0][0] != K_HEADER:
        raise RecoverError(f"{where}: journal has no header record ({reason or 'empty'})")
    try:
        header = json.loads(payloads[0][1:])
        if not isinstance(header, dict) or "project_uuid" not in header:
            raise ValueError("header without project_uuid")
    except (ValueError, UnicodeDecodeError) as err:
        raise RecoverError(f"{where}: bad journal header: {err}") from err
    journal = Journal(header)
    strings: list[str] = []
    decoders: dict[int, Callable[[bytes], Entry]] = {
        K_IMAGE: _decode_image,
        K_POINTCLOUD: _decode_pointcloud,
        K_INTRINSICS: _decode_intrinsics,
        K_TF: _decode_tf,
        K_LABELS: _decode_labels,
    }
    good = len(MAGIC) + _FRAME.size + len(payloads[0])
    for p in payloads[1:]:
        try:
            kind = p[0]
            if kind == K_STATS:
                counters = json.loads(p[1:])
                if not isinstance(counters, dict):
                    raise ValueError("stats record is not an object")
                journal.stats = counters
                good += _FRAME.size + len(p)
                continue
            entry: Entry = (
                _decode_block(p, strings) if kind == K_PACKED_BLOCK else decoders[kind](p)
            )
        except (KeyError, ValueError, struct.error, IndexError) as err:
            reason = f"undecodable record: {err}"
            end = good
            break
        journal.entries.append(entry)
        good += _FRAME.size + len(p)
    journal.torn_bytes = len(data) - end
    journal.torn_reason = reason if journal.torn_bytes else ""
    return journal


# ---------------------------------------------------------------- I/O
def read_journal(path: str | os.PathLike[str]) -> Journal:
    """Read and decode a journal file (see :func:`parse`)."""
    try:
        data = Path(path).read_bytes()
    except OSError as err:
        raise RecoverError(f"{path}: cannot read the journal: {err}") from err
    return parse(data, os.fspath(path))


class JournalAppender:
    """The open journal of one file being written (owned by its ``ProjectWriter``)."""

    def __init__(self, path: Path, header: dict[str, Any]) -> None:
        self.path = path
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_APPEND, 0o644)
        try:
            self._write_all(MAGIC + header_record(header))
            os.fsync(self._fd)
            fsync_path(path.parent)
        except BaseException:
            self.close()
            raise

    def _write_all(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            n = os.write(self._fd, view)
            view = view[n:]

    def append(self, records: Sequence[bytes]) -> None:
        """Append the records of one flush (one write + fsync)."""
        if records:
            self._write_all(b"".join(records))
            os.fsync(self._fd)

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1

    def remove(self) -> None:
        """Close and delete the journal (the file was closed cleanly and fsynced)."""
        self.close()
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()
