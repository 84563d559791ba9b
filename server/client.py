"""Python client of a sensorvault server (blocking; used by the CLI).

::

    with Client("127.0.0.1:9090") as client:
        for project in client.projects():
            print(project.uuid, project.name)
        for result in client.query(Query(kind=DataKind.IMAGE, sort_by_time=True)):
            print(result.uuid, result.stamp_ns)

Results are the wire messages (``server.api.v1.query_pb2.Result`` etc.). Every failed call
raises :class:`RemoteError` carrying the gRPC status code name and the server's message.
"""

from __future__ import annotations

import math
import os
import threading
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING

import grpc
from grpc.experimental import ChannelOptions
from grpc_health.v1 import health_pb2, health_pb2_grpc

from server.api.v1 import (
    common_pb2,
    labels_pb2,
    labels_pb2_grpc,
    meta_pb2,
    meta_pb2_grpc,
    query_pb2,
    query_pb2_grpc,
)
from server.errors import ServerError
from server.query import DataKind, Polygon, Query

if TYPE_CHECKING:
    from recorder.model import TransformSeries
    from server.handoff_client import HandoffOutcome

MIB = 1 << 20
DEFAULT_MAX_MESSAGE_BYTES = 64 * MIB


class RemoteError(ServerError):
    """A call to the server failed; ``code`` is the gRPC status code name."""

    def __init__(self, code: str, details: str) -> None:
        super().__init__(f"{code}: {details}")
        self.code = code
        self.details = details


def _remote(err: grpc.RpcError) -> RemoteError:
    code = err.code() if hasattr(err, "code") else None
    details = err.details() if hasattr(err, "details") else str(err)
    return RemoteError(code.name if code is not None else "UNKNOWN", details or "")


def polygon_to_wire(poly: Polygon) -> common_pb2.Polygon:
    return common_pb2.Polygon(
        vertices=[common_pb2.Point2(x=x, y=y) for x, y in poly.vertices],
        z=poly.z,
        height=poly.height,
    )


_TYPE_BY_KIND = {
    DataKind.IMAGE: common_pb2.DATA_TYPE_IMAGE,
    DataKind.POINTCLOUD: common_pb2.DATA_TYPE_POINTCLOUD,
}


def query_to_wire(q: Query) -> query_pb2.Query:
    msg = query_pb2.Query(
        projects=list(q.projects),
        type=_TYPE_BY_KIND[q.kind] if q.kind is not None else common_pb2.DATA_TYPE_UNSPECIFIED,
        fully_inside=q.fully_inside,
        intervals=[
            common_pb2.TimeInterval(from_ns=iv.start_ns, to_ns=iv.end_ns) for iv in q.intervals
        ],
        labels=[query_pb2.LabelFilter(category=lf.category, name=lf.name) for lf in q.labels],
        must_have_all_labels=q.must_have_all_labels,
        uuids=list(q.uuids),
        instance_uuids=list(q.instance_uuids),
        max_results=q.max_results,
        sort_by_time=q.sort_by_time,
        with_data=q.with_data,
    )
    if q.polygon is not None:
        msg.polygon.CopyFrom(polygon_to_wire(q.polygon))
    if q.sensor_polygon is not None:
        msg.sensor_polygon.CopyFrom(polygon_to_wire(q.sensor_polygon))
    return msg


def new_label(
    name: str, instance_uuid: str = "", confidence: float = float("nan")
) -> labels_pb2.NewLabel:
    msg = labels_pb2.NewLabel(name=name, instance_uuid=instance_uuid)
    if not math.isnan(confidence):
        msg.confidence = confidence
    return msg


class Client:
    """A connection to one server (``HOST:PORT``); use as a context manager or ``close()``."""

    def __init__(
        self,
        target: str,
        *,
        timeout: float | None = 30.0,
        max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
        metadata: Sequence[tuple[str, str]] = (),
        tls_ca: str | os.PathLike[str] | None = None,
        stream_timeout: float | None = None,
        batched: bool = True,
    ) -> None:
        """``timeout``: deadline of unary calls and of the connection a stream waits for;
        ``stream_timeout``: overall deadline of a streaming call (None: a stream may be
        long, but it only starts once the server answered the HTTP/2 handshake);
        ``batched``: query with ``QueryBatched`` (falling back to ``Query`` on a server
        without it); False: always ``Query``, one result per message."""
        self.target = target
        self.timeout = timeout
        self.stream_timeout = stream_timeout
        self._connected = False
        # Does the server have QueryBatched? None: not known yet.
        self._batched: bool | None = None if batched else False
        self._metadata = tuple(metadata)
        self._tls_ca = tls_ca
        options = [
            ("grpc.max_send_message_length", max_message_bytes),
            ("grpc.max_receive_message_length", max_message_bytes),
            # Streams are read by the thread iterating them, not by a helper "channel spin"
            # thread started per call: that start and the hand-offs between the two threads
            # cost more than a small query itself (profiled). Every stream here is consumed
            # by the caller's own iteration, which is all this option requires.
            (ChannelOptions.SingleThreadedUnaryStream, 1),
        ]
        if tls_ca is None:
            self._channel = grpc.insecure_channel(target, options=options)
        else:
            from server.auth import channel_credentials

            creds = channel_credentials(tls_ca)
            self._channel = grpc.secure_channel(target, creds, options=options)
        self._query = query_pb2_grpc.QueryServiceStub(self._channel)
        self._meta = meta_pb2_grpc.MetaServiceStub(self._channel)
        self._labels = labels_pb2_grpc.LabelServiceStub(self._channel)
        self._health = health_pb2_grpc.HealthStub(self._channel)

    def __enter__(self) -> Client:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def close(self) -> None:
        self._channel.close()

    def _await_connection(self) -> None:
        """Before a stream (which has no deadline): wait up to ``timeout`` for the channel
        to connect, so a peer that accepts TCP but never speaks gRPC fails instead of
        hanging. A refused connection goes on to the call, which fails fast (UNAVAILABLE)."""
        if self._connected:
            return
        settled = threading.Event()
        seen: list[grpc.ChannelConnectivity] = []
        final = (
            grpc.ChannelConnectivity.READY,
            grpc.ChannelConnectivity.TRANSIENT_FAILURE,
            grpc.ChannelConnectivity.SHUTDOWN,
        )

        def watch(state: grpc.ChannelConnectivity) -> None:
            if state in final:
                seen.append(state)
                settled.set()

        self._channel.subscribe(watch, try_to_connect=True)
        try:
            settled.wait(self.timeout)
        finally:
            self._channel.unsubscribe(watch)
        if not seen:
            raise RemoteError(
                "DEADLINE_EXCEEDED",
                f"{self.target} accepted no gRPC connection within {self.timeout} s "
                f"(is it a sensorvault server?)",
            )
        self._connected = seen[0] == grpc.ChannelConnectivity.READY

    # ---------------------------------------------------------------- calls
    def health(self, service: str = "") -> str:
        """The serving status name (``SERVING``, ``NOT_SERVING``, ...) of ``service``."""
        try:
            resp = self._health.Check(
                health_pb2.HealthCheckRequest(service=service), timeout=self.timeout
            )
        except grpc.RpcError as err:
            raise _remote(err) from None
        return health_pb2.HealthCheckResponse.ServingStatus.Name(resp.status)

    def projects(self) -> list[meta_pb2.ProjectSummary]:
        try:
            resp = self._meta.ListProjects(meta_pb2.ListProjectsRequest(), timeout=self.timeout)
        except grpc.RpcError as err:
            raise _remote(err) from None
        return list(resp.projects)

    def frames(self, project: str) -> meta_pb2.GetFramesResponse:
        try:
            return self._meta.GetFrames(
                meta_pb2.GetFramesRequest(project=project), timeout=self.timeout
            )
        except grpc.RpcError as err:
            raise _remote(err) from None

    def lookup_transform(
        self, project: str, target: str, source: str, stamp_ns: int
    ) -> meta_pb2.LookupTransformResponse:
        try:
            return self._meta.LookupTransform(
                meta_pb2.LookupTransformRequest(
                    project=project, target_frame=target, source_frame=source, stamp_ns=stamp_ns
                ),
                timeout=self.timeout,
            )
        except grpc.RpcError as err:
            raise _remote(err) from None

    def query(self, q: Query | query_pb2.Query) -> Iterator[query_pb2.Result]:
        """Stream the results of ``q`` (a domain Query or a wire message), in server order.

        Asks ``QueryBatched`` (several results per message); a server without it answers
        UNIMPLEMENTED before any result, and this client then uses ``Query`` (one result per
        message) from then on."""
        msg = q if isinstance(q, query_pb2.Query) else query_to_wire(q)
        self._await_connection()
        try:
            if self._batched is not False:
                batches = self._query.QueryBatched(msg, timeout=self.stream_timeout)
                try:
                    first = next(batches, None)
                except grpc.RpcError as err:
                    if err.code() != grpc.StatusCode.UNIMPLEMENTED:
                        raise
                    self._batched = False  # an older server: one result per message
                else:
                    self._batched = True
                    if first is not None:
                        yield from first.results
                        for batch in batches:
                            yield from batch.results
                    return
            yield from self._query.Query(msg, timeout=self.stream_timeout)
        except grpc.RpcError as err:
            raise _remote(err) from None

    def add_labels(
        self,
        data_uuid: str,
        category: str,
        labels: Sequence[labels_pb2.NewLabel | str],
        *,
        project: str = "",
    ) -> labels_pb2.AddLabelsResponse:
        request = labels_pb2.AddLabelsRequest(
            project=project,
            data_uuid=data_uuid,
            category=category,
            labels=[new_label(lb) if isinstance(lb, str) else lb for lb in labels],
        )
        try:
            return self._labels.AddLabels(
                request, timeout=self.timeout, metadata=self._metadata or None
            )
        except grpc.RpcError as err:
            raise _remote(err) from None

    def handoff(
        self,
        path: str | os.PathLike[str],
        *,
        token: str | None = None,
        progress: Callable[[int, int], None] | None = None,
    ) -> HandoffOutcome:
        """Hand a project file to the server: resumable, retrying while it is unreachable.

        Blocking wrapper of :meth:`server.handoff_client.HandoffClient.handoff`; ``token``
        defaults to the bearer token of this client's metadata.
        """
        import asyncio

        from server.handoff_client import HandoffClient

        if token is None:
            for key, value in self._metadata:
                if key.lower() == "authorization" and value.startswith("Bearer "):
                    token = value[len("Bearer ") :]
        tls_ca = None if self._tls_ca is None else Path(self._tls_ca)
        client = HandoffClient(self.target, token=token, tls_ca=tls_ca)
        return asyncio.run(client.handoff(Path(path), progress=progress))

    # ---------------------------------------------------------------- sub-datasets
    def transform_samples(
        self,
        project: str,
        *,
        query: Query | None = None,
        data_uuids: Sequence[str] = (),
        frames: Sequence[str] = (),
        all_frames: bool = False,
        interval: tuple[int, int] | None = None,
    ) -> list[TransformSeries]:
        """The tf samples placing the selected data / frames in ``project``'s frame
        (``TransformService.GetTransformSamples``), one series per edge."""
        from server.api.v1 import transforms_pb2, transforms_pb2_grpc
        from server.export.plan import merge_series
        from server.grpc_transforms import series_from_wire

        request = transforms_pb2.TransformSamplesRequest(
            project=project, data_uuids=list(data_uuids), frames=list(frames),
            all_frames=all_frames,
        )
        if query is not None:
            request.query.CopyFrom(query_to_wire(query))
        if interval is not None:
            request.interval.from_ns, request.interval.to_ns = interval
        stub = transforms_pb2_grpc.TransformServiceStub(self._channel)
        self._await_connection()
        try:
            parts = [
                series_from_wire(m)
                for m in stub.GetTransformSamples(request, timeout=self.stream_timeout)
            ]
        except grpc.RpcError as err:
            raise _remote(err) from None
        return merge_series(parts)

    def export(self, query: Query, out: str, fmt: str | None = None) -> dict[str, object]:
        """Write the sub-dataset of ``query`` (with payloads) to ``out``: ``PATH.h5``,
        ``PATH.mcap`` or ``PATH/`` (``fmt`` = h5 | mcap | folder overrides the suffix);
        returns the report. See :mod:`server.export.runner`."""
        from server.export.runner import run_export

        return run_export(self, query, out, fmt)
