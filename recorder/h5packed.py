"""HDF5 I/O of the packed small-image store (``recorder.layout``, packed small images).

Writer side: :func:`append_block` stores one :class:`recorder.packing.PackedBlock` (a
contiguous payload dataset and the rows appended to the index table). Reader side:
:class:`PackedImages` loads the index once and returns rows and payloads by uuid. Call
everything under :data:`recorder.h5lock.H5_LOCK`.
"""

from __future__ import annotations

import h5py
import numpy as np
from h5py import h5d, h5p, h5s, h5t

from recorder import layout as L
from recorder.errors import LayoutError
from recorder.packing import PackedBlock

_DCPL = h5p.create(h5p.DATASET_CREATE)
_DCPL.set_obj_track_times(False)


def append_block(f: h5py.File, block: PackedBlock) -> None:
    """Write the block's payload as one contiguous dataset and append its index rows."""
    grp = f.require_group(L.PACKED_IMAGES)
    name = L.packed_blob_name(block.block).encode()
    data = np.ascontiguousarray(block.payload, dtype=np.uint8).reshape(-1)
    space = h5s.create_simple((data.size,))
    dset = h5d.create(grp.id, name, h5t.STD_U8LE, space, dcpl=_DCPL)
    if data.size:
        dset.write(h5s.ALL, h5s.ALL, data)
    if L.PACKED_INDEX in grp:
        index = grp[L.PACKED_INDEX]
    else:
        index = grp.create_dataset(
            L.PACKED_INDEX,
            shape=(0,),
            maxshape=(None,),
            chunks=(L.PACKED_INDEX_CHUNK,),
            dtype=L.PACKED_IMAGE_DTYPE,
        )
    n0 = index.shape[0]
    index.resize((n0 + len(block.rows),))
    index[n0:] = block.rows


def _text(value: object) -> str:
    return value.decode("utf-8", "replace") if isinstance(value, bytes) else str(value)


class PackedImages:
    """The packed images of an open file (empty when the file has none)."""

    def __init__(self, f: h5py.File) -> None:
        self._f = f
        self.rows = np.empty(0, dtype=L.PACKED_IMAGE_DTYPE)
        self._pos: dict[str, int] = {}
        if L.PACKED_IMAGES not in f or L.PACKED_INDEX not in f[L.PACKED_IMAGES]:
            return
        try:
            raw = np.asarray(f[L.PACKED_IMAGES][L.PACKED_INDEX][()])
        except (OSError, RuntimeError, KeyError) as err:
            raise LayoutError(f"{f.filename}: unreadable packed image index: {err}") from err
        if raw.dtype.names != L.PACKED_IMAGE_DTYPE.names:
            raise LayoutError(f"{f.filename}: packed image index has fields {raw.dtype.names}")
        self.rows = raw
        self._pos = {_text(u): i for i, u in enumerate(raw["uuid"].tolist())}

    def __len__(self) -> int:
        return len(self._pos)

    def __contains__(self, uuid: str) -> bool:
        return uuid in self._pos

    def uuids(self) -> list[str]:
        return sorted(self._pos)

    def row(self, uuid: str) -> np.void:
        return self.rows[self._pos[uuid]]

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

    @staticmethod
    def text(value: object) -> str:
        return _text(value)
