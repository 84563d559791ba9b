"""Where sources hand messages to a recording: counts them and puts them on the byte queue.

- :meth:`Ingest.offer` is for live sources (a Zenoh subscription callback, on any thread):
  it never blocks; when the queue is full the message is counted as dropped.
- :meth:`Ingest.put` is for file and synthetic sources running on the event loop: it waits
  for room without blocking the loop, so nothing is ever dropped.
- :meth:`Ingest.put_blocking` is the same for a source's own reading thread (a bag import
  hands each message straight from its reader thread to the writer thread's queue).

Once the queue is closed (the session is stopping) messages are ignored and not counted.
With ``topics`` given, messages of other topics are ignored too (not counted; both methods
return True: handled by not recording them) -- for sources that cannot filter themselves.
"""

from __future__ import annotations

import asyncio
import threading
import time
from collections.abc import Collection

from recorder.byte_queue import ByteQueue, QueueClosed
from recorder.envelope import Envelope
from recorder.stats import RecorderStats

# How long one waiting put blocks its worker thread before re-checking; short so that a
# cancelled source does not leave a thread behind for long.
_PUT_SLICE_S = 0.1
# put_blocking polls a full queue this big (bytes) every REFILL_SLEEP_S seconds.
REFILL_QUEUE_BYTES = 64 * 1024 * 1024
REFILL_SLEEP_S = 0.02


class Ingest:
    def __init__(
        self,
        queue: ByteQueue[Envelope],
        stats: RecorderStats,
        topics: Collection[str] | None = None,
    ) -> None:
        self.queue = queue
        self.stats = stats
        self.topics = frozenset(topics) if topics else None

    @property
    def closed(self) -> bool:
        return self.queue.closed

    def offer(self, env: Envelope) -> bool:
        """Enqueue now or count a drop; never blocks. False when dropped or closed."""
        if self.topics is not None and env.topic not in self.topics:
            return True
        if self.queue.try_put(env):
            self.stats.count_received(env.topic, env.nbytes)
            return True
        if self.queue.closed:
            return False
        self.stats.count_received(env.topic, env.nbytes, accepted=False)
        return False

    async def put(self, env: Envelope) -> bool:
        """Enqueue, waiting for room without blocking the event loop. False when closed."""
        if self.topics is not None and env.topic not in self.topics:
            return True
        if self.queue.try_put(env):
            self.stats.count_received(env.topic, env.nbytes)
            return True
        while True:
            try:
                ok = await asyncio.to_thread(self.queue.put, env, _PUT_SLICE_S)
            except QueueClosed:
                return False
            if ok:
                self.stats.count_received(env.topic, env.nbytes)
                return True

    def put_blocking(self, env: Envelope, halt: threading.Event | None = None) -> bool:
        """Enqueue from a worker thread, waiting for room (never drops). False when the
        queue is closed or ``halt`` is set while waiting (the message is then not counted).

        With a queue of at least :data:`REFILL_QUEUE_BYTES` a full queue is polled every
        :data:`REFILL_SLEEP_S`: the reader refills it in bursts instead of waking up (and
        taking the GIL from the writer) for every message the writer takes; the queue
        holds far more than the writer drains in one sleep, so the writer never waits.
        """
        if self.topics is not None and env.topic not in self.topics:
            return True
        queue = self.queue
        poll = queue.max_bytes >= REFILL_QUEUE_BYTES
        while True:
            try:
                ok = queue.try_put(env) if poll else queue.put(env, _PUT_SLICE_S)
            except QueueClosed:
                return False
            if ok:
                self.stats.count_received(env.topic, env.nbytes)
                return True
            if halt is not None and halt.is_set():
                return False
            if poll:
                if queue.closed:
                    return False
                time.sleep(REFILL_SLEEP_S)
