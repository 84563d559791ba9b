"""Reading project files in the SEEREP layout (ours and SEEREP's own).

:class:`ProjectReader` opens a file read-only under :data:`recorder.h5lock.H5_LOCK` and
returns :mod:`recorder.model` records. It accepts what SEEREP's C++ writers produce:
``stamp_seconds`` as int32/int64/uint64, no ``header_seq``/``data_uri``/
``max_viewing_distance``/``labelConfidence_*``, old label dataset names (ignored), no
summary group (the index tables are then built by scanning every group).
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Collection, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import h5py
import numpy as np
from h5py import h5a, h5d

from recorder import layout as L
from recorder.errors import LayoutError
from recorder.h5lock import H5_LOCK
from recorder.h5packed import PackedImages
from recorder.h5summary import read_table
from recorder.h5writer import KIND_IMAGE, KIND_POINTCLOUD, label_rows, read_category
from recorder.model import (
    CameraIntrinsics,
    Header,
    Image,
    Label,
    PointCloud,
    PointField,
    ProjectInfo,
    Summary,
    TransformSeries,
)

_EMPTY_U8 = np.empty(0, dtype=np.uint8)
_READ_ERRORS = (OSError, RuntimeError, ValueError, TypeError)


@dataclass(frozen=True, slots=True)
class AttributeRead:
    """One attribute as :func:`read_attributes` found it: its value as h5py returns it (None
    when it was not read: ``error`` then says why, or it is larger than the limit) and the
    bytes its value takes in the file."""

    value: Any
    storage_size: int
    error: str = ""


Attributes = Mapping[str, AttributeRead]


class _Held(NamedTuple):
    """The group ProjectReader.verify is checking, with its attributes read once."""

    top: str
    name: str
    obj: h5py.HLObject
    attrs: Attributes

# an extra check of one group during ProjectReader.verify: (top, object, its attributes) ->
# the problem, or None
Inspect = Callable[[str, h5py.HLObject, Attributes], str | None]


def read_attributes(obj: h5py.HLObject, max_bytes: int | None = None) -> dict[str, AttributeRead]:
    """Every attribute of ``obj``, each read once (call locked); one larger than
    ``max_bytes`` in the file is not read. Raises when the attribute list does not read."""
    out: dict[str, AttributeRead] = {}
    attrs, oid = obj.attrs, obj.id
    for name in attrs:
        try:
            # the size from the object header, without opening the attribute (~3 us here
            # against ~25 us for an open that also translates its type)
            size = int(h5a.get_info(oid, name=name.encode()).data_size)
            if max_bytes is not None and size > max_bytes:
                out[name] = AttributeRead(None, size)
            else:
                out[name] = AttributeRead(attrs[name], size)
        except _READ_ERRORS as err:
            out[name] = AttributeRead(None, 0, str(err) or type(err).__name__)
    return out


def _decode(value: object) -> str:
    if isinstance(value, bytes):
        return value.decode("utf-8", "replace")
    if isinstance(value, np.ndarray) and value.ndim == 0:
        return _decode(value.item())
    return str(value)


def describe_open_error(path: str | os.PathLike[str], err: BaseException) -> str:
    """A one-line reason why libhdf5 refused to open ``path``."""
    text = str(err)
    low = text.lower()
    if "truncated file" in low:
        return (
            f"{path}: truncated HDF5 file (shorter than its superblock says; "
            f"run `sensorvault recover`)"
        )
    if "already open for write" in low or "file consistency flags" in low:
        return (
            f"{path}: file is marked open for writing by a writer that did not close it "
            f"(run `sensorvault recover`)"
        )
    if "unable to lock file" in low:
        return f"{path}: in use by another process (a writer still running?)"
    if "signature" in low or "not an hdf5" in low:
        return f"{path}: not an HDF5 file"
    return f"{path}: cannot open HDF5 file: {text.splitlines()[0] if text else err!r}"


def require_file(path: str | os.PathLike[str]) -> Path:
    """``path`` as a Path; LayoutError when it is missing or a directory."""
    p = Path(path)
    if not p.exists():
        raise LayoutError(f"{p}: no such file")
    if p.is_dir():
        raise LayoutError(f"{p}: is a directory, not an HDF5 file")
    return p


def open_h5_readonly(path: str | os.PathLike[str]) -> h5py.File:
    """Open ``path`` 'r' with specific LayoutErrors for the usual bad inputs (call locked)."""
    p = require_file(path)
    try:
        if not h5py.is_hdf5(os.fspath(p)):
            raise LayoutError(f"{p}: not an HDF5 file")
        return h5py.File(os.fspath(p), "r")
    except LayoutError:
        raise
    except (OSError, ValueError) as err:
        raise LayoutError(describe_open_error(p, err)) from err


class ProjectReader:
    """Read-only access to one project file. Use as a context manager."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self._path = Path(path)
        # during verify: the group being checked and its attributes, read once
        self._held: _Held | None = None
        with H5_LOCK:
            self._f = open_h5_readonly(self._path)
            try:
                has_name = L.ATTR_PROJECT_NAME in self._f.attrs
            except (KeyError, OSError, RuntimeError, ValueError) as err:
                self._f.close()
                raise LayoutError(
                    f"{self._path}: damaged HDF5 file ({err}); try sensorvault recover"
                ) from err
            if not has_name:
                self._f.close()
                raise LayoutError(
                    f"{self._path}: not a SEEREP project file "
                    f"(missing required attribute {L.ATTR_PROJECT_NAME} on /)"
                )

    # ------------------------------------------------------------ lifetime
    @property
    def path(self) -> Path:
        return self._path

    def close(self) -> None:
        with H5_LOCK:
            if self._f.id.valid:
                self._f.close()

    def __enter__(self) -> ProjectReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------ attribute helpers
    def _held_attrs(self, obj: h5py.HLObject) -> Attributes | None:
        held = self._held
        return held.attrs if held is not None and held.obj is obj else None

    def _held_group(self, top: str, name: str) -> h5py.HLObject | None:
        held = self._held
        return held.obj if held is not None and (held.top, held.name) == (top, name) else None

    def _req(self, obj: h5py.HLObject, name: str) -> Any:
        held = self._held_attrs(obj)
        try:
            if held is None:
                return obj.attrs[name]
            read = held[name]
        except KeyError:
            raise LayoutError(
                f"{self._path}: missing required attribute {name} on {obj.name}"
            ) from None
        except (OSError, RuntimeError) as err:
            raise self._unreadable(obj, name, err) from err
        if read.value is None:
            raise self._unreadable(
                obj, name, read.error or f"{read.storage_size} bytes, larger than the limit")
        return read.value

    def _unreadable(self, obj: h5py.HLObject, name: str, why: object) -> LayoutError:
        return LayoutError(f"{self._path}: unreadable attribute {name} on {obj.name}: {why}")

    def _opt(self, obj: h5py.HLObject, name: str, default: Any) -> Any:
        held = self._held_attrs(obj)
        if held is not None:
            read = held.get(name)
            return default if read is None or read.value is None else read.value
        try:
            return obj.attrs[name]
        except (KeyError, OSError):
            return default

    def _header(self, g: h5py.Group) -> Header:
        sec = int(self._req(g, L.ATTR_STAMP_SECONDS))
        nsec = int(self._req(g, L.ATTR_STAMP_NANOS))
        frame = L.normalize_frame(_decode(self._req(g, L.ATTR_FRAME_ID)))
        seq = int(self._opt(g, L.ATTR_HEADER_SEQ, 0))
        return Header(stamp_ns=L.stamp_to_ns(sec, nsec), frame_id=frame, seq=seq)

    def _group(self, top: str, uuid: str, what: str) -> h5py.Group:
        try:
            uid = L.canonical_uuid(uuid)
        except ValueError as err:
            raise LayoutError(f"{uuid!r} is not a UUID") from err
        held = self._held_group(top, uid)
        if held is not None:
            return held
        try:
            g = self._f[top][uid]
        except KeyError:
            raise LayoutError(f"{self._path}: no {what} {uid}") from None
        except (OSError, RuntimeError, ValueError) as err:
            raise LayoutError(f"{self._path}: unreadable {what} {uid}: {err}") from err
        if not isinstance(g, h5py.Group):
            raise LayoutError(f"{self._path}: /{top}/{uid} is not a group")
        return g

    def _uuids(self, top: str) -> list[str]:
        with H5_LOCK:
            try:
                if top not in self._f:
                    return []
                return sorted(self._f[top].keys())
            except (OSError, RuntimeError, KeyError, ValueError) as err:
                raise LayoutError(f"{self._path}: cannot list /{top}: {err}") from err

    def _labels(self, g: h5py.Group) -> list[Label]:
        out: list[Label] = []
        for cat in L.categories_of(list(g.keys())):
            try:
                out.extend(read_category(g, cat))
            except (OSError, KeyError, ValueError) as err:
                raise LayoutError(
                    f"{self._path}: unreadable labels {cat!r} on {g.name}: {err}"
                ) from err
        return out

    def _data(self, g: h5py.Group, name: str) -> np.ndarray:
        try:
            ds = g[name]
        except KeyError:
            raise LayoutError(f"{self._path}: missing dataset {name} in {g.name}") from None
        try:
            return np.asarray(ds[()], dtype=np.uint8).reshape(-1)
        except (OSError, RuntimeError) as err:
            raise LayoutError(f"{self._path}: unreadable dataset {ds.name}: {err}") from err

    # ------------------------------------------------------------ project
    def info(self) -> ProjectInfo:
        with H5_LOCK:
            a = self._f.attrs
            name = _decode(self._req(self._f, L.ATTR_PROJECT_NAME))
            frame = L.normalize_frame(_decode(self._req(self._f, L.ATTR_PROJECT_FRAME)))
            stats: dict[str, dict[str, int]] = {}
            raw_stats = a.get(L.ATTR_STATS)
            if raw_stats is not None:
                try:
                    parsed = json.loads(_decode(raw_stats))
                    if isinstance(parsed, dict):
                        stats = parsed
                except ValueError:
                    stats = {}
            return ProjectInfo(
                uuid=L.project_uuid_from_filename(self._path.name) or self._path.stem,
                name=name,
                frame_id=frame,
                version=_decode(a.get(L.ATTR_VERSION, "")),
                mission=_decode(a.get(L.ATTR_MISSION, "")),
                part=int(a.get(L.ATTR_PART, 0)),
                stats=stats,
                closed_cleanly=bool(a.get(L.ATTR_CLOSED_CLEANLY, False)),
            )

    def root_attr(self, name: str, default: Any = None) -> Any:
        """A root attribute by its layout name (strings decoded), or ``default``."""
        with H5_LOCK:
            value = self._f.attrs.get(name, default)
        return _decode(value) if isinstance(value, (bytes, str)) else value

    def has_summary(self) -> bool:
        with H5_LOCK:
            if L.GROUP_SUMMARY not in self._f:
                return False
            grp = self._f[L.GROUP_SUMMARY]
            return all(
                n in grp
                for n in (
                    L.SUMMARY_IMAGES,
                    L.SUMMARY_POINTCLOUDS,
                    L.SUMMARY_INTRINSICS,
                    L.SUMMARY_LABELS,
                )
            )

    def group_names(self, top: str) -> list[str]:
        """Sorted member names of a top-level group (``layout.GROUP_*``); [] if absent."""
        return self._uuids(top)

    def image_uuids(self) -> list[str]:
        """Images with a SEEREP group (see :meth:`packed_image_uuids` for the others)."""
        return self._uuids(L.GROUP_IMAGES)

    def _packed_images(self) -> PackedImages:
        """The packed small-image store, loaded once (call locked)."""
        packed: PackedImages | None = getattr(self, "_packed", None)
        if packed is None:
            packed = self._packed = PackedImages(self._f)
        return packed

    def packed_image_uuids(self) -> list[str]:
        """Images in the packed small-image store (``layout``, packed small images)."""
        with H5_LOCK:
            return self._packed_images().uuids()

    def _packed_uuid(self, uuid: str) -> str | None:
        """``uuid`` canonical when it is a packed image without a group, else None."""
        try:
            uid = L.canonical_uuid(uuid)
        except ValueError:
            return None
        if L.GROUP_IMAGES in self._f and uid in self._f[L.GROUP_IMAGES]:
            return None
        return uid if uid in self._packed_images() else None

    def _read_packed_image(self, uid: str, with_data: bool) -> Image:
        packed = self._packed_images()
        row = packed.row(uid)
        return Image(
            uuid=uid,
            header=Header(
                stamp_ns=L.stamp_to_ns(
                    int(row[L.COL_STAMP_SECONDS]), int(row[L.COL_STAMP_NANOS])
                ),
                frame_id=L.normalize_frame(packed.text(row, L.COL_FRAME_ID)),
                seq=int(row[L.COL_HEADER_SEQ]),
            ),
            height=int(row[L.COL_HEIGHT]),
            width=int(row[L.COL_WIDTH]),
            encoding=packed.text(row, L.COL_ENCODING),
            is_bigendian=bool(row[L.COL_IS_BIGENDIAN]),
            step=int(row[L.COL_STEP]),
            data=packed.payload(uid) if with_data else _EMPTY_U8,
            camera_intrinsics_uuid=packed.text(row, L.COL_CAMERA_INTRINSICS_UUID),
            compressed_format=packed.text(row, L.COL_FORMAT),
            labels=[],
        )

    def pointcloud_uuids(self) -> list[str]:
        return self._uuids(L.GROUP_POINTCLOUDS)

    def intrinsics_uuids(self) -> list[str]:
        return self._uuids(L.GROUP_INTRINSICS)

    # ------------------------------------------------------------ records
    def read_image(self, uuid: str, with_data: bool = True) -> Image:
        with H5_LOCK:
            held = self._held_group(L.GROUP_IMAGES, uuid) is not None
            packed = None if held else self._packed_uuid(uuid)
            if packed is not None:
                return self._read_packed_image(packed, with_data)
            g = self._group(L.GROUP_IMAGES, uuid, "image")
            header = self._header(g)
            data = self._data(g, L.DATASET_RAWDATA) if with_data else _EMPTY_U8
            if not with_data and L.DATASET_RAWDATA not in g:
                raise LayoutError(f"{self._path}: missing dataset {L.DATASET_RAWDATA} in {g.name}")
            return Image(
                uuid=g.name.rsplit("/", 1)[-1],
                header=header,
                height=int(self._req(g, L.ATTR_HEIGHT)),
                width=int(self._req(g, L.ATTR_WIDTH)),
                encoding=_decode(self._req(g, L.ATTR_ENCODING)),
                is_bigendian=bool(self._opt(g, L.ATTR_IS_BIGENDIAN, False)),
                step=int(self._req(g, L.ATTR_STEP)),
                data=data,
                camera_intrinsics_uuid=_decode(self._req(g, L.ATTR_CAMERA_INTRINSICS_UUID)),
                compressed_format=_decode(self._opt(g, L.ATTR_FORMAT, "")),
                labels=self._labels(g),
            )

    def read_pointcloud(self, uuid: str, with_data: bool = True) -> PointCloud:
        with H5_LOCK:
            g = self._group(L.GROUP_POINTCLOUDS, uuid, "point cloud")
            header = self._header(g)
            names = [_decode(v) for v in np.asarray(self._req(g, L.ATTR_FIELD_NAME)).reshape(-1)]
            offsets = np.asarray(self._req(g, L.ATTR_FIELD_OFFSET)).reshape(-1)
            types = np.asarray(self._req(g, L.ATTR_FIELD_DATATYPE)).reshape(-1)
            counts = np.asarray(self._req(g, L.ATTR_FIELD_COUNT)).reshape(-1)
            if not len(names) == len(offsets) == len(types) == len(counts):
                raise LayoutError(f"{self._path}: field_* attributes differ in length on {g.name}")
            bbox = np.asarray(self._req(g, L.ATTR_BOUNDINGBOX), dtype=L.DTYPE_BOUNDINGBOX)
            bbox = bbox.reshape(-1)
            if bbox.size != 6:
                raise LayoutError(f"{self._path}: boundingbox on {g.name} has {bbox.size} values")
            data = self._data(g, L.DATASET_POINTS) if with_data else _EMPTY_U8
            if not with_data and L.DATASET_POINTS not in g:
                raise LayoutError(f"{self._path}: missing dataset {L.DATASET_POINTS} in {g.name}")
            return PointCloud(
                uuid=g.name.rsplit("/", 1)[-1],
                header=header,
                height=int(self._req(g, L.ATTR_HEIGHT)),
                width=int(self._req(g, L.ATTR_WIDTH)),
                fields=[
                    PointField(n, int(o), int(t), int(c))
                    for n, o, t, c in zip(names, offsets, types, counts, strict=True)
                ],
                is_bigendian=bool(self._opt(g, L.ATTR_IS_BIGENDIAN, False)),
                point_step=int(self._req(g, L.ATTR_POINT_STEP)),
                row_step=int(self._req(g, L.ATTR_ROW_STEP)),
                data=data,
                is_dense=bool(self._opt(g, L.ATTR_IS_DENSE, False)),
                boundingbox=bbox,
                labels=self._labels(g),
            )

    def read_intrinsics(self, uuid: str) -> CameraIntrinsics:
        with H5_LOCK:
            g = self._group(L.GROUP_INTRINSICS, uuid, "camera intrinsics")

            def f64(name: str) -> np.ndarray:
                return np.asarray(self._opt(g, name, np.empty(0)), dtype=np.float64).reshape(-1)

            k = np.asarray(self._req(g, L.ATTR_INTRINSIC_MATRIX), dtype=np.float64).reshape(-1)
            return CameraIntrinsics(
                uuid=g.name.rsplit("/", 1)[-1],
                header=self._header(g),
                height=int(self._req(g, L.ATTR_HEIGHT)),
                width=int(self._req(g, L.ATTR_WIDTH)),
                distortion_model=_decode(self._opt(g, L.ATTR_DISTORTION_MODEL, "")),
                distortion=f64(L.ATTR_DISTORTION),
                k=k,
                r=f64(L.ATTR_RECTIFICATION_MATRIX),
                p=f64(L.ATTR_PROJECTION_MATRIX),
                binning_x=int(self._opt(g, L.ATTR_BINNING_X, 0)),
                binning_y=int(self._opt(g, L.ATTR_BINNING_Y, 0)),
                roi_x_offset=int(self._opt(g, L.ATTR_ROI_X_OFFSET, 0)),
                roi_y_offset=int(self._opt(g, L.ATTR_ROI_Y_OFFSET, 0)),
                roi_height=int(self._opt(g, L.ATTR_ROI_HEIGHT, 0)),
                roi_width=int(self._opt(g, L.ATTR_ROI_WIDTH, 0)),
                roi_do_rectify=bool(self._opt(g, L.ATTR_ROI_DO_RECTIFY, False)),
                max_viewing_distance=float(
                    self._opt(g, L.ATTR_MAX_VIEWING_DISTANCE, L.DEFAULT_MAX_VIEWING_DISTANCE)
                ),
                estimated=bool(self._opt(g, L.ATTR_INTRINSICS_ESTIMATED, False)),
            )

    def transforms(self) -> list[TransformSeries]:
        """Every tf / tf_static series, rows sorted by stamp, only the ``size`` valid rows."""
        out: list[TransformSeries] = []
        with H5_LOCK:
            for top, static in ((L.GROUP_TF, False), (L.GROUP_TF_STATIC, True)):
                if top not in self._f:
                    continue
                for name in sorted(self._f[top].keys()):
                    out.append(self._series(self._f[top][name], static))
        return out

    def _series(self, g: h5py.Group, static: bool) -> TransformSeries:
        parent = L.normalize_frame(_decode(self._req(g, L.ATTR_PARENT_FRAME)))
        child = L.normalize_frame(_decode(self._req(g, L.ATTR_CHILD_FRAME)))
        try:
            t = np.asarray(g[L.DATASET_TF_TIME][()], dtype=np.int64).reshape(-1, 2)
            tr = np.asarray(g[L.DATASET_TF_TRANSLATION][()], dtype=np.float64).reshape(-1, 3)
            rot = np.asarray(g[L.DATASET_TF_ROTATION][()], dtype=np.float64).reshape(-1, 4)
        except KeyError as err:
            raise LayoutError(f"{self._path}: missing tf dataset in {g.name}: {err}") from err
        except (OSError, RuntimeError) as err:
            raise LayoutError(f"{self._path}: unreadable tf dataset in {g.name}: {err}") from err
        n = min(len(t), len(tr), len(rot))
        n = min(n, int(self._opt(g, L.ATTR_TF_SIZE, n)))
        stamps = t[:n, 0] * 1_000_000_000 + t[:n, 1]
        order = np.argsort(stamps, kind="stable")
        return TransformSeries(
            parent=parent,
            child=child,
            static=static,
            stamps_ns=stamps[order],
            translations=tr[:n][order],
            rotations=rot[:n][order],
        )

    # ------------------------------------------------------------ validation (recover)
    def sound(self, top: str, name: str) -> str | None:
        """None when the object headers of ``/<top>/<name>`` and of its members parse
        completely (every attribute read, every member opened), else why not.

        A group that fails here has damaged metadata (a writer killed in the middle of a
        metadata flush): keeping it reachable would trip up other tools.
        """
        with H5_LOCK:
            try:
                obj = self._f[top][name]
                _touch(obj)
                if isinstance(obj, h5py.Group):
                    for key in obj:
                        _touch(obj[key])  # raises when the member does not open
            except (OSError, RuntimeError, KeyError, ValueError, TypeError) as err:
                return f"/{top}/{name}: damaged object header: {err}"
            return None

    def verify(
        self,
        top: str,
        name: str,
        valid_size: int | None = None,
        inspect: Inspect | None = None,
        max_attribute_bytes: int | None = None,
    ) -> str | None:
        """None when ``/<top>/<name>`` reads completely, else why not.

        ``valid_size``: bytes of the file known to hold real data (a truncated file padded
        with zeros); raw data stored beyond it counts as lost. ``inspect``: a further check of
        the group and its attributes (an upload's policy), run before the record is read;
        ``max_attribute_bytes``: attributes larger than that are not read (``inspect`` sees
        their size). The group is opened once, and with ``inspect`` each attribute is read
        once for both checks.
        """
        if top not in (L.GROUP_IMAGES, L.GROUP_POINTCLOUDS, L.GROUP_INTRINSICS, L.GROUP_TF,
                       L.GROUP_TF_STATIC):
            return f"/{top} is not a data group"
        with H5_LOCK:
            try:
                obj = self._f[top][name]
                if inspect is None:  # the record reads only the attributes it needs
                    return self._verify_record(top, name, obj, valid_size)
                attrs = read_attributes(obj, max_attribute_bytes)
                problem = inspect(top, obj, attrs)
                if problem:
                    return problem
                self._held = _Held(top, name, obj, attrs)
                try:
                    return self._verify_record(top, name, obj, valid_size)
                finally:
                    self._held = None
            except LayoutError as err:
                return str(err)
            except (OSError, KeyError, ValueError, TypeError, RuntimeError) as err:
                return f"{self._path}: /{top}/{name} does not read: {err}"

    def _verify_record(
        self, top: str, name: str, obj: h5py.HLObject, valid_size: int | None
    ) -> str | None:
        if top in (L.GROUP_TF, L.GROUP_TF_STATIC):
            self._series(obj, top == L.GROUP_TF_STATIC)
            return None
        if not isinstance(obj, h5py.Group):
            raise LayoutError(f"{self._path}: /{top}/{name} is not a group")
        if top == L.GROUP_INTRINSICS:
            self.read_intrinsics(name)
            return None
        if top == L.GROUP_IMAGES:
            self.read_image(name, with_data=False)
            return _dataset_problem(obj[L.DATASET_RAWDATA], valid_size)
        self.read_pointcloud(name, with_data=False)
        return _dataset_problem(obj[L.DATASET_POINTS], valid_size)

    def tf_valid_rows(self, top: str, name: str, valid_size: int | None = None) -> int:
        """Rows of a tf group that read: ``size``, the datasets' lengths, and (when
        ``valid_size`` is given) no row in a chunk stored beyond ``valid_size``."""
        with H5_LOCK:
            g = self._f[top][name]
            n = int(self._opt(g, L.ATTR_TF_SIZE, 0))
            for ds_name in (L.DATASET_TF_TIME, L.DATASET_TF_TRANSLATION, L.DATASET_TF_ROTATION):
                ds = g[ds_name]
                n = min(n, int(ds.shape[0]))
                if valid_size is not None and ds.chunks is not None:
                    for i in range(ds.id.get_num_chunks()):
                        ci = ds.id.get_chunk_info(i)
                        if ci.byte_offset is None or ci.byte_offset + ci.size > valid_size:
                            n = min(n, int(ci.chunk_offset[0]))
            return n

    # ------------------------------------------------------------ index tables
    def index_tables(self, with_strings: bool = True) -> Summary:
        """The server's index input: from the summary group if present, else by scanning.

        ``with_strings=False``: tables read from a dictionary-coded summary keep the codes in
        their string columns (``Summary.coded`` has the strings); faster, for the index."""
        coded: dict[str, Any] = {}
        try:
            info = self.info()
            transforms = self.transforms()
            with H5_LOCK:
                tables = (self._summary_tables(coded, with_strings) if self.has_summary()
                          else None)
                from_summary = tables is not None
                if tables is None:
                    coded.clear()
                    tables = self.scan_tables()
        except (OSError, RuntimeError, KeyError, ValueError, TypeError) as err:
            raise LayoutError(
                f"{self._path}: damaged project file ({err}); try `sensorvault recover`"
            ) from err
        images, pcs, cis, labels = tables
        return Summary(
            info=info,
            images=images,
            pointclouds=pcs,
            intrinsics=cis,
            labels=labels,
            transforms=transforms,
            from_summary_tables=from_summary,
            coded=coded,
        )

    def _summary_tables(
        self, coded: dict[str, Any], with_strings: bool = True
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
        """The four tables (either summary format); None (scan instead) when one is missing,
        unreadable, or an older/foreign table. ``coded`` gets the string columns' codes."""
        grp = self._f[L.GROUP_SUMMARY]
        out = []
        for name, dtype in (
            (L.SUMMARY_IMAGES, L.SUMMARY_IMAGE_DTYPE),
            (L.SUMMARY_POINTCLOUDS, L.SUMMARY_POINTCLOUD_DTYPE),
            (L.SUMMARY_INTRINSICS, L.SUMMARY_INTRINSICS_DTYPE),
            (L.SUMMARY_LABELS, L.SUMMARY_LABEL_DTYPE),
        ):
            try:
                got = read_table(grp, name, dtype, with_strings)
            except (OSError, KeyError, RuntimeError):
                return None
            if got is None:
                return None
            out.append(got[0])
            coded.update({f"{name}.{col}": c for col, c in got[1].items()})
        return out[0], out[1], out[2], out[3]

    def scan_tables(
        self, skip: Collection[str] = ()
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Build the four summary tables by reading every data group (no summary needed).

        ``skip``: group paths (``/images/<uuid>``, ...) to leave out.
        """
        with H5_LOCK:
            img_rows: list[tuple[Any, ...]] = []
            pc_rows: list[tuple[Any, ...]] = []
            ci_rows: list[tuple[Any, ...]] = []
            lab_rows: list[tuple[Any, ...]] = []
            for uid in self.image_uuids():
                if f"/{L.GROUP_IMAGES}/{uid}" in skip:
                    continue
                g = self._group(L.GROUP_IMAGES, uid, "image")
                h = self._header(g)
                img_rows.append(
                    (
                        uid.encode(),
                        h.stamp_seconds,
                        h.stamp_nanos,
                        h.frame_id,
                        _decode(self._req(g, L.ATTR_CAMERA_INTRINSICS_UUID)).encode(
                            "ascii", "replace"
                        )[:36],
                        int(self._req(g, L.ATTR_HEIGHT)),
                        int(self._req(g, L.ATTR_WIDTH)),
                        _decode(self._req(g, L.ATTR_ENCODING)),
                    )
                )
                lab_rows.extend(label_rows(uid, KIND_IMAGE, self._labels(g)))
            for uid in self.pointcloud_uuids():
                if f"/{L.GROUP_POINTCLOUDS}/{uid}" in skip:
                    continue
                g = self._group(L.GROUP_POINTCLOUDS, uid, "point cloud")
                h = self._header(g)
                bbox = np.asarray(self._req(g, L.ATTR_BOUNDINGBOX), dtype=np.float32).reshape(-1)
                if bbox.size != 6:
                    raise LayoutError(f"{self._path}: boundingbox on {g.name} has {bbox.size}")
                pc_rows.append(
                    (
                        uid.encode(),
                        h.stamp_seconds,
                        h.stamp_nanos,
                        h.frame_id,
                        bbox,
                        int(self._req(g, L.ATTR_HEIGHT)) * int(self._req(g, L.ATTR_WIDTH)),
                    )
                )
                lab_rows.extend(label_rows(uid, KIND_POINTCLOUD, self._labels(g)))
            for uid in self.intrinsics_uuids():
                if f"/{L.GROUP_INTRINSICS}/{uid}" in skip:
                    continue
                g = self._group(L.GROUP_INTRINSICS, uid, "camera intrinsics")
                k = np.asarray(self._req(g, L.ATTR_INTRINSIC_MATRIX), np.float64).reshape(-1)
                k9 = np.zeros(9, np.float64)
                k9[: min(9, k.size)] = k[:9]
                ci_rows.append(
                    (
                        uid.encode(),
                        L.normalize_frame(_decode(self._req(g, L.ATTR_FRAME_ID))),
                        int(self._req(g, L.ATTR_HEIGHT)),
                        int(self._req(g, L.ATTR_WIDTH)),
                        k9,
                        float(
                            self._opt(
                                g, L.ATTR_MAX_VIEWING_DISTANCE, L.DEFAULT_MAX_VIEWING_DISTANCE
                            )
                        ),
                    )
                )
            images = _table(img_rows, L.SUMMARY_IMAGE_DTYPE)
            packed = self._packed_images().summary_rows()
            if packed.size:  # packed images have no groups (and no labels)
                keep = [f"/{L.PACKED_IMAGES}/{u.decode()}" not in skip for u in packed[L.COL_UUID]]
                images = np.concatenate([images, packed[np.asarray(keep, dtype=bool)]])
            return (
                images,
                _table(pc_rows, L.SUMMARY_POINTCLOUD_DTYPE),
                _table(ci_rows, L.SUMMARY_INTRINSICS_DTYPE),
                _table(lab_rows, L.SUMMARY_LABEL_DTYPE),
            )


def _touch(obj: h5py.HLObject) -> None:
    """Parse an object's whole header: every attribute, and a dataset's type/space/layout."""
    for key in obj.attrs:
        obj.attrs[key]
    if isinstance(obj, h5py.Dataset):
        _ = (obj.shape, obj.dtype, obj.id.get_create_plist().get_layout())


def _dataset_problem(ds: h5py.Dataset, valid_size: int | None) -> str | None:
    """Why the raw bytes of ``ds`` cannot be trusted, or None."""
    nbytes = int(ds.size) * ds.dtype.itemsize
    if nbytes == 0:
        return None
    layout = ds.id.get_create_plist().get_layout()
    if layout == h5d.CONTIGUOUS:
        offset = ds.id.get_offset()
        if offset is None:
            return f"{ds.name}: raw data never written"
        if valid_size is not None and offset + nbytes > valid_size:
            return f"{ds.name}: raw data lost (beyond the end of the truncated file)"
    elif layout == h5d.CHUNKED and valid_size is not None:
        for i in range(ds.id.get_num_chunks()):
            ci = ds.id.get_chunk_info(i)
            if ci.byte_offset is None or ci.byte_offset + ci.size > valid_size:
                return f"{ds.name}: raw data lost (beyond the end of the truncated file)"
    try:
        if layout == h5d.CONTIGUOUS:
            ds[:1], ds[-1:]  # a read probe at both ends
        else:
            ds[()]
    except (OSError, RuntimeError) as err:
        return f"{ds.name}: raw data do not read: {err}"
    return None


def _table(rows: list[tuple[Any, ...]], dtype: np.dtype) -> np.ndarray:
    table = np.empty(len(rows), dtype=dtype)
    for i, row in enumerate(rows):
        table[i] = row
    return table
