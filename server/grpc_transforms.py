"""Thin gRPC servicer of ``TransformService``: the tf samples that place data.

Decodes the request, asks :meth:`server.vault.Vault.transform_samples` (selection rules in
:mod:`server.export.plan`) and streams the samples, at most
:data:`server.export.plan.DEFAULT_SAMPLES_PER_MESSAGE` per message. Errors map to status
codes through the one table of :mod:`server.grpc_api`.
"""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator

import grpc
import numpy as np

from recorder.model import TransformSeries
from server import errors
from server.api.v1 import transforms_pb2, transforms_pb2_grpc
from server.export import plan
from server.grpc_api import _stream, query_from_wire
from server.vault import Vault


def series_to_wire(s: TransformSeries) -> transforms_pb2.TransformSamples:
    return transforms_pb2.TransformSamples(
        parent=s.parent,
        child=s.child,
        static=s.static,
        stamps_ns=np.asarray(s.stamps_ns, dtype=np.int64).tolist(),
        translations=np.asarray(s.translations, dtype=np.float64).reshape(-1).tolist(),
        rotations=np.asarray(s.rotations, dtype=np.float64).reshape(-1).tolist(),
    )


def series_from_wire(msg: transforms_pb2.TransformSamples) -> TransformSeries:
    n = len(msg.stamps_ns)
    trans = np.asarray(msg.translations, dtype=np.float64)
    rots = np.asarray(msg.rotations, dtype=np.float64)
    if trans.size != 3 * n or rots.size != 4 * n:
        raise errors.InvalidArgument(
            f"tf samples {msg.parent} -> {msg.child}: {n} stamps but {trans.size} translation "
            f"and {rots.size} rotation values"
        )
    return TransformSeries(
        parent=msg.parent,
        child=msg.child,
        static=msg.static,
        stamps_ns=np.asarray(msg.stamps_ns, dtype=np.int64),
        translations=trans.reshape(n, 3),
        rotations=rots.reshape(n, 4),
    )


class TransformServicer(transforms_pb2_grpc.TransformServiceServicer):
    def __init__(self, vault: Vault) -> None:
        self._vault = vault

    @_stream
    async def GetTransformSamples(
        self, request: transforms_pb2.TransformSamplesRequest, context: grpc.aio.ServicerContext
    ) -> AsyncIterator[transforms_pb2.TransformSamples]:
        interval: tuple[int, int] | None = None
        if request.HasField("interval"):
            lo, hi = int(request.interval.from_ns), int(request.interval.to_ns)
            if hi < lo:
                raise errors.InvalidArgument(f"interval: to ({hi}) is before from ({lo})")
            interval = (lo, hi)
        query = query_from_wire(request.query) if request.HasField("query") else None
        series = await asyncio.to_thread(
            self._vault.transform_samples,
            request.project,
            data_uuids=tuple(request.data_uuids),
            query=query,
            frames=tuple(request.frames),
            all_frames=bool(request.all_frames),
            interval=interval,
        )
        for piece in plan.split_series(series):
            yield series_to_wire(piece)


def add_servicer(server: grpc.aio.Server, vault: Vault) -> list[str]:
    """Register TransformService; returns its full name (for health and reflection)."""
    transforms_pb2_grpc.add_TransformServiceServicer_to_server(TransformServicer(vault), server)
    return [transforms_pb2.DESCRIPTOR.services_by_name["TransformService"].full_name]
