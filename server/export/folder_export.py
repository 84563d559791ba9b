"""Sub-dataset as a folder of plain files, the shape ML tools ingest.

::

    PATH/labels.json                 one JSON object for the whole sub-dataset (see below)
    PATH/images/<uuid>.png           raw images: rgb8, bgr8, rgba8, bgra8, mono8, mono16/16UC1
                                     (16-bit PNG, e.g. depth in mm); pixels exactly as recorded
                                     (bgr reordered to rgb)
    PATH/images/<uuid>.jpg|.png|...  compressed images, bytes as recorded
    PATH/images/<uuid>.npy           other raw numeric encodings (32FC1, 16SC1, ...) as
                                     (height, width[, channels]) arrays
    PATH/pointclouds/<uuid>.npy      float32 (N, 3) x, y, z or (N, 4) x, y, z, intensity
                                     (float64 when a field is float64), N = height * width

``labels.json``::

    {"format": "sensorvault-subset/1",
     "projects": [{"uuid", "name", "frame_id"}, ...],
     "items": [{"uuid", "project", "type", "file", "stamp_ns", "frame_id", "width",
                "height", "encoding" (images) | "fields" (clouds),
                "pose": {"frame_id", "translation", "rotation" (x, y, z, w), "matrix" (4x4)}
                        or null (no tf at the stamp),
                "labels": [{"category", "name", "instance_uuid"?, "confidence"?}],
                "intrinsics": {"uuid", "frame_id", "width", "height", "distortion_model",
                               "distortion", "k" (3x3), "r", "p", "max_viewing_distance"}
                              or null}, ...],
     "count": N, "images": I, "pointclouds": P}

The pose maps the datum's frame into its project frame at its stamp, computed with the
server's tf rules (:class:`server.tf.TfTree`) from the samples the server sent. Items are
streamed into ``labels.json.part`` (renamed at the end), one at a time: memory stays bounded.
PATH must not exist or be an empty folder; a failed export removes what it wrote.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Final, TextIO

import numpy as np

from recorder import layout
from recorder.model import CameraIntrinsics, Image, PointCloud
from server.errors import MissingTransform
from server.export import png
from server.export.plan import ExportItem, ExportProject, compressed_extension, labels_json
from server.tf import TfTree
from server.vault import matrix_to_quaternion

LABELS_FILE: Final = "labels.json"
IMAGES_DIR: Final = "images"
POINTCLOUDS_DIR: Final = "pointclouds"
FORMAT_TAG: Final = "sensorvault-subset/1"
_CV_TYPE: Final = re.compile(r"^(8|16|32|64)([USF])C(\d+)$")


def numeric_dtype(encoding: str) -> tuple[np.dtype, int] | None:
    """(dtype, channels) of an OpenCV-style encoding such as ``32FC1``; None otherwise."""
    m = _CV_TYPE.match(encoding.strip().upper())
    if m is None:
        return None
    bits, kind, ch = int(m.group(1)), m.group(2), int(m.group(3))
    code = {"U": "u", "S": "i", "F": "f"}[kind]
    if code == "f" and bits < 32:
        return None
    return np.dtype(f"{code}{bits // 8}"), ch


def cloud_array(pc: PointCloud) -> np.ndarray:
    """(N, 3|4) x, y, z(, intensity) of a PointCloud2 blob (float32, or float64 if a field
    is)."""
    by_name = {f.name: f for f in pc.fields}
    names: list[str] = [n for n in ("x", "y", "z") if n in by_name]
    if len(names) != 3:
        raise ValueError(f"point cloud {pc.uuid} has no x, y, z fields")
    if "intensity" in by_name:
        names.append("intensity")
    big = bool(pc.is_bigendian)
    formats = []
    for n in names:
        base = layout.POINTFIELD_DTYPES.get(by_name[n].datatype)
        if base is None or by_name[n].offset + base.itemsize > pc.point_step:
            raise ValueError(f"point cloud {pc.uuid}: field {n!r} is not readable")
        formats.append(base.newbyteorder(">") if big else base.newbyteorder("<"))
    dtype = np.dtype({"names": names, "formats": formats,
                      "offsets": [by_name[n].offset for n in names], "itemsize": pc.point_step})
    data = pc.data
    buf = np.frombuffer(data, np.uint8) if not isinstance(data, np.ndarray) else data
    buf = buf.reshape(-1).view(np.uint8)
    h, w = int(pc.height), int(pc.width)
    row = w * pc.point_step
    stride = pc.row_step if h > 1 else row
    if h * w == 0:
        view = np.zeros((0,), dtype=dtype)
    else:
        if buf.size < (h - 1) * stride + row:
            raise ValueError(f"point cloud {pc.uuid}: data shorter than {w}x{h} points")
        view = np.ndarray(shape=(h, w), dtype=dtype, buffer=buf, strides=(stride, pc.point_step))
        view = view.reshape(-1) if h == 1 else view.reshape(h * w)
    out_t = np.float64 if any(f.itemsize == 8 and f.kind == "f" for f in formats) else np.float32
    return np.stack([view[n].astype(out_t) for n in names], axis=1)


def _intrinsics_json(ci: CameraIntrinsics | None) -> dict[str, Any] | None:
    if ci is None:
        return None
    k = np.asarray(ci.k, dtype=np.float64).reshape(-1)
    return {
        "uuid": ci.uuid,
        "frame_id": ci.header.frame_id,
        "width": int(ci.width),
        "height": int(ci.height),
        "distortion_model": ci.distortion_model,
        "distortion": np.asarray(ci.distortion, dtype=np.float64).reshape(-1).tolist(),
        "k": k.reshape(3, 3).tolist() if k.size == 9 else k.tolist(),
        "r": np.asarray(ci.r, dtype=np.float64).reshape(-1).tolist(),
        "p": np.asarray(ci.p, dtype=np.float64).reshape(-1).tolist(),
        "max_viewing_distance": float(ci.max_viewing_distance),
    }


class FolderExport:
    """Writes the folder ``path`` (absent or empty)."""

    def __init__(self, path: Path, *, png_level: int = 6) -> None:
        self.path = Path(path)
        self._level = png_level
        self._trees: dict[str, TfTree] = {}
        self._frames: dict[str, str] = {}
        self._made: list[Path] = []
        self._fh: TextIO | None = None
        self._tmp = self.path / (LABELS_FILE + ".part")
        self._counts = {"count": 0, "images": 0, "pointclouds": 0}
        self._bytes = 0
        self._files_bytes = 0

    def _mkdir(self, p: Path) -> None:
        if not p.exists():
            p.mkdir(parents=True)
            self._made.append(p)

    def begin(self, projects: Sequence[ExportProject]) -> None:
        if self.path.exists() and (not self.path.is_dir() or any(self.path.iterdir())):
            raise FileExistsError(f"{self.path} exists and is not an empty folder")
        self._mkdir(self.path)
        self._mkdir(self.path / IMAGES_DIR)
        self._mkdir(self.path / POINTCLOUDS_DIR)
        for p in projects:
            self._trees[p.uuid] = TfTree(p.tf, p.frame_id)
            self._frames[p.uuid] = layout.normalize_frame(p.frame_id)
        self._fh = open(self._tmp, "x", encoding="utf-8")  # noqa: SIM115 - closed in close()
        head = {
            "format": FORMAT_TAG,
            "projects": [{"uuid": p.uuid, "name": p.name, "frame_id": p.frame_id}
                         for p in projects],
        }
        text = json.dumps(head, indent=1)
        self._fh.write(text[: text.rindex("}")].rstrip() + ',\n "items": [')

    def _pose(self, item: ExportItem) -> dict[str, Any] | None:
        tree = self._trees.get(item.project)
        if tree is None:
            return None
        target = self._frames[item.project]
        try:
            m = tree.lookup(target, layout.normalize_frame(item.frame_id), item.stamp_ns)
        except MissingTransform:
            return None
        x, y, z, w = matrix_to_quaternion(m)
        return {
            "frame_id": target,
            "translation": [float(v) for v in m[:3, 3]],
            "rotation": [x, y, z, w],
            "matrix": np.asarray(m, dtype=np.float64).tolist(),
        }

    def _write_image(self, img: Image) -> tuple[str, dict[str, Any]]:
        extra: dict[str, Any] = {"width": int(img.width), "height": int(img.height),
                                 "encoding": img.encoding}
        if img.compressed_format:
            extra["format"] = img.compressed_format
            rel = f"{IMAGES_DIR}/{img.uuid}{compressed_extension(img.compressed_format)}"
            data = img.data
            blob = data.tobytes() if isinstance(data, np.ndarray) else bytes(data)
            with open(self.path / rel, "xb") as fh:
                fh.write(blob)
            self._files_bytes += len(blob)
            return rel, extra
        if png.supported(img.encoding):
            rel = f"{IMAGES_DIR}/{img.uuid}.png"
            with open(self.path / rel, "xb") as fh:
                self._files_bytes += png.write_ros_png(
                    fh, img.data, encoding=img.encoding, height=img.height, width=img.width,
                    step=img.step, is_bigendian=bool(img.is_bigendian), level=self._level,
                )
            return rel, extra
        spec = numeric_dtype(img.encoding)
        data = img.data
        buf = np.frombuffer(data, np.uint8) if not isinstance(data, np.ndarray) else data
        buf = buf.reshape(-1).view(np.uint8)
        if spec is not None:
            dt, ch = spec
            dt = dt.newbyteorder(">" if img.is_bigendian else "<")
            row = img.width * ch * dt.itemsize
            if img.step >= row and buf.size >= (img.height - 1) * img.step + row > 0:
                rows = np.lib.stride_tricks.as_strided(
                    buf, shape=(img.height, row), strides=(img.step, 1), writeable=False
                )
                arr = np.ascontiguousarray(rows).view(dt).reshape(img.height, img.width, ch)
                arr = arr.astype(dt.newbyteorder("="))
                rel = f"{IMAGES_DIR}/{img.uuid}.npy"
                np.save(self.path / rel, arr[:, :, 0] if ch == 1 else arr)
                self._files_bytes += (self.path / rel).stat().st_size
                return rel, extra
        rel = f"{IMAGES_DIR}/{img.uuid}.raw"  # unknown encoding: the bytes as recorded
        with open(self.path / rel, "xb") as fh:
            fh.write(buf.tobytes())
        extra["step"] = int(img.step)
        self._files_bytes += int(buf.size)
        return rel, extra

    def write(self, item: ExportItem) -> None:
        fh = self._fh
        if fh is None:
            raise RuntimeError("begin() first")
        payload = item.payload
        if isinstance(payload, Image):
            rel, extra = self._write_image(payload)
            self._counts["images"] += 1
        else:
            rel = f"{POINTCLOUDS_DIR}/{payload.uuid}.npy"
            arr = cloud_array(payload)
            np.save(self.path / rel, arr)
            self._files_bytes += (self.path / rel).stat().st_size
            extra = {"width": int(payload.width), "height": int(payload.height),
                     "fields": ["x", "y", "z", "intensity"][: arr.shape[1]]}
            self._counts["pointclouds"] += 1
        entry: dict[str, Any] = {
            "uuid": item.uuid,
            "project": item.project,
            "type": item.kind,
            "file": rel,
            "stamp_ns": int(item.stamp_ns),
            "frame_id": item.frame_id,
            **extra,
            "pose": self._pose(item),
            "labels": labels_json(item.labels),
            "intrinsics": _intrinsics_json(item.intrinsics),
        }
        fh.write(("\n  " if self._counts["count"] == 0 else ",\n  ") + json.dumps(entry))
        self._counts["count"] += 1
        self._bytes += item.nbytes

    def close(self) -> dict[str, object]:
        if self._fh is not None:
            c = self._counts
            self._fh.write(
                f"\n ],\n \"count\": {c['count']},\n \"images\": {c['images']},\n"
                f" \"pointclouds\": {c['pointclouds']}\n}}\n"
            )
            self._fh.flush()
            os.fsync(self._fh.fileno())
            self._fh.close()
            self._fh = None
            os.link(self._tmp, self.path / LABELS_FILE)
            self._tmp.unlink()
        return {
            "path": str(self.path),
            "labels_json": str(self.path / LABELS_FILE),
            **self._counts,
            "payload_bytes": self._bytes,
            "file_bytes": self._files_bytes,
        }

    def abort(self) -> None:
        if self._fh is not None:
            with contextlib.suppress(Exception):
                self._fh.close()
            self._fh = None
        with contextlib.suppress(OSError):
            self._tmp.unlink()
        for p in reversed(self._made):  # only what this export created
            shutil.rmtree(p, ignore_errors=True)
