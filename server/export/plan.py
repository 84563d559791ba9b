"""Which tf samples a sub-dataset needs, and other pure planning of an export.

A datum at stamp ``s`` in frame ``f`` is placed in the project frame by the chain of tf edges
from ``f`` to the project frame (:meth:`server.tf.TfTree.chain`). :class:`SampleSelection`
collects, per edge, the samples that reproduce the server's lookups exactly:

* a static edge: all its samples (the last one counts, see :mod:`server.tf`);
* a dynamic edge at a stamp ``s`` inside its range: the two samples the interpolation of
  :class:`~server.tf.TfTree` uses (``j = clip(searchsorted(stamps, s, 'right') - 1, 0,
  n - 2)`` and ``j + 1``), so a project holding just these samples interpolates the same two
  samples with the same fraction; outside its range: nothing (the datum has no tf there
  either);
* a dynamic edge over a window ``[lo, hi]``: every sample inside it plus those bracketing
  its ends.

Pure: numpy and :mod:`recorder.model` only; no files, no gRPC.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Final, Protocol

import numpy as np

from recorder import layout
from recorder.model import CameraIntrinsics, Image, Label, PointCloud, TransformSeries
from server.tf import TfTree

DEFAULT_SAMPLES_PER_MESSAGE: Final = 32_768

FORMAT_H5: Final = "h5"
FORMAT_MCAP: Final = "mcap"
FORMAT_FOLDER: Final = "folder"
FORMATS: Final = (FORMAT_H5, FORMAT_MCAP, FORMAT_FOLDER)

_EdgeKey = tuple[str, str, bool]


def bracket_indices(stamps: np.ndarray, at: np.ndarray) -> np.ndarray:
    """Sorted distinct sample indices a dynamic edge with sorted ``stamps`` interpolates
    for the stamps ``at`` (stamps outside ``[stamps[0], stamps[-1]]`` need none)."""
    st = np.asarray(stamps, dtype=np.int64).reshape(-1)
    q = np.asarray(at, dtype=np.int64).reshape(-1)
    n = st.size
    if n == 0 or q.size == 0:
        return np.zeros(0, dtype=np.int64)
    q = q[(q >= st[0]) & (q <= st[-1])]
    if q.size == 0:
        return np.zeros(0, dtype=np.int64)
    if n == 1:
        return np.zeros(1, dtype=np.int64)
    j = np.clip(np.searchsorted(st, q, side="right") - 1, 0, n - 2)
    return np.unique(np.concatenate([j, j + 1])).astype(np.int64)


def window_indices(stamps: np.ndarray, lo: int | None, hi: int | None) -> np.ndarray:
    """Sample indices of a dynamic edge that serve every lookup in ``[lo, hi]`` (None =
    unbounded): the samples inside plus the ones bracketing both ends."""
    st = np.asarray(stamps, dtype=np.int64).reshape(-1)
    n = st.size
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    lo_v = int(st[0]) if lo is None else max(int(lo), int(st[0]))
    hi_v = int(st[-1]) if hi is None else min(int(hi), int(st[-1]))
    if lo_v > hi_v:
        return np.zeros(0, dtype=np.int64)
    if n == 1:
        return np.zeros(1, dtype=np.int64)
    a = int(np.clip(np.searchsorted(st, lo_v, side="right") - 1, 0, n - 2))
    b = int(np.clip(np.searchsorted(st, hi_v, side="right") - 1, 0, n - 2)) + 1
    return np.arange(a, b + 1, dtype=np.int64)


def take(series: TransformSeries, idx: np.ndarray) -> TransformSeries:
    """The samples ``idx`` of a series (a copy)."""
    return TransformSeries(
        parent=series.parent,
        child=series.child,
        static=series.static,
        stamps_ns=np.asarray(series.stamps_ns, dtype=np.int64)[idx],
        translations=np.asarray(series.translations, dtype=np.float64).reshape(-1, 3)[idx],
        rotations=np.asarray(series.rotations, dtype=np.float64).reshape(-1, 4)[idx],
    )


class SampleSelection:
    """Accumulates the samples needed per edge; :meth:`result` gives them as series."""

    def __init__(self) -> None:
        self._edges: dict[_EdgeKey, TransformSeries] = {}
        self._parts: dict[_EdgeKey, list[np.ndarray]] = {}

    def _add(self, edge: TransformSeries, idx: np.ndarray) -> None:
        key = (edge.parent, edge.child, edge.static)
        self._edges.setdefault(key, edge)
        self._parts.setdefault(key, []).append(np.asarray(idx, dtype=np.int64))

    def add_stamps(self, chain: Iterable[TransformSeries], stamps_ns: np.ndarray) -> None:
        """Samples placing data at ``stamps_ns`` through ``chain``."""
        at = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
        for edge in chain:
            n = len(edge.stamps_ns)
            if edge.static:
                self._add(edge, np.arange(n, dtype=np.int64))
            else:
                self._add(edge, bracket_indices(edge.stamps_ns, at))

    def add_window(
        self, chain: Iterable[TransformSeries], lo: int | None = None, hi: int | None = None
    ) -> None:
        """Samples serving every lookup through ``chain`` in ``[lo, hi]`` (None = open)."""
        for edge in chain:
            n = len(edge.stamps_ns)
            if edge.static:
                self._add(edge, np.arange(n, dtype=np.int64))
            else:
                self._add(edge, window_indices(edge.stamps_ns, lo, hi))

    def result(self) -> list[TransformSeries]:
        """One series per edge with at least one needed sample, sorted by (parent, child)."""
        out = []
        for key in sorted(self._edges):
            idx = np.unique(np.concatenate(self._parts[key]))
            if idx.size:
                out.append(take(self._edges[key], idx))
        return out


def place_data(
    tree: TfTree,
    placements: Iterable[tuple[str, int]],
    sel: SampleSelection | None = None,
) -> SampleSelection:
    """Add the samples placing every ``(frame_id, stamp_ns)`` in ``tree``'s project frame."""
    sel = SampleSelection() if sel is None else sel
    by_frame: dict[str, list[int]] = {}
    for frame, stamp in placements:
        by_frame.setdefault(layout.normalize_frame(frame), []).append(int(stamp))
    for frame in sorted(by_frame):
        chain = tree.chain(frame)
        if chain:
            sel.add_stamps(chain, np.asarray(by_frame[frame], dtype=np.int64))
    return sel


def place_frames(
    tree: TfTree,
    frames: Iterable[str],
    lo: int | None = None,
    hi: int | None = None,
    sel: SampleSelection | None = None,
) -> SampleSelection:
    """Add the samples placing ``frames`` in the project frame over ``[lo, hi]``."""
    sel = SampleSelection() if sel is None else sel
    for frame in sorted({layout.normalize_frame(f) for f in frames}):
        chain = tree.chain(frame)
        if chain:
            sel.add_window(chain, lo, hi)
    return sel


def all_edges(
    tree: TfTree,
    lo: int | None = None,
    hi: int | None = None,
    sel: SampleSelection | None = None,
) -> SampleSelection:
    """Add every edge of ``tree`` with its samples serving lookups in ``[lo, hi]``."""
    sel = SampleSelection() if sel is None else sel
    sel.add_window(tree.edges(), lo, hi)
    return sel


def merge_series(parts: Iterable[TransformSeries]) -> list[TransformSeries]:
    """Join the pieces of the same edge (as a stream delivers them) into one series each."""
    groups: dict[_EdgeKey, list[TransformSeries]] = {}
    for s in parts:
        groups.setdefault((s.parent, s.child, s.static), []).append(s)
    out = []
    for (parent, child, static), group in sorted(groups.items()):
        stamps = np.concatenate([np.asarray(g.stamps_ns, dtype=np.int64) for g in group])
        order = np.argsort(stamps, kind="stable")
        out.append(
            TransformSeries(
                parent=parent,
                child=child,
                static=static,
                stamps_ns=stamps[order],
                translations=np.concatenate(
                    [np.asarray(g.translations, np.float64).reshape(-1, 3) for g in group]
                )[order],
                rotations=np.concatenate(
                    [np.asarray(g.rotations, np.float64).reshape(-1, 4) for g in group]
                )[order],
            )
        )
    return out


def split_series(
    series: Iterable[TransformSeries], max_samples: int = DEFAULT_SAMPLES_PER_MESSAGE
) -> Iterator[TransformSeries]:
    """Pieces of at most ``max_samples`` samples, in order (for bounded wire messages)."""
    step = max(1, int(max_samples))
    for s in series:
        n = len(s.stamps_ns)
        for a in range(0, max(n, 1), step):
            yield take(s, np.arange(a, min(n, a + step), dtype=np.int64))


def tf_sample_count(series: Iterable[TransformSeries]) -> int:
    return sum(len(s.stamps_ns) for s in series)


# ------------------------------------------------------------------ output paths
def resolve_format(out: str, fmt: str | None) -> str:
    """The export format of ``--out PATH [--format F]``; ValueError when it cannot be told.

    ``PATH.h5`` -> h5, ``PATH.mcap`` -> mcap, ``PATH/`` -> folder; ``--format`` wins.
    """
    if fmt is not None:
        if fmt not in FORMATS:
            raise ValueError(f"unknown export format {fmt!r} (one of {', '.join(FORMATS)})")
        return fmt
    if out.endswith(("/", "\\")):
        return FORMAT_FOLDER
    suffix = Path(out).suffix.lower()
    if suffix == layout.FILE_SUFFIX:
        return FORMAT_H5
    if suffix == ".mcap":
        return FORMAT_MCAP
    raise ValueError(
        f"cannot tell the export format of {out!r}: end it with .h5, .mcap or /, "
        f"or give --format h5|mcap|folder"
    )


def h5_target(out: str, new_uuid: str) -> tuple[Path, str]:
    """Where an h5 export goes and its project uuid.

    ``DIR/`` (or an existing folder) -> ``DIR/<new_uuid>.h5``; ``NAME.h5`` whose stem is a
    UUID -> that file, that uuid; any other ``PATH`` -> exactly ``PATH`` with ``new_uuid``
    (a server loads it once it is copied to ``<uuid>.h5``).
    """
    path = Path(out)
    if out.endswith(("/", "\\")) or path.is_dir():
        return path / layout.file_name(new_uuid), layout.canonical_uuid(new_uuid)
    stem_uuid = layout.project_uuid_from_filename(path.name)
    if stem_uuid is not None:
        return path, stem_uuid
    return path, layout.canonical_uuid(new_uuid)


_IMAGE_EXT: Final = {"jpeg": ".jpg", "jpg": ".jpg", "png": ".png", "tiff": ".tiff", "webp": ".webp"}


def compressed_extension(fmt: str) -> str:
    """File extension of a CompressedImage ``format`` ("jpeg", "rgb8; png compressed", ...)."""
    text = fmt.lower()
    for key, ext in _IMAGE_EXT.items():
        if key in text:
            return ext
    return ".bin"


# ------------------------------------------------------------------ what the writers get
@dataclass(slots=True)
class ExportProject:
    """A source project of an export: identity and the tf samples placing its data."""

    uuid: str
    name: str
    frame_id: str
    tf: list[TransformSeries] = field(default_factory=list)


@dataclass(slots=True)
class ExportItem:
    """One matched datum with its payload (and, for images, the intrinsics it references)."""

    project: str
    payload: Image | PointCloud
    intrinsics: CameraIntrinsics | None = None

    @property
    def kind(self) -> str:
        return "image" if isinstance(self.payload, Image) else "pointcloud"

    @property
    def uuid(self) -> str:
        return self.payload.uuid

    @property
    def stamp_ns(self) -> int:
        return self.payload.header.stamp_ns

    @property
    def frame_id(self) -> str:
        return self.payload.header.frame_id

    @property
    def labels(self) -> list[Label]:
        return self.payload.labels

    @property
    def nbytes(self) -> int:
        data = self.payload.data
        return int(data.nbytes) if isinstance(data, np.ndarray) else memoryview(data).nbytes


class ExportWriter(Protocol):
    """What the runner drives: ``begin`` once, ``write`` per item, then ``close`` (or
    ``abort`` after a failure, which removes what was written)."""

    def begin(self, projects: Sequence[ExportProject]) -> None: ...

    def write(self, item: ExportItem) -> None: ...

    def close(self) -> dict[str, object]: ...

    def abort(self) -> None: ...


def labels_json(labels: Iterable[Label]) -> list[dict[str, object]]:
    out: list[dict[str, object]] = []
    for lb in labels:
        item: dict[str, object] = {"category": lb.category, "name": lb.name}
        if lb.instance_uuid:
            item["instance_uuid"] = lb.instance_uuid
        if not math.isnan(lb.confidence):
            item["confidence"] = round(float(lb.confidence), 6)
        out.append(item)
    return out


def safe_topic_part(frame: str) -> str:
    """A frame id usable inside a ROS topic name (``[A-Za-z0-9_/]``, no empty tokens)."""
    cleaned = re.sub(r"[^A-Za-z0-9_/]", "_", frame.strip("/"))
    parts = [p if not p[0].isdigit() else f"_{p}" for p in cleaned.split("/") if p]
    return "/".join(parts) or "unknown"
