"""``sensorvault handoff``: stream finished recordings to a server, resuming and retrying.

``sensorvault handoff FILE_OR_DIR ... --server HOST:PORT [--token T] [--watch DIR] [--json]``

Files are handed off in the order given; a folder contributes its closed ``<uuid>.h5``
recordings (sorted). While the server is unreachable the client waits with capped
exponential backoff and resumes from what the server already holds. ``--watch DIR`` keeps
polling DIR and hands off each recording once it is closed and settled (never one that is
still being written), remembering what it handed off in ``DIR/.sensorvault-handoff.json``.
A progress bar with MiB/s goes to stderr when it is a terminal; ``--json`` prints one summary
object on stdout at the end. The bytes go over the server's bulk port when it offers one
(``--no-bulk``: always as gRPC messages); the control, the digest and the verification stay
on gRPC either way.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import signal
import sys
import time
from collections.abc import Iterator
from pathlib import Path

from recorder import layout
from recorder.errors import UsageError
from server.auth import token_from
from server.handoff import CHUNK_SIZE, MIB
from server.handoff_client import (
    Backoff,
    HandoffClient,
    HandoffFailed,
    HandoffOutcome,
    Progress,
)
from server.watch import (
    DEFAULT_SETTLE_NS,
    STATE_FILE,
    FileFacts,
    HandedOff,
    state_from_json,
    state_to_json,
    to_hand_off,
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("paths", nargs="*", type=Path, metavar="FILE_OR_DIR")
    parser.add_argument("--server", required=True, metavar="HOST:PORT", help="server address")
    parser.add_argument("--token", default=None, help="bearer token (default: $SENSORVAULT_TOKEN)")
    parser.add_argument("--tls-ca", type=Path, default=None, help="CA certificate (PEM) for TLS")
    parser.add_argument(
        "--watch", type=Path, default=None, metavar="DIR", help="keep handing off DIR"
    )
    parser.add_argument(
        "--interval", type=float, default=2.0, help="--watch poll interval, seconds (default 2)"
    )
    parser.add_argument(
        "--once", action="store_true", help="with --watch: one pass over DIR, then exit"
    )
    parser.add_argument(
        "--chunk-mib",
        type=float,
        default=CHUNK_SIZE / MIB,
        help="upload chunk size in MiB (default %(default)g)",
    )
    parser.add_argument(
        "--give-up-after",
        type=float,
        default=None,
        metavar="SECONDS",
        help="stop waiting for an unreachable server after this long (default: never)",
    )
    parser.add_argument(
        "--no-bulk",
        action="store_true",
        help="stream the bytes over gRPC even when the server offers its bulk port",
    )
    parser.add_argument("--json", action="store_true", help="print a JSON summary on stdout")


# ---------------------------------------------------------------- probing files (I/O)


def is_closed(path: Path) -> bool:
    """True when ``path`` is a recording its writer closed cleanly (read-only probe).

    The superblock must not say "open for writing", and the root attribute
    ``ATTR_CLOSED_CLEANLY`` must be set; the file is opened read-only without HDF5 file
    locking (so the probe never gets in a writer's way), under ``H5_LOCK``.
    """
    import h5py

    from recorder.h5lock import H5_LOCK
    from recorder.superblock import read_superblock

    try:
        sb = read_superblock(path)
    except OSError:
        return False
    if sb is None or sb.status_flags != 0 or sb.stored_eof > path.stat().st_size:
        return False
    with H5_LOCK:
        try:
            with h5py.File(path, "r", locking=False) as f:
                return bool(f.attrs.get(layout.ATTR_CLOSED_CLEANLY, False))
        except (OSError, ValueError, KeyError):
            return False


def facts_of(path: Path) -> FileFacts | None:
    try:
        st = path.stat()
    except OSError:
        return None
    journaled = layout.journal_path(path).exists()
    return FileFacts(path.name, st.st_size, st.st_mtime_ns, is_closed(path), journaled)


def recordings_in(folder: Path) -> Iterator[Path]:
    for entry in sorted(folder.iterdir()):
        if entry.is_file() and layout.project_uuid_from_filename(entry.name) == entry.name[:-3]:
            yield entry


def load_state(folder: Path) -> dict[str, HandedOff]:
    path = folder / STATE_FILE
    try:
        return state_from_json(path.read_text())
    except FileNotFoundError:
        return {}
    except (OSError, ValueError) as err:
        raise UsageError(f"{path}: cannot read the handoff state: {err}") from err


def save_state(folder: Path, state: dict[str, HandedOff]) -> None:
    path = folder / STATE_FILE
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(state_to_json(state))
    os.replace(tmp, path)


# ---------------------------------------------------------------- progress


class _Bar:
    """A rich progress bar with MiB/s on stderr (TTY only); silent otherwise."""

    def __init__(self, enabled: bool) -> None:
        self._progress = None
        if enabled:
            from rich.console import Console
            from rich.progress import (
                BarColumn,
                DownloadColumn,
                Progress,
                ProgressColumn,
                Task,
                TextColumn,
                TimeRemainingColumn,
            )
            from rich.text import Text

            class MibPerSecond(ProgressColumn):
                def render(self, task: Task) -> Text:
                    speed = task.speed
                    return Text("   ? MiB/s" if speed is None else f"{speed / MIB:6.1f} MiB/s")

            self._progress = Progress(
                TextColumn("{task.description}"),
                BarColumn(),
                DownloadColumn(binary_units=True),
                MibPerSecond(),
                TimeRemainingColumn(),
                console=Console(stderr=True),
                transient=False,
            )

    def __enter__(self) -> _Bar:
        if self._progress is not None:
            self._progress.start()
        return self

    def __exit__(self, *exc: object) -> None:
        if self._progress is not None:
            self._progress.stop()

    def log(self, text: str) -> None:
        """One line on stderr (above the bar while it is shown)."""
        if self._progress is not None:
            self._progress.console.print(text, markup=False, highlight=False)
        else:
            print(text, file=sys.stderr, flush=True)

    def track(self, name: str, size: int) -> Progress | None:
        if self._progress is None:
            return None
        progress = self._progress
        task = progress.add_task(name[:13] + "…", total=size)
        return lambda done, _total: progress.update(task, completed=done)


# ---------------------------------------------------------------- running


def _line(out: HandoffOutcome) -> str:
    verb = "already on the server" if out.already_present else "handed off"
    return (
        f"sensorvault handoff: {out.path.name} {verb}: {out.size / MIB:.1f} MiB, "
        f"{out.bytes_sent / MIB:.1f} MiB sent in {out.seconds:.2f} s "
        f"({out.mib_per_s:.1f} MiB/s, {len(out.attempts)} attempt(s)) -> project "
        f"{out.project_uuid}"
    )


def summary(outcomes: list[HandoffOutcome], wall_seconds: float) -> dict[str, object]:
    """The --json object; ``seconds`` and ``mib_per_s`` count the handoffs, not idle polling."""
    sent = sum(o.bytes_sent for o in outcomes)
    seconds = sum(o.seconds for o in outcomes)
    return {
        "files": len(outcomes),
        "bytes": sum(o.size for o in outcomes),
        "bytes_sent": sent,
        "seconds": round(seconds, 6),
        "mib_per_s": round(sent / MIB / seconds, 3) if seconds > 0 else 0.0,
        "wall_seconds": round(wall_seconds, 6),
        "projects": [o.project_uuid for o in outcomes],
        "handoffs": [o.to_dict() for o in outcomes],
    }


def explicit_paths(paths: list[Path]) -> list[Path]:
    files: list[Path] = []
    for p in paths:
        if p.is_dir():
            for rec in recordings_in(p):
                if is_closed(rec):
                    files.append(rec)
                else:
                    print(
                        f"sensorvault handoff: skipping {rec}: still being written (not closed)",
                        file=sys.stderr,
                    )
        elif p.is_file():
            files.append(p)
        else:
            raise UsageError(f"{p}: no such file or folder")
    return files


async def _handoff_all(
    client: HandoffClient, files: list[Path], bar: _Bar, outcomes: list[HandoffOutcome]
) -> None:
    for path in files:
        out = await client.handoff(path, progress=bar.track(path.name, path.stat().st_size))
        outcomes.append(out)
        bar.log(_line(out))


async def _watch(
    client: HandoffClient,
    folder: Path,
    interval: float,
    once: bool,
    bar: _Bar,
    outcomes: list[HandoffOutcome],
    stop: asyncio.Event,
) -> None:
    state = load_state(folder)
    previous: dict[str, FileFacts] = {}
    failed: dict[str, FileFacts] = {}  # refused by the server: not retried until it changes
    while not stop.is_set():
        seen = [f for f in (facts_of(p) for p in recordings_in(folder)) if f is not None]
        settle_ns = 0 if once else DEFAULT_SETTLE_NS  # one pass: no second look to compare
        picked = to_hand_off(seen, state, previous, time.time_ns(), settle_ns)
        by_name = {f.name: f for f in seen}
        for name in picked:
            if stop.is_set():
                break
            if failed.get(name) == by_name[name]:
                continue
            path = folder / name
            try:
                out = await client.handoff(path, progress=bar.track(name, by_name[name].size))
            except HandoffFailed as err:
                failed[name] = by_name[name]
                bar.log(f"sensorvault handoff: {err}")
                continue
            outcomes.append(out)
            facts = by_name[name]
            digest = f"{out.digest_algorithm or 'sha256'}:{out.digest or out.sha256}"
            state[name] = HandedOff(digest, facts.size, facts.mtime_ns, out.project_uuid)
            save_state(folder, state)
            bar.log(_line(out))
        previous = by_name
        if once:
            return
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(stop.wait(), interval)


def run(args: argparse.Namespace) -> int:
    if not args.paths and args.watch is None:
        raise UsageError("give FILE_OR_DIR arguments or --watch DIR")
    if args.chunk_mib <= 0 or args.chunk_mib > 32:
        raise UsageError("--chunk-mib must be in (0, 32]")
    if args.interval <= 0:
        raise UsageError("--interval must be positive")
    if args.watch is not None and not args.watch.is_dir():
        raise UsageError(f"--watch {args.watch} is not a folder")
    if args.once and args.watch is None:
        raise UsageError("--once needs --watch DIR")
    files = explicit_paths(args.paths)
    client = HandoffClient(
        args.server,
        token=token_from(args.token),
        chunk_size=int(args.chunk_mib * MIB),
        backoff=Backoff(),
        give_up_after=args.give_up_after,
        tls_ca=args.tls_ca,
        bulk=not args.no_bulk,
    )
    outcomes: list[HandoffOutcome] = []
    started = time.perf_counter()

    async def main() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        with _Bar(sys.stderr.isatty()) as bar:

            async def jobs() -> None:
                await _handoff_all(client, files, bar, outcomes)
                if args.watch is not None:
                    await _watch(client, args.watch, args.interval, args.once, bar, outcomes, stop)

            work = asyncio.ensure_future(jobs())
            stopper = asyncio.ensure_future(stop.wait())
            done, _ = await asyncio.wait({work, stopper}, return_when=asyncio.FIRST_COMPLETED)
            stopper.cancel()
            if work not in done:  # SIGINT/SIGTERM: stop the upload in flight (it resumes later)
                work.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await work
                if args.watch is None:
                    raise KeyboardInterrupt
                return  # --watch ends on a signal: that is its normal end
            work.result()

    try:
        asyncio.run(main())
    finally:
        if args.json:
            print(json.dumps(summary(outcomes, time.perf_counter() - started)), flush=True)
    return 0
