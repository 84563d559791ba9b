"""Case 6: security against real server processes. Without --listen only loopback is bound;
with a token every writing RPC (every method of the writing services, found from the proto
descriptors) refuses a missing or wrong token with UNAUTHENTICATED while reading RPCs stay
open (the policy in server/auth.py and README "Access"); TLS round trip with a self-signed
certificate; message size limits; no request reads or writes outside the data folder.
(In-process token/TLS/path-name checks of the handoff are in tests/test_handoff.py; the
upload size limit in test_cli_upload_limit_is_one_error_line.)"""

from __future__ import annotations

import asyncio
import json
import os
import socket
import subprocess
import time
import uuid as uuid_mod
from pathlib import Path
from typing import Any

import grpc
import pytest
from faults import LOOPBACK, Procs, clean_env, cli, folder_state, serve, sha, write_project
from google.protobuf import message_factory
from grpc_health.v1 import health_pb2, health_pb2_grpc
from test_handoff import make_cert

from server.api.v1 import handoff_pb2, labels_pb2, meta_pb2, query_pb2, transforms_pb2
from server.auth import WRITING_SERVICES
from server.client import Client, RemoteError
from server.handoff_client import HandoffClient, HandoffFailed
from server.query import Query

SERVICES = [
    s
    for m in (handoff_pb2, labels_pb2, meta_pb2, query_pb2, transforms_pb2)
    for s in m.DESCRIPTOR.services_by_name.values()
]
TOKEN = "s3cret-t0ken"
BAD_TOKENS: list[tuple[tuple[str, str], ...]] = [
    (),
    (("authorization", "Bearer wrong"),),
    (("authorization", f"Bearer {TOKEN}x"),),
    (("authorization", f"bearer {TOKEN}"),),
    (("authorization", TOKEN),),
    (("authorization", f"Basic {TOKEN}"),),
    (("x-token", TOKEN),),
]


def _call(ch: grpc.Channel, method: Any, metadata: tuple[tuple[str, str], ...]) -> str:
    """Call ``method`` with an empty request; the status code name."""
    cls = message_factory.GetMessageClass(method.input_type)
    path = f"/{method.containing_service.full_name}/{method.name}"
    ser, des = cls.SerializeToString, (lambda b: b)
    try:
        if method.client_streaming:
            ch.stream_unary(path, ser, des)(iter([cls()]), metadata=metadata, timeout=20)
        elif method.server_streaming:
            list(ch.unary_stream(path, ser, des)(cls(), metadata=metadata, timeout=20))
        else:
            ch.unary_unary(path, ser, des)(cls(), metadata=metadata, timeout=20)
    except grpc.RpcError as err:
        return str(err.code().name)  # type: ignore[attr-defined]
    return "OK"


@pytest.fixture(scope="module")
def secured(tmp_path_factory: pytest.TempPathFactory) -> Any:
    data = tmp_path_factory.mktemp("data")
    project = write_project(data, images=4, seed=1)
    with Procs() as procs:
        _, address, _ = serve(procs, data, "--token", TOKEN, "--max-message-mib", "1")
        yield address, data, project


def test_every_writing_rpc_refuses_7_missing_or_wrong_tokens(secured: Any) -> None:
    address, data, _ = secured
    before = folder_state(data)
    writing = [m for s in SERVICES if s.full_name in WRITING_SERVICES for m in s.methods]
    assert {m.name for m in writing} == {
        "GetUploadStatus", "Upload", "OpenBulk", "CommitBulk", "AddLabels"
    }
    with grpc.insecure_channel(address) as ch:
        for method in writing:
            for md in BAD_TOKENS:
                assert _call(ch, method, md) == "UNAUTHENTICATED", (method.name, md)
            # the right token gets past the check (then the empty request is refused)
            good = _call(ch, method, (("authorization", f"Bearer {TOKEN}"),))
            assert good not in ("UNAUTHENTICATED", "INTERNAL", "UNKNOWN"), method.name
    assert folder_state(data) == before
    assert not list((data / ".incoming").glob("*.part"))


def test_reading_rpcs_stay_open_without_a_token(secured: Any) -> None:
    address, _, project = secured
    reading = [m for s in SERVICES if s.full_name not in WRITING_SERVICES for m in s.methods]
    assert len(reading) >= 7
    with grpc.insecure_channel(address) as ch:
        for method in reading:
            assert _call(ch, method, ()) not in ("UNAUTHENTICATED", "INTERNAL", "UNKNOWN")
        health = health_pb2_grpc.HealthStub(ch).Check(health_pb2.HealthCheckRequest())
        assert health.status == health_pb2.HealthCheckResponse.SERVING
    with Client(address) as c:
        assert [p.uuid for p in c.projects()] == [project.stem]


def test_message_size_limit_is_enforced(secured: Any, tmp_path: Path) -> None:
    address, data, project = secured
    big = query_pb2.Query(uuids=[str(uuid_mod.uuid4()) for _ in range(40_000)])  # ~1.5 MiB
    assert big.ByteSize() > 1 << 20
    with grpc.insecure_channel(address, options=[("grpc.max_send_message_length", 8 << 20)]) as ch:
        stub = ch.unary_stream(
            "/sensorvault.v1.QueryService/Query", query_pb2.Query.SerializeToString
        )
        with pytest.raises(grpc.RpcError) as info:
            list(stub(big, timeout=20))
        assert info.value.code() is grpc.StatusCode.RESOURCE_EXHAUSTED  # type: ignore[attr-defined]
    # an upload whose chunks exceed the message limit is refused, and nothing is placed
    robot = tmp_path / "robot"
    robot.mkdir()
    upload = write_project(robot, images=30, width=160, height=120, seed=2)
    # over the gRPC data path (its chunks are messages; the bulk port has no message limit)
    client = HandoffClient(address, token=TOKEN, chunk_size=2 << 20, bulk=False)
    with pytest.raises(HandoffFailed) as failed:
        asyncio.run(client.handoff(upload, max_attempts=2))
    assert failed.value.code in (grpc.StatusCode.RESOURCE_EXHAUSTED, grpc.StatusCode.INTERNAL)
    assert not (data / upload.name).exists()
    with Client(address) as c:
        assert c.health() == "SERVING" and [p.uuid for p in c.projects()] == [project.stem]


def _listening(pid: int) -> list[str]:
    """Local addresses of the TCP sockets ``pid`` listens on (from /proc)."""
    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    out = []
    for table in ("tcp", "tcp6"):
        with open(f"/proc/net/{table}") as f:
            next(f)
            for line in f:
                cols = line.split()
                if cols[3] == "0A" and cols[9] in inodes:  # LISTEN
                    out.append(cols[1])
    return out


def test_without_listen_only_loopback_is_bound(tmp_path: Path) -> None:
    deadline = time.monotonic() + 60  # another test may hold the default port a moment
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex((LOOPBACK, 9090)) != 0:
                break
        time.sleep(0.5)
    with Procs() as procs:
        proc = procs.start(cli("serve", "--data", tmp_path, "--json-ready"))
        line = proc.out.wait(lambda s: s.startswith("{"), 60)
        assert line is not None, proc.err.join()
        assert json.loads(line)["address"] == "127.0.0.1:9090"
        bound = _listening(proc.popen.pid)
    assert bound, "no listening socket found"
    # /proc/net/tcp(6): hex 127.0.0.1 as IPv4 or IPv4-mapped IPv6; nothing on 0.0.0.0 / ::
    loopback = {"0100007F", "0000000000000000FFFF00000100007F"}
    assert all(a.split(":")[0] in loopback for a in bound), bound


def test_tls_round_trip_with_a_self_signed_certificate(tmp_path: Path) -> None:
    cert, key = make_cert(tmp_path)
    data = tmp_path / "data"
    data.mkdir()
    robot = tmp_path / "robot"
    robot.mkdir()
    upload = write_project(robot, images=3, seed=5)
    with Procs() as procs:
        _, address, _ = serve(
            procs, data, "--tls-cert", str(cert), "--tls-key", str(key), "--token", TOKEN
        )
        env = clean_env(SENSORVAULT_TOKEN=TOKEN)
        done = subprocess.run(
            cli("handoff", upload, "--server", address, "--tls-ca", cert, "--json"),
            capture_output=True, text=True, env=env, timeout=120,
        )  # fmt: skip
        assert done.returncode == 0, done.stderr
        listed = subprocess.run(
            cli("projects", "--server", address, "--tls-ca", cert),
            capture_output=True, text=True, env=env, timeout=60,
        )  # fmt: skip
        assert listed.returncode == 0 and upload.stem in listed.stdout, listed.stderr
        with Client(address, tls_ca=cert) as c:
            results = list(c.query(Query(with_data=True)))
            assert len(results) == 3 and all(len(r.image.data) == 64 * 48 * 3 for r in results)
        with Client(address, timeout=5) as plain, pytest.raises(RemoteError) as info:
            plain.projects()  # plaintext to a TLS port: refused
        assert info.value.code == "UNAVAILABLE"


def test_no_request_reads_or_writes_outside_the_data_folder(tmp_path: Path) -> None:
    data, outside = tmp_path / "data", tmp_path / "outside"
    data.mkdir()
    outside.mkdir()
    project = write_project(data, images=3, seed=6)
    elsewhere = write_project(outside, images=2, seed=7)
    os.symlink(elsewhere, data / elsewhere.name)  # a symlink out: never served
    robot = tmp_path / "robot"
    robot.mkdir()
    upload = write_project(robot, images=2, seed=8)
    outside_before = folder_state(outside)
    with Procs() as procs:
        _, address, ready = serve(procs, data)
        assert ready["projects"] == 1 and len(ready["skipped"]) == 1
        with Client(address) as c:
            assert [p.uuid for p in c.projects()] == [project.stem]
            datum = next(iter(c.query(Query()))).uuid
            for bad in ("../outside", "/etc/passwd", f"{project.stem}/../x", f"../{project.stem}",
                        elsewhere.stem, f"{uuid_mod.uuid4()}/{uuid_mod.uuid4()}"):
                for call in (
                    lambda b=bad: list(c.query(Query(projects=(b,)))),
                    lambda b=bad: c.frames(b),
                    lambda b=bad: c.add_labels(datum, "c", ["x"], project=b),
                    lambda b=bad: c.add_labels(b, "c", ["x"]),
                ):
                    with pytest.raises(RemoteError) as info:
                        call()
                    assert info.value.code in ("INVALID_ARGUMENT", "NOT_FOUND"), bad
            # the served file swapped for a symlink out of the folder: reads and label
            # writes are refused, the outside file is not touched
            original = data / project.name
            keep = tmp_path / "keep.h5"
            os.rename(original, keep)
            os.symlink(elsewhere, original)
            with pytest.raises(RemoteError) as info:
                list(c.query(Query(with_data=True)))
            assert info.value.code == "PERMISSION_DENIED"
            with pytest.raises(RemoteError) as info:
                c.add_labels(datum, "c", ["x"])
            assert info.value.code == "PERMISSION_DENIED"
            original.unlink()
            os.rename(keep, original)
        # an .incoming that is a symlink out of the folder is not written through
        os.symlink(outside, data / ".incoming")
        with pytest.raises(HandoffFailed) as refused:
            asyncio.run(HandoffClient(address).handoff(upload, max_attempts=2))
        assert refused.value.code is grpc.StatusCode.PERMISSION_DENIED
        assert not (data / upload.name).exists()
    assert folder_state(outside) == outside_before
    assert sorted(p.name for p in outside.iterdir()) == [elsewhere.name]
    assert sha(elsewhere) == outside_before[elsewhere.name]


def test_undecodable_requests_are_invalid_argument_after_the_token_check(secured: Any) -> None:
    address, _, _ = secured
    garbage = b"\xff\xff\xff\xff"
    with grpc.insecure_channel(address) as ch:
        query = ch.unary_stream("/sensorvault.v1.QueryService/Query")
        with pytest.raises(grpc.RpcError) as info:
            list(query(garbage, timeout=20))
        assert info.value.code() is grpc.StatusCode.INVALID_ARGUMENT  # type: ignore[attr-defined]
        assert "not a valid protobuf message" in info.value.details()  # type: ignore[attr-defined]
        labels = ch.unary_unary("/sensorvault.v1.LabelService/AddLabels")
        for md, code in (
            ((), grpc.StatusCode.UNAUTHENTICATED),
            ((("authorization", f"Bearer {TOKEN}"),), grpc.StatusCode.INVALID_ARGUMENT),
        ):
            with pytest.raises(grpc.RpcError) as info:
                labels(garbage, metadata=md, timeout=20)
            assert info.value.code() is code  # type: ignore[attr-defined]
