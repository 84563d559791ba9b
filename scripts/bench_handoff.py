"""Handoff throughput beside a plain socket copy of the same file over loopback, same run.

Usage: ``python scripts/bench_handoff.py [--mib 200] [--chunk-mib 4] [--repeat 3]``

Writes a recorder project of about ``--mib`` MiB (random rgb8 images) into a temp folder,
then, ``--repeat`` times each:

* handoff: ``sensorvault serve`` runs as a separate process on 127.0.0.1 with an empty data
  folder; :class:`server.handoff_client.HandoffClient` streams the file (sha256 first, chunks
  with crc32; the server hashes, fsyncs, verifies the project, places it and indexes it);
* socket copy: a separate receiver process writes what arrives on a loopback TCP socket to a
  file in a temp folder, fsyncs and acknowledges with one byte; the sender uses
  ``socket.sendfile``;
* gRPC floor: the same bytes client-streamed in the same chunks to a grpc.aio servicer (a
  separate process) that only counts them -- what Python gRPC itself costs.

Prints MiB/s for both (median of the runs) and the handoff's parts (client hash, streaming
and server-side finish).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
import uuid as uuid_mod
from pathlib import Path

import numpy as np

from recorder import layout
from recorder.h5writer import ProjectWriter
from recorder.model import Header, Image
from server.handoff_client import HandoffClient

MIB = 1 << 20

RECEIVER = r"""
import os, socket, sys
out = sys.argv[1]
srv = socket.create_server(("127.0.0.1", 0))
print(srv.getsockname()[1], flush=True)
conn, _ = srv.accept()
size = int.from_bytes(conn.recv(8, socket.MSG_WAITALL), "big")
buf = bytearray(4 << 20)
view = memoryview(buf)
got = 0
with open(out, "wb") as f:
    while got < size:
        n = conn.recv_into(view)
        if not n:
            break
        f.write(view[:n])
        got += n
    f.flush()
    os.fsync(f.fileno())
conn.sendall(b"k" if got == size else b"x")
conn.close()
"""


GRPC_SINK = r"""
import asyncio
import grpc
from server.api.v1 import handoff_pb2, handoff_pb2_grpc

class Sink(handoff_pb2_grpc.HandoffServiceServicer):
    async def Upload(self, requests, context):
        n = 0
        async for chunk in requests:
            n += len(chunk.data)
        return handoff_pb2.UploadResponse(received_bytes=n)

async def main():
    opts = [("grpc.max_receive_message_length", 64 << 20)]
    server = grpc.aio.server(options=opts)
    handoff_pb2_grpc.add_HandoffServiceServicer_to_server(Sink(), server)
    print(server.add_insecure_port("127.0.0.1:0"), flush=True)
    await server.start()
    await server.wait_for_termination()

asyncio.run(main())
"""


def make_project(folder: Path, mib: int) -> Path:
    project_uuid = str(uuid_mod.uuid4())
    path = folder / layout.file_name(project_uuid)
    rng = np.random.default_rng(0)
    h, w = 1080, 1920
    n = max(1, round(mib * MIB / (h * w * 3)))
    with ProjectWriter(path, project_uuid=project_uuid, name="bench", frame_id="map") as wr:
        for i in range(n):
            wr.write_image(
                Image(
                    uuid=str(uuid_mod.uuid4()),
                    header=Header(1_000_000_000 + i * 50_000_000, "cam"),
                    height=h,
                    width=w,
                    encoding="rgb8",
                    is_bigendian=False,
                    step=w * 3,
                    data=rng.integers(0, 256, h * w * 3, dtype=np.uint8),
                )
            )
    return path


def socket_copy(path: Path, workdir: Path) -> float:
    out = workdir / "copy.bin"
    proc = subprocess.Popen(
        [sys.executable, "-c", RECEIVER, str(out)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert proc.stdout is not None
        port = int(proc.stdout.readline())
        size = path.stat().st_size
        started = time.perf_counter()
        with socket.create_connection(("127.0.0.1", port)) as s, open(path, "rb") as f:
            s.sendall(size.to_bytes(8, "big"))
            s.sendfile(f)
            ack = s.recv(1)
        seconds = time.perf_counter() - started
        if ack != b"k":
            raise RuntimeError("socket copy incomplete")
        return seconds
    finally:
        proc.wait(timeout=30)
        out.unlink(missing_ok=True)


def grpc_floor(path: Path, chunk: int) -> float:
    """Seconds to client-stream ``path`` to a servicer that discards it (separate process)."""
    import grpc

    from server.api.v1 import handoff_pb2, handoff_pb2_grpc

    proc = subprocess.Popen([sys.executable, "-c", GRPC_SINK], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        port = int(proc.stdout.readline())

        async def go() -> float:
            opts = [("grpc.max_send_message_length", chunk + (1 << 20))]
            async with grpc.aio.insecure_channel(f"127.0.0.1:{port}", options=opts) as ch:
                stub = handoff_pb2_grpc.HandoffServiceStub(ch)
                started = time.perf_counter()
                call = stub.Upload()
                with open(path, "rb") as f:
                    offset = 0
                    while data := f.read(chunk):
                        await call.write(handoff_pb2.UploadChunk(offset=offset, data=data))
                        offset += len(data)
                await call.done_writing()
                resp = await call
                if resp.received_bytes != path.stat().st_size:
                    raise RuntimeError("gRPC floor: bytes lost")
                return time.perf_counter() - started

        return asyncio.run(go())
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def handoff_once(path: Path, workdir: Path, chunk: int) -> dict[str, float]:
    data = Path(tempfile.mkdtemp(dir=workdir))
    proc = subprocess.Popen(
        ["sensorvault", "serve", "--data", str(data), "--listen", "127.0.0.1:0", "--json-ready"],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None
        address = json.loads(proc.stdout.readline())["address"]
        client = HandoffClient(address, chunk_size=chunk)
        marks: list[float] = []  # [status answered, last chunk written to the stream]

        def progress(done: int, total: int) -> None:
            if not marks or (len(marks) == 1 and done == total):
                marks.append(time.perf_counter())

        started = time.perf_counter()
        out = asyncio.run(client.handoff(path, progress=progress))
        ended = time.perf_counter()
        if out.bytes_sent != path.stat().st_size or len(marks) != 2:
            raise RuntimeError("not one full upload")
        return {
            "total": ended - started,
            "hash": out.hash_seconds,
            "stream": marks[1] - marks[0],
            "finish": ended - marks[1],
        }
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=30)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mib", type=int, default=200)
    ap.add_argument("--chunk-mib", type=float, default=4.0)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench_handoff_") as tmp:
        work = Path(tmp)
        t0 = time.perf_counter()
        path = make_project(work, args.mib)
        size = path.stat().st_size
        print(f"file: {size / MIB:.1f} MiB project written in {time.perf_counter() - t0:.1f} s")
        sock, hand, floor = [], [], []
        for _ in range(args.repeat):
            sock.append(socket_copy(path, work))
            floor.append(grpc_floor(path, int(args.chunk_mib * MIB)))
            hand.append(handoff_once(path, work, int(args.chunk_mib * MIB)))
        mib = size / MIB
        s_med = statistics.median(sock)
        h_med = statistics.median(h["total"] for h in hand)
        st_med = statistics.median(h["stream"] for h in hand)
        print(
            f"plain socket copy (sendfile -> recv_into+write+fsync): median {s_med:.3f} s "
            f"= {mib / s_med:.0f} MiB/s   runs {[round(mib / s) for s in sock]}"
        )
        f_med = statistics.median(floor)
        print(
            f"gRPC floor (client-streaming the bytes to a servicer that drops them): median "
            f"{f_med:.3f} s = {mib / f_med:.0f} MiB/s   runs {[round(mib / s) for s in floor]}"
        )
        print(
            f"handoff end to end (sha256 + stream + verify/place/index): median {h_med:.3f} s "
            f"= {mib / h_med:.0f} MiB/s   runs {[round(mib / h['total']) for h in hand]}"
        )
        print(
            f"  of which streaming only: median {st_med:.3f} s = {mib / st_med:.0f} MiB/s; "
            f"client sha256 {statistics.median(h['hash'] for h in hand):.3f} s; "
            f"server finish {statistics.median(h['finish'] for h in hand):.3f} s"
        )
        print(
            f"handoff / socket copy (end to end): {s_med / h_med:.2f}; "
            f"streaming only: {s_med / st_med:.2f}  (chunk {args.chunk_mib} MiB, "
            f"{os.cpu_count()} cores)"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
