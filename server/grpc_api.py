"""Thin gRPC servicers: wire <-> domain translation and ONE error -> status table.

The servicers decode requests into ``server.query`` objects, call :class:`server.vault.Vault`
and encode its answers. They hold no logic of their own. Every domain error is mapped to a
``grpc.StatusCode`` by :data:`STATUS_BY_ERROR`, looked up along the exception's MRO (so
subclasses map like their base); anything else is a bug: it is logged with its traceback and
the client gets INTERNAL with a generic message, and the server keeps running.

Blocking work (HDF5 reads and writes, index queries, encoding query results into batches)
runs in worker threads via ``asyncio.to_thread``; the vault serializes index access with its
own lock and h5py calls with ``recorder.h5lock.H5_LOCK``. One exception: a metadata query
whose work the index bounds as small before it runs (:data:`INLINE_WORK`) is selected and
encoded in place on the event loop, if the vault lock is free at once (never waited for)
and no other query is being answered, since a thread hop costs more than such a query.
Query results are cut into batches by :func:`server.batching.batched`; the ``*Batched`` rpcs
send one batch per message, the old rpcs the same results one per message.
"""

from __future__ import annotations

import asyncio
import functools
import logging
import math
from collections.abc import AsyncIterator, Awaitable, Callable, Iterable, Iterator
from typing import Any, TypeVar

import grpc
import numpy as np

from recorder import errors as rec_errors
from recorder.model import CameraIntrinsics, Image, Label, PointCloud
from server import errors
from server.api.v1 import (
    common_pb2,
    labels_pb2,
    labels_pb2_grpc,
    meta_pb2,
    meta_pb2_grpc,
    query_pb2,
    query_pb2_grpc,
)
from server.batching import BatchLimits, batched
from server.index import DatumRecord, WorkBound
from server.query import DataKind, LabelFilter, Polygon, Query, TimeInterval
from server.vault import MESSAGE_OVERHEAD_BYTES, NewLabel, ProjectStats, QueryResult, Vault

log = logging.getLogger("sensorvault.server")

# ------------------------------------------------------------------ the one error table
STATUS_BY_ERROR: dict[type[BaseException], grpc.StatusCode] = {
    errors.InvalidArgument: grpc.StatusCode.INVALID_ARGUMENT,
    errors.NotFound: grpc.StatusCode.NOT_FOUND,
    errors.AlreadyExists: grpc.StatusCode.ALREADY_EXISTS,
    errors.Unauthenticated: grpc.StatusCode.UNAUTHENTICATED,
    errors.PermissionDenied: grpc.StatusCode.PERMISSION_DENIED,
    errors.ResourceExhausted: grpc.StatusCode.RESOURCE_EXHAUSTED,
    errors.FailedPrecondition: grpc.StatusCode.FAILED_PRECONDITION,
    errors.MissingTransform: grpc.StatusCode.NOT_FOUND,
    errors.LoadFailed: grpc.StatusCode.DATA_LOSS,
    errors.ServerError: grpc.StatusCode.UNKNOWN,
    # The recorder's errors surface when a project file cannot be read or written.
    rec_errors.UsageError: grpc.StatusCode.INVALID_ARGUMENT,
    rec_errors.LayoutError: grpc.StatusCode.DATA_LOSS,
    rec_errors.WriterError: grpc.StatusCode.UNAVAILABLE,
    rec_errors.SensorvaultError: grpc.StatusCode.UNKNOWN,
}
INTERNAL_MESSAGE = "internal server error (logged on the server)"


def status_for(err: BaseException) -> grpc.StatusCode | None:
    """The status of a domain error (first match along its MRO), None for unexpected ones."""
    for cls in type(err).__mro__:
        code = STATUS_BY_ERROR.get(cls)
        if code is not None:
            return code
    return None


def _status_and_message(err: Exception, method: str) -> tuple[grpc.StatusCode, str]:
    code = status_for(err)
    if code is None:
        log.exception("unexpected error in %s", method)
        return grpc.StatusCode.INTERNAL, INTERNAL_MESSAGE
    return code, str(err) or type(err).__name__


_Req = TypeVar("_Req")
_Resp = TypeVar("_Resp")


def _unary(
    fn: Callable[[Any, _Req, grpc.aio.ServicerContext], Awaitable[_Resp]],
) -> Callable[[Any, _Req, grpc.aio.ServicerContext], Awaitable[_Resp]]:
    @functools.wraps(fn)
    async def wrapper(self: Any, request: _Req, context: grpc.aio.ServicerContext) -> _Resp:
        try:
            return await fn(self, request, context)
        except grpc.aio.AbortError:
            raise
        except Exception as err:  # every error becomes a status; the server keeps running
            code, message = _status_and_message(err, fn.__name__)
        await context.abort(code, message)
        raise AssertionError("unreachable")  # context.abort raises

    return wrapper


def _stream(
    fn: Callable[[Any, _Req, grpc.aio.ServicerContext], AsyncIterator[_Resp]],
) -> Callable[[Any, _Req, grpc.aio.ServicerContext], AsyncIterator[_Resp]]:
    @functools.wraps(fn)
    async def wrapper(
        self: Any, request: _Req, context: grpc.aio.ServicerContext
    ) -> AsyncIterator[_Resp]:
        try:
            async for item in fn(self, request, context):
                yield item
            return
        except grpc.aio.AbortError:
            raise
        except Exception as err:  # every error becomes a status; the server keeps running
            code, message = _status_and_message(err, fn.__name__)
        await context.abort(code, message)

    return wrapper


# ------------------------------------------------------------------ wire -> domain
_KIND_BY_TYPE = {
    common_pb2.DATA_TYPE_IMAGE: DataKind.IMAGE,
    common_pb2.DATA_TYPE_POINTCLOUD: DataKind.POINTCLOUD,
}
_TYPE_BY_KIND = {kind: t for t, kind in _KIND_BY_TYPE.items()}


def kind_from_wire(value: int) -> DataKind | None:
    if value == common_pb2.DATA_TYPE_UNSPECIFIED:
        return None
    kind = _KIND_BY_TYPE.get(value)  # type: ignore[call-overload]
    if kind is None:
        raise errors.InvalidArgument(
            f"unknown data type {value} (expected DATA_TYPE_IMAGE=1 or DATA_TYPE_POINTCLOUD=2)"
        )
    return kind


def polygon_from_wire(msg: common_pb2.Polygon, what: str) -> Polygon:
    poly = Polygon(
        vertices=tuple((float(v.x), float(v.y)) for v in msg.vertices),
        z=float(msg.z),
        height=float(msg.height),
    )
    try:
        poly.validate()
    except errors.InvalidArgument as err:
        if what == "polygon":
            raise
        raise errors.InvalidArgument(f"{what}: {err}") from err
    return poly


def query_from_wire(msg: query_pb2.Query, forced: DataKind | None = None) -> Query:
    """The domain query of a request; ``forced`` is the kind a typed RPC implies."""
    kind = kind_from_wire(msg.type)
    if forced is not None:
        if kind is not None and kind is not forced:
            raise errors.InvalidArgument(
                f"data type {common_pb2.DataType.Name(msg.type)} does not match this RPC, "
                f"which returns {forced.name.lower()} data only"
            )
        kind = forced
    intervals = []
    for i, iv in enumerate(msg.intervals):
        if iv.to_ns < iv.from_ns:
            raise errors.InvalidArgument(
                f"time interval {i}: to ({iv.to_ns}) is before from ({iv.from_ns})"
            )
        intervals.append(TimeInterval(int(iv.from_ns), int(iv.to_ns)))
    query = Query(
        projects=tuple(msg.projects),
        kind=kind,
        polygon=polygon_from_wire(msg.polygon, "polygon") if msg.HasField("polygon") else None,
        fully_inside=bool(msg.fully_inside),
        sensor_polygon=(
            polygon_from_wire(msg.sensor_polygon, "sensor_polygon")
            if msg.HasField("sensor_polygon")
            else None
        ),
        intervals=tuple(intervals),
        labels=tuple(LabelFilter(lf.category, lf.name) for lf in msg.labels),
        must_have_all_labels=bool(msg.must_have_all_labels),
        uuids=tuple(msg.uuids),
        instance_uuids=tuple(msg.instance_uuids),
        max_results=int(msg.max_results),
        sort_by_time=bool(msg.sort_by_time),
        with_data=bool(msg.with_data),
    )
    return query.validate()


# ------------------------------------------------------------------ domain -> wire
def _point3(p: Iterable[float]) -> common_pb2.Point3:
    x, y, z = (float(v) for v in p)
    return common_pb2.Point3(x=x, y=y, z=z)


def _aabb(box: np.ndarray) -> common_pb2.AxisAlignedBox:
    b = np.asarray(box, dtype=np.float64).reshape(6)
    return common_pb2.AxisAlignedBox(min=_point3(b[:3]), max=_point3(b[3:]))


def label_to_wire(label: Label) -> common_pb2.Label:
    msg = common_pb2.Label(
        category=label.category, name=label.name, instance_uuid=label.instance_uuid
    )
    if not math.isnan(label.confidence):
        msg.confidence = float(label.confidence)
    return msg


def _fill_image(msg: query_pb2.ImagePayload, img: Image) -> None:
    msg.height = img.height
    msg.width = img.width
    msg.encoding = img.encoding
    msg.step = img.step
    msg.is_bigendian = bool(img.is_bigendian)
    msg.data = bytes(img.data)  # no copy when the reader gave bytes; set in place: one copy
    msg.compressed_format = img.compressed_format


def _fill_cloud(msg: query_pb2.PointCloudPayload, pc: PointCloud) -> None:
    msg.height = pc.height
    msg.width = pc.width
    add = msg.fields.add
    for f in pc.fields:
        add(name=f.name, offset=f.offset, datatype=f.datatype, count=f.count)
    msg.is_bigendian = bool(pc.is_bigendian)
    msg.point_step = pc.point_step
    msg.row_step = pc.row_step
    msg.is_dense = bool(pc.is_dense)
    msg.data = bytes(pc.data)
    msg.boundingbox.extend(np.asarray(pc.boundingbox, dtype=np.float64).reshape(-1).tolist())


def _fill_intrinsics(msg: query_pb2.CameraIntrinsics, ci: CameraIntrinsics) -> None:
    msg.uuid = ci.uuid
    msg.frame_id = ci.header.frame_id
    msg.height = ci.height
    msg.width = ci.width
    msg.distortion_model = ci.distortion_model
    msg.distortion.extend(np.asarray(ci.distortion, dtype=np.float64).reshape(-1).tolist())
    msg.k.extend(np.asarray(ci.k, dtype=np.float64).reshape(-1).tolist())
    msg.r.extend(np.asarray(ci.r, dtype=np.float64).reshape(-1).tolist())
    msg.p.extend(np.asarray(ci.p, dtype=np.float64).reshape(-1).tolist())
    msg.max_viewing_distance = float(ci.max_viewing_distance)


# A batch's extents are written as protobuf wire bytes with numpy and merged into each result,
# several times cheaper than setting 20-30 coordinates one attribute at a time (profiled).
# Extent = {points: 1, aabb: 2 {min: 1, max: 2}, sensor_position: 3}, Point3 = {x, y, z:
# doubles 1, 2, 3}; every point goes out as one length-delimited field holding all three
# coordinates (explicit zeros parse like omitted ones).
_POINT_FIELD = np.dtype([("tag", "u1"), ("len", "u1"), ("tx", "u1"), ("x", "<f8"),
                         ("ty", "u1"), ("y", "<f8"), ("tz", "u1"), ("z", "<f8")])
_POINT_BYTES = _POINT_FIELD.itemsize  # 29: field tag, length 27, three tagged doubles
_TAG_POINTS, _TAG_SENSOR, _TAG_MIN, _TAG_MAX = 0x0A, 0x1A, 0x0A, 0x12
_AABB_HEADER = bytes([0x12, 2 * _POINT_BYTES])  # field 2 (aabb), length 58


def _point_fields(points: list[np.ndarray], tags: int | np.ndarray) -> bytes:
    if not points:
        return b""
    xyz = np.concatenate(points).reshape(-1, 3)
    out = np.empty(len(xyz), dtype=_POINT_FIELD)
    out["tag"] = tags
    out["len"] = _POINT_BYTES - 2
    out["tx"], out["ty"], out["tz"] = 0x09, 0x11, 0x19
    out["x"], out["y"], out["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    return out.tobytes()


def extent_fields(records: Iterable[DatumRecord]) -> list[bytes]:
    """Each record's encoded ``Extent`` (b"" when it has none): what :func:`fill_result`
    would set field by field, for many records at once."""
    pts: list[np.ndarray] = []
    boxes: list[np.ndarray] = []
    sensors: list[np.ndarray] = []
    shape: list[tuple[int, bool, bool]] = []
    for rec in records:
        n = 0
        if rec.extent is not None:
            e = np.asarray(rec.extent, dtype=np.float64)
            pts.append(e)
            n = e.size // 3
        if rec.aabb is not None:
            boxes.append(np.asarray(rec.aabb, dtype=np.float64))
        if rec.sensor_position is not None:
            sensors.append(np.asarray(rec.sensor_position, dtype=np.float64))
        shape.append((n, rec.aabb is not None, rec.sensor_position is not None))
    box_tags = np.tile(np.array([_TAG_MIN, _TAG_MAX], dtype=np.uint8), len(boxes))
    pblob = _point_fields(pts, _TAG_POINTS)
    bblob = _point_fields(boxes, box_tags)
    sblob = _point_fields(sensors, _TAG_SENSOR)
    out: list[bytes] = []
    p = b = s = 0
    for n, has_box, has_sensor in shape:
        parts = [pblob[p:p + n * _POINT_BYTES]]
        p += n * _POINT_BYTES
        if has_box:
            parts += (_AABB_HEADER, bblob[b:b + 2 * _POINT_BYTES])
            b += 2 * _POINT_BYTES
        if has_sensor:
            parts.append(sblob[s:s + _POINT_BYTES])
            s += _POINT_BYTES
        out.append(b"".join(parts))
    return out


def fill_result(
    msg: query_pb2.Result, res: QueryResult, extent_bytes: bytes | None = None
) -> query_pb2.Result:
    """Encode ``res`` into the empty ``msg`` in place (e.g. a batch's ``results.add()``:
    building a result inside its batch saves copying it, payload included); returns ``msg``.
    ``extent_bytes``: the record's encoded extent from :func:`extent_fields` (None: set
    the extent field by field)."""
    rec = res.record
    stamp_ns = int(rec.stamp_ns)
    msg.uuid = rec.uuid
    msg.project = rec.project
    msg.type = _TYPE_BY_KIND[rec.kind]
    stamp = msg.stamp
    stamp.seconds, stamp.nanos = divmod(stamp_ns, 1_000_000_000)
    msg.stamp_ns = stamp_ns
    msg.frame_id = rec.frame_id
    add_label = msg.labels.add
    for lb in rec.labels:
        if math.isnan(lb.confidence):
            add_label(category=lb.category, name=lb.name, instance_uuid=lb.instance_uuid)
        else:
            add_label(category=lb.category, name=lb.name, instance_uuid=lb.instance_uuid,
                      confidence=float(lb.confidence))
    msg.missing_tf = not rec.has_tf
    msg.intrinsics_uuid = rec.intrinsics_uuid or ""
    if extent_bytes is not None:
        if extent_bytes:
            msg.extent.MergeFromString(extent_bytes)
        return _fill_data(msg, res)
    extent = msg.extent
    if rec.extent is not None:
        add = extent.points.add
        for x, y, z in np.asarray(rec.extent, dtype=np.float64).reshape(-1, 3).tolist():
            add(x=x, y=y, z=z)
    if rec.aabb is not None:
        x0, y0, z0, x1, y1, z1 = np.asarray(rec.aabb, dtype=np.float64).reshape(6).tolist()
        lo, hi = extent.aabb.min, extent.aabb.max
        lo.x, lo.y, lo.z = x0, y0, z0
        hi.x, hi.y, hi.z = x1, y1, z1
    if rec.sensor_position is not None:
        sp = extent.sensor_position
        sp.x, sp.y, sp.z = np.asarray(rec.sensor_position, dtype=np.float64).reshape(3).tolist()
    return _fill_data(msg, res)


def _fill_data(msg: query_pb2.Result, res: QueryResult) -> query_pb2.Result:
    if isinstance(res.payload, Image):
        _fill_image(msg.image, res.payload)
    elif isinstance(res.payload, PointCloud):
        _fill_cloud(msg.pointcloud, res.payload)
    if res.intrinsics is not None:
        _fill_intrinsics(msg.intrinsics, res.intrinsics)
    return msg


def result_to_wire(res: QueryResult) -> query_pb2.Result:
    return fill_result(query_pb2.Result(), res)


# An encoded result's metadata is a few hundred bytes: uuids, stamp, extent (<= 8 points),
# aabb, sensor position; each label adds its strings and a few bytes of tags.
_RESULT_BYTES = 640
_LABEL_BYTES = 24
_PAYLOAD_BYTES = 1024  # a payload's own fields and the intrinsics beside it


def wire_size(res: QueryResult) -> int:
    """A generous estimate of ``res``'s encoded size, for the byte bound of result batches."""
    rec = res.record
    size = _RESULT_BYTES + len(rec.frame_id)
    for lb in rec.labels:
        size += _LABEL_BYTES + len(lb.category) + len(lb.name) + len(lb.instance_uuid)
    if res.payload is not None:
        data = res.payload.data
        size += _PAYLOAD_BYTES + (data.nbytes if isinstance(data, np.ndarray)
                                  else memoryview(data).nbytes)
    return size


def project_to_wire(st: ProjectStats) -> meta_pb2.ProjectSummary:
    msg = meta_pb2.ProjectSummary(
        uuid=st.uuid,
        name=st.name,
        frame_id=st.frame_id,
        image_count=st.image_count,
        pointcloud_count=st.pointcloud_count,
        missing_tf_count=st.missing_tf_count,
        from_summary_tables=st.from_summary_tables,
        categories=[
            meta_pb2.Category(name=cat, labels=sorted(names))
            for cat, names in sorted(st.categories.items())
        ],
    )
    if st.time_range is not None:
        msg.has_time_range = True
        msg.start_ns, msg.end_ns = (int(v) for v in st.time_range)
    if st.bbox is not None:
        msg.has_bbox = True
        msg.bbox.CopyFrom(_aabb(st.bbox))
    return msg


# ------------------------------------------------------------------ servicers
# Metadata results are ~0.5 KB and encoded at ~7 us each: a first batch of 256 leaves within
# ~2 ms of the select and holds a typical capped query whole (one message, one thread hop).
METADATA_BATCHES = BatchLimits(first_count=256, max_count=2048, max_bytes=4 << 20, growth=4)
# Payload results are read from disk one by one: a small first batch, bounded by bytes.
PAYLOAD_BATCHES = BatchLimits(first_count=8, max_count=256, max_bytes=4 << 20, growth=4)


# A metadata query whose work is bounded this small before it runs runs in place on the
# event loop (select and encoding): waking a worker thread for it would cost more than the
# query (~0.3-0.6 ms a hop on this VM, more when it is slow). Measured costs per unit here:
# ~0.1 us per row of a vectorized pass, ~2 us per exact geometric test (plus ~0.6 ms once),
# ~25 us per result (record and encoding), so even a query at all three bounds stalls the
# loop ~2.5 ms (the GIL switch interval, which a query in a worker thread can hold the loop
# for too, is 5 ms); typical empty and small queries take 0.1-0.3 ms.
INLINE_WORK = WorkBound(rows=8192, exact=128, results=32)


class QueryServicer(query_pb2_grpc.QueryServiceServicer):
    """Query rpcs. A metadata query whose work the index bounds by ``inline`` before it runs
    (:meth:`server.vault.Vault.select_within`; the vault lock free at once), arriving while
    no other query is being answered, runs in place on the event loop: a thread hop would
    cost more than such a query. All other work (larger selects, payload loads, encoding
    their results into batches) runs in worker threads, one ``asyncio.to_thread`` hop per
    batch, so the event loop only ships finished messages (and stays free for health
    checks, uploads and other calls)."""

    def __init__(
        self,
        vault: Vault,
        limits: BatchLimits = METADATA_BATCHES,
        data_limits: BatchLimits = PAYLOAD_BATCHES,
        inline: WorkBound | None = INLINE_WORK,
    ) -> None:
        """``limits``: batches of metadata-only queries; ``data_limits``: of ``with_data``
        ones (each result is loaded from its file, so the first batch is small);
        ``inline``: the work bound of queries run on the event loop (None: none are)."""
        self._vault = vault
        # A batch must fit a message beside the slack the vault leaves for one result.
        room = vault.max_message_bytes - MESSAGE_OVERHEAD_BYTES
        self._limits = limits.within(room)
        self._data_limits = data_limits.within(room)
        self._inline = inline
        self._running = 0  # queries being answered now (counted on the event loop)

    def _batches(self, query: Query) -> Iterator[tuple[query_pb2.ResultBatch, bool]]:
        """(batch, last) pairs of ``query``'s results, selected at the first ``next`` (a
        generator: nothing runs on the call); blocking, run it in a worker thread."""
        records = self._vault.select(query)
        if query.with_data:
            loaded = (self._vault.load(rec) for rec in records)
            yield from self._encode(loaded, self._data_limits)
        else:
            yield from self._encode([QueryResult(rec) for rec in records], self._limits)

    @staticmethod
    def _encode(
        results: Iterable[QueryResult], limits: BatchLimits
    ) -> Iterator[tuple[query_pb2.ResultBatch, bool]]:
        for run, last in batched(results, wire_size, limits):
            batch = query_pb2.ResultBatch()
            add = batch.results.add
            for res, extent in zip(run, extent_fields(r.record for r in run), strict=True):
                fill_result(add(), res, extent)
            yield batch, last

    async def _run(
        self, request: query_pb2.Query, forced: DataKind | None
    ) -> AsyncIterator[query_pb2.ResultBatch]:
        query = query_from_wire(request, forced)
        self._running += 1
        try:
            # In place only when no other query is being answered: with others, worker
            # threads are awake (a hop is cheap), the vault lock is likely busy, and the
            # loop is the one thread shipping every call's messages.
            if self._inline is not None and not query.with_data and self._running == 1:
                records = self._vault.select_within(query, self._inline)
                if records is not None:  # small: selected and encoded here, no thread hop
                    results = [QueryResult(r) for r in records]
                    for small, _ in self._encode(results, self._limits):
                        yield small
                    return
            batches = self._batches(query)
            while True:
                batch, last = await asyncio.to_thread(next, batches, (None, True))
                if batch is not None:
                    yield batch
                if last:
                    return
        finally:
            self._running -= 1

    async def _run_each(
        self, request: query_pb2.Query, forced: DataKind | None
    ) -> AsyncIterator[query_pb2.Result]:
        async for batch in self._run(request, forced):
            for msg in batch.results:
                yield msg

    @_stream
    async def Query(
        self, request: query_pb2.Query, context: grpc.aio.ServicerContext
    ) -> AsyncIterator[query_pb2.Result]:
        async for item in self._run_each(request, None):
            yield item

    @_stream
    async def QueryImages(
        self, request: query_pb2.Query, context: grpc.aio.ServicerContext
    ) -> AsyncIterator[query_pb2.Result]:
        async for item in self._run_each(request, DataKind.IMAGE):
            yield item

    @_stream
    async def QueryPointClouds(
        self, request: query_pb2.Query, context: grpc.aio.ServicerContext
    ) -> AsyncIterator[query_pb2.Result]:
        async for item in self._run_each(request, DataKind.POINTCLOUD):
            yield item

    @_stream
    async def QueryBatched(
        self, request: query_pb2.Query, context: grpc.aio.ServicerContext
    ) -> AsyncIterator[query_pb2.ResultBatch]:
        async for batch in self._run(request, None):
            yield batch

    @_stream
    async def QueryImagesBatched(
        self, request: query_pb2.Query, context: grpc.aio.ServicerContext
    ) -> AsyncIterator[query_pb2.ResultBatch]:
        async for batch in self._run(request, DataKind.IMAGE):
            yield batch

    @_stream
    async def QueryPointCloudsBatched(
        self, request: query_pb2.Query, context: grpc.aio.ServicerContext
    ) -> AsyncIterator[query_pb2.ResultBatch]:
        async for batch in self._run(request, DataKind.POINTCLOUD):
            yield batch


class MetaServicer(meta_pb2_grpc.MetaServiceServicer):
    def __init__(self, vault: Vault) -> None:
        self._vault = vault

    @_unary
    async def ListProjects(
        self, request: meta_pb2.ListProjectsRequest, context: grpc.aio.ServicerContext
    ) -> meta_pb2.ListProjectsResponse:
        # Worker threads (here and below): the vault lock may be held by a query's select().
        stats = await asyncio.to_thread(self._vault.projects)
        return meta_pb2.ListProjectsResponse(projects=[project_to_wire(st) for st in stats])

    @_unary
    async def GetFrames(
        self, request: meta_pb2.GetFramesRequest, context: grpc.aio.ServicerContext
    ) -> meta_pb2.GetFramesResponse:
        project_frame, frames = await asyncio.to_thread(self._vault.frames, request.project)
        return meta_pb2.GetFramesResponse(project_frame=project_frame, frames=frames)

    @_unary
    async def LookupTransform(
        self, request: meta_pb2.LookupTransformRequest, context: grpc.aio.ServicerContext
    ) -> meta_pb2.LookupTransformResponse:
        tf = await asyncio.to_thread(
            self._vault.lookup_transform,
            request.project,
            request.target_frame,
            request.source_frame,
            int(request.stamp_ns),
        )
        x, y, z, w = tf.rotation
        return meta_pb2.LookupTransformResponse(
            translation=_point3(tf.translation),
            rotation=common_pb2.Quaternion(x=x, y=y, z=z, w=w),
            matrix=np.asarray(tf.matrix, dtype=np.float64).reshape(16).tolist(),
        )


class LabelServicer(labels_pb2_grpc.LabelServiceServicer):
    def __init__(self, vault: Vault) -> None:
        self._vault = vault

    @_unary
    async def AddLabels(
        self, request: labels_pb2.AddLabelsRequest, context: grpc.aio.ServicerContext
    ) -> labels_pb2.AddLabelsResponse:
        new = [
            NewLabel(
                name=lb.name,
                instance_uuid=lb.instance_uuid,
                confidence=lb.confidence if lb.HasField("confidence") else float("nan"),
            )
            for lb in request.labels
        ]
        outcome = await asyncio.to_thread(
            self._vault.add_labels, request.project, request.data_uuid, request.category, new
        )
        return labels_pb2.AddLabelsResponse(
            project=outcome.project,
            data_uuid=outcome.data_uuid,
            type=_TYPE_BY_KIND[outcome.kind],
            labels=[label_to_wire(lb) for lb in outcome.labels],
        )


def add_servicers(server: grpc.aio.Server, vault: Vault) -> list[str]:
    """Register the sensorvault services; returns their full names (for health/reflection)."""
    query_pb2_grpc.add_QueryServiceServicer_to_server(QueryServicer(vault), server)
    meta_pb2_grpc.add_MetaServiceServicer_to_server(MetaServicer(vault), server)
    labels_pb2_grpc.add_LabelServiceServicer_to_server(LabelServicer(vault), server)
    return [
        query_pb2.DESCRIPTOR.services_by_name["QueryService"].full_name,
        meta_pb2.DESCRIPTOR.services_by_name["MetaService"].full_name,
        labels_pb2.DESCRIPTOR.services_by_name["LabelService"].full_name,
    ]
