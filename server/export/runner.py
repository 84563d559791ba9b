"""Drive a query through a :class:`server.client.Client` into a sub-dataset writer.

Steps: resolve the format (``PATH.h5``, ``PATH.mcap``, ``PATH/`` or ``--format``); find the
projects with matches (a metadata-only pass when several projects are candidates; h5 and
MCAP take exactly one); fetch the tf samples that place the matches
(``TransformService.GetTransformSamples`` with the same query); then stream the results
with their payloads, one at a time, into the writer. Nothing is held but the current result
(plus the tf samples, at most two per datum and edge), so memory stays bounded whatever the
size of the sub-dataset. On any failure the writer removes what it wrote.

h5 naming: a server loads only ``<uuid>.h5`` files. ``--out DIR/ --format h5`` writes
``DIR/<new uuid>.h5``; ``--out <uuid>.h5`` uses that uuid; any other ``--out NAME.h5`` is
written exactly there with a new project uuid, and the report's ``serve_as`` names the file
name to copy it to for a server.
"""

from __future__ import annotations

import math
import time
import uuid as uuid_mod
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from recorder import layout
from recorder.errors import UsageError
from recorder.model import CameraIntrinsics, Header, Image, Label, PointCloud, PointField
from server.api.v1 import common_pb2, query_pb2
from server.errors import InvalidArgument
from server.export import plan
from server.query import Query

if TYPE_CHECKING:
    from server.client import Client

MIB = 1 << 20


def _labels(res: query_pb2.Result) -> list[Label]:
    return [
        Label(
            category=lb.category,
            name=lb.name,
            instance_uuid=lb.instance_uuid,
            confidence=float(lb.confidence) if lb.HasField("confidence") else math.nan,
        )
        for lb in res.labels
    ]


def item_from_wire(res: query_pb2.Result) -> plan.ExportItem:
    """The export item of a result that carries its payload."""
    header = Header(stamp_ns=int(res.stamp_ns), frame_id=res.frame_id)
    which = res.WhichOneof("payload")
    if which == "image":
        im = res.image
        img = Image(
            uuid=res.uuid,
            header=header,
            height=im.height,
            width=im.width,
            encoding=im.encoding,
            is_bigendian=im.is_bigendian,
            step=im.step,
            data=np.frombuffer(im.data, dtype=np.uint8),
            camera_intrinsics_uuid=res.intrinsics_uuid,
            compressed_format=im.compressed_format,
            labels=_labels(res),
        )
        ci = None
        if res.HasField("intrinsics") and res.intrinsics.uuid:
            w = res.intrinsics
            ci = CameraIntrinsics(
                uuid=w.uuid,
                header=Header(stamp_ns=0, frame_id=w.frame_id),
                height=w.height,
                width=w.width,
                distortion_model=w.distortion_model,
                distortion=np.asarray(w.distortion, dtype=np.float64),
                k=np.asarray(w.k, dtype=np.float64),
                r=np.asarray(w.r, dtype=np.float64),
                p=np.asarray(w.p, dtype=np.float64),
                max_viewing_distance=float(w.max_viewing_distance),
            )
        return plan.ExportItem(project=res.project, payload=img, intrinsics=ci)
    if which == "pointcloud":
        pc = res.pointcloud
        cloud = PointCloud(
            uuid=res.uuid,
            header=header,
            height=pc.height,
            width=pc.width,
            fields=[PointField(f.name, f.offset, f.datatype, f.count) for f in pc.fields],
            is_bigendian=pc.is_bigendian,
            point_step=pc.point_step,
            row_step=pc.row_step,
            data=np.frombuffer(pc.data, dtype=np.uint8),
            is_dense=pc.is_dense,
            boundingbox=np.asarray(pc.boundingbox, dtype=np.float32),
            labels=_labels(res),
        )
        return plan.ExportItem(project=res.project, payload=cloud)
    kind = common_pb2.DataType.Name(res.type)
    raise InvalidArgument(f"result {res.uuid} ({kind}) came without its payload")


def _check_target(path: Path, fmt: str) -> None:
    if fmt == plan.FORMAT_FOLDER:
        if path.exists() and (not path.is_dir() or any(path.iterdir())):
            raise UsageError(f"--out {path}: exists and is not an empty folder")
    elif path.exists():
        raise UsageError(f"--out {path}: file exists (an export never overwrites)")


def run_export(
    client: Client,
    query: Query,
    out: str,
    fmt: str | None = None,
    *,
    on_item: Callable[[plan.ExportItem], None] | None = None,
) -> dict[str, object]:
    """Write the sub-dataset of ``query`` to ``out``; returns the report (JSON-able)."""
    started = time.perf_counter()
    try:
        fmt = plan.resolve_format(out, fmt)
    except ValueError as err:
        raise UsageError(str(err)) from None
    known = {p.uuid: p for p in client.projects()}
    candidates = []
    for value in query.projects:
        try:
            candidates.append(layout.canonical_uuid(value))
        except ValueError:
            raise UsageError(f"--project {value!r} is not a UUID") from None
    candidates = sorted(set(candidates)) if candidates else sorted(known)
    for c in candidates:
        if c not in known:
            raise UsageError(f"the server has no project {c}")
    if len(candidates) > 1:
        meta = replace(query, with_data=False, projects=tuple(candidates))
        involved = sorted({res.project for res in client.query(meta)})
    else:
        involved = list(candidates)
    single = fmt in (plan.FORMAT_H5, plan.FORMAT_MCAP)
    if single and len(involved) > 1:
        raise UsageError(
            f"the query matches data of {len(involved)} projects ({', '.join(involved)}); "
            f"an {fmt} sub-dataset holds one project: add --project UUID (or write a folder)"
        )
    if single and not involved:
        raise UsageError("the query matches nothing and names no single --project")
    projects = []
    for uuid in involved:
        pq = replace(query, projects=(uuid,), with_data=False)
        tf = client.transform_samples(uuid, query=pq)
        s = known[uuid]
        projects.append(plan.ExportProject(uuid=uuid, name=s.name, frame_id=s.frame_id, tf=tf))

    report: dict[str, object] = {"format": fmt}
    writer: plan.ExportWriter
    if fmt == plan.FORMAT_H5:
        from server.export.h5_export import H5Export

        path, project_uuid = plan.h5_target(out, str(uuid_mod.uuid4()))
        _check_target(path, fmt)
        writer = H5Export(path, project_uuid)
        report["project_uuid"] = project_uuid
        if layout.project_uuid_from_filename(path.name) != project_uuid:
            report["serve_as"] = layout.file_name(project_uuid)
    elif fmt == plan.FORMAT_MCAP:
        from server.export.mcap_export import McapExport

        path = Path(out)
        _check_target(path, fmt)
        writer = McapExport(path)
    else:
        from server.export.folder_export import FolderExport

        path = Path(out)
        _check_target(path, fmt)
        writer = FolderExport(path)
    report["source_projects"] = involved
    data_query = replace(
        query,
        projects=tuple(involved) if involved else query.projects,
        with_data=True,
        # the order never changes the set without a limit: time order suits MCAP readers
        sort_by_time=query.sort_by_time or query.max_results == 0,
    )
    results = 0
    try:
        writer.begin(projects)
        if involved:
            for res in client.query(data_query):
                item = item_from_wire(res)
                writer.write(item)
                results += 1
                if on_item is not None:
                    on_item(item)
        summary = writer.close()
    except BaseException:
        writer.abort()
        raise
    seconds = time.perf_counter() - started
    report.update(summary)
    payload = summary.get("payload_bytes", 0)
    report["results"] = results
    report["tf_samples_received"] = plan.tf_sample_count(s for p in projects for s in p.tf)
    report["seconds"] = round(seconds, 6)
    report["mib_per_s"] = (
        round(float(payload) / MIB / seconds, 3)
        if isinstance(payload, int) and seconds > 0
        else 0.0
    )
    return report
