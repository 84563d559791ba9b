"""Sub-dataset as a new project file in the same layout (via recorder.h5writer.ProjectWriter).

The file holds the matched images and point clouds (same uuids, payloads, labels), the
camera intrinsics they reference (each once), and the tf samples that place them
(:mod:`server.export.plan`), so a server loading it answers every query for these data as
the source project does. Data and tf rows are flushed every :data:`FLUSH_EVERY` items, which
keeps the writer's metadata cache (and so memory) bounded.

Only the fields the query API carries survive: label ``id_datumaro`` values and the
intrinsics' binning, region of interest and own stamp are not on the wire (the intrinsics
get the stamp of the first image that references them).
"""

from __future__ import annotations

import contextlib
from collections.abc import Sequence
from pathlib import Path
from typing import Final

from recorder.h5writer import ProjectWriter
from recorder.model import CameraIntrinsics, Header, Image, PointCloud, Transform
from server.export.plan import ExportItem, ExportProject

FLUSH_EVERY: Final = 256
TF_FLUSH_EVERY: Final = 20_000


class H5Export:
    """Writes ``path`` as project ``project_uuid``; the file must not exist."""

    def __init__(self, path: Path, project_uuid: str) -> None:
        self.path = Path(path)
        self.project_uuid = project_uuid
        self._writer: ProjectWriter | None = None
        self._intrinsics: set[str] = set()
        self._since_flush = 0
        self._counts = {"images": 0, "pointclouds": 0, "intrinsics": 0, "tf_samples": 0}
        self._bytes = 0
        self._created = False  # only a file this export created is ever removed

    def begin(self, projects: Sequence[ExportProject]) -> None:
        if len(projects) != 1:
            raise ValueError("an h5 sub-dataset holds data of exactly one project")
        src = projects[0]
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._writer = ProjectWriter(
            self.path,
            project_uuid=self.project_uuid,
            name=f"{src.name or 'project'} (sub-dataset of {src.uuid})",
            frame_id=src.frame_id,
            pack_below=0,  # pure SEEREP layout: a stock SEEREP loads the sub-dataset
        )
        self._created = True
        rows = 0
        for series in src.tf:
            for i in range(len(series.stamps_ns)):
                t = series.translations[i]
                q = series.rotations[i]
                self._writer.write_transform(
                    Transform(
                        stamp_ns=int(series.stamps_ns[i]),
                        parent=series.parent,
                        child=series.child,
                        translation=(float(t[0]), float(t[1]), float(t[2])),
                        rotation=(float(q[0]), float(q[1]), float(q[2]), float(q[3])),
                        static=series.static,
                    )
                )
                rows += 1
                if rows % TF_FLUSH_EVERY == 0:
                    self._writer.flush()
        self._counts["tf_samples"] = rows
        self._writer.flush()

    def write(self, item: ExportItem) -> None:
        w = self._writer
        if w is None:
            raise RuntimeError("begin() first")
        payload = item.payload
        if isinstance(payload, Image):
            ci = item.intrinsics
            if ci is not None and ci.uuid and ci.uuid not in self._intrinsics:
                w.write_intrinsics(_stamped(ci, payload.header))
                self._intrinsics.add(ci.uuid)
                self._counts["intrinsics"] += 1
            w.write_image(payload)
            self._counts["images"] += 1
        elif isinstance(payload, PointCloud):
            w.write_pointcloud(payload)
            self._counts["pointclouds"] += 1
        self._bytes += item.nbytes
        self._since_flush += 1
        if self._since_flush >= FLUSH_EVERY:
            w.flush()
            self._since_flush = 0

    def close(self) -> dict[str, object]:
        if self._writer is not None:
            self._writer.close(stats={"export": dict(self._counts)})
        return {
            "path": str(self.path),
            "project_uuid": self.project_uuid,
            **self._counts,
            "payload_bytes": self._bytes,
            "file_bytes": self.path.stat().st_size if self.path.exists() else 0,
        }

    def abort(self) -> None:
        if self._writer is not None:
            with contextlib.suppress(Exception):
                self._writer.close()
        if self._created:
            with contextlib.suppress(OSError):
                self.path.unlink()


def _stamped(ci: CameraIntrinsics, header: Header) -> CameraIntrinsics:
    if ci.header.stamp_ns:
        return ci
    ci.header = Header(stamp_ns=header.stamp_ns, frame_id=ci.header.frame_id or header.frame_id)
    return ci
