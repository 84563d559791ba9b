"""Live status of a recording on stderr: a per-topic table, a progress bar, or status lines.

Modes (see :func:`choose_mode`):

- ``live``: a rich table (topic, received, written, dropped, MiB) redrawn about twice a
  second, or for an import with a known message count a progress bar; only when stderr is
  a TTY.
- ``lines``: one plain status line every few seconds (``--progress`` without a TTY).
- ``off``: nothing.

The display only reads :class:`~recorder.stats.RecorderStats`; it never writes to stdout, so
``--json`` output stays one clean object.
"""

from __future__ import annotations

import asyncio
import sys
import time
from collections.abc import Callable
from typing import IO, Any

from recorder.stats import RecorderStats, TopicCounts

MIB = 1024 * 1024
LIVE_INTERVAL_S = 0.5
LINE_INTERVAL_S = 5.0


def choose_mode(*, progress: bool, stream: IO[str] | None = None) -> str:
    """``live`` on a TTY, ``lines`` when ``progress`` was asked for, else ``off``."""
    s = sys.stderr if stream is None else stream
    try:
        tty = bool(s.isatty())
    except (AttributeError, ValueError):
        tty = False
    if tty:
        return "live"
    return "lines" if progress else "off"


def status_rows(snapshot: dict[str, TopicCounts]) -> list[tuple[str, int, int, int, float]]:
    """(topic, received, written, dropped, MiB) per topic, then a ``total`` row."""
    rows = [(t, c.received, c.written, c.dropped, c.bytes / MIB) for t, c in snapshot.items()]
    total = TopicCounts()
    for c in snapshot.values():
        total.add(c)
    rows.append(("total", total.received, total.written, total.dropped, total.bytes / MIB))
    return rows


def status_line(
    snapshot: dict[str, TopicCounts],
    elapsed_s: float,
    *,
    queue_bytes: int = 0,
    total_messages: int | None = None,
) -> str:
    """One line: elapsed, messages written/received, drops, MiB, MiB/s, queue fill."""
    total = TopicCounts()
    for c in snapshot.values():
        total.add(c)
    mib = total.bytes / MIB
    rate = mib / elapsed_s if elapsed_s > 0 else 0.0
    done = total.written + total.skipped + total.bad + total.dropped
    of = f"/{total_messages}" if total_messages is not None else ""
    return (
        f"[{elapsed_s:7.1f} s] {done}{of} msgs ({total.written} written, "
        f"{total.dropped} dropped, {total.bad} bad), {mib:.1f} MiB, {rate:.1f} MiB/s, "
        f"queue {queue_bytes / MIB:.1f} MiB"
    )


class StatusDisplay:
    """Shows the stats of a running session on stderr until :meth:`stop`."""

    def __init__(
        self,
        stats: RecorderStats,
        *,
        mode: str = "off",
        queue_bytes: Callable[[], int] | None = None,
        total_messages: int | None = None,
        title: str = "sensorvault",
        stream: IO[str] | None = None,
        line_interval: float = LINE_INTERVAL_S,
    ) -> None:
        if mode not in ("live", "lines", "off"):
            raise ValueError(f"unknown display mode {mode!r}")
        self.stats = stats
        self.mode = mode
        self._queue_bytes = queue_bytes or (lambda: 0)
        self.total_messages = total_messages
        self.title = title
        self._stream = sys.stderr if stream is None else stream
        self._line_interval = line_interval
        self._t0 = time.monotonic()
        self._live: Any = None
        self._progress: Any = None
        self._task_id: Any = None

    # ------------------------------------------------------------ rendering
    def _table(self) -> Any:
        from rich.table import Table

        elapsed = time.monotonic() - self._t0
        table = Table(title=f"{self.title}  {elapsed:6.1f} s", title_justify="left")
        table.add_column("topic")
        for name in ("received", "written", "dropped", "MiB"):
            table.add_column(name, justify="right")
        rows = status_rows(self.stats.snapshot())
        for topic, rec, wr, dr, mib in rows:
            style = "bold" if topic == "total" else ("red" if dr else None)
            table.add_row(topic, str(rec), str(wr), str(dr), f"{mib:.1f}", style=style)
        queue_mib = self._queue_bytes() / MIB
        table.caption = f"queue {queue_mib:.1f} MiB"
        return table

    def start(self) -> None:
        self._t0 = time.monotonic()
        if self.mode != "live":
            return
        from rich.console import Console

        console = Console(file=self._stream, stderr=self._stream is sys.stderr)
        if self.total_messages is not None:
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                Progress,
                TextColumn,
                TimeElapsedColumn,
                TimeRemainingColumn,
            )

            self._progress = Progress(
                TextColumn("{task.description}"),
                BarColumn(),
                MofNCompleteColumn(),
                TimeElapsedColumn(),
                TimeRemainingColumn(),
                TextColumn("{task.fields[info]}"),
                console=console,
                transient=False,
            )
            self._task_id = self._progress.add_task(self.title, total=self.total_messages, info="")
            self._progress.start()
        else:
            from rich.live import Live

            self._live = Live(self._table(), console=console, refresh_per_second=4)
            self._live.start()

    def update(self) -> None:
        if self.mode == "live":
            if self._progress is not None:
                t = self.stats.totals()
                done = t.written + t.skipped + t.bad + t.dropped
                info = f"{t.written} written, {t.bytes / MIB:.1f} MiB"
                self._progress.update(self._task_id, completed=done, info=info)
            elif self._live is not None:
                self._live.update(self._table())
        elif self.mode == "lines":
            line = status_line(
                self.stats.snapshot(),
                time.monotonic() - self._t0,
                queue_bytes=self._queue_bytes(),
                total_messages=self.total_messages,
            )
            print(line, file=self._stream, flush=True)

    def stop(self) -> None:
        """Draw the final state once and release the terminal."""
        if self.mode == "off":
            return
        self.update()
        if self._progress is not None:
            self._progress.stop()
            self._progress = None
        if self._live is not None:
            self._live.stop()
            self._live = None

    async def run(self, stop: asyncio.Event) -> None:
        """Refresh until ``stop`` is set (``start``/``stop`` are the caller's)."""
        if self.mode == "off":
            await stop.wait()
            return
        interval = LIVE_INTERVAL_S if self.mode == "live" else self._line_interval
        while not stop.is_set():
            try:
                await asyncio.wait_for(stop.wait(), timeout=interval)
            except TimeoutError:
                self.update()
