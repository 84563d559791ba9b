"""The server's domain service: the loaded projects, their indices and their files.

:class:`Vault` knows nothing of gRPC. It answers queries from the in-memory indices
(:class:`server.index.Catalog`), loads payloads and camera intrinsics from the project files
on demand, writes labels into a project's HDF5 label datasets and updates its index at once.

Path safety: a project is named only by a canonical UUID (``recorder.layout.canonical_uuid``);
its file is the one the loader found directly inside the data folder, re-resolved (symlinks
followed) and checked to lie inside the folder every time it is opened. No request string is
ever used to build a path.

Threading: index reads and updates run under one lock; every h5py call runs under
``recorder.h5lock.H5_LOCK``. Methods may be called from any thread; all but
:meth:`Vault.select_within` (which declines instead of waiting) may wait for the lock.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from recorder import layout
from recorder.h5lock import H5_LOCK
from recorder.model import CameraIntrinsics, Image, Label, PointCloud, TransformSeries
from server.errors import InvalidArgument, NotFound, ResourceExhausted
from server.index import Catalog, DatumRecord, WorkBound
from server.loader import LoadedProject, LoadReport, inside, load_directory, load_project
from server.query import DataKind, Query

MIB = 1 << 20
DEFAULT_MAX_MESSAGE_BYTES = 64 * MIB
MESSAGE_OVERHEAD_BYTES = 64 * 1024  # room for a result's metadata beside its payload


@dataclass(frozen=True, slots=True)
class ProjectStats:
    uuid: str
    name: str
    frame_id: str
    image_count: int
    pointcloud_count: int
    time_range: tuple[int, int] | None  # first and last stamp (ns), None without data
    bbox: np.ndarray | None  # float64[6] min xyz, max xyz of all extents, None without any
    categories: dict[str, list[str]]
    missing_tf_count: int
    from_summary_tables: bool
    file_name: str


@dataclass(slots=True)
class QueryResult:
    record: DatumRecord
    payload: Image | PointCloud | None = None
    intrinsics: CameraIntrinsics | None = None


@dataclass(frozen=True, slots=True)
class NewLabel:
    name: str
    instance_uuid: str = ""
    confidence: float = float("nan")


@dataclass(frozen=True, slots=True)
class LabelOutcome:
    project: str
    data_uuid: str
    kind: DataKind
    labels: list[Label] = field(default_factory=list)


@dataclass(frozen=True, slots=True)
class TransformResult:
    matrix: np.ndarray  # 4x4, maps source-frame points into the target frame
    translation: tuple[float, float, float]
    rotation: tuple[float, float, float, float]  # x, y, z, w


def project_uuid(value: str, what: str = "project") -> str:
    """The canonical form of a project (or data) uuid; InvalidArgument when not a UUID."""
    try:
        return layout.canonical_uuid(value)
    except (ValueError, TypeError, AttributeError) as err:
        raise InvalidArgument(f"{what} id {value!r} is not a UUID") from err


def matrix_to_quaternion(m: np.ndarray) -> tuple[float, float, float, float]:
    """Unit quaternion (x, y, z, w) of the rotation part of a 4x4 (or 3x3) matrix."""
    r = np.asarray(m, dtype=np.float64)[:3, :3]
    tr = float(np.trace(r))
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        w, x = 0.25 * s, (r[2, 1] - r[1, 2]) / s
        y, z = (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = math.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2]) * 2
        w, x = (r[2, 1] - r[1, 2]) / s, 0.25 * s
        y, z = (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s
    elif r[1, 1] > r[2, 2]:
        s = math.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2]) * 2
        w, x = (r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s
        y, z = 0.25 * s, (r[1, 2] + r[2, 1]) / s
    else:
        s = math.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1]) * 2
        w, x = (r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s
        y, z = (r[1, 2] + r[2, 1]) / s, 0.25 * s
    q = np.array([x, y, z, w], dtype=np.float64)
    q /= np.linalg.norm(q)
    if q[3] < 0:
        q = -q
    return (float(q[0]), float(q[1]), float(q[2]), float(q[3]))


class Vault:
    """Loaded projects of one data folder; the server's only domain entry point."""

    def __init__(self, data_dir: Path, *, max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES):
        self.data_dir = Path(data_dir).resolve()
        self.max_message_bytes = int(max_message_bytes)
        self._lock = threading.RLock()
        self._projects: dict[str, LoadedProject] = {}
        self._catalog = Catalog()

    # ---------------------------------------------------------------- loading
    @classmethod
    def open(
        cls, data_dir: Path, *, max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES
    ) -> tuple[Vault, LoadReport]:
        """Load every project of ``data_dir`` (unreadable files skipped, see the report)."""
        vault = cls(data_dir, max_message_bytes=max_message_bytes)
        report = load_directory(vault.data_dir)
        for project in report.projects:
            vault._register(project)
        return vault, report

    def _register(self, project: LoadedProject) -> None:
        with self._lock:
            self._projects[project.uuid] = project
            self._catalog.add(project.uuid, project.index)

    def add_project(self, path: Path) -> ProjectStats:
        """Load and index a project file placed in the data folder (used by the handoff)."""
        resolved = inside(self.data_dir, Path(path))
        if resolved.parent != self.data_dir:
            raise InvalidArgument(f"{Path(path).name} is not directly inside the data folder")
        uuid = layout.project_uuid_from_filename(resolved.name)
        if uuid is None:
            raise InvalidArgument(f"{resolved.name} is not named <uuid>.h5")
        project = load_project(uuid, resolved)
        self._register(project)
        return self._stats(project)

    def project_summary(self, project_uuid: str) -> ProjectStats | None:
        with self._lock:
            project = self._projects.get(project_uuid)
            return None if project is None else self._stats(project)

    # ---------------------------------------------------------------- metadata
    def _project(self, value: str) -> LoadedProject:
        uuid = project_uuid(value)
        with self._lock:
            project = self._projects.get(uuid)
        if project is None:
            raise NotFound(f"unknown project {uuid}")
        return project

    def _stats(self, project: LoadedProject) -> ProjectStats:
        st = project.index.stats()
        return ProjectStats(
            uuid=project.uuid,
            name=project.info.name,
            frame_id=project.info.frame_id,
            image_count=int(st.image_count),
            pointcloud_count=int(st.pointcloud_count),
            time_range=st.time_range,
            bbox=st.bbox,
            categories={c: sorted(n) for c, n in st.categories.items()},
            missing_tf_count=int(st.missing_tf_count),
            from_summary_tables=project.from_summary_tables,
            file_name=project.path.name,
        )

    def projects(self) -> list[ProjectStats]:
        with self._lock:
            return [self._stats(p) for _, p in sorted(self._projects.items())]

    def frames(self, project: str) -> tuple[str, list[str]]:
        p = self._project(project)
        with self._lock:
            return p.info.frame_id, sorted(p.index.frames())

    def lookup_transform(
        self, project: str, target: str, source: str, stamp_ns: int
    ) -> TransformResult:
        p = self._project(project)
        if not target or not source:
            raise InvalidArgument("lookup_transform needs both a target and a source frame")
        with self._lock:
            m = np.asarray(
                p.index.lookup_transform(
                    layout.normalize_frame(target), layout.normalize_frame(source), stamp_ns
                ),
                dtype=np.float64,
            )
        t = m[:3, 3]
        return TransformResult(
            matrix=m,
            translation=(float(t[0]), float(t[1]), float(t[2])),
            rotation=matrix_to_quaternion(m),
        )

    def transform_samples(
        self,
        project: str,
        *,
        data_uuids: Sequence[str] = (),
        query: Query | None = None,
        frames: Sequence[str] = (),
        all_frames: bool = False,
        interval: tuple[int, int] | None = None,
    ) -> list[TransformSeries]:
        """The tf samples placing the selected data / frames in the project frame (the
        selection rules are in ``server.export.plan``; used to export sub-datasets)."""
        from server.export import plan

        p = self._project(project)
        if query is not None:
            if any(project_uuid(q) != p.uuid for q in query.projects):
                raise InvalidArgument(f"the query of a transform request must be in {p.uuid}")
            query = replace(query, projects=(p.uuid,), with_data=False)
        uuids = [project_uuid(u, "data") for u in data_uuids]
        lo, hi = interval if interval is not None else (None, None)
        with self._lock:
            records = list(self._catalog.query(query)) if query is not None else []
            for uuid in uuids:
                record = p.index.get(uuid)
                if record is None:
                    raise NotFound(f"project {p.uuid} holds no datum {uuid}")
                records.append(record)
            tree = p.index.tf
            sel = plan.place_data(tree, ((r.frame_id, r.stamp_ns) for r in records))
            if frames:
                plan.place_frames(tree, frames, lo, hi, sel)
            if all_frames:
                plan.all_edges(tree, lo, hi, sel)
        return sel.result()

    # ---------------------------------------------------------------- queries
    def select(self, query: Query) -> list[DatumRecord]:
        """The metadata records matching ``query`` in their documented order."""
        self._check_ids(query)
        with self._lock:
            return list(self._catalog.query(query))

    def select_within(self, query: Query, limit: WorkBound) -> list[DatumRecord] | None:
        """:meth:`select` if the index lock is free at once and the query's work is bounded
        by ``limit`` before it runs (:meth:`server.index.Catalog.query_within`); else None,
        having waited for nothing and done no more than planning. Never blocks on another
        thread: a caller on an event loop may run small queries in place this way."""
        if not self._lock.acquire(blocking=False):
            return None
        try:  # the lock is re-entrant: _check_ids takes it again
            self._check_ids(query)
            return self._catalog.query_within(query.validate(), limit)
        finally:
            self._lock.release()

    def _check_ids(self, query: Query) -> None:
        """The project and data ids of ``query`` are uuids (InvalidArgument), its projects
        are loaded (NotFound)."""
        for uuid in tuple(project_uuid(p) for p in query.projects):
            self._project(uuid)
        for value in (*query.uuids, *query.instance_uuids):
            project_uuid(value, "data")

    def load(self, record: DatumRecord) -> QueryResult:
        """The record with its payload (and, for images, the camera intrinsics it references)."""
        project = self._project(record.project)
        path = inside(self.data_dir, project.path)
        from recorder.h5reader import ProjectReader

        intrinsics: CameraIntrinsics | None = None
        payload: Image | PointCloud
        with H5_LOCK, ProjectReader(path) as reader:
            if record.kind is DataKind.IMAGE:
                payload = reader.read_image(record.uuid, True)
                if record.intrinsics_uuid:
                    intrinsics = reader.read_intrinsics(record.intrinsics_uuid)
            else:
                payload = reader.read_pointcloud(record.uuid, True)
        data = payload.data
        size = data.nbytes if isinstance(data, np.ndarray) else memoryview(data).nbytes
        if size + MESSAGE_OVERHEAD_BYTES > self.max_message_bytes:
            raise ResourceExhausted(
                f"{record.kind.name.lower()} {record.uuid} has a {size:,}-byte payload, above "
                f"the {self.max_message_bytes:,}-byte message limit; query it without with_data"
            )
        return QueryResult(record, payload, intrinsics)

    # ---------------------------------------------------------------- labels
    def add_labels(
        self, project: str, data_uuid: str, category: str, labels: Sequence[NewLabel]
    ) -> LabelOutcome:
        """Write labels into the datum's label datasets, update the index, return all labels."""
        uuid = project_uuid(data_uuid, "data")
        if not labels:
            raise InvalidArgument("add_labels needs at least one label")
        try:
            cat = layout.label_category_name(category)
        except ValueError as err:
            raise InvalidArgument(str(err)) from err
        new: list[Label] = []
        for lb in labels:
            if not lb.name:
                raise InvalidArgument("a label name must not be empty")
            if "\x00" in lb.name or "\x00" in cat:
                raise InvalidArgument(f"label {lb.name[:40]!r} contains a NUL character")
            instance = project_uuid(lb.instance_uuid, "instance") if lb.instance_uuid else ""
            conf = float(lb.confidence)
            if not math.isnan(conf) and not 0.0 <= conf <= 1.0:
                raise InvalidArgument(f"confidence {conf} of label {lb.name!r} is not in [0, 1]")
            new.append(Label(category=cat, name=lb.name, instance_uuid=instance, confidence=conf))
        owner = self._owner(project, uuid)
        path = inside(self.data_dir, owner.path)
        from recorder.h5writer import add_labels_to_file

        with H5_LOCK:  # the file first: the index never shows labels the file lacks
            add_labels_to_file(path, uuid, new)
        with self._lock:
            owner.index.add_labels(uuid, new)
            record = owner.index.get(uuid)
            if record is None:  # _owner checked it; the index never drops data
                raise NotFound(f"project {owner.uuid} holds no datum {uuid}")
            return LabelOutcome(owner.uuid, uuid, record.kind, list(record.labels))

    def _owner(self, project: str, data_uuid: str) -> LoadedProject:
        if project:
            owner = self._project(project)
            with self._lock:
                if owner.index.get(data_uuid) is None:
                    raise NotFound(f"project {owner.uuid} holds no datum {data_uuid}")
            return owner
        with self._lock:
            for candidate in self._projects.values():
                if candidate.index.get(data_uuid) is not None:
                    return candidate
        raise NotFound(f"no project holds a datum {data_uuid}")
