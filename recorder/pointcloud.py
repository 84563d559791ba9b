"""Bounding box of a raw PointCloud2 blob (pure numpy, no copies of the whole cloud).

The x, y, z fields are read in place with a strided structured view built from the
PointField offsets / datatypes, the cloud's endianness, ``point_step`` and ``row_step``.
Points with any non-finite coordinate are ignored; a cloud without finite points (or without
x, y, z fields) gets an all-zero box.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from recorder import layout
from recorder.errors import DecodeError
from recorder.model import PointField

_AXES = ("x", "y", "z")


def xyz_dtype(fields: Sequence[PointField], point_step: int, is_bigendian: bool) -> np.dtype:
    """A structured dtype of ``point_step`` bytes exposing the x, y, z fields in place."""
    by_name = {f.name: f for f in fields}
    missing = [a for a in _AXES if a not in by_name]
    if missing:
        raise KeyError(f"point cloud has no field {missing[0]!r}")
    names, formats, offsets = [], [], []
    for axis in _AXES:
        f = by_name[axis]
        base = layout.POINTFIELD_DTYPES.get(f.datatype)
        if base is None:
            raise DecodeError(f"point field {axis!r} has unknown datatype {f.datatype}")
        if f.offset < 0 or f.offset + base.itemsize > point_step:
            raise DecodeError(
                f"point field {axis!r} (offset {f.offset}, {base.itemsize} bytes) does not fit "
                f"in point_step {point_step}"
            )
        names.append(axis)
        formats.append(base.newbyteorder(">" if is_bigendian else "<"))
        offsets.append(f.offset)
    return np.dtype(
        {"names": names, "formats": formats, "offsets": offsets, "itemsize": point_step}
    )


def points_view(
    data: np.ndarray | bytes | memoryview,
    fields: Sequence[PointField],
    *,
    width: int,
    height: int,
    point_step: int,
    row_step: int,
    is_bigendian: bool,
) -> np.ndarray:
    """A (height, width) structured view with fields x, y, z over the raw blob."""
    if width < 0 or height < 0 or point_step <= 0:
        raise DecodeError(f"bad cloud shape {width}x{height}, point_step {point_step}")
    if height > 1 and row_step < width * point_step:
        raise DecodeError(f"row_step {row_step} < width {width} * point_step {point_step}")
    buf = np.frombuffer(data, dtype=np.uint8) if not isinstance(data, np.ndarray) else data
    buf = buf.reshape(-1).view(np.uint8)
    needed = 0 if width * height == 0 else (height - 1) * row_step + width * point_step
    if buf.size < needed:
        raise DecodeError(
            f"point cloud data is {buf.size} bytes, {width}x{height} points need {needed}"
        )
    dtype = xyz_dtype(fields, point_step, is_bigendian)
    if needed == 0:
        return np.empty((0, 0), dtype=dtype)
    stride_row = row_step if height > 1 else width * point_step
    return np.ndarray(
        shape=(height, width),
        dtype=dtype,
        buffer=buf,
        offset=0,
        strides=(stride_row, point_step),
    )


def _down(values: np.ndarray) -> np.ndarray:
    out = values.astype(np.float32)
    return np.where(out > values, np.nextafter(out, np.float32(-np.inf)), out)


def _up(values: np.ndarray) -> np.ndarray:
    out = values.astype(np.float32)
    return np.where(out < values, np.nextafter(out, np.float32(np.inf)), out)


def bounding_box(
    data: np.ndarray | bytes | memoryview,
    fields: Sequence[PointField],
    *,
    width: int,
    height: int,
    point_step: int,
    row_step: int,
    is_bigendian: bool,
) -> np.ndarray:
    """float32[6] ``min x, min y, min z, max x, max y, max z`` of the finite points.

    The float32 box always contains the points (float64 coordinates are rounded outwards).
    """
    try:
        view = points_view(
            data,
            fields,
            width=width,
            height=height,
            point_step=point_step,
            row_step=row_step,
            is_bigendian=is_bigendian,
        )
    except KeyError:
        return np.zeros(6, dtype=layout.DTYPE_BOUNDINGBOX)
    if view.size == 0:
        return np.zeros(6, dtype=layout.DTYPE_BOUNDINGBOX)
    # One contiguous column per axis (1-D reductions are much faster than axis=0 ones);
    # float32 clouds stay float32, anything else is widened to float64.
    work = np.float32 if all(view.dtype[a] == np.float32 for a in _AXES) else np.float64
    cols = [np.ascontiguousarray(view[a].reshape(-1), dtype=work) for a in _AXES]
    finite = np.isfinite(cols[0]) & np.isfinite(cols[1]) & np.isfinite(cols[2])
    if not finite.all():
        if not finite.any():
            return np.zeros(6, dtype=layout.DTYPE_BOUNDINGBOX)
        cols = [c[finite] for c in cols]
    lo = _down(np.array([c.min() for c in cols], dtype=np.float64))
    hi = _up(np.array([c.max() for c in cols], dtype=np.float64))
    return np.concatenate([lo, hi]).astype(layout.DTYPE_BOUNDINGBOX)
