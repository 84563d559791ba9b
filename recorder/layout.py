"""The SEEREP HDF5 layout: every group name, attribute name and dtype, in one place.

This module is the single source of truth for the on-disk format (spec:
``shared/docs/seerep-hdf5-layout.md``). The writer, the reader, the server and the tests
import these names; no other module spells them.

Layout summary::

    /<root attrs: projectname, projectframeid, version, sensorvault_* extras>
    /images/<uuid>/            group attrs (header + image fields), dataset ``rawdata``
    /cameraintrinsics/<uuid>/  group attrs (header + CameraInfo fields)
    /pointclouds/<uuid>/       group attrs (header + cloud fields), dataset ``points``
    /tf/<parent>_<child>/      attrs PARENT_FRAME, CHILD_FRAME, size;
                               datasets time, translation, rotation
    /tf_static/<parent>_<child>/
    /sensorvault/summary/      our compact summary tables (SEEREP ignores unknown root groups)

Labels live as five datasets per category inside an image or point cloud group.
"""

from __future__ import annotations

import os
import re
import uuid as uuid_mod
from pathlib import Path
from typing import Any, Final

import h5py
import numpy as np

LAYOUT_VERSION_PREFIX: Final = "sensorvault"  # every version sensorvault wrote starts so
LAYOUT_VERSION: Final = f"{LAYOUT_VERSION_PREFIX}-1"
# The ROS topic of static transforms (namespaced: "/<ns>/tf_static"); its rows go to tf_static.
TOPIC_TF_STATIC: Final = "/tf_static"

# ---------------------------------------------------------------- file identity
FILE_SUFFIX: Final = ".h5"
# Append-only sidecar journal of a file being written (``recorder.journal``): ``<file>.journal``.
# While it exists the file is not finished (handoff --watch skips it); removed at clean close.
JOURNAL_SUFFIX: Final = ".journal"
# What ``sensorvault recover`` keeps beside a file it rebuilt from its journal.
DAMAGED_SUFFIX: Final = ".damaged"

# Root attributes (SEEREP).
ATTR_PROJECT_NAME: Final = "projectname"
ATTR_PROJECT_FRAME: Final = "projectframeid"
ATTR_VERSION: Final = "version"
ATTR_GEO_COORDSYS: Final = "geoloc_coordinatesystem"
ATTR_GEO_ALTITUDE: Final = "geoloc_altitude"
ATTR_GEO_LATITUDE: Final = "geoloc_latitude"
ATTR_GEO_LONGITUDE: Final = "geoloc_longitude"

# Root attributes (sensorvault extras; SEEREP ignores them).
ATTR_MISSION: Final = "sensorvault_mission"  # shared by every file of one split mission
ATTR_PART: Final = "sensorvault_part"  # int64, 0-based index of this file in its mission
ATTR_STATS: Final = "sensorvault_stats"  # JSON string: per-topic received/written/dropped/bytes
ATTR_CLOSED_CLEANLY: Final = "sensorvault_closed"  # bool, written last at close
ATTR_RECOVERED: Final = "sensorvault_recovered"  # bool, set by `sensorvault recover`
ATTR_STARTED_NS: Final = "sensorvault_started_ns"  # int64 wall clock ns at open
ATTR_CLOSED_NS: Final = "sensorvault_closed_ns"  # int64 wall clock ns at close

# ---------------------------------------------------------------- top-level groups
GROUP_IMAGES: Final = "images"
GROUP_POINTCLOUDS: Final = "pointclouds"
GROUP_INTRINSICS: Final = "cameraintrinsics"
GROUP_TF: Final = "tf"
GROUP_TF_STATIC: Final = "tf_static"
GROUP_SENSORVAULT: Final = "sensorvault"  # reserved place for our extras
GROUP_SUMMARY: Final = "sensorvault/summary"
GROUP_QUARANTINE: Final = "sensorvault/quarantine"  # groups `recover` found unreadable

# ---------------------------------------------------------------- header attributes
ATTR_STAMP_SECONDS: Final = "stamp_seconds"
ATTR_STAMP_NANOS: Final = "stamp_nanos"
ATTR_FRAME_ID: Final = "frame_id"
ATTR_HEADER_SEQ: Final = "header_seq"

DTYPE_STAMP_SECONDS: Final = np.dtype(np.int64)
DTYPE_STAMP_NANOS: Final = np.dtype(np.int32)
DTYPE_HEADER_SEQ: Final = np.dtype(np.uint32)

# ---------------------------------------------------------------- images
ATTR_HEIGHT: Final = "height"
ATTR_WIDTH: Final = "width"
ATTR_STEP: Final = "step"
ATTR_ENCODING: Final = "encoding"
ATTR_IS_BIGENDIAN: Final = "is_bigendian"
ATTR_CAMERA_INTRINSICS_UUID: Final = "camera_intrinsics_uuid"
ATTR_DATA_URI: Final = "data_uri"
ATTR_FORMAT: Final = "format"  # CompressedImage format ("jpeg", "png", ...)
DATASET_RAWDATA: Final = "rawdata"

DTYPE_UINT32: Final = np.dtype(np.uint32)
DTYPE_RAW: Final = np.dtype(np.uint8)

# ---------------------------------------------------------------- camera intrinsics
ATTR_DISTORTION_MODEL: Final = "distortion_model"
ATTR_DISTORTION: Final = "distortion"
ATTR_INTRINSIC_MATRIX: Final = "intrinsic_matrix"
ATTR_RECTIFICATION_MATRIX: Final = "rectification_matrix"
ATTR_PROJECTION_MATRIX: Final = "projection_matrix"
ATTR_BINNING_X: Final = "binning_x"
ATTR_BINNING_Y: Final = "binning_y"
ATTR_ROI_X_OFFSET: Final = "region_of_interest/x_offset"
ATTR_ROI_Y_OFFSET: Final = "region_of_interest/y_offset"
ATTR_ROI_HEIGHT: Final = "region_of_interest/height"
ATTR_ROI_WIDTH: Final = "region_of_interest/width"
ATTR_ROI_DO_RECTIFY: Final = "region_of_interest/do_rectify"
ATTR_MAX_VIEWING_DISTANCE: Final = "max_viewing_distance"
# sensorvault extra (bool): the intrinsics are a guess (no usable CameraInfo), not a calibration
ATTR_INTRINSICS_ESTIMATED: Final = "sensorvault_estimated"

DTYPE_FLOAT64: Final = np.dtype(np.float64)
DISTORTION_MODELS: Final = ("", "plumb_bob", "rational_polynomial", "equidistant")
DEFAULT_MAX_VIEWING_DISTANCE: Final = 10.0  # metres, when neither flag nor config says

# ---------------------------------------------------------------- point clouds
ATTR_POINT_STEP: Final = "point_step"
ATTR_ROW_STEP: Final = "row_step"
ATTR_IS_DENSE: Final = "is_dense"
ATTR_FIELD_NAME: Final = "field_name"
ATTR_FIELD_OFFSET: Final = "field_offset"
ATTR_FIELD_DATATYPE: Final = "field_datatype"
ATTR_FIELD_COUNT: Final = "field_count"
ATTR_BOUNDINGBOX: Final = "boundingbox"
DATASET_POINTS: Final = "points"

DTYPE_FIELD_DATATYPE: Final = np.dtype(np.uint8)
DTYPE_BOUNDINGBOX: Final = np.dtype(np.float32)

# ROS sensor_msgs/PointField datatype codes -> numpy base dtypes.
POINTFIELD_DTYPES: Final[dict[int, np.dtype]] = {
    1: np.dtype(np.int8),
    2: np.dtype(np.uint8),
    3: np.dtype(np.int16),
    4: np.dtype(np.uint16),
    5: np.dtype(np.int32),
    6: np.dtype(np.uint32),
    7: np.dtype(np.float32),
    8: np.dtype(np.float64),
}

# ---------------------------------------------------------------- labels
LABEL_PREFIX: Final = "label_"
LABEL_ID_DATUMARO_PREFIX: Final = "labelIdDatumaro_"
LABEL_INSTANCES_PREFIX: Final = "labelInstances_"
LABEL_INSTANCES_ID_DATUMARO_PREFIX: Final = "labelInstancesIdDatumaro_"
LABEL_DATUMARO_JSON_PREFIX: Final = "datumaroJson_"
LABEL_CONFIDENCE_PREFIX: Final = "labelConfidence_"  # sensorvault extra, float32[]; SEEREP ignores
LABEL_PREFIXES: Final = (
    LABEL_PREFIX,
    LABEL_ID_DATUMARO_PREFIX,
    LABEL_INSTANCES_PREFIX,
    LABEL_INSTANCES_ID_DATUMARO_PREFIX,
    LABEL_DATUMARO_JSON_PREFIX,
)
DTYPE_LABEL_ID: Final = np.dtype(np.int32)
DTYPE_LABEL_CONFIDENCE: Final = np.dtype(np.float32)

# ---------------------------------------------------------------- transforms
ATTR_PARENT_FRAME: Final = "PARENT_FRAME"
ATTR_CHILD_FRAME: Final = "CHILD_FRAME"
ATTR_TF_SIZE: Final = "size"
DATASET_TF_TIME: Final = "time"
DATASET_TF_TRANSLATION: Final = "translation"
DATASET_TF_ROTATION: Final = "rotation"
DTYPE_TF_TIME: Final = np.dtype(np.int64)  # [N, 2] seconds, nanoseconds
DTYPE_TF_SIZE: Final = np.dtype(np.uint64)
TF_CHUNK_ROWS: Final = 256

# ---------------------------------------------------------------- HDF5 string/bool types
STR_DTYPE: Final = h5py.string_dtype("utf-8")  # variable-length UTF-8
BOOL_DTYPE: Final = np.dtype(np.bool_)  # h5py maps to enum {FALSE=0, TRUE=1} over int8

# ---------------------------------------------------------------- summary tables
# One compound table per data type under /sensorvault/summary, written at close so that the
# server loads a file with a few bulk reads. Row order is arbitrary; uuids are the keys.
SUMMARY_IMAGES: Final = "images"
SUMMARY_POINTCLOUDS: Final = "pointclouds"
SUMMARY_INTRINSICS: Final = "cameraintrinsics"
SUMMARY_LABELS: Final = "labels"

UUID_DTYPE: Final = np.dtype("S36")

# Column names of the summary tables (and of the packed image index, which shares some).
COL_UUID: Final = "uuid"
COL_STAMP_SECONDS: Final = "stamp_seconds"
COL_STAMP_NANOS: Final = "stamp_nanos"
COL_FRAME_ID: Final = "frame_id"
COL_INTRINSICS_UUID: Final = "intrinsics_uuid"
COL_HEIGHT: Final = "height"
COL_WIDTH: Final = "width"
COL_ENCODING: Final = "encoding"
COL_BOUNDINGBOX: Final = "boundingbox"
COL_NUM_POINTS: Final = "num_points"
COL_INTRINSIC_MATRIX: Final = "intrinsic_matrix"
COL_MAX_VIEWING_DISTANCE: Final = "max_viewing_distance"
COL_DATA_UUID: Final = "data_uuid"
COL_DATA_KIND: Final = "data_kind"
COL_CATEGORY: Final = "category"
COL_LABEL: Final = "label"
COL_INSTANCE_UUID: Final = "instance_uuid"
COL_CONFIDENCE: Final = "confidence"
# ... and of the packed image index only (PACKED_IMAGE_DTYPE below)
COL_BLOCK: Final = "block"
COL_OFFSET: Final = "offset"
COL_NBYTES: Final = "nbytes"
COL_HEADER_SEQ: Final = "header_seq"
COL_STEP: Final = "step"
COL_IS_BIGENDIAN: Final = "is_bigendian"
COL_CAMERA_INTRINSICS_UUID: Final = "camera_intrinsics_uuid"
COL_FORMAT: Final = "format"

SUMMARY_IMAGE_DTYPE: Final = np.dtype(
    [
        (COL_UUID, UUID_DTYPE),
        (COL_STAMP_SECONDS, np.int64),
        (COL_STAMP_NANOS, np.int32),
        (COL_FRAME_ID, STR_DTYPE),
        (COL_INTRINSICS_UUID, UUID_DTYPE),
        (COL_HEIGHT, np.uint32),
        (COL_WIDTH, np.uint32),
        (COL_ENCODING, STR_DTYPE),
    ]
)
SUMMARY_POINTCLOUD_DTYPE: Final = np.dtype(
    [
        (COL_UUID, UUID_DTYPE),
        (COL_STAMP_SECONDS, np.int64),
        (COL_STAMP_NANOS, np.int32),
        (COL_FRAME_ID, STR_DTYPE),
        (COL_BOUNDINGBOX, np.float32, (6,)),
        (COL_NUM_POINTS, np.uint64),
    ]
)
SUMMARY_INTRINSICS_DTYPE: Final = np.dtype(
    [
        (COL_UUID, UUID_DTYPE),
        (COL_FRAME_ID, STR_DTYPE),
        (COL_HEIGHT, np.uint32),
        (COL_WIDTH, np.uint32),
        (COL_INTRINSIC_MATRIX, np.float64, (9,)),
        (COL_MAX_VIEWING_DISTANCE, np.float64),
    ]
)
# data_kind: 0 = image, 1 = point cloud
SUMMARY_LABEL_DTYPE: Final = np.dtype(
    [
        (COL_DATA_UUID, UUID_DTYPE),
        (COL_DATA_KIND, np.uint8),
        (COL_CATEGORY, STR_DTYPE),
        (COL_LABEL, STR_DTYPE),
        (COL_INSTANCE_UUID, STR_DTYPE),
        (COL_CONFIDENCE, np.float32),
    ]
)
SUMMARY_KIND_IMAGE: Final = 0
SUMMARY_KIND_POINTCLOUD: Final = 1

# On disk (summary format 2, ``recorder.summary_codec``) every string column of a summary
# table is dictionary-coded, so the server loads it with one vectorised read: the compound
# dataset holds DTYPE_SUMMARY_CODE codes in place of the column (``summary_disk_dtype``), and
# ``<table>_strings`` (``summary_strings_name``: 1-D, variable-length UTF-8, chunked,
# resizable) holds the distinct strings of all string columns of that table; a code is a
# position in it. Rows and strings are only ever appended. The in-memory tables
# (``recorder.model.Summary``) keep the dtypes above. Format 1 (string columns stored as
# variable-length strings, no ``_strings`` dataset) still loads.
SUMMARY_STRINGS_SUFFIX: Final = "_strings"
DTYPE_SUMMARY_CODE: Final = np.dtype(np.uint32)
# int64 attribute on a coded table and on its string table, equal when they belong together
# (a table whose string table was replaced without it is not trusted: the reader scans).
ATTR_SUMMARY_STRINGS_ID: Final = "sensorvault_strings_id"


def summary_strings_name(table: str) -> str:
    """The string table of summary table ``table`` (``images`` -> ``images_strings``)."""
    return table + SUMMARY_STRINGS_SUFFIX


def summary_string_columns(dtype: np.dtype) -> tuple[str, ...]:
    """Names of the variable-length string columns of an in-memory summary dtype."""
    fields: dict[str, Any] = dict(dtype.fields or {})
    return tuple(n for n in dtype.names or () if fields[n][0].kind == "O")


def summary_disk_dtype(dtype: np.dtype) -> np.dtype:
    """The on-disk (format 2) dtype of an in-memory summary dtype: strings become codes."""
    fields: dict[str, Any] = dict(dtype.fields or {})
    return np.dtype([
        (n, DTYPE_SUMMARY_CODE if fields[n][0].kind == "O" else fields[n][0])
        for n in dtype.names or ()
    ])

# ---------------------------------------------------------------- helpers (pure)
_CATEGORY_OK = re.compile(r"[^A-Za-z0-9_.\-]")


def file_name(project_uuid: str) -> str:
    """``<uuid>.h5`` for a canonical UUID string."""
    return f"{canonical_uuid(project_uuid)}{FILE_SUFFIX}"


_CANONICAL_UUID = re.compile(r"[0-9a-f]{8}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{12}")


def canonical_uuid(value: str) -> str:
    """Canonical lowercase 8-4-4-4-12 form; raises ValueError for anything else."""
    if isinstance(value, str) and _CANONICAL_UUID.fullmatch(value):
        return value  # already canonical (the writer's hot path): skip parsing
    return str(uuid_mod.UUID(value))


def journal_path(path: str | os.PathLike[str]) -> Path:
    """The journal of project file ``path``: ``<path>.journal`` beside it."""
    p = Path(path)
    return p.with_name(p.name + JOURNAL_SUFFIX)


def project_uuid_from_filename(name: str) -> str | None:
    """The project UUID of a file name stem, or None when the stem is not a UUID."""
    if not name.endswith(FILE_SUFFIX):
        return None
    stem = name[: -len(FILE_SUFFIX)]
    try:
        parsed = uuid_mod.UUID(stem)
    except ValueError:
        return None
    return str(parsed) if str(parsed) == stem.lower() else None


def normalize_frame(frame_id: str) -> str:
    """Frame ids are stored without a leading '/' (ROS 1 bags often carry '/camera')."""
    return frame_id.lstrip("/")


def tf_group_name(parent: str, child: str) -> str:
    """SEEREP's group name ``<parent>_<child>`` with '/' replaced by '_'.

    Names can collide; writers disambiguate with :func:`tf_group_name_unique` and readers
    trust the PARENT_FRAME / CHILD_FRAME attributes, never the name.
    """
    return f"{parent}_{child}".replace("/", "_")


def tf_group_name_unique(parent: str, child: str, taken: set[str]) -> str:
    """A tf group name not in ``taken``: SEEREP's name, with ``~N`` appended on collision."""
    base = tf_group_name(parent, child)
    name, n = base, 1
    while name in taken:
        name = f"{base}~{n}"
        n += 1
    return name


def label_category_name(category: str) -> str:
    """A category string usable inside an HDF5 link name (no '/', no leading underscore).

    ``/camera0/detections`` becomes ``camera0_detections``.
    """
    cleaned = _CATEGORY_OK.sub("_", category.strip("/"))
    cleaned = cleaned.strip("_")
    if not cleaned:
        raise ValueError(f"label category {category!r} has no usable characters")
    return cleaned


def label_dataset_names(category: str) -> tuple[str, str, str, str, str]:
    """The five label dataset names of a (sanitized) category, in LABEL_PREFIXES order."""
    return tuple(prefix + category for prefix in LABEL_PREFIXES)  # type: ignore[return-value]


def categories_of(dataset_names: list[str] | tuple[str, ...]) -> list[str]:
    """Categories present in a data group, found by the ``label_`` prefix."""
    return sorted(n[len(LABEL_PREFIX) :] for n in dataset_names if n.startswith(LABEL_PREFIX))


def stamp_to_ns(seconds: int, nanos: int) -> int:
    return int(seconds) * 1_000_000_000 + int(nanos)


def summary_stamps_ns(table: np.ndarray) -> np.ndarray:
    """int64 nanosecond stamps of a summary table's (stamp_seconds, stamp_nanos) columns."""
    return (
        np.asarray(table[COL_STAMP_SECONDS], dtype=np.int64) * 1_000_000_000
        + np.asarray(table[COL_STAMP_NANOS], dtype=np.int64)
    )


def ns_to_stamp(ns: int) -> tuple[int, int]:
    sec, nsec = divmod(int(ns), 1_000_000_000)
    return sec, nsec


# ---------------------------------------------------------------- packed small images
# The recorder's small-message layout (``ProjectWriter(pack_below=N)``, record/import
# ``--pack-below``, config ``pack_below``; default DEFAULT_PACK_BELOW = 256 KiB, 0 = off).
# SEEREP's one-group-per-message layout costs libhdf5 ~150-400 us per
# message (group + dataset + 10 attributes), far more than writing a 10 KiB payload. Images
# without labels whose payload is smaller than N bytes are therefore buffered and written many
# at a time into one packed store; larger images keep SEEREP's layout::
#
#     /sensorvault/packed/images/blob_000000  uint8[n], contiguous: one block of payloads,
#     /sensorvault/packed/images/blob_000001  back to back (~PACKED_BLOCK_BYTES each) ...
#     /sensorvault/packed/images/index        PACKED_IMAGE_DTYPE[m], chunked, extendible: one
#                                             row per image (its header and image fields, and
#                                             where its payload lies: block, offset, nbytes)
#     /sensorvault/packed/images/strings      str[k], chunked, extendible: the index's strings
#     /sensorvault/packed/images/superseded   UUID_DTYPE[j], chunked, extendible (optional):
#                                             packed images that got labels after their block
#                                             was written and now live in their SEEREP group
#                                             /images/<uuid> (readers skip their index rows)
#
# Labels need SEEREP's label datasets, so an image that gets labels (a detection arriving
# after its image) moves to a group: still pending, it leaves the buffer; already in a block,
# its payload is copied into the group and its uuid listed in ``superseded``.
# Packed images appear in the summary image table like any other, so the server indexes them
# unchanged; ``recorder.h5reader.ProjectReader`` reads both layouts (``read_image`` by uuid,
# ``scan_tables`` without a summary). SEEREP itself does not see packed images. Rows and
# payload reach the file at each flush (and whenever PACKED_BLOCK_BYTES are pending), in the
# same crash-safe way as everything else: after a crash the file holds the last flush.
GROUP_PACKED: Final = "sensorvault/packed"
PACKED_IMAGES: Final = "sensorvault/packed/images"
PACKED_BLOB_PREFIX: Final = "blob_"
PACKED_INDEX: Final = "index"
PACKED_INDEX_CHUNK: Final = 1024  # rows per chunk of ``index`` (and of ``strings``)
PACKED_BLOCK_BYTES: Final = 8 << 20  # pending payload bytes that trigger a block write
PACKED_SUPERSEDED: Final = "superseded"
# Images strictly smaller than this are packed by default; 256 KiB and up (VGA mono8
# 300 KiB, VGA rgb8 900 KiB, HD) keep their SEEREP group, so SEEREP itself reads them.
# 0 = every image gets its SEEREP group (sub-datasets exported for SEEREP use that).
DEFAULT_PACK_BELOW: Final = 256 * 1024

# Strings of the index (frame ids, encodings, intrinsics uuids, formats) are stored once each
# in the ``strings`` dataset (variable-length UTF-8, extendible); the index holds their
# positions there (codes). Writing a row of numbers is several times cheaper than converting
# variable-length strings per row.
PACKED_STRINGS: Final = "strings"
PACKED_IMAGE_DTYPE: Final = np.dtype(
    [
        (COL_UUID, UUID_DTYPE),
        (COL_BLOCK, np.uint32),  # payload in dataset packed_blob_name(block)
        (COL_OFFSET, np.uint64),  # byte offset inside that block
        (COL_NBYTES, np.uint64),
        (COL_STAMP_SECONDS, np.int64),
        (COL_STAMP_NANOS, np.int32),
        (COL_HEADER_SEQ, np.uint32),
        (COL_HEIGHT, np.uint32),
        (COL_WIDTH, np.uint32),
        (COL_STEP, np.uint32),
        (COL_IS_BIGENDIAN, np.bool_),
        (COL_FRAME_ID, np.uint32),  # codes: positions in the ``strings`` dataset
        (COL_ENCODING, np.uint32),
        (COL_CAMERA_INTRINSICS_UUID, np.uint32),
        (COL_FORMAT, np.uint32),
    ]
)
PACKED_STRING_FIELDS: Final = (COL_FRAME_ID, COL_ENCODING, COL_CAMERA_INTRINSICS_UUID, COL_FORMAT)


def packed_blob_name(block: int) -> str:
    """Name of packed payload block ``block`` inside a packed store group."""
    return f"{PACKED_BLOB_PREFIX}{int(block):06d}"
