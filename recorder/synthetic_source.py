"""Source that feeds a :class:`~recorder.synthetic.SyntheticRobot`'s messages to an ingest.

In real time (default) each message is offered when the wall clock reaches its stamp
(relative to the start), like a live source: ``ingest.offer`` may refuse it, which counts as
a drop. With ``realtime=False`` messages go as fast as the ingest takes them via ``await
ingest.put``, so nothing is dropped.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from typing import Any, Protocol

import numpy as np

from recorder.envelope import Encoding, Envelope
from recorder.synthetic import NS, SyntheticRobot

_YIELD_EVERY = 32  # non-realtime: give the loop a turn every so many messages
_BASE_BYTES = 64


class Ingest(Protocol):
    def offer(self, env: Envelope) -> bool: ...

    async def put(self, env: Envelope) -> bool: ...


def approx_nbytes(msg: Any) -> int:
    """A cheap estimate of a message's size: its big arrays plus a fixed overhead."""
    size = _BASE_BYTES
    data = getattr(msg, "data", None)
    if isinstance(data, np.ndarray):
        size += int(data.nbytes)
    for name in ("detections", "transforms", "fields"):
        items = getattr(msg, name, None)
        if isinstance(items, list):
            size += 128 * len(items)
    return size


class SyntheticSource:
    """Plays ``duration_s`` seconds of a synthetic robot into an ingest."""

    name = "synthetic"

    def __init__(self, robot: SyntheticRobot, duration_s: float, realtime: bool = True) -> None:
        if not duration_s > 0:
            raise ValueError(f"duration must be > 0 s, got {duration_s}")
        self.robot = robot
        self.duration_s = float(duration_s)
        self.realtime = realtime
        self.offered = 0
        self.accepted = 0
        self.dropped = 0
        self.finished = False  # True when every message was handed over
        # it plays exactly ``duration_s`` of robot time and then ends: the session needs no
        # wall-clock timer for it
        self.plays_duration = math.isfinite(self.duration_s)

    async def run(self, ingest: Ingest, stop: asyncio.Event) -> None:
        start_ns = self.robot.config.start_ns
        t0 = time.monotonic()
        for n, m in enumerate(self.robot.messages(self.duration_s)):
            if stop.is_set():
                return
            if self.realtime:
                delay = t0 + (m.stamp_ns - start_ns) / NS - time.monotonic()
                if delay > 0:
                    with contextlib.suppress(TimeoutError):
                        await asyncio.wait_for(stop.wait(), delay)
                    if stop.is_set():
                        return
            env = Envelope(
                topic=m.topic,
                msgtype=m.msgtype,
                payload=m.msg,
                encoding=Encoding.OBJECT,
                recv_ns=time.time_ns(),
                nbytes=approx_nbytes(m.msg),
            )
            self.offered += 1
            if self.realtime:
                ok = bool(ingest.offer(env))
            else:
                ok = bool(await ingest.put(env))
                if n % _YIELD_EVERY == _YIELD_EVERY - 1:
                    await asyncio.sleep(0)
            if ok:
                self.accepted += 1
            else:
                self.dropped += 1
        self.finished = True
