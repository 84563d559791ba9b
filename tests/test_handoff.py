"""Handoff from robot to server: real grpc.aio servers on 127.0.0.1 port 0, real files.

Covers: a full upload is served; a cut mid-upload resumes without re-sending what arrived
(client stopped; server stopped and started again); corrupted chunk / wrong digest / not a
project are rejected and nothing is served; the same file twice is one project; the bearer
token guards the writing RPCs only; path-like names or digests cannot write outside the data
folder; the size limit; the pure --watch decisions and the auth helpers. The test server
offers the bulk port as ``serve`` does, so the client's bytes go over it; the upload, cut and
restart cases also run with ``bulk=False`` (the gRPC data path). Bulk specifics:
tests/test_handoff_bulk.py.
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import json
import os
import signal
import socket
import subprocess
import time
import uuid as uuid_mod
import zlib
from collections.abc import AsyncIterator, Awaitable, Callable, Iterator
from pathlib import Path
from typing import Any

import blake3
import grpc
import numpy as np
import pytest

from recorder import layout
from recorder.errors import UsageError
from recorder.h5reader import ProjectReader
from recorder.h5writer import ProjectWriter
from recorder.model import CameraIntrinsics, Header, Image, Transform
from server import app
from server.api.v1 import (
    handoff_pb2,
    handoff_pb2_grpc,
    labels_pb2,
    labels_pb2_grpc,
    meta_pb2,
    meta_pb2_grpc,
)
from server.auth import (
    TOKEN_ENV,
    TokenInterceptor,
    channel_credentials,
    is_writing_method,
    server_credentials,
    token_from,
    token_matches,
)
from server.bulk_listener import BulkListener
from server.client import Client
from server.errors import InvalidArgument, ResourceExhausted
from server.grpc_handoff import handoff_services
from server.handoff import (
    INCOMING_DIR,
    PART_SUFFIX,
    IncomingStorage,
    UploadCorrupted,
    UploadHeader,
    check_chunk,
    file_sha256,
    project_uuid_of_name,
    validate_header,
)
from server.handoff_client import Backoff, HandoffClient, HandoffFailed
from server.query import Query
from server.vault import Vault
from server.watch import FileFacts, HandedOff, state_from_json, state_to_json, to_hand_off

CHUNK = 64 * 1024
FAST = Backoff(initial=0.05, factor=2.0, cap=0.5)


def write_project(
    folder: Path,
    *,
    images: int = 6,
    seed: int = 0,
    name: str = "mission",
    width: int = 160,
    height: int = 120,
) -> Path:
    """A closed recorder project of ``images`` random rgb8 images (160x120: ~58 KiB each)."""
    rng = np.random.default_rng(seed)
    project_uuid = str(uuid_mod.UUID(int=int(rng.integers(1, 2**62)) << 40))
    path = folder / layout.file_name(project_uuid)
    intr_uuid = str(uuid_mod.uuid4())
    with ProjectWriter(path, project_uuid=project_uuid, name=name, frame_id="map") as w:
        w.write_intrinsics(
            CameraIntrinsics(
                uuid=intr_uuid,
                header=Header(1_000_000_000, "cam"),
                height=height,
                width=width,
                distortion_model="plumb_bob",
                distortion=np.zeros(5),
                k=np.array([100.0, 0, width / 2, 0, 100.0, height / 2, 0, 0, 1]),
                r=np.eye(3).reshape(9),
                p=np.zeros(12),
            )
        )
        w.write_transform(
            Transform(0, "map", "cam", (0.0, 0.0, 1.0), (0.0, 0.0, 0.0, 1.0), static=True)
        )
        for i in range(images):
            w.write_image(
                Image(
                    uuid=str(uuid_mod.UUID(int=int(rng.integers(1, 2**62)))),
                    header=Header(1_000_000_000 + i * 100_000_000, "cam"),
                    height=height,
                    width=width,
                    encoding="rgb8",
                    is_bigendian=False,
                    step=3 * width,
                    data=rng.integers(0, 256, height * width * 3, dtype=np.uint8),
                    camera_intrinsics_uuid=intr_uuid,
                )
            )
    return path


class Server:
    """A real sensorvault server (query/meta/labels + handoff) that can be stopped/restarted."""

    def __init__(
        self,
        data: Path,
        token: str | None = None,
        max_upload: int = 1 << 30,
        digests: tuple[str, ...] = ("sha256", "blake3"),
        bulk: bool = True,
    ):
        self.data = data
        self.digests = digests
        self.bulk = bulk  # offer the bulk port (as `serve` does); False: as `serve --no-bulk`
        self.token = token
        self.max_upload = max_upload
        self.running: app.RunningServer | None = None
        self.port = 0

    async def start(self) -> Server:
        vault, _ = await asyncio.to_thread(Vault.open, self.data)
        bulk = BulkListener() if self.bulk else None
        self.running = await app.start(
            vault,
            f"127.0.0.1:{self.port}",
            interceptors=[TokenInterceptor(self.token)],
            extra_services=[handoff_services(self.max_upload, self.digests, bulk=bulk)],
            listeners=[bulk] if bulk is not None else [],
        )
        self.port = self.running.port
        return self

    async def stop(self) -> None:
        if self.running is not None:
            await self.running.stop(0)
            self.running = None

    @property
    def address(self) -> str:
        return f"127.0.0.1:{self.port}"

    async def projects(self) -> list[meta_pb2.ProjectSummary]:
        async with grpc.aio.insecure_channel(self.address) as ch:
            resp = await meta_pb2_grpc.MetaServiceStub(ch).ListProjects(
                meta_pb2.ListProjectsRequest()
            )
        return list(resp.projects)

    async def held(self, sha: str, size: int, name: str = "") -> int:
        """Bytes held of the upload known by ``sha`` (or, with ``sha=""``, by ``name``)."""
        async with grpc.aio.insecure_channel(self.address) as ch:
            st = await handoff_pb2_grpc.HandoffServiceStub(ch).GetUploadStatus(
                handoff_pb2.UploadStatusRequest(sha256=sha, size=size, name=name),
                metadata=_md(self.token),
            )
        return int(st.received_bytes)


def _md(token: str | None) -> tuple[tuple[str, str], ...]:
    return (("authorization", f"Bearer {token}"),) if token else ()


def run(fn: Callable[..., Awaitable[Any]], *args: Any) -> Any:
    return asyncio.run(fn(*args))


@contextlib.asynccontextmanager
async def serving(data: Path, **kw: Any) -> AsyncIterator[Server]:
    server = await Server(data, **kw).start()
    try:
        yield server
    finally:
        await server.stop()


def parts(data: Path) -> list[Path]:
    return sorted((data / INCOMING_DIR).glob(f"*{PART_SUFFIX}"))


async def raw_upload(
    address: str, chunks: list[handoff_pb2.UploadChunk], token: str | None = None
) -> handoff_pb2.UploadResponse:
    async with grpc.aio.insecure_channel(address) as ch:
        stub = handoff_pb2_grpc.HandoffServiceStub(ch)

        async def gen() -> AsyncIterator[handoff_pb2.UploadChunk]:
            for c in chunks:
                yield c

        return await stub.Upload(gen(), metadata=_md(token))


async def rejected(
    address: str, chunks: list[handoff_pb2.UploadChunk]
) -> tuple[grpc.StatusCode, str]:
    """The status an upload of ``chunks`` is rejected with (fails if it is accepted).

    gRPC may report a write into a stream the server already closed as INTERNAL ("Internal
    error from Core"); the server's reason is then in GetUploadStatus, as the client reads it.
    """
    with pytest.raises(grpc.aio.AioRpcError) as info:
        await raw_upload(address, chunks)
    code, details = info.value.code(), info.value.details() or ""
    if code is not grpc.StatusCode.INTERNAL:
        return code, details
    h = chunks[0].header
    async with grpc.aio.insecure_channel(address) as ch:
        stub = handoff_pb2_grpc.HandoffServiceStub(ch)
        try:
            st = await stub.GetUploadStatus(  # a digest-last upload is known by its name
                handoff_pb2.UploadStatusRequest(
                    sha256=h.sha256, size=h.size, name="" if h.sha256 else h.name
                )
            )
        except grpc.aio.AioRpcError as err:
            return err.code(), err.details() or ""
    return grpc.StatusCode.__members__[st.rejected_code], st.rejected


def chunks_of(path: Path, name: str | None = None, sha: str | None = None):
    blob = path.read_bytes()
    header = handoff_pb2.UploadHeader(
        name=path.name if name is None else name,
        sha256=hashlib.sha256(blob).hexdigest() if sha is None else sha,
        size=len(blob),
    )
    out = []
    for off in range(0, len(blob), CHUNK):
        data = blob[off : off + CHUNK]
        out.append(handoff_pb2.UploadChunk(offset=off, data=data, crc32=zlib.crc32(data)))
    out[0].header.CopyFrom(header)
    return out


@pytest.fixture()
def recording(tmp_path: Path) -> Path:
    robot = tmp_path / "robot"
    robot.mkdir()
    return write_project(robot)


@pytest.fixture()
def data(tmp_path: Path) -> Path:
    d = tmp_path / "data"
    d.mkdir()
    return d


# ---------------------------------------------------------------- full upload, resume


@pytest.mark.parametrize("bulk", [True, False], ids=["bulk", "grpc-data"])
def test_full_upload_is_loaded_indexed_and_served(
    recording: Path, data: Path, bulk: bool
) -> None:
    async def main() -> None:
        async with serving(data, bulk=bulk) as srv:
            assert await srv.projects() == []
            seen: list[int] = []
            client = HandoffClient(srv.address, chunk_size=CHUNK, backoff=FAST)
            out = await client.handoff(recording, progress=lambda done, _t: seen.append(done))
            size = recording.stat().st_size
            assert out.transport == ("bulk" if bulk else "grpc")
            assert out.bytes_sent == size
            assert out.summary is not None and out.summary.uuid == out.project_uuid
            assert out.summary.image_count == 6
            assert not out.already_present
            assert seen[-1] == size and seen == sorted(seen)
            projects = await srv.projects()
            assert [(p.uuid, p.image_count, p.name) for p in projects] == [
                (out.project_uuid, 6, "mission")
            ]
            placed = data / recording.name
            assert placed.read_bytes() == recording.read_bytes()
            assert parts(data) == []

    run(main)


@pytest.mark.parametrize("bulk", [True, False], ids=["bulk", "grpc-data"])
def test_client_cut_mid_upload_resumes_with_only_the_rest(
    recording: Path, data: Path, bulk: bool
) -> None:
    size = recording.stat().st_size
    name = recording.name  # the client's upload is known by name and size (digest sent last)

    class Cut(Exception):
        pass

    async def main() -> None:
        async with serving(data, bulk=bulk) as srv:

            async def cut_after_three(offset: int, index: int) -> None:
                if index == 3:
                    while await srv.held("", size, name) < offset:
                        await asyncio.sleep(0.01)
                    raise Cut  # the client dies: its stream is cancelled

            client = HandoffClient(srv.address, chunk_size=CHUNK, backoff=FAST)
            with pytest.raises(Cut):
                await client.handoff(recording, chunk_hook=cut_after_three)
            assert await srv.held("", size, name) == 3 * CHUNK
            assert await srv.projects() == []  # nothing half-received is served
            assert not (data / recording.name).exists()

            out = await HandoffClient(srv.address, chunk_size=CHUNK).handoff(recording)
            assert out.transport == ("bulk" if bulk else "grpc")
            assert [(a.offset, a.sent) for a in out.attempts] == [(3 * CHUNK, size - 3 * CHUNK)]
            assert out.bytes_sent == size - 3 * CHUNK
            assert [p.uuid for p in await srv.projects()] == [out.project_uuid]
            assert (data / recording.name).read_bytes() == recording.read_bytes()

    run(main)


@pytest.mark.parametrize("bulk", [True, False], ids=["bulk", "grpc-data"])
def test_server_stopped_and_restarted_mid_upload_resumes(
    recording: Path, data: Path, bulk: bool
) -> None:
    size = recording.stat().st_size
    name, key = recording.name, recording.name[: -len(layout.FILE_SUFFIX)]  # key: the uuid
    storage = IncomingStorage(data)
    held_at_restart: list[int] = []

    async def main() -> None:
        srv = await Server(data, bulk=bulk).start()
        tasks: list[asyncio.Task[None]] = []

        async def restart_later() -> None:
            await srv.stop()
            await asyncio.sleep(0.6)  # unreachable for a while: the client backs off
            held_at_restart.append(storage.held(key, size))
            await srv.start()  # same port, fresh vault over the same folder

        async def stop_after_three(offset: int, index: int) -> None:
            if index == 3 and not tasks:  # once: the resumed attempt also has a third chunk
                while await srv.held("", size, name) < offset:
                    await asyncio.sleep(0.01)
                tasks.append(asyncio.create_task(restart_later()))
                await asyncio.sleep(0)

        try:
            client = HandoffClient(srv.address, chunk_size=CHUNK, backoff=FAST)
            out = await client.handoff(recording, chunk_hook=stop_after_three)
            await asyncio.gather(*tasks)
            assert held_at_restart and held_at_restart[0] >= 3 * CHUNK
            assert len(out.attempts) >= 2
            assert all(a.error for a in out.attempts[:-1])
            last = out.attempts[-1]
            assert last.error == ""
            assert last.offset == held_at_restart[0]
            assert last.sent == size - held_at_restart[0]
            assert out.transport == ("bulk" if bulk else "grpc")
            assert [p.uuid for p in await srv.projects()] == [out.project_uuid]
            assert (data / recording.name).read_bytes() == recording.read_bytes()
            assert parts(data) == []
        finally:
            await srv.stop()

    run(main)


# ---------------------------------------------------------------- rejections


def test_corrupted_chunk_is_rejected_and_nothing_served(recording: Path, data: Path) -> None:
    async def main() -> None:
        async with serving(data) as srv:
            chunks = chunks_of(recording)
            bad = bytearray(chunks[2].data)
            bad[100] ^= 0xFF
            chunks[2].data = bytes(bad)  # crc32 no longer matches
            code, details = await rejected(srv.address, chunks)
            assert code == grpc.StatusCode.DATA_LOSS
            assert "corrupted" in details
            assert parts(data) == []
            assert await srv.projects() == []
            assert not (data / recording.name).exists()

    run(main)


def test_wrong_digest_is_rejected_and_partial_discarded(recording: Path, data: Path) -> None:
    async def main() -> None:
        async with serving(data) as srv:
            chunks = chunks_of(recording, sha=hashlib.sha256(b"something else").hexdigest())
            code, details = await rejected(srv.address, chunks)
            assert code == grpc.StatusCode.DATA_LOSS
            assert "sha256" in details
            # bytes altered in flight with a matching crc32: the whole-file digest catches it
            chunks = chunks_of(recording)
            altered = bytearray(chunks[1].data)
            altered[7] ^= 0x01
            chunks[1].data = bytes(altered)
            chunks[1].crc32 = zlib.crc32(chunks[1].data)
            code, _ = await rejected(srv.address, chunks)
            assert code == grpc.StatusCode.DATA_LOSS
            assert parts(data) == []
            assert await srv.projects() == []
            assert sorted(p.name for p in data.iterdir()) == [INCOMING_DIR]

    run(main)


def test_file_that_is_not_a_project_is_rejected(tmp_path: Path, data: Path) -> None:
    junk = tmp_path / layout.file_name(str(uuid_mod.uuid4()))
    junk.write_bytes(os.urandom(3 * CHUNK + 17))

    async def main() -> None:
        async with serving(data) as srv:
            with pytest.raises(HandoffFailed) as info:
                await HandoffClient(srv.address, chunk_size=CHUNK).handoff(junk)
            assert info.value.code == grpc.StatusCode.INVALID_ARGUMENT
            assert "not a readable project" in str(info.value)
            assert parts(data) == [] and not (data / junk.name).exists()
            assert await srv.projects() == []

    run(main)


def test_upload_size_limit(recording: Path, data: Path) -> None:
    async def main() -> None:
        async with serving(data, max_upload=CHUNK) as srv:
            with pytest.raises(HandoffFailed) as info:
                await HandoffClient(srv.address, chunk_size=CHUNK).handoff(recording)
            assert info.value.code == grpc.StatusCode.RESOURCE_EXHAUSTED
            assert parts(data) == []

    run(main)


# ---------------------------------------------------------------- idempotence


def test_same_file_twice_is_one_project_and_other_content_is_refused(
    recording: Path, data: Path, tmp_path: Path
) -> None:
    async def main() -> None:
        async with serving(data) as srv:
            client = HandoffClient(srv.address, chunk_size=CHUNK)
            first = await client.handoff(recording)
            again = await client.handoff(recording)
            assert not first.already_present and again.already_present
            assert again.bytes_sent == 0
            assert again.summary is not None and again.summary.uuid == first.project_uuid
            assert [p.uuid for p in await srv.projects()] == [first.project_uuid]
        async with serving(data) as srv:  # a restarted server remembers it too
            third = await HandoffClient(srv.address, chunk_size=CHUNK).handoff(recording)
            assert third.already_present and third.bytes_sent == 0
            # another file claiming the same project uuid never replaces the project
            other_dir = tmp_path / "other"
            other_dir.mkdir()
            other = write_project(other_dir, images=2, seed=0, name="impostor")
            assert other.name == recording.name
            assert other.read_bytes() != recording.read_bytes()
            with pytest.raises(HandoffFailed) as info:
                await HandoffClient(srv.address, chunk_size=CHUNK).handoff(other)
            assert info.value.code == grpc.StatusCode.ALREADY_EXISTS
            assert (data / recording.name).read_bytes() == recording.read_bytes()
            assert [(p.uuid, p.name) for p in await srv.projects()] == [
                (first.project_uuid, "mission")
            ]
            assert parts(data) == []

    run(main)


# ---------------------------------------------------------------- access


def test_token_required_for_writing_rpcs_only(recording: Path, data: Path) -> None:
    async def main() -> None:
        async with serving(data, token="s3cret") as srv:
            for token in (None, "wrong", "s3cret "):
                with pytest.raises(HandoffFailed) as info:
                    await HandoffClient(srv.address, token=token, chunk_size=CHUNK).handoff(
                        recording
                    )
                assert info.value.code == grpc.StatusCode.UNAUTHENTICATED
            assert not (data / INCOMING_DIR).exists() or parts(data) == []
            async with grpc.aio.insecure_channel(srv.address) as ch:
                labels = labels_pb2_grpc.LabelServiceStub(ch)
                req = labels_pb2.AddLabelsRequest(
                    data_uuid=str(uuid_mod.uuid4()),
                    category="c",
                    labels=[labels_pb2.NewLabel(name="x")],
                )
                with pytest.raises(grpc.aio.AioRpcError) as rpc:
                    await labels.AddLabels(req)
                assert rpc.value.code() == grpc.StatusCode.UNAUTHENTICATED
                with pytest.raises(grpc.aio.AioRpcError) as rpc:
                    await labels.AddLabels(req, metadata=_md("s3cret"))
                assert rpc.value.code() == grpc.StatusCode.NOT_FOUND  # past auth
            assert await srv.projects() == []  # reading stays open
            out = await HandoffClient(srv.address, token="s3cret", chunk_size=CHUNK).handoff(
                recording
            )
            assert [p.uuid for p in await srv.projects()] == [out.project_uuid]

    run(main)


def test_auth_helpers(monkeypatch: pytest.MonkeyPatch) -> None:
    assert is_writing_method("/sensorvault.v1.HandoffService/Upload")
    assert is_writing_method("/sensorvault.v1.LabelService/AddLabels")
    assert not is_writing_method("/sensorvault.v1.MetaService/ListProjects")
    assert not is_writing_method("/grpc.health.v1.Health/Check")
    assert token_matches([("authorization", "Bearer t")], "t")
    assert not token_matches([("authorization", "Bearer t2")], "t")
    assert not token_matches([("authorization", "t")], "t")
    assert not token_matches([], "t")
    monkeypatch.delenv(TOKEN_ENV, raising=False)
    assert token_from(None) is None
    monkeypatch.setenv(TOKEN_ENV, "env-token")
    assert token_from(None) == "env-token"
    assert token_from("flag") == "flag"


# ---------------------------------------------------------------- path safety


def test_path_like_names_and_digests_cannot_escape_the_data_folder(
    recording: Path, data: Path, tmp_path: Path
) -> None:
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    uuid = recording.name[: -len(layout.FILE_SUFFIX)]
    names = [
        "../x.h5",
        f"../{uuid}.h5",
        f"/tmp/{uuid}.h5",
        "/etc/passwd",
        f"sub/{uuid}.h5",
        f"{uuid.upper()}.h5",
        f"{uuid}.h5/../../x",
        "",
    ]

    async def main() -> None:
        async with serving(data) as srv:
            for name in names:
                # the header alone: the server refuses it on arrival, and a client still
                # streaming data chunks into the closed stream could see INTERNAL instead,
                # with no upload record to ask for the reason (the name is refused)
                code, details = await rejected(srv.address, chunks_of(recording, name=name)[:1])
                assert code == grpc.StatusCode.INVALID_ARGUMENT, name
                assert "upload name must be '<uuid>.h5'" in details, (name, details)
                if not name:
                    continue  # an empty name in GetUploadStatus means "not given"
                async with grpc.aio.insecure_channel(srv.address) as ch:
                    stub = handoff_pb2_grpc.HandoffServiceStub(ch)
                    with pytest.raises(grpc.aio.AioRpcError) as info:
                        await stub.GetUploadStatus(
                            handoff_pb2.UploadStatusRequest(sha256="a" * 64, size=5, name=name)
                        )
                    assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT, name
            for sha in ("../../etc/passwd", "a" * 63, "A" * 64, "/" + "a" * 63):
                async with grpc.aio.insecure_channel(srv.address) as ch:
                    stub = handoff_pb2_grpc.HandoffServiceStub(ch)
                    with pytest.raises(grpc.aio.AioRpcError) as info:
                        await stub.GetUploadStatus(
                            handoff_pb2.UploadStatusRequest(sha256=sha, size=5)
                        )
                    assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT
                # refused on the header: its first message alone (see the digest-last test)
                code, _ = await rejected(srv.address, chunks_of(recording, sha=sha)[:1])
                assert code == grpc.StatusCode.INVALID_ARGUMENT
            assert await srv.projects() == []

    run(main)
    after = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    assert [p for p in after if p not in before] in ([], [Path("data") / INCOMING_DIR])
    assert project_uuid_of_name(recording.name) == uuid
    with pytest.raises(UsageError):
        run(HandoffClient("127.0.0.1:1").handoff, tmp_path / "not-a-uuid.h5")


# ---------------------------------------------------------------- --watch decisions


def test_watch_picks_closed_settled_files_not_handed_off() -> None:
    a, b, c, d = (f"{uuid_mod.UUID(int=i)}.h5" for i in (1, 2, 3, 4))
    now = 100_000_000_000
    seen = [
        FileFacts(a, 10, now - 5_000_000_000, closed=True),  # old and closed
        FileFacts(b, 10, now - 100, closed=True),  # just closed, first sighting: wait
        FileFacts(c, 10, now - 5_000_000_000, closed=False),  # being written
        FileFacts(d, 20, now - 100, closed=True),  # unchanged since the previous poll
        FileFacts("notes.h5", 10, 0, closed=True),  # not a recording
    ]
    previous = {d: FileFacts(d, 20, now - 100, closed=True)}
    assert to_hand_off(seen, {}, previous, now) == [a, d]
    done = {a: HandedOff("sha256:" + "0" * 64, 10, now - 5_000_000_000, "x")}
    assert to_hand_off(seen, done, previous, now) == [d]
    changed = {a: HandedOff("sha256:" + "0" * 64, 9, now - 5_000_000_000, "x")}  # size differs
    assert to_hand_off(seen, changed, previous, now) == [a, d]
    assert state_from_json(state_to_json(done)) == done
    old_style = json.dumps({"version": 1, "handed_off": {a: {  # a state file from before BLAKE3
        "sha256": "1" * 64, "size": 10, "mtime_ns": 5, "project_uuid": "x"}}})
    assert state_from_json(old_style)[a].digest == "sha256:" + "1" * 64
    with pytest.raises(ValueError):
        state_from_json('{"version": 99, "handed_off": {}}')
    with pytest.raises(ValueError):
        state_from_json("not json")


# ---------------------------------------------------------------- the CLI, real processes


@contextlib.contextmanager
def serve_process(data: Path, token: str | None = None) -> Iterator[str]:
    cmd = ["sensorvault", "serve", "--data", str(data), "--listen", "127.0.0.1:0", "--json-ready"]
    if token:
        cmd += ["--token", token]
    env = {k: v for k, v in os.environ.items() if k != TOKEN_ENV}
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        assert proc.stdout is not None
        ready = json.loads(proc.stdout.readline())
        yield ready["address"]
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def handoff_cli(*args: str, token: str | None = None) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if k != TOKEN_ENV}
    if token:
        env[TOKEN_ENV] = token
    return subprocess.run(
        ["sensorvault", "handoff", *args], capture_output=True, text=True, env=env, timeout=120
    )


def test_cli_handoff_and_watch_only_closed_recordings(tmp_path: Path, data: Path) -> None:
    robot = tmp_path / "robot"
    robot.mkdir()
    first = write_project(robot, seed=1)
    open_uuid = str(uuid_mod.uuid4())
    writer = ProjectWriter(
        robot / layout.file_name(open_uuid), project_uuid=open_uuid, name="live", frame_id="map"
    )
    try:
        with serve_process(data, token="tok") as address:
            refused = handoff_cli(str(first), "--server", address)
            assert refused.returncode != 0
            assert "UNAUTHENTICATED" in refused.stderr
            assert len(refused.stderr.strip().splitlines()) == 1  # one line, no traceback

            res = handoff_cli(
                "--watch", str(robot), "--once", "--json", "--server", address, token="tok"
            )
            assert res.returncode == 0, res.stderr
            summary = json.loads(res.stdout)
            assert summary["projects"] == [first.name[:-3]]  # the open recording is not picked
            assert summary["bytes"] == first.stat().st_size
            state = state_from_json((robot / ".sensorvault-handoff.json").read_text())
            assert list(state) == [first.name]
            assert state[first.name].digest == "blake3:" + blake3.blake3(
                first.read_bytes()).hexdigest()

            writer.close()  # the recording is closed now: the next pass takes it, only it
            res = handoff_cli(
                "--watch", str(robot), "--once", "--json", "--server", address, token="tok"
            )
            assert res.returncode == 0, res.stderr
            assert json.loads(res.stdout)["projects"] == [open_uuid]

            again = handoff_cli(str(first), "--json", "--server", address, "--token", "tok")
            assert again.returncode == 0, again.stderr
            assert json.loads(again.stdout)["handoffs"][0]["already_present"] is True
            assert sorted(p.name for p in data.glob("*.h5")) == sorted(
                [first.name, layout.file_name(open_uuid)]
            )
    finally:
        writer.close()


def test_killed_client_process_resumes_without_resending(tmp_path: Path, data: Path) -> None:
    robot = tmp_path / "robot"
    robot.mkdir()
    big = write_project(robot, images=40, width=640, height=480, seed=3)  # ~35 MiB
    size = big.stat().st_size
    part = data / INCOMING_DIR / f"{big.name[: -len(layout.FILE_SUFFIX)]}-{size}{PART_SUFFIX}"
    with serve_process(data) as address:
        env = {k: v for k, v in os.environ.items() if k != TOKEN_ENV}
        proc = subprocess.Popen(
            ["sensorvault", "handoff", str(big), "--server", address, "--chunk-mib", "0.0625"],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            env=env,
        )
        try:
            while proc.poll() is None and not (part.exists() and part.stat().st_size > 0):
                time.sleep(0.005)
            proc.kill()  # kill -9 mid-upload
        finally:
            proc.wait()
        assert not (data / big.name).exists(), "upload finished before the kill"

        async def held_now() -> int:
            async with grpc.aio.insecure_channel(address) as ch:
                st = await handoff_pb2_grpc.HandoffServiceStub(ch).GetUploadStatus(
                    handoff_pb2.UploadStatusRequest(size=size, name=big.name)
                )
            return int(st.received_bytes)

        held = run(held_now)
        assert 0 < held < size
        res = handoff_cli(str(big), "--server", address, "--json")
        assert res.returncode == 0, res.stderr
        report = json.loads(res.stdout)["handoffs"][0]
        # it resumed where the server stood (a chunk in flight at the kill may land after
        # the status read above) and sent only the rest
        assert report["resumed_from"] >= held
        assert report["bytes_sent"] == size - report["resumed_from"]
        assert report["attempts"] == 1
        assert (data / big.name).read_bytes() == big.read_bytes()


def test_concurrent_handoffs_of_one_file_make_one_project(recording: Path, data: Path) -> None:
    async def main() -> None:
        async with serving(data) as srv:
            clients = [HandoffClient(srv.address, chunk_size=CHUNK, backoff=FAST) for _ in range(3)]
            outs = await asyncio.gather(*(c.handoff(recording) for c in clients))
            assert {o.project_uuid for o in outs} == {recording.name[:-3]}
            assert sum(not o.already_present for o in outs) == 1
            assert [p.uuid for p in await srv.projects()] == [recording.name[:-3]]
            assert (data / recording.name).read_bytes() == recording.read_bytes()
            assert parts(data) == []

    run(main)


def test_done_records_written_from_several_threads_at_once(data: Path) -> None:
    # a status check (no lock) and a commit may record the same digest at the same moment;
    # a shared temporary name made one of them fail (os.replace: FileNotFoundError)
    import threading

    storage = IncomingStorage(data)
    storage.incoming.mkdir(parents=True, exist_ok=True)
    sha, project = "ab" * 32, str(uuid_mod.uuid4())
    errors: list[BaseException] = []
    start = threading.Barrier(6)

    def mark() -> None:
        start.wait()
        try:
            for _ in range(200):
                storage.mark_done(sha, project)
        except BaseException as err:  # reported below
            errors.append(err)

    threads = [threading.Thread(target=mark) for _ in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    assert json.loads(storage.done_path(sha).read_text()) == {"project_uuid": project}
    assert [p.name for p in storage.incoming.iterdir()] == [storage.done_path(sha).name]


def test_start_writeback_starts_on_a_file_and_refuses_a_bad_descriptor(tmp_path: Path) -> None:
    from recorder.fsync import start_writeback

    path = tmp_path / "f.bin"
    data = os.urandom(3 << 20)
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        assert start_writeback(f.fileno(), 0, len(data))  # Linux: sync_file_range exists
        assert not start_writeback(f.fileno(), 0, 0)
        fd = os.dup(f.fileno())
    os.close(fd)
    assert not start_writeback(fd, 0, len(data))  # EBADF: reported, not raised
    assert path.read_bytes() == data


def test_cli_upload_limit_is_one_error_line(recording: Path, data: Path) -> None:
    env = {k: v for k, v in os.environ.items() if k != TOKEN_ENV}
    cmd = ["sensorvault", "serve", "--data", str(data), "--listen", "127.0.0.1:0", "--json-ready"]
    proc = subprocess.Popen(
        [*cmd, "--max-upload-gib", "0.00001"], stdout=subprocess.PIPE, text=True, env=env
    )
    try:
        assert proc.stdout is not None
        address = json.loads(proc.stdout.readline())["address"]
        res = handoff_cli(str(recording), "--server", address)
        assert res.returncode != 0
        assert "RESOURCE_EXHAUSTED" in res.stderr and "limit" in res.stderr
        assert len(res.stderr.strip().splitlines()) == 1
    finally:
        proc.terminate()
        proc.wait(timeout=20)


# ---------------------------------------------------------------- TLS


def make_cert(folder: Path) -> tuple[Path, Path]:
    """A self-signed certificate for 127.0.0.1 (openssl, offline)."""
    cert, key = folder / "cert.pem", folder / "key.pem"
    subprocess.run(
        ["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1",
         "-keyout", str(key), "-out", str(cert), "-subj", "/CN=127.0.0.1",
         "-addext", "subjectAltName=IP:127.0.0.1"],
        check=True,
        capture_output=True,
    )  # fmt: skip
    return cert, key


def test_tls_handoff_and_queries(recording: Path, data: Path, tmp_path: Path) -> None:
    cert, key = make_cert(tmp_path)

    async def main() -> None:
        vault, _ = await asyncio.to_thread(Vault.open, data)
        running = await app.start(
            vault,
            "127.0.0.1:0",
            interceptors=[TokenInterceptor("t")],
            extra_services=[handoff_services()],
            credentials=server_credentials(cert, key),
        )
        try:
            plain = HandoffClient(running.address, token="t", chunk_size=CHUNK, backoff=FAST)
            with pytest.raises(HandoffFailed) as info:
                await plain.handoff(recording, max_attempts=2)
            assert info.value.code == grpc.StatusCode.UNAVAILABLE
            assert not (data / recording.name).exists()
            secure = HandoffClient(running.address, token="t", chunk_size=CHUNK, tls_ca=cert)
            out = await secure.handoff(recording)
            assert out.bytes_sent == recording.stat().st_size

            def list_projects() -> list[str]:
                with Client(running.address, tls_ca=cert) as client:
                    return [p.uuid for p in client.projects()]

            assert await asyncio.to_thread(list_projects) == [out.project_uuid]
        finally:
            await running.stop(0)

    run(main)
    with pytest.raises(UsageError):
        server_credentials(recording, key)  # not a PEM file
    with pytest.raises(UsageError):
        channel_credentials(tmp_path / "missing.pem")


# ---------------------------------------------------------------- pure checks


def test_header_chunk_and_backoff_rules() -> None:
    good = f"{uuid_mod.UUID(int=7)}.h5"
    sha = "ab" * 32
    assert validate_header(UploadHeader(good, sha, 10), max_upload_bytes=10) == good[:-3]
    with pytest.raises(ResourceExhausted):
        validate_header(UploadHeader(good, sha, 11), max_upload_bytes=10)
    for bad in (UploadHeader(good, sha, 0), UploadHeader(good, "AB" * 32, 5)):
        with pytest.raises(InvalidArgument):
            validate_header(bad, max_upload_bytes=10)
    data = b"0123456789"
    assert check_chunk(0, 20, 0, data, zlib.crc32(data)) == 10
    with pytest.raises(InvalidArgument, match="expected offset 10"):
        check_chunk(10, 20, 0, data, zlib.crc32(data))
    with pytest.raises(InvalidArgument, match="beyond the declared size"):
        check_chunk(15, 20, 15, data, zlib.crc32(data))
    with pytest.raises(UploadCorrupted):
        check_chunk(0, 20, 0, data, zlib.crc32(data) ^ 1)
    delays = Backoff(initial=0.5, factor=3.0, cap=4.0).delays()
    assert [next(delays) for _ in range(5)] == [0.5, 1.5, 4.0, 4.0, 4.0]


def test_handoff_again_after_labels_were_added_is_still_one_project(
    recording: Path, data: Path
) -> None:
    async def main() -> None:
        async with serving(data, token="t") as srv:
            client = HandoffClient(srv.address, token="t", chunk_size=CHUNK)
            first = await client.handoff(recording)
            assert srv.running is not None
            datum = srv.running.vault.select(Query())[0]
            async with grpc.aio.insecure_channel(srv.address) as ch:
                await labels_pb2_grpc.LabelServiceStub(ch).AddLabels(
                    labels_pb2.AddLabelsRequest(
                        data_uuid=datum.uuid,
                        category="review",
                        labels=[labels_pb2.NewLabel(name="checked")],
                    ),
                    metadata=_md("t"),
                )
            placed = data / recording.name
            assert placed.read_bytes() != recording.read_bytes()  # labels live in the file
            again = await client.handoff(recording)
            assert again.already_present and again.bytes_sent == 0
            assert again.summary is not None
            assert [c.name for c in again.summary.categories] == ["review"]
            assert [p.uuid for p in await srv.projects()] == [first.project_uuid]

    run(main)


def test_same_bytes_under_another_project_name_is_a_second_project(
    recording: Path, data: Path, tmp_path: Path
) -> None:
    twin_dir = tmp_path / "twin"
    twin_dir.mkdir()
    twin = twin_dir / layout.file_name(str(uuid_mod.uuid4()))
    twin.write_bytes(recording.read_bytes())

    async def main() -> None:
        async with serving(data) as srv:
            a = await HandoffClient(srv.address, chunk_size=CHUNK).handoff(recording)
            b = await HandoffClient(srv.address, chunk_size=CHUNK).handoff(twin)
            assert not b.already_present and b.bytes_sent == twin.stat().st_size
            assert sorted(p.uuid for p in await srv.projects()) == sorted(
                [a.project_uuid, b.project_uuid]
            )

    run(main)


def test_client_waits_for_a_server_that_is_not_up_yet(recording: Path, data: Path) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]

    async def main() -> None:
        srv = Server(data)
        srv.port = port
        client = HandoffClient(srv.address, chunk_size=CHUNK, backoff=FAST)
        task = asyncio.create_task(client.handoff(recording))
        try:
            await asyncio.sleep(0.5)  # the robot is still in the field for a moment
            assert not task.done()
            await srv.start()  # it reaches its base station
            out = await task
            assert len(out.attempts) >= 2
            assert {a.error for a in out.attempts[:-1]} == {"UNAVAILABLE"}
            assert out.bytes_sent == recording.stat().st_size
            assert [p.uuid for p in await srv.projects()] == [out.project_uuid]
        finally:
            task.cancel()
            await srv.stop()

    run(main)


def test_abandoned_partial_uploads_are_removed_fresh_ones_kept(data: Path) -> None:
    storage = IncomingStorage(data)
    storage.incoming.mkdir()
    old = storage.part_path("a" * 64, 10)
    new = storage.part_path("b" * 64, 10)
    keep = storage.incoming / "notes.txt"
    for p in (old, new, keep):
        p.write_bytes(b"x")
    os.utime(old, (1_000_000, 1_000_000))
    os.utime(keep, (1_000_000, 1_000_000))
    assert storage.remove_stale_parts(3600, time.time()) == [old.name]
    assert not old.exists() and new.exists() and keep.exists()


def test_upload_bytes_that_do_not_parse_are_invalid_argument(recording: Path, data: Path) -> None:
    """Upload's chunks go through the hand-written decoder: bad bytes end the call with
    INVALID_ARGUMENT (DecodeGuard) and nothing is written."""

    async def main() -> None:
        async with serving(data) as srv:
            async with grpc.aio.insecure_channel(srv.address) as ch:
                upload = ch.stream_unary(
                    "/sensorvault.v1.HandoffService/Upload",
                    request_serializer=None,
                    response_deserializer=handoff_pb2.UploadResponse.FromString,
                )
                good = chunks_of(recording)[0].SerializeToString()
                for bad in (b"\x1a\xff\xff\x7f", b"\x80", b"\x0a\x05abc", b"\x1e"):
                    with pytest.raises(grpc.aio.AioRpcError) as info:
                        await upload(iter([bad]))
                    assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT
                    assert "UploadChunk" in (info.value.details() or "") or "valid" in (
                        info.value.details() or ""
                    )
                    with pytest.raises(grpc.aio.AioRpcError) as info:
                        await upload(iter([good, bad]))  # a bad second chunk too
                    assert info.value.code() in (
                        grpc.StatusCode.INVALID_ARGUMENT,
                        grpc.StatusCode.INTERNAL,  # a write into the stream the server closed
                    )
            assert await srv.projects() == []
            assert not (data / recording.name).exists()

    run(main)


# ---------------------------------------------------------------- digest sent last


def _uuid_of(path: Path) -> str:
    return path.name[: -len(layout.FILE_SUFFIX)]


def digest_last_chunks(path: Path, sha: str | None = None) -> list[handoff_pb2.UploadChunk]:
    """The chunks a client sends when it hashes while streaming: a header without sha256,
    the digest (``sha``, default the true one) in the last chunk."""
    chunks = chunks_of(path, sha="")
    chunks[-1].sha256 = file_sha256(path) if sha is None else sha
    return chunks


def test_digest_sent_last_is_verified_and_keyed_by_name(recording: Path, data: Path) -> None:
    size = recording.stat().st_size

    async def main() -> None:
        async with serving(data) as srv:
            # a wrong digest in the last chunk: DATA_LOSS, the partial discarded
            code, details = await rejected(
                srv.address, digest_last_chunks(recording, hashlib.sha256(b"x").hexdigest())
            )
            assert code == grpc.StatusCode.DATA_LOSS and "sha256" in details
            assert parts(data) == [] and await srv.projects() == []
            # no digest at all: refused, but the bytes stay for a resume that sends it
            code, details = await rejected(srv.address, chunks_of(recording, sha=""))
            assert code == grpc.StatusCode.INVALID_ARGUMENT and "sha256" in details
            assert [p.name for p in parts(data)] == [f"{_uuid_of(recording)}-{size}.part"]
            assert await srv.held("", size, recording.name) == size
            # a last-chunk digest that contradicts the header's
            chunks = chunks_of(recording)
            chunks[-1].sha256 = hashlib.sha256(b"y").hexdigest()
            code, _ = await rejected(srv.address, chunks)
            assert code == grpc.StatusCode.INVALID_ARGUMENT
            assert await srv.projects() == []
            sha_part = f"{file_sha256(recording)}-{size}.part"  # kept, like any refused commit
            assert sorted(p.name for p in parts(data)) == sorted(
                [sha_part, f"{_uuid_of(recording)}-{size}.part"]
            )
            # the resume sends only the digest: one message, no data
            tail = handoff_pb2.UploadChunk(offset=size, sha256=file_sha256(recording))
            tail.header.CopyFrom(chunks_of(recording, sha="")[0].header)
            resp = await raw_upload(srv.address, [tail])
            assert resp.received_bytes == 0 and not resp.already_present
            assert [p.uuid for p in await srv.projects()] == [_uuid_of(recording)]
            assert (data / recording.name).read_bytes() == recording.read_bytes()
            assert [p.name for p in parts(data)] == [sha_part]  # the name-keyed one is placed
            # now served: asked by name, the server says so (the client then sends the digest)
            async with grpc.aio.insecure_channel(srv.address) as ch:
                stub = handoff_pb2_grpc.HandoffServiceStub(ch)
                st = await stub.GetUploadStatus(
                    handoff_pb2.UploadStatusRequest(size=size, name=recording.name)
                )
                assert st.project_exists and not st.complete and st.received_bytes == 0
                st = await stub.GetUploadStatus(
                    handoff_pb2.UploadStatusRequest(
                        sha256=file_sha256(recording), size=size, name=recording.name
                    )
                )
                assert st.complete and st.project_uuid == _uuid_of(recording)
                with pytest.raises(grpc.aio.AioRpcError) as info:  # neither digest nor name
                    await stub.GetUploadStatus(handoff_pb2.UploadStatusRequest(size=size))
                assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT
            # a digest-last upload of a served project is refused before any byte is written;
            # only its first message (header + data) is sent: with more to send, a client
            # still writing into the refused stream may see INTERNAL, and a served project
            # leaves no rejection record to read the reason from (failed once in CI)
            code, _ = await rejected(srv.address, digest_last_chunks(recording)[:1])
            assert code == grpc.StatusCode.FAILED_PRECONDITION
            assert [p.name for p in parts(data)] == [sha_part]

    run(main)


def test_file_changed_between_attempts_restarts_from_zero(recording: Path, data: Path) -> None:
    """Same name and size, other bytes (the prefix the server holds is stale): the resumed
    upload's digest does not match, the server discards its part, the client starts over
    once, and the server ends up with exactly the file as it is now."""
    size = recording.stat().st_size
    blob = bytearray(recording.read_bytes())
    with ProjectReader(recording) as reader:
        first_image = _text(reader.index_tables().images[layout.COL_UUID].tolist()[0])
        pixels = bytes(reader.read_image(first_image, with_data=True).data)
    at = bytes(blob).find(pixels[:256])
    assert 0 < at < 3 * CHUNK - 300  # pixel bytes inside what the server will hold

    class Cut(Exception):
        pass

    async def main() -> None:
        async with serving(data) as srv:

            async def cut_after_three(offset: int, index: int) -> None:
                if index == 3:
                    while await srv.held("", size, recording.name) < offset:
                        await asyncio.sleep(0.01)
                    raise Cut

            with pytest.raises(Cut):
                await HandoffClient(srv.address, chunk_size=CHUNK).handoff(
                    recording, chunk_hook=cut_after_three
                )
            blob[at + 100] ^= 0xFF  # one pixel changes; still a valid project, same size
            recording.write_bytes(bytes(blob))
            out = await HandoffClient(srv.address, chunk_size=CHUNK, backoff=FAST).handoff(
                recording
            )
            # the server refuses the held bytes at the first message (their BLAKE3 differs
            # from the client's resume_digest): DATA_LOSS, or INTERNAL for the write into the
            # stream it closed, followed by its recorded DATA_LOSS; then once more from 0
            assert [a.offset for a in out.attempts] == [3 * CHUNK, 0]
            assert out.attempts[0].error in ("DATA_LOSS", "INTERNAL")
            assert out.attempts[1].error == ""
            assert out.digest_algorithm == "blake3"
            assert out.digest == blake3.blake3(bytes(blob)).hexdigest()
            assert (data / recording.name).read_bytes() == bytes(blob)
            assert [p.uuid for p in await srv.projects()] == [out.project_uuid]
            assert parts(data) == []

    run(main)


# ---------------------------------------------------------------- digest negotiation


def blake3_chunks(
    path: Path, digest: str | None = None, start: int = 0, resume_digest: str = ""
) -> list[handoff_pb2.UploadChunk]:
    """The chunks a BLAKE3 client sends from ``start``: no crc32, the file's BLAKE3 (``digest``,
    default the true one) in the last chunk, ``resume_digest`` in the header."""
    blob = path.read_bytes()
    out = [
        handoff_pb2.UploadChunk(offset=off, data=blob[off : off + CHUNK])
        for off in range(start, len(blob), CHUNK)
    ]
    out[0].header.CopyFrom(
        handoff_pb2.UploadHeader(
            name=path.name,
            size=len(blob),
            digest_algorithm="blake3",
            resume_digest=resume_digest,
        )
    )
    out[-1].digest = blake3.blake3(blob).hexdigest() if digest is None else digest
    return out


async def listed_algorithms(address: str, path: Path) -> list[str]:
    async with grpc.aio.insecure_channel(address) as ch:
        st = await handoff_pb2_grpc.HandoffServiceStub(ch).GetUploadStatus(
            handoff_pb2.UploadStatusRequest(size=path.stat().st_size, name=path.name)
        )
    return list(st.digest_algorithms)


def test_header_digest_algorithm_rules() -> None:
    good = layout.file_name(str(uuid_mod.uuid4()))
    uuid = good[: -len(layout.FILE_SUFFIX)]
    b3 = blake3.blake3(b"x").hexdigest()
    assert validate_header(UploadHeader(good, "", 10, "blake3"), 10) == uuid
    assert validate_header(UploadHeader(good, b3, 10, "blake3", b3), 10) == uuid
    assert validate_header(UploadHeader(good, "", 10, "sha256"), 10) == uuid
    for bad, algorithms in (
        (UploadHeader(good, "", 10, "md5"), ("sha256", "blake3")),
        (UploadHeader(good, "", 10, "blake3"), ("sha256",)),  # a server without BLAKE3
        (UploadHeader(good, "", 10, "blake3", "XY" * 32), ("sha256", "blake3")),
    ):
        with pytest.raises(InvalidArgument):
            validate_header(bad, 10, algorithms)


def test_new_client_uses_blake3_and_an_old_style_client_still_sha256(
    recording: Path, data: Path, tmp_path: Path
) -> None:
    twin_dir = tmp_path / "twin"
    twin_dir.mkdir()
    twin = write_project(twin_dir, seed=1)  # another project, handed off the old way

    async def main() -> None:
        async with serving(data) as srv:
            assert await listed_algorithms(srv.address, recording) == ["blake3"]
            new = await HandoffClient(srv.address, chunk_size=CHUNK).handoff(recording)
            assert new.digest_algorithm == "blake3" and new.sha256 == ""
            assert new.digest == blake3.blake3(recording.read_bytes()).hexdigest()
            old = await HandoffClient(srv.address, chunk_size=CHUNK, digest="sha256").handoff(
                twin
            )
            assert old.digest_algorithm == "sha256"
            assert old.sha256 == old.digest == file_sha256(twin)
            assert sorted(p.uuid for p in await srv.projects()) == sorted(
                [_uuid_of(recording), _uuid_of(twin)]
            )
            for path in (recording, twin):
                assert (data / path.name).read_bytes() == path.read_bytes()
            # the same files again: already present, nothing sent, whichever digest is used
            for path, digest in ((recording, "sha256"), (twin, "auto"), (recording, "auto")):
                again = await HandoffClient(
                    srv.address, chunk_size=CHUNK, digest=digest
                ).handoff(path)
                assert again.already_present and again.bytes_sent == 0
            assert parts(data) == []

    run(main)


def test_new_client_against_a_server_that_only_knows_sha256(recording: Path, data: Path) -> None:
    size = recording.stat().st_size

    async def main() -> None:
        async with serving(data, digests=("sha256",)) as srv:
            assert await listed_algorithms(srv.address, recording) == []
            # a BLAKE3 upload is refused by such a server before any byte is kept
            code, details = await rejected(srv.address, blake3_chunks(recording)[:1])
            assert code == grpc.StatusCode.INVALID_ARGUMENT and "blake3" in details
            assert parts(data) == []
            # the client sees no BLAKE3 listed: sha256 with crc32 chunks, resumable as ever
            class Cut(Exception):
                pass

            async def cut_after_two(offset: int, index: int) -> None:
                if index == 2:
                    while await srv.held("", size, recording.name) < offset:
                        await asyncio.sleep(0.01)
                    raise Cut

            with pytest.raises(Cut):
                await HandoffClient(srv.address, chunk_size=CHUNK).handoff(
                    recording, chunk_hook=cut_after_two
                )
            out = await HandoffClient(srv.address, chunk_size=CHUNK).handoff(recording)
            assert out.digest_algorithm == "sha256" and out.sha256 == file_sha256(recording)
            assert [a.offset for a in out.attempts] == [2 * CHUNK]
            assert out.bytes_sent == size - 2 * CHUNK
            assert (data / recording.name).read_bytes() == recording.read_bytes()

    run(main)


def test_blake3_upload_is_verified_and_a_resume_must_match_the_held_bytes(
    recording: Path, data: Path
) -> None:
    size = recording.stat().st_size
    blob = recording.read_bytes()
    part = f"{_uuid_of(recording)}-{size}.part"

    async def main() -> None:
        async with serving(data) as srv:
            # a wrong BLAKE3 in the last chunk: DATA_LOSS, the partial discarded
            code, details = await rejected(
                srv.address, blake3_chunks(recording, blake3.blake3(b"x").hexdigest())
            )
            assert code == grpc.StatusCode.DATA_LOSS and "blake3" in details
            assert parts(data) == [] and await srv.projects() == []
            # bytes altered in flight (no crc32 to catch them): the BLAKE3 does, at the end
            chunks = blake3_chunks(recording)
            bad = bytearray(chunks[1].data)
            bad[7] ^= 1
            chunks[1].data = bytes(bad)
            code, _ = await rejected(srv.address, chunks)
            assert code == grpc.StatusCode.DATA_LOSS
            assert parts(data) == [] and await srv.projects() == []
            # the last chunk without its digest: refused, the bytes kept for a resume
            chunks = blake3_chunks(recording, digest="")
            code, details = await rejected(srv.address, chunks)
            assert code == grpc.StatusCode.INVALID_ARGUMENT and "blake3" in details
            assert [p.name for p in parts(data)] == [part]
            # a resume whose resume_digest does not match the held bytes: DATA_LOSS, and they
            # are discarded (the resume point never covers bytes the client did not send)
            (data / INCOMING_DIR / part).write_bytes(blob[: 2 * CHUNK - 1] + b"\0")
            true_prefix = blake3.blake3(blob[: 2 * CHUNK]).hexdigest()
            code, details = await rejected(
                srv.address, blake3_chunks(recording, start=2 * CHUNK, resume_digest=true_prefix)
            )
            assert code == grpc.StatusCode.DATA_LOSS and "resume_digest" in details
            assert parts(data) == [] and await srv.held("", size, recording.name) == 0
            # a resume with no resume_digest is refused the same way
            (data / INCOMING_DIR / part).write_bytes(blob[: 2 * CHUNK])
            code, _ = await rejected(srv.address, blake3_chunks(recording, start=2 * CHUNK))
            assert code == grpc.StatusCode.DATA_LOSS and parts(data) == []
            # held bytes that match: the resume appends only the rest and the file is placed
            (data / INCOMING_DIR / part).write_bytes(blob[: 2 * CHUNK])
            resp = await raw_upload(
                srv.address, blake3_chunks(recording, start=2 * CHUNK, resume_digest=true_prefix)
            )
            assert resp.received_bytes == size - 2 * CHUNK and not resp.already_present
            assert (data / recording.name).read_bytes() == blob
            assert [p.uuid for p in await srv.projects()] == [_uuid_of(recording)]
            assert parts(data) == []

    run(main)


def test_client_resumes_a_blake3_upload_after_a_cut_and_restarts_when_held_bytes_differ(
    recording: Path, data: Path
) -> None:
    size = recording.stat().st_size
    part = f"{_uuid_of(recording)}-{size}.part"

    class Cut(Exception):
        pass

    async def main() -> None:
        async with serving(data) as srv:

            async def cut_after_three(offset: int, index: int) -> None:
                if index == 3:
                    while await srv.held("", size, recording.name) < offset:
                        await asyncio.sleep(0.01)
                    raise Cut

            with pytest.raises(Cut):
                await HandoffClient(srv.address, chunk_size=CHUNK).handoff(
                    recording, chunk_hook=cut_after_three
                )
            # one held byte is damaged on the server's disk: the resume is refused, the
            # client starts once more from byte 0 and the placed file is the client's
            held = data / INCOMING_DIR / part
            damaged = bytearray(held.read_bytes())
            damaged[CHUNK + 5] ^= 0xFF
            held.write_bytes(bytes(damaged))
            out = await HandoffClient(srv.address, chunk_size=CHUNK, backoff=FAST).handoff(
                recording
            )
            assert [a.offset for a in out.attempts] == [3 * CHUNK, 0]
            assert out.attempts[0].error in ("DATA_LOSS", "INTERNAL")
            assert out.bytes_sent == size + (out.attempts[0].sent)
            assert out.digest_algorithm == "blake3"
            assert (data / recording.name).read_bytes() == recording.read_bytes()
            assert parts(data) == []

    run(main)


def _text(value: object) -> str:
    return value.decode() if isinstance(value, bytes) else str(value)
