"""HDF5 I/O of the packed small-image store (``recorder.layout``, packed small images).

Writer side: :func:`append_block` stores one :class:`recorder.packing.PackedBlock` (its new
strings, a contiguous payload dataset, its index rows). Reader side: :class:`PackedImages`
loads the index and strings once and returns rows and payloads by uuid. Call everything under
:data:`recorder.h5lock.H5_LOCK`.
"""

from __future__ import annotations

import h5py
import numpy as np
from h5py import h5d, h5p, h5s, h5t

from recorder import layout as L
from recorder.errors import LayoutError
from recorder.packing import PackedBlock, summary_rows

_DCPL = h5p.create(h5p.DATASET_CREATE)
_DCPL.set_obj_track_times(False)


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
    data = np.ascontiguousarray(block.payload, dtype=np.uint8).reshape(-1)
    space = h5s.create_simple((data.size,))
    dset = h5d.create(grp.id, L.packed_blob_name(block.block).encode(), h5t.STD_U8LE, space,
                      dcpl=_DCPL)
    if data.size:
        dset.write(h5s.ALL, h5s.ALL, data)
    _append(_extendible(grp, L.PACKED_INDEX, L.PACKED_IMAGE_DTYPE), block.rows)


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
        except (OSError, RuntimeError, KeyError, ValueError) as err:
            raise LayoutError(f"{f.filename}: unreadable packed image index: {err}") from err
        if raw.dtype.names != L.PACKED_IMAGE_DTYPE.names:
            raise LayoutError(f"{f.filename}: packed image index has fields {raw.dtype.names}")
        self.strings = [_text(s) for s in np.asarray(strings, dtype=object).reshape(-1)]
        for name in L.PACKED_STRING_FIELDS:
            if raw.size and int(raw[name].max()) >= len(self.strings):
                raise LayoutError(f"{f.filename}: packed image index refers to a missing string")
        self.rows = raw
        self._pos = {u.decode("ascii", "replace"): i for i, u in enumerate(raw["uuid"].tolist())}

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
        name = L.packed_blob_name(int(row["block"]))
        start, n = int(row["offset"]), int(row["nbytes"])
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
