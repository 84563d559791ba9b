"""Load a data folder: every ``<uuid>.h5`` project file, read and indexed.

Each file is one project (SEEREP's rule: the project uuid is the file name's stem). The
reader (:class:`recorder.h5reader.ProjectReader`) returns the index tables -- from the
recorder's summary group when present, else by scanning the groups (SEEREP-written files) --
and :meth:`server.index.ProjectIndex.build` indexes them.

A file that cannot be read (corrupt, truncated, not in the layout) is logged, listed in the
:class:`LoadReport` and skipped; the other files are served. Only regular files directly
inside the folder are considered; a symlink that resolves outside the folder is refused.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

from recorder import layout
from recorder.errors import SensorvaultError
from recorder.h5lock import H5_LOCK
from recorder.model import ProjectInfo, Summary
from server.errors import LoadFailed
from server.index import ProjectIndex
from server.malloc_tuning import reused_heap

log = logging.getLogger("sensorvault.server.loader")


@dataclass(slots=True)
class LoadedProject:
    uuid: str
    path: Path  # resolved, inside the data folder
    info: ProjectInfo
    index: ProjectIndex
    image_count: int
    pointcloud_count: int
    tf_samples: int
    from_summary_tables: bool
    seconds: float

    @property
    def data_count(self) -> int:
        return self.image_count + self.pointcloud_count


@dataclass(frozen=True, slots=True)
class SkippedFile:
    path: Path
    reason: str


@dataclass(slots=True)
class LoadReport:
    data_dir: Path
    projects: list[LoadedProject] = field(default_factory=list)
    skipped: list[SkippedFile] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def data_count(self) -> int:
        return sum(p.data_count for p in self.projects)

    @property
    def data_per_second(self) -> float:
        return self.data_count / self.seconds if self.seconds > 0 else 0.0

    @property
    def summary_tables(self) -> str:
        """``all``, ``none`` or ``some``: how many loaded projects came from summary tables."""
        used = [p.from_summary_tables for p in self.projects]
        if used and all(used):
            return "all"
        return "some" if any(used) else "none"

    def to_dict(self) -> dict[str, object]:
        return {
            "data_dir": str(self.data_dir),
            "projects": len(self.projects),
            "data": self.data_count,
            "seconds": round(self.seconds, 6),
            "data_per_second": round(self.data_per_second, 1),
            "summary_tables": self.summary_tables,
            "skipped": [{"file": s.path.name, "reason": s.reason} for s in self.skipped],
        }

    def describe(self) -> str:
        return (
            f"{len(self.projects)} projects, {self.data_count} data in {self.seconds:.3f} s "
            f"({self.data_per_second:,.0f} data/s, summary tables: {self.summary_tables}), "
            f"{len(self.skipped)} files skipped"
        )


def inside(folder: Path, path: Path) -> Path:
    """``path`` resolved (symlinks followed); raises PermissionDenied outside ``folder``."""
    from server.errors import PermissionDenied

    root = folder.resolve()
    resolved = path.resolve()
    if not resolved.is_relative_to(root):
        raise PermissionDenied(f"{path.name} resolves outside the data folder")
    return resolved


def project_files(data_dir: Path) -> tuple[list[tuple[str, Path]], list[SkippedFile]]:
    """``(uuid, resolved path)`` of every project file in ``data_dir``, and refused ones."""
    root = Path(data_dir).resolve()
    if not root.is_dir():
        raise LoadFailed(f"data folder {data_dir} does not exist or is not a folder")
    found: dict[str, tuple[Path, Path]] = {}  # uuid -> (entry, resolved)
    skipped: list[SkippedFile] = []
    # Canonical names first, so ``<uuid>.h5`` wins over an upper-case twin of the same uuid.
    entries = sorted(root.iterdir(), key=lambda e: (e.name != e.name.lower(), e.name))
    for entry in entries:
        uuid = layout.project_uuid_from_filename(entry.name)
        if uuid is None:
            continue
        resolved = entry.resolve()
        if not resolved.is_relative_to(root):
            skipped.append(SkippedFile(entry, "symlink points outside the data folder"))
        elif not resolved.is_file():
            skipped.append(SkippedFile(entry, "not a regular file"))
        elif uuid in found:
            skipped.append(
                SkippedFile(entry, f"duplicate of project {uuid} ({found[uuid][0].name})")
            )
        else:
            found[uuid] = (entry, resolved)
    return sorted((u, r) for u, (_, r) in found.items()), skipped


def read_summary(path: Path) -> Summary:
    from recorder.h5reader import ProjectReader

    with H5_LOCK, ProjectReader(path) as reader:
        return reader.index_tables(with_strings=False)  # the index needs only the codes


def load_project(uuid: str, path: Path) -> LoadedProject:
    """Read and index one project file; raises LoadFailed when it cannot be read."""
    t0 = time.perf_counter()
    try:
        with reused_heap():
            summary = read_summary(path)
            summary.info.uuid = uuid  # SEEREP's rule: the file name names the project
            info, images, clouds = summary.info, len(summary.images), len(summary.pointclouds)
            tf_samples = sum(len(s.stamps_ns) for s in summary.transforms)
            from_summary = bool(summary.from_summary_tables)
            # each table goes as soon as the build has what it needs from it
            index = ProjectIndex.build(summary, summary.info.frame_id, release_tables=True)
            del summary  # the rest goes before the heap is trimmed
    except SensorvaultError as err:  # names the file itself
        raise LoadFailed(str(err)) from err
    except Exception as err:  # any failure of one file must not stop the others
        raise LoadFailed(f"{path.name}: {type(err).__name__}: {err}") from err
    return LoadedProject(
        uuid=uuid,
        path=path,
        info=info,
        index=index,
        image_count=images,
        pointcloud_count=clouds,
        tf_samples=tf_samples,
        from_summary_tables=from_summary,
        seconds=time.perf_counter() - t0,
    )


def load_directory(data_dir: Path) -> LoadReport:
    """Load every project of ``data_dir``; unreadable files are reported and skipped."""
    t0 = time.perf_counter()
    files, skipped = project_files(data_dir)
    report = LoadReport(Path(data_dir).resolve(), skipped=skipped)
    for s in skipped:
        log.warning("skipped %s: %s", s.path.name, s.reason)
    for uuid, path in files:
        try:
            project = load_project(uuid, path)
        except LoadFailed as err:
            log.warning("skipped %s", err)
            report.skipped.append(SkippedFile(path, str(err)))
            continue
        log.info(
            "loaded %s (%s): %d data in %.3f s",
            path.name,
            project.info.name,
            project.data_count,
            project.seconds,
        )
        report.projects.append(project)
    report.seconds = time.perf_counter() - t0
    return report
