"""The token interceptor's denials take their status from grpc_api's one error table."""

from __future__ import annotations

import asyncio
from pathlib import Path

import grpc
import pytest

from server import app, errors, grpc_api
from server.api.v1 import labels_pb2, labels_pb2_grpc, meta_pb2, meta_pb2_grpc
from server.auth import TokenInterceptor, bearer_metadata
from server.vault import Vault
from tests.server_data import write_scene


def _add_labels(
    folder: Path, metadata: tuple[tuple[str, str], ...]
) -> tuple[grpc.StatusCode, str, int]:
    scene = write_scene(folder, "auth")

    async def main() -> tuple[grpc.StatusCode, str, int]:
        vault, _ = Vault.open(folder)
        running = await app.start(vault, "127.0.0.1:0", interceptors=[TokenInterceptor("k")])
        try:
            async with grpc.aio.insecure_channel(running.address) as ch:
                request = labels_pb2.AddLabelsRequest(
                    project=scene.project, data_uuid=scene.images[0], category="c",
                    labels=[labels_pb2.NewLabel(name="x")],
                )
                code, details = grpc.StatusCode.OK, ""
                try:
                    await labels_pb2_grpc.LabelServiceStub(ch).AddLabels(
                        request, metadata=metadata
                    )
                except grpc.aio.AioRpcError as err:
                    code, details = err.code(), err.details() or ""
                listed = await meta_pb2_grpc.MetaServiceStub(ch).ListProjects(
                    meta_pb2.ListProjectsRequest()
                )
                return code, details, len(listed.projects)
        finally:
            await running.stop(0)

    return asyncio.run(main())


def test_missing_token_is_unauthenticated_and_reading_stays_open(tmp_path: Path) -> None:
    code, details, projects = _add_labels(tmp_path, ())
    assert code == grpc.StatusCode.UNAUTHENTICATED
    assert "needs 'authorization: Bearer <token>'" in details
    assert projects == 1


def test_right_token_passes(tmp_path: Path) -> None:
    code, _, _ = _add_labels(tmp_path, bearer_metadata("k"))
    assert code == grpc.StatusCode.OK


def test_denial_status_comes_from_the_error_table(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setitem(
        grpc_api.STATUS_BY_ERROR, errors.Unauthenticated, grpc.StatusCode.PERMISSION_DENIED
    )
    code, _, _ = _add_labels(tmp_path, bearer_metadata("wrong"))
    assert code == grpc.StatusCode.PERMISSION_DENIED
