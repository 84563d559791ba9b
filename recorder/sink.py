"""Where the router puts records: the interface the HDF5 project writer implements."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Final, Protocol

from recorder.model import CameraIntrinsics, Image, Label, PointCloud, Transform

# ``kind`` of :meth:`Sink.add_labels` (the same strings as recorder.h5writer's KIND_*).
KIND_IMAGE: Final = "image"
KIND_POINTCLOUD: Final = "pointcloud"


class Sink(Protocol):
    """Receives finished records in the order they must be stored.

    Intrinsics referenced by an image are always written before the image. Labels of an
    image or cloud come either inside the record (``labels``) or later via
    :meth:`add_labels` for a datum already written.
    """

    def write_intrinsics(self, ci: CameraIntrinsics) -> None: ...

    def write_image(self, img: Image) -> None: ...

    def write_pointcloud(self, pc: PointCloud) -> None: ...

    def write_transform(self, tf: Transform) -> None: ...

    def add_labels(self, data_uuid: str, kind: str, labels: Sequence[Label]) -> None:
        """Append labels to an image (``kind`` = KIND_IMAGE) or cloud (KIND_POINTCLOUD)."""
        ...
