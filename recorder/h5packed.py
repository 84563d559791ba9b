"""HDF5 I/O of the packed small-image store (``recorder.layout``, packed small images).

Writer side: :func:`append_block` stores one :class:`recorder.packing.PackedBlock` (its new
strings, a contiguous payload dataset written with a few large pwrite calls, its index
rows). Reader side: :class:`PackedImages` loads the index and strings once and returns rows
and payloads by uuid. Call everything under :data:`recorder.h5lock.H5_LOCK`.
"""

from __future__ import annotations

from collections.abc import Sequence

import h5py
import numpy as np
from h5py import h5d, h5p, h5s, h5t

from recorder import layout as L
from recorder.errors import LayoutError
from recorder.packing import PackedBlock, summary_rows, view
from recorder.writebehind import pwrite_full

# Payload blocks: contiguous, file space allocated when the dataset is created and never
# filled by libhdf5, so the payloads can be written straight to their place in the file with
# pwrite (see pwrite_all). libhdf5 never caches or writes
# raw data of a dataset nobody H5Dwrites.
_DCPL = h5p.create(h5p.DATASET_CREATE)
_DCPL.set_obj_track_times(False)
_DCPL.set_alloc_time(h5d.ALLOC_TIME_EARLY)
_DCPL.set_fill_time(h5d.FILL_TIME_NEVER)
_PWRITE_ALONE = 32 << 10  # parts this large are written one pwrite each (see pwrite_all)
_STAGING_BYTES = 1 << 20  # smaller parts are copied into a staging buffer of this size
_staging: bytearray | None = None  # allocated at first use; calls are under H5_LOCK


def pwrite_all(fd: int, parts: Sequence[bytes | np.ndarray], offset: int) -> None:
    """Write ``parts`` back to back at ``offset`` of ``fd``; short writes are resumed.

    A part of ``_PWRITE_ALONE`` or more gets a ``pwrite`` of its own, straight from its
    buffer; runs of smaller parts are copied into one reused 1 MiB staging buffer and written
    with one ``pwrite`` per MiB. Measured on the benchmark VM (ext4 in the page cache, Linux
    6.18, 250 MiB of 10 KiB parts in 8 MiB blocks, 5 interleaved runs): one ``pwritev`` of
    the ~800 parts of a block ran at a median 0.47 GiB/s (0.07-2.67), copy + ``pwrite`` per
    MiB at 2.51 GiB/s (2.08-2.68); on tmpfs 2.07 vs 2.06 GiB/s. A ``pwritev`` of 100 KiB
    buffers had been slower still (~90 MiB/s), hence the ``pwrite`` per large part."""
    global _staging
    stage = _staging
    pos = 0  # bytes staged, to be written at offset
    for part in parts:
        data: bytes | memoryview
        if isinstance(part, bytes):
            data, n = part, len(part)
        else:
            data = view(part)
            n = data.nbytes
        if n >= _PWRITE_ALONE or pos + n > _STAGING_BYTES:
            if pos:
                _pwrite_staged(fd, pos, offset)
                offset += pos
                pos = 0
            if n >= _PWRITE_ALONE:
                pwrite_full(fd, memoryview(data), offset)
                offset += n
                continue
        if not n:
            continue
        if stage is None:
            stage = _staging = bytearray(_STAGING_BYTES)
        stage[pos : pos + n] = data
        pos += n
    if pos:
        _pwrite_staged(fd, pos, offset)


def _pwrite_staged(fd: int, nbytes: int, offset: int) -> None:
    assert _staging is not None
    with memoryview(_staging) as staged:
        pwrite_full(fd, staged[:nbytes], offset)


def _extendible(grp: h5py.Group, name: str, dtype: np.dtype) -> h5py.Dataset:
    if name in grp:
        return grp[name]
    return grp.create_dataset(
        name, shape=(0,), maxshape=(None,), chunks=(L.PACKED_INDEX_CHUNK,), dtype=dtype
    )


def _append(ds: h5py.Dataset, values: np.ndarray) -> None:
    n0 = ds.shape[0]
    ds.resize((n0 + len(values),))
    ds[n0:] = values


def append_block(f: h5py.File, block: PackedBlock) -> None:
    """Write the block's new strings, its payload (one contiguous dataset) and its rows."""
    grp = f.require_group(L.PACKED_IMAGES)
    strings = _extendible(grp, L.PACKED_STRINGS, L.STR_DTYPE)
    if strings.shape[0] != block.first_code:
        raise LayoutError(
            f"{f.filename}: packed strings hold {strings.shape[0]} entries, block "
            f"{block.block} continues at {block.first_code}"
        )
    if block.new_strings:
        _append(strings, np.array(block.new_strings, dtype=L.STR_DTYPE))
    space = h5s.create_simple((block.nbytes,))
    dset = h5d.create(grp.id, L.packed_blob_name(block.block).encode(), h5t.STD_U8LE, space,
                      dcpl=_DCPL)
    if block.nbytes:
        offset = dset.get_offset()
        if offset is None:
            raise LayoutError(f"{f.filename}: packed block {block.block} has no file space")
        pwrite_all(int(f.id.get_vfd_handle()), block.parts, int(offset))
    _append(_extendible(grp, L.PACKED_INDEX, L.PACKED_IMAGE_DTYPE), block.rows)


def append_superseded(f: h5py.File, uuids: Sequence[bytes]) -> None:
    """List packed images that moved to their SEEREP group (``layout.PACKED_SUPERSEDED``)."""
    if uuids:
        grp = f.require_group(L.PACKED_IMAGES)
        _append(_extendible(grp, L.PACKED_SUPERSEDED, L.UUID_DTYPE),
                np.array(uuids, dtype=L.UUID_DTYPE))


def _text(value: object) -> str:
    return value.decode("utf-8", "replace") if isinstance(value, bytes) else str(value)


class PackedImages:
    """The packed images of an open file (empty when the file has none)."""

    def __init__(self, f: h5py.File) -> None:
        self._f = f
        self.rows = np.empty(0, dtype=L.PACKED_IMAGE_DTYPE)
        self.strings: list[str] = []
        self._pos: dict[str, int] = {}
        if L.PACKED_IMAGES not in f:
            return
        grp = f[L.PACKED_IMAGES]
        if L.PACKED_INDEX not in grp:
            return
        try:
            raw = np.asarray(grp[L.PACKED_INDEX][()])
            strings = grp[L.PACKED_STRINGS][()] if L.PACKED_STRINGS in grp else []
            gone = grp[L.PACKED_SUPERSEDED][()] if L.PACKED_SUPERSEDED in grp else []
        except (OSError, RuntimeError, KeyError, ValueError) as err:
            raise LayoutError(f"{f.filename}: unreadable packed image index: {err}") from err
        if raw.dtype.names != L.PACKED_IMAGE_DTYPE.names:
            raise LayoutError(f"{f.filename}: packed image index has fields {raw.dtype.names}")
        self.strings = [_text(s) for s in np.asarray(strings, dtype=object).reshape(-1)]
        for name in L.PACKED_STRING_FIELDS:
            if raw.size and int(raw[name].max()) >= len(self.strings):
                raise LayoutError(f"{f.filename}: packed image index refers to a missing string")
        if len(gone):  # moved to their SEEREP group (labels added later)
            raw = raw[~np.isin(raw[L.COL_UUID], np.asarray(gone, dtype=L.UUID_DTYPE))]
        self.rows = raw
        uuids = raw[L.COL_UUID].tolist()
        self._pos = {u.decode("ascii", "replace"): i for i, u in enumerate(uuids)}

    def __len__(self) -> int:
        return len(self._pos)

    def __contains__(self, uuid: str) -> bool:
        return uuid in self._pos

    def uuids(self) -> list[str]:
        return sorted(self._pos)

    def row(self, uuid: str) -> np.void:
        return self.rows[self._pos[uuid]]

    def text(self, row: np.void, field: str) -> str:
        """A string field (``layout.PACKED_STRING_FIELDS``) of an index row."""
        return self.strings[int(row[field])]

    def summary_rows(self) -> np.ndarray:
        """Every packed image as summary image table rows."""
        return summary_rows(self.rows, self.strings)

    def payload(self, uuid: str) -> np.ndarray:
        row = self.row(uuid)
        name = L.packed_blob_name(int(row[L.COL_BLOCK]))
        start, n = int(row[L.COL_OFFSET]), int(row[L.COL_NBYTES])
        try:
            ds = self._f[L.PACKED_IMAGES][name]
            if start + n > ds.shape[0]:
                raise LayoutError(
                    f"{self._f.filename}: packed image {uuid} lies beyond its block {name}"
                )
            return np.asarray(ds[start : start + n], dtype=np.uint8)
        except KeyError:
            raise LayoutError(f"{self._f.filename}: packed block {name} missing") from None
        except (OSError, RuntimeError) as err:
            raise LayoutError(f"{self._f.filename}: unreadable packed block {name}: {err}") from err
