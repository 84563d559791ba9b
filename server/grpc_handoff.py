"""Thin gRPC servicer of ``sensorvault.v1.HandoffService`` over ``server.handoff``.

Wire <-> domain only. Errors map to status codes through the one table in
``server.grpc_api`` (``UploadCorrupted`` is a ``LoadFailed`` -> DATA_LOSS). File work runs in
worker threads, so the event loop keeps serving queries during an upload.

With a :class:`server.bulk_listener.BulkListener` (``handoff_services(bulk=...)``, what
``serve`` does unless ``--no-bulk``) the servicer also answers OpenBulk (the header and offset
checked by ``HandoffService.begin`` exactly as for the first UploadChunk, then a one-time
ticket for the listener's port) and CommitBulk (``session.commit`` once the listener received
every byte); without one those two are UNIMPLEMENTED and clients stream UploadChunks.
"""

from __future__ import annotations

import asyncio
import collections
import importlib
import logging
from collections.abc import AsyncIterator, Callable
from concurrent.futures import ThreadPoolExecutor
from typing import TYPE_CHECKING

import grpc

from server.api.v1 import handoff_pb2, handoff_pb2_grpc
from server.errors import InvalidArgument, ServerError
from server.grpc_api import _unary, project_to_wire, status_for
from server.handoff import (
    DEFAULT_MAX_UPLOAD_BYTES,
    DIGEST_ALGORITHMS,
    HandoffResult,
    HandoffService,
    UploadHeader,
    UploadSession,
)
from server.handoff_wire import IncomingChunk, decode_chunk

if TYPE_CHECKING:
    from server.bulk_listener import BulkListener
from server.malloc_tuning import keep_large_buffers
from server.vault import Vault

log = logging.getLogger("sensorvault.server.handoff")

SERVICE_NAME = handoff_pb2.DESCRIPTOR.services_by_name["HandoffService"].full_name
WRITE_BACKLOG = 3  # received chunks that may wait for the writer thread of their upload


def _response(result: HandoffResult) -> handoff_pb2.UploadResponse:
    return handoff_pb2.UploadResponse(
        project=project_to_wire(result.summary),  # type: ignore[arg-type]
        already_present=result.already_present,
        received_bytes=result.received_bytes,
    )


def _header_of(h: handoff_pb2.UploadHeader) -> UploadHeader:
    return UploadHeader(
        name=h.name,
        sha256=h.sha256,
        size=int(h.size),
        digest_algorithm=h.digest_algorithm,
        resume_digest=h.resume_digest,
    )


class HandoffServicer(handoff_pb2_grpc.HandoffServiceServicer):
    def __init__(self, service: HandoffService, bulk: BulkListener | None = None) -> None:
        self._service = service
        self._bulk = bulk

    @_unary
    async def GetUploadStatus(
        self, request: handoff_pb2.UploadStatusRequest, context: grpc.aio.ServicerContext
    ) -> handoff_pb2.UploadStatusResponse:
        st = await asyncio.to_thread(
            self._service.status,
            request.sha256,
            int(request.size),
            request.name,
            request.digest_algorithm,
        )
        msg = handoff_pb2.UploadStatusResponse(
            received_bytes=st.received_bytes,
            complete=st.complete,
            project_uuid=st.project_uuid,
            project_exists=st.project_exists,
            digest_algorithms=list(st.digest_algorithms),
        )
        if st.rejection is not None:
            code = status_for(st.rejection)
            msg.rejected_code = (code or grpc.StatusCode.INTERNAL).name
            msg.rejected = str(st.rejection)
        return msg

    @_unary
    async def Upload(
        self,
        request_iterator: AsyncIterator[IncomingChunk],
        context: grpc.aio.ServicerContext,
    ) -> handoff_pb2.UploadResponse:
        session: UploadSession | None = None
        header: UploadHeader | None = None
        # Chunks are written in order by one thread of this call while the next ones are
        # received; at most WRITE_BACKLOG of them wait (memory: that many chunks).
        writer = ThreadPoolExecutor(max_workers=1, thread_name_prefix="sv-upload")
        loop = asyncio.get_running_loop()
        pending: collections.deque[asyncio.Future[None]] = collections.deque()
        trailer_sha256 = ""  # the digest sent with the last chunk (header without one)
        trailer_digest = ""  # the same for a blake3 upload
        try:
            async for chunk in request_iterator:
                if session is None:
                    h = chunk.header
                    if h is None:
                        raise InvalidArgument("the first UploadChunk must carry the header")
                    header = _header_of(h)
                    present = await asyncio.to_thread(self._service.already_present, header)
                    if present is not None:
                        return _response(present)
                    session = await asyncio.to_thread(
                        self._service.begin, header, int(chunk.offset)
                    )
                if chunk.sha256:
                    trailer_sha256 = chunk.sha256
                if chunk.digest:
                    trailer_digest = chunk.digest
                while len(pending) >= WRITE_BACKLOG:
                    await pending.popleft()  # the first failed write raises here
                pending.append(
                    loop.run_in_executor(
                        writer, session.write, int(chunk.offset), chunk.data, chunk.crc32
                    )
                )
            if session is None:
                raise InvalidArgument("empty upload: no UploadChunk was sent")
            while pending:
                await pending.popleft()
            result = await asyncio.to_thread(session.commit, trailer_sha256, trailer_digest)
            return _response(result)
        except ServerError as err:
            if header is not None:
                self._service.record_rejection(header, err)
            raise
        finally:
            if pending:
                # Ended early (an error, client gone, server stopping): let the queued writes
                # end first, so nothing is written to the partial file after this call ended
                # (after a rejection they find the session closed and write nothing).
                await asyncio.wait(pending)
                for done in pending:
                    if not done.cancelled():
                        done.exception()  # retrieved: superseded by the first error
            writer.shutdown(wait=False)
            if session is not None:
                session.close()

    @_unary
    async def OpenBulk(
        self, request: handoff_pb2.BulkOpenRequest, context: grpc.aio.ServicerContext
    ) -> handoff_pb2.BulkOpenResponse:
        """Checks the header and offset as the first UploadChunk would (same errors), begins
        the session and registers it with the bulk listener under a one-time ticket."""
        bulk = self._bulk
        assert bulk is not None  # registered only with a listener
        header = _header_of(request.header)
        try:
            present = await asyncio.to_thread(self._service.already_present, header)
            if present is not None:
                return handoff_pb2.BulkOpenResponse(done=_response(present))
            session = await asyncio.to_thread(self._service.begin, header, int(request.offset))
            try:
                ticket = bulk.issue(session)
            except BaseException:
                session.close()
                raise
        except ServerError as err:
            self._service.record_rejection(header, err)
            raise
        return handoff_pb2.BulkOpenResponse(
            port=bulk.port,
            ticket=ticket,
            expires_in_seconds=bulk.ticket_seconds,
            tls=bulk.tls,
        )

    @_unary
    async def CommitBulk(
        self, request: handoff_pb2.BulkCommitRequest, context: grpc.aio.ServicerContext
    ) -> handoff_pb2.UploadResponse:
        """Verifies, places and loads the file whose bytes arrived with the ticket."""
        bulk = self._bulk
        assert bulk is not None
        session = await asyncio.to_thread(bulk.finish, bytes(request.ticket))
        try:
            result = await asyncio.to_thread(session.commit, request.sha256, request.digest)
        except ServerError as err:
            self._service.record_rejection(session.header, err)
            raise
        finally:
            session.close()
        return _response(result)


def _code_name(err: Exception) -> str:
    return (status_for(err) or grpc.StatusCode.INTERNAL).name


def add_handoff_servicer(
    server: grpc.aio.Server, service: HandoffService, bulk: BulkListener | None = None
) -> str:
    """Registers the servicer; returns the service's full name (for health/reflection).

    Upload's chunks are parsed by :func:`server.handoff_wire.decode_chunk` (the payload stays
    a view into the received bytes) instead of the generated protobuf deserializer.
    """
    servicer = HandoffServicer(service, bulk)
    handlers = {
        "GetUploadStatus": grpc.unary_unary_rpc_method_handler(
            servicer.GetUploadStatus,
            request_deserializer=handoff_pb2.UploadStatusRequest.FromString,
            response_serializer=handoff_pb2.UploadStatusResponse.SerializeToString,
        ),
        "Upload": grpc.stream_unary_rpc_method_handler(
            servicer.Upload,
            request_deserializer=decode_chunk,
            response_serializer=handoff_pb2.UploadResponse.SerializeToString,
        ),
    }
    if bulk is not None:  # without it OpenBulk is UNIMPLEMENTED: clients stream UploadChunks
        bulk.attach(_code_name, lambda session, err: service.record_rejection(session.header, err))
        handlers["OpenBulk"] = grpc.unary_unary_rpc_method_handler(
            servicer.OpenBulk,
            request_deserializer=handoff_pb2.BulkOpenRequest.FromString,
            response_serializer=handoff_pb2.BulkOpenResponse.SerializeToString,
        )
        handlers["CommitBulk"] = grpc.unary_unary_rpc_method_handler(
            servicer.CommitBulk,
            request_deserializer=handoff_pb2.BulkCommitRequest.FromString,
            response_serializer=handoff_pb2.UploadResponse.SerializeToString,
        )
    server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler(SERVICE_NAME, handlers),))
    return SERVICE_NAME


def handoff_services(
    max_upload_bytes: int = DEFAULT_MAX_UPLOAD_BYTES,
    digest_algorithms: tuple[str, ...] = DIGEST_ALGORITHMS,
    bulk: BulkListener | None = None,
) -> Callable[[grpc.aio.Server, Vault], list[str]]:
    """An ``extra_services`` hook for ``server.app.start``: the handoff into the vault's folder
    (``digest_algorithms=("sha256",)``: a server as before BLAKE3, for tests). With ``bulk``
    (give the same listener to ``server.app.start(listeners=...)``, which binds and stops it)
    the server offers bulk transfers; without, OpenBulk is UNIMPLEMENTED."""

    def hook(server: grpc.aio.Server, vault: Vault) -> list[str]:
        keep_large_buffers()  # received chunks reuse heap memory (see server.malloc_tuning)
        importlib.import_module("server.upload_check")  # at start, not in the first upload
        service = HandoffService(
            vault.data_dir,
            vault,
            max_upload_bytes=max_upload_bytes,
            digest_algorithms=digest_algorithms,
        )
        for name in service.remove_stale():
            log.info("removed abandoned partial upload %s", name)
        return [add_handoff_servicer(server, service, bulk)]

    return hook
