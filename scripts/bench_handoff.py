"""Handoff throughput beside a plain socket copy of the same file over loopback, same run.

Usage: ``python scripts/bench_handoff.py [--mib 200] [--chunk-mib 1] [--repeat 3]
[--modes cache,durable] [--digests auto,sha256] [--transports bulk,grpc]
[--cache-dir /dev/shm] [--durable-dir DIR]``

Writes a recorder project of about ``--mib`` MiB (random rgb8 images) into a temp folder
(on the cache dir, so reading it costs the same in every mode), then, ``--repeat`` times,
interleaved (floors, then socket copy and handoff per mode -- in alternating order -- and
again):

* handoff: ``sensorvault serve`` runs as a separate process on 127.0.0.1 with an empty data
  folder; :class:`server.handoff_client.HandoffClient` hands the file off, once per
  ``--transports`` x ``--digests`` in the same interleaved run. Transports: ``bulk`` (the
  default handoff: the bytes go over the server's bulk port, negotiated by OpenBulk, sent
  with ``socket.sendfile``, committed by CommitBulk) and ``grpc`` (``handoff (grpc data)``:
  the bytes as UploadChunks in the gRPC stream, as before the bulk port). Digests: ``auto``
  (BLAKE3 negotiated, no chunk crc32) and ``sha256`` (sha256, and a crc32 per chunk on the
  gRPC path, as clients before BLAKE3); the digest is computed while sending and sent last;
  the server hashes, fsyncs, verifies the project, places it and indexes it;
* socket copy: a separate receiver process writes what arrives on a loopback TCP socket to a
  file in a temp folder (``recv_into`` a 1 MiB buffer, ``write``), fsyncs and acknowledges
  with one byte; the sender uses ``socket.sendfile``. (1 MiB, as the bulk listener: with 4 MiB
  writes this VM's ext4 spent 1-3 s of system CPU per 200 MiB under writeback, which made
  the durable baseline slower than the handoff);
* gRPC floor: the same bytes client-streamed in the same chunks to a grpc.aio servicer (a
  separate process) that only counts them -- what Python gRPC itself costs; both processes
  with the allocator settings the handoff uses (:mod:`server.malloc_tuning`), and once more
  with glibc's defaults (``floor, glibc defaults``) to show what those settings are worth.

Both receivers fsync what they wrote, the same way (write the chunks, one fsync at the end;
the handoff also fsyncs two directory entries). The modes differ only in where they write:

* ``cache``: a tmpfs folder (``--cache-dir``, default /dev/shm): fsync returns at once, so
  this is the "to page cache" figure -- the transfer's own cost;
* ``durable``: a folder on the real disk (``--durable-dir``, default the system temp dir):
  the fsync waits for the disk, whose throttled write rate then bounds both transfers.

Prints MiB/s (median, min-max of the runs) per mode, the ratio to the socket copy, the
handoff's parts (client hash, streaming, server-side finish) and the CPU seconds each side
spent.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import resource
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
import uuid as uuid_mod
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from recorder import layout
from recorder.h5writer import ProjectWriter
from recorder.model import Header, Image
from server.handoff import CHUNK_SIZE
from server.handoff_client import HandoffClient

MIB = 1 << 20

RECEIVER = r"""
import os, socket, sys
out = sys.argv[1]
srv = socket.create_server(("127.0.0.1", 0))
print(srv.getsockname()[1], flush=True)
conn, _ = srv.accept()
size = int.from_bytes(conn.recv(8, socket.MSG_WAITALL), "big")
buf = bytearray(1 << 20)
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
import asyncio, sys
import grpc
from server.api.v1 import handoff_pb2, handoff_pb2_grpc
from server.malloc_tuning import keep_large_buffers
if sys.argv[1] == "tuned":
    keep_large_buffers()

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


def socket_copy(path: Path, workdir: Path, cpu: list[float] | None = None) -> float:
    """Seconds to send ``path`` over a loopback TCP socket to a receiver process that writes
    it into ``workdir`` and fsyncs it before acknowledging; ``cpu`` gets the CPU seconds of
    sender and receiver appended."""
    out = workdir / "copy.bin"
    proc = subprocess.Popen(
        [sys.executable, "-c", RECEIVER, str(out)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert proc.stdout is not None
        port = int(proc.stdout.readline())
        size = path.stat().st_size
        receiver_cpu0, sender_cpu0 = _proc_cpu(proc.pid), _own_cpu()
        started = time.perf_counter()
        with socket.create_connection(("127.0.0.1", port)) as s, open(path, "rb") as f:
            s.sendall(size.to_bytes(8, "big"))
            s.sendfile(f)
            ack = s.recv(1)
        seconds = time.perf_counter() - started
        if cpu is not None:
            cpu += [_own_cpu() - sender_cpu0, _proc_cpu(proc.pid) - receiver_cpu0]
        if ack != b"k":
            raise RuntimeError("socket copy incomplete")
        return seconds
    finally:
        proc.wait(timeout=60)
        out.unlink(missing_ok=True)


def _proc_cpu(pid: int) -> float:
    """CPU seconds (user + system, all threads) of a live process."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _own_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def grpc_floor(path: Path, chunk: int, tuned: bool = True) -> float:
    """Seconds to client-stream ``path`` to a servicer that discards it (separate process);
    ``tuned``: both sides with :func:`server.malloc_tuning.keep_large_buffers` (this process
    keeps it once applied, so run the untuned floors in a fresh process: see main)."""
    import grpc

    from server.api.v1 import handoff_pb2, handoff_pb2_grpc

    mode = "tuned" if tuned else "default"
    proc = subprocess.Popen(
        [sys.executable, "-c", GRPC_SINK, mode], stdout=subprocess.PIPE, text=True
    )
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


UNTUNED_FLOOR = r"""
import json, sys
from pathlib import Path
sys.path[:0] = [sys.argv[3]]
from bench_handoff import grpc_floor
print(json.dumps(grpc_floor(Path(sys.argv[1]), int(sys.argv[2]), tuned=False)))
"""


def grpc_floor_untuned(path: Path, chunk: int) -> float:
    """:func:`grpc_floor` with glibc's allocator defaults, in a fresh client process."""
    out = subprocess.run(
        [sys.executable, "-c", UNTUNED_FLOOR, str(path), str(chunk), str(Path(__file__).parent)],
        check=True,
        capture_output=True,
        text=True,
    )
    return float(out.stdout.strip().splitlines()[-1])


def handoff_once(
    path: Path, workdir: Path, chunk: int, digest: str = "auto", bulk: bool = True
) -> dict[str, float]:
    """One handoff of ``path`` to a fresh ``sensorvault serve`` whose data folder is in
    ``workdir``: seconds in total and per part, and the CPU seconds of client and server."""
    data = Path(tempfile.mkdtemp(dir=workdir))
    proc = subprocess.Popen(
        ["sensorvault", "serve", "--data", str(data), "--listen", "127.0.0.1:0", "--json-ready"],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None
        address = json.loads(proc.stdout.readline())["address"]
        client = HandoffClient(address, chunk_size=chunk, digest=digest, bulk=bulk)
        marks: list[float] = []  # [status answered, last chunk written to the stream]

        def progress(done: int, total: int) -> None:
            if not marks or (len(marks) == 1 and done == total):
                marks.append(time.perf_counter())

        server_cpu0, client_cpu0 = _proc_cpu(proc.pid), _own_cpu()
        started = time.perf_counter()
        out = asyncio.run(client.handoff(path, progress=progress))
        ended = time.perf_counter()
        server_cpu, client_cpu = _proc_cpu(proc.pid) - server_cpu0, _own_cpu() - client_cpu0
        want = "blake3" if digest == "auto" else digest
        if out.bytes_sent != path.stat().st_size or len(marks) != 2 or (
            out.digest_algorithm != want
        ):
            raise RuntimeError("not one full upload")
        if out.transport != ("bulk" if bulk else "grpc"):
            raise RuntimeError(f"handoff went over {out.transport!r}")
        return {
            "total": ended - started,
            "hash": out.hash_seconds,
            "stream": marks[1] - marks[0],
            "finish": ended - marks[1],
            "client_cpu": client_cpu,
            "server_cpu": server_cpu,
        }
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=30)
        shutil.rmtree(data, ignore_errors=True)


@dataclass(frozen=True)
class Spread:
    median: float
    lo: float
    hi: float

    @classmethod
    def of(cls, values: list[float]) -> Spread:
        return cls(statistics.median(values), min(values), max(values))

    def text(self, digits: int = 0) -> str:
        return f"{self.median:.{digits}f} ({self.lo:.{digits}f}-{self.hi:.{digits}f})"


def main() -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--mib", type=int, default=200)
    ap.add_argument("--chunk-mib", type=float, default=CHUNK_SIZE / MIB)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--modes", default="cache,durable", help="comma list of cache, durable")
    ap.add_argument("--cache-dir", type=Path, default=Path("/dev/shm"))
    ap.add_argument("--durable-dir", type=Path, default=Path(tempfile.gettempdir()))
    ap.add_argument("--no-untuned-floor", action="store_true")
    ap.add_argument("--digests", default="auto,sha256", help=(
        "comma list of client digest modes run side by side: auto (BLAKE3, no chunk crc32), "
        "sha256 (sha256 + crc32 per chunk, as clients before BLAKE3)"))
    ap.add_argument("--transports", default="bulk,grpc", help=(
        "comma list run side by side: bulk (the default handoff, bytes over the bulk port), "
        "grpc (the bytes as UploadChunks over gRPC)"))
    args = ap.parse_args()
    modes = [m for m in args.modes.split(",") if m]
    # (transport, digest) variants, each a row
    digests = [
        (t, d)
        for t in args.transports.split(",") if t
        for d in args.digests.split(",") if d
    ]
    chunk = int(args.chunk_mib * MIB)
    dirs = {"cache": args.cache_dir, "durable": args.durable_dir}
    with contextlib.ExitStack() as stack:
        work = {
            m: Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="bench_handoff_",
                                                                    dir=dirs[m])))
            for m in modes
        }
        src = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="bench_handoff_src_",
                                                                   dir=args.cache_dir)))
        t0 = time.perf_counter()
        path = make_project(src, args.mib)
        size = path.stat().st_size
        mib = size / MIB
        print(f"file: {mib:.1f} MiB project written in {time.perf_counter() - t0:.1f} s; "
              f"{args.repeat} interleaved runs, chunk {args.chunk_mib:g} MiB, "
              f"{os.cpu_count()} cores; modes: "
              + ", ".join(f"{m} -> {dirs[m]}" for m in modes), flush=True)
        sock: dict[str, list[float]] = {m: [] for m in modes}
        sock_cpu: dict[str, list[list[float]]] = {m: [] for m in modes}
        hand: dict[tuple[str, tuple[str, str]], list[dict[str, float]]] = {
            (m, d): [] for m in modes for d in digests
        }
        floor: list[float] = []
        floor_default: list[float] = []
        for i in range(args.repeat):
            floor.append(grpc_floor(path, chunk))
            if not args.no_untuned_floor:
                floor_default.append(grpc_floor_untuned(path, chunk))
            for m in modes:
                # A B, then B A: neither transfer always finds the disk's burst budget spent
                cpu: list[float] = []
                order = digests if i % 2 == 0 else digests[::-1]
                if i % 2 == 0:
                    sock[m].append(socket_copy(path, work[m], cpu))
                for d in order:
                    transport, digest = d
                    hand[m, d].append(
                        handoff_once(path, work[m], chunk, digest, transport == "bulk")
                    )
                if i % 2 == 1:
                    sock[m].append(socket_copy(path, work[m], cpu))
                sock_cpu[m].append(cpu)
        print("MiB/s: median (min-max)")
        f = Spread.of([mib / s for s in floor])
        print(f"gRPC floor (same chunks to a servicer that drops them): {f.text()}")
        if floor_default:
            fd = Spread.of([mib / s for s in floor_default])
            print(f"gRPC floor, glibc defaults: {fd.text()}")
        for m in modes:
            what = {"cache": "to page cache (tmpfs)", "durable": "durable (disk, fsync)"}[m]
            s = Spread.of([mib / x for x in sock[m]])
            print(f"[{m}] {what}")
            print(f"  plain socket copy (sendfile -> recv_into+write+fsync): {s.text()}; CPU s: "
                  f"sender {Spread.of([c[0] for c in sock_cpu[m]]).text(2)}, receiver "
                  f"{Spread.of([c[1] for c in sock_cpu[m]]).text(2)}")
            for d in digests:
                runs = hand[m, d]
                h = Spread.of([mib / x["total"] for x in runs])
                st = Spread.of([mib / x["stream"] for x in runs])
                part = {k: Spread.of([x[k] for x in runs]) for k in runs[0]}
                transport, digest = d
                if transport == "bulk":
                    label = "handoff " + {"auto": "[blake3]", "sha256": "[sha256]"}.get(
                        digest, digest)
                else:
                    label = "handoff (grpc data) " + {
                        "auto": "[blake3]", "sha256": "[sha256+crc32]"}.get(digest, digest)
                print(f"  {label} end to end (send + digest + verify/place/index): "
                      f"{h.text()}; sending part only: {st.text()}")
                print("    parts, s: " + ", ".join(
                    f"{k} {part[k].text(3)}" for k in ("hash", "stream", "finish")))
                print(f"    CPU s: client {part['client_cpu'].text(2)}, "
                      f"server {part['server_cpu'].text(2)}")
                print("    ratio to the socket copy (medians): end to end "
                      f"{h.median / s.median:.2f}, streaming only {st.median / s.median:.2f}; "
                      f"floor / socket copy {f.median / s.median:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
