"""Deep check of a handed-off project file before the server places and serves it.

The loader trusts a file's summary tables (fast start over a data folder the operator put
there); an upload comes from the network, so before it is placed every data group is read:

- the file opens as a project and its index tables read (``ProjectReader.index_tables``);
- no attribute of the root or of a data group is larger than :data:`MAX_ATTRIBUTE_BYTES`;
- every member of ``images``, ``pointclouds`` and ``cameraintrinsics`` is a group named by a
  canonical UUID (nothing named like a path);
- when the index came from the summary tables, they list exactly the data groups present;
- every tf group, and every data group (up to :data:`MAX_DEEP_CHECKS` of them, else a seeded
  sample of that many, so a large mission is checked in seconds) reads in full
  (``ProjectReader.verify``: attributes, raw data location), with uint8 raw data, a
  string ``frame_id`` and integer stamps. Each group is opened and each of its attributes
  read once for all of these checks (libhdf5 2.0 takes ~25-40 us per attribute read here,
  which is most of a check: 51 groups of 6 MiB images took ~90 ms reading them twice).
  A damaged group outside the sample still fails cleanly when queried (DATA_LOSS for that
  datum).

Anything else raises :class:`recorder.errors.LayoutError` with the first reason. h5py calls
take :data:`recorder.h5lock.H5_LOCK` one group at a time, so queries keep being answered
while a large upload is checked.
"""

from __future__ import annotations

import os
import random
from pathlib import Path

import h5py
import numpy as np

from recorder import layout as L
from recorder.errors import LayoutError
from recorder.h5lock import H5_LOCK
from recorder.h5reader import Attributes, ProjectReader, read_attributes
from recorder.model import Summary

MAX_ATTRIBUTE_BYTES = 64 * 1024  # far above any real attribute (names, matrices, stamps)
MAX_DEEP_CHECKS = 500  # data groups read in full; larger files: a seeded sample of them
_DATA_TOPS = (L.GROUP_IMAGES, L.GROUP_POINTCLOUDS, L.GROUP_INTRINSICS)
_TF_TOPS = (L.GROUP_TF, L.GROUP_TF_STATIC)


def _is_text(value: object) -> bool:
    """A string attribute as h5py returns it: str / bytes, or an array of strings (h5py marks
    variable-length string dtypes; other object arrays -- variable-length numbers, object
    references -- are not text)."""
    if isinstance(value, np.ndarray):
        return value.dtype.kind in "SU" or h5py.check_string_dtype(value.dtype) is not None
    return isinstance(value, str | bytes)


def _attribute_problem(where: str, attrs: Attributes) -> str | None:
    """Too large an attribute (variable-length strings measured by their text), an unreadable
    one, a ``frame_id`` that is not a string, or stamps that are not integers (``attrs``:
    those of ``where``, as h5py returns them)."""
    for name, read in attrs.items():
        if read.error:
            return f"attribute {name!r} on {where} does not read: {read.error}"
        value, size = read.value, read.storage_size
        is_text = _is_text(value)
        if is_text:
            items = value.ravel().tolist() if isinstance(value, np.ndarray) else [value]
            size = max(size, sum(len(v) for v in items if isinstance(v, str | bytes)))
        if size > MAX_ATTRIBUTE_BYTES:
            return (
                f"attribute {name!r} on {where} holds {size} bytes "
                f"(limit {MAX_ATTRIBUTE_BYTES})"
            )
        if name == L.ATTR_FRAME_ID and not is_text:
            return f"attribute {name!r} on {where} is not a string ({_kind(value)})"
        if name in (L.ATTR_STAMP_SECONDS, L.ATTR_STAMP_NANOS) and not (
            isinstance(value, np.integer)
            or (isinstance(value, np.ndarray) and value.dtype.kind in "iu" and value.size == 1
                and value.ndim == 1)
        ):
            return f"attribute {name!r} on {where} is not an integer ({_kind(value)})"
    return None


def _kind(value: object) -> str:
    """What an attribute value is, for a message: its dtype and shape, or its Python type."""
    if isinstance(value, np.ndarray | np.generic):
        return f"{value.dtype} {value.shape}"
    return type(value).__name__


def _group_problem(top: str, obj: h5py.HLObject, attrs: Attributes) -> str | None:
    """The upload's checks of one data or tf group beside ``ProjectReader.verify``'s."""
    return _attribute_problem(obj.name, attrs) or _dataset_problem(obj, top)


def _dataset_problem(obj: h5py.HLObject, top: str) -> str | None:
    """Raw data of images / point clouds must be uint8 bytes (the layout's DTYPE_RAW)."""
    name = {L.GROUP_IMAGES: L.DATASET_RAWDATA, L.GROUP_POINTCLOUDS: L.DATASET_POINTS}.get(top)
    if name is None or not isinstance(obj, h5py.Group) or name not in obj:
        return None
    ds = obj[name]
    if not isinstance(ds, h5py.Dataset) or ds.dtype != L.DTYPE_RAW or ds.ndim != 1:
        what = f"{ds.dtype} {ds.shape}" if isinstance(ds, h5py.Dataset) else "not a dataset"
        return f"{obj.name}/{name} must be 1-D {L.DTYPE_RAW} bytes, got {what}"
    return None


def _members(f: h5py.File, top: str) -> list[str]:
    with H5_LOCK:
        if top not in f:
            return []
        obj = f[top]
        if not isinstance(obj, h5py.Group):
            raise LayoutError(f"/{top} is not a group")
        return list(obj.keys())


def check_upload(
    path: str | os.PathLike[str], *, max_deep: int = MAX_DEEP_CHECKS, seed: int = 0
) -> Summary:
    """The index tables of ``path`` after the checks in the module docstring."""
    p = Path(path)
    with ProjectReader(p) as reader:
        summary = reader.index_tables()
        f = reader._f  # read-only structural walk beside the reader
        with H5_LOCK:
            problem = _attribute_problem(f.name, read_attributes(f, MAX_ATTRIBUTE_BYTES))
        if problem:
            raise LayoutError(problem)
        present: dict[str, set[str]] = {}
        groups: list[tuple[str, str]] = []
        for top in (*_DATA_TOPS, *_TF_TOPS):
            names = _members(f, top)
            present[top] = set(names)
            for name in names:
                if top in _DATA_TOPS:
                    try:
                        canonical = L.canonical_uuid(name)
                    except ValueError:
                        canonical = ""
                    if canonical != name:
                        raise LayoutError(f"/{top}/{name[:80]!r} is not named by a UUID")
                groups.append((top, name))
        packed = getattr(reader, "packed_image_uuids", None)
        if packed is not None:  # images in the packed small-image store have no group
            present[L.GROUP_IMAGES] |= set(packed())
        if summary.from_summary_tables:
            for top, table in (
                (L.GROUP_IMAGES, summary.images),
                (L.GROUP_POINTCLOUDS, summary.pointclouds),
                (L.GROUP_INTRINSICS, summary.intrinsics),
            ):
                listed = {_text(u) for u in table[L.COL_UUID].tolist()}
                if listed != present[top]:
                    extra = sorted(listed - present[top])[:3]
                    unlisted = sorted(present[top] - listed)[:3]
                    raise LayoutError(
                        f"summary table of /{top} does not match its groups "
                        f"(listed but missing {extra}, present but not listed {unlisted})"
                    )
        if len(groups) > max_deep:  # bounded time: a seeded sample of the data groups
            tf = [g for g in groups if g[0] in _TF_TOPS]
            data = [g for g in groups if g[0] not in _TF_TOPS]
            groups = tf + random.Random(seed).sample(data, max(0, max_deep - len(tf)))
        for top, name in groups:
            problem = reader.verify(
                top, name, inspect=_group_problem, max_attribute_bytes=MAX_ATTRIBUTE_BYTES
            )
            if problem:
                raise LayoutError(problem)
    return summary


def _text(value: object) -> str:
    return value.decode() if isinstance(value, bytes) else str(value)
