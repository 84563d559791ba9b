"""Domain records the recorder writes and the reader returns.

Plain dataclasses, independent of ROS message classes, HDF5 and the wire. Converters
(``recorder.convert``) build them from ROS messages; ``recorder.h5writer`` stores them;
``recorder.h5reader`` returns them; the server indexes them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass(frozen=True, slots=True)
class Header:
    stamp_ns: int  # nanoseconds since the epoch (header stamp, not receive time)
    frame_id: str  # normalized: no leading '/'
    seq: int = 0  # ROS 1 header seq, 0 for ROS 2

    @property
    def stamp_seconds(self) -> int:
        return self.stamp_ns // 1_000_000_000

    @property
    def stamp_nanos(self) -> int:
        return self.stamp_ns % 1_000_000_000


@dataclass(frozen=True, slots=True)
class Label:
    category: str  # sanitized with layout.label_category_name
    name: str
    instance_uuid: str = ""  # canonical UUID or ""
    confidence: float = float("nan")
    id_datumaro: int = -1
    instance_id_datumaro: int = -1


@dataclass(slots=True)
class CameraIntrinsics:
    uuid: str
    header: Header
    height: int
    width: int
    distortion_model: str
    distortion: np.ndarray  # float64[]
    k: np.ndarray  # float64[9], row-major
    r: np.ndarray  # float64[9] (or empty)
    p: np.ndarray  # float64[12] (or empty)
    binning_x: int = 0
    binning_y: int = 0
    roi_x_offset: int = 0
    roi_y_offset: int = 0
    roi_height: int = 0
    roi_width: int = 0
    roi_do_rectify: bool = False
    max_viewing_distance: float = 10.0
    estimated: bool = False  # a guess, not a calibration (layout.ATTR_INTRINSICS_ESTIMATED)

    def content_key(self) -> tuple[object, ...]:
        """Identity used to deduplicate identical CameraInfo messages (stamp excluded)."""
        return (
            self.header.frame_id,
            self.height,
            self.width,
            self.distortion_model,
            tuple(np.asarray(self.distortion, dtype=np.float64).tolist()),
            tuple(np.asarray(self.k, dtype=np.float64).tolist()),
            tuple(np.asarray(self.r, dtype=np.float64).tolist()),
            tuple(np.asarray(self.p, dtype=np.float64).tolist()),
            self.binning_x,
            self.binning_y,
            self.roi_x_offset,
            self.roi_y_offset,
            self.roi_height,
            self.roi_width,
            self.roi_do_rectify,
            float(self.max_viewing_distance),
        )


@dataclass(slots=True)
class Image:
    uuid: str
    header: Header
    height: int
    width: int
    encoding: str
    is_bigendian: bool
    step: int
    data: np.ndarray | bytes | memoryview  # uint8 buffer, height*step bytes (or compressed)
    camera_intrinsics_uuid: str = ""
    compressed_format: str = ""  # non-empty for sensor_msgs/CompressedImage
    labels: list[Label] = field(default_factory=list)


@dataclass(frozen=True, slots=True)
class PointField:
    name: str
    offset: int
    datatype: int  # ROS PointField code 1..8
    count: int


@dataclass(slots=True)
class PointCloud:
    uuid: str
    header: Header
    height: int
    width: int
    fields: list[PointField]
    is_bigendian: bool
    point_step: int
    row_step: int
    data: np.ndarray | bytes | memoryview  # uint8 buffer, the raw PointCloud2 data blob
    is_dense: bool
    boundingbox: np.ndarray  # float32[6]: min x,y,z, max x,y,z of finite points, own frame
    labels: list[Label] = field(default_factory=list)


@dataclass(frozen=True, slots=True)
class Transform:
    stamp_ns: int
    parent: str  # normalized frame ids
    child: str
    translation: tuple[float, float, float]
    rotation: tuple[float, float, float, float]  # x, y, z, w
    static: bool = False


@dataclass(slots=True)
class ProjectInfo:
    uuid: str
    name: str
    frame_id: str
    version: str = ""
    mission: str = ""
    part: int = 0
    stats: dict[str, dict[str, int]] = field(default_factory=dict)
    closed_cleanly: bool = False


@dataclass(slots=True)
class TransformSeries:
    """All samples of one (parent, child) pair, sorted by stamp, as the reader returns them."""

    parent: str
    child: str
    static: bool
    stamps_ns: np.ndarray  # int64[N]
    translations: np.ndarray  # float64[N, 3]
    rotations: np.ndarray  # float64[N, 4] x, y, z, w


@dataclass(slots=True)
class Summary:
    """Everything the server needs to index one project, as a few numpy tables.

    ``images``, ``pointclouds``, ``intrinsics`` and ``labels`` are structured arrays with the
    dtypes ``layout.SUMMARY_IMAGE_DTYPE``, ``SUMMARY_POINTCLOUD_DTYPE``,
    ``SUMMARY_INTRINSICS_DTYPE`` and ``SUMMARY_LABEL_DTYPE``. The reader fills them from the
    recorder's summary group when present, else by scanning the groups (SEEREP files).
    """

    info: ProjectInfo
    images: np.ndarray
    pointclouds: np.ndarray
    intrinsics: np.ndarray
    labels: np.ndarray
    transforms: list[TransformSeries]
    from_summary_tables: bool
    # Codes of string columns as read from a dictionary-coded summary ("<table>.<column>"
    # -> recorder.summary_codec.Coded); they describe the tables' rows exactly as read, so
    # whoever replaces a table must drop its entries. Empty: factorize the strings. From
    # ``ProjectReader.index_tables(with_strings=False)`` the string columns of such tables
    # hold these codes (layout.summary_disk_dtype) instead of strings.
    coded: dict[str, Any] = field(default_factory=dict)
