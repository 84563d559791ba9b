"""A thread-safe FIFO bounded by the bytes it holds, not by the number of items.

Live sources (Zenoh subscription callbacks) call :meth:`ByteQueue.try_put`, which never
blocks: when the queue is full the message is refused and the caller counts a drop. File
sources call :meth:`ByteQueue.put`, which waits for room, so an import never drops. The one
writer thread drains the queue with :meth:`ByteQueue.get`.

An item larger than the whole capacity is accepted when the queue is empty, so a single
oversized message is never refused forever.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from typing import Generic, Protocol, TypeVar

DEFAULT_QUEUE_BYTES = 512 * 1024 * 1024  # 512 MiB


class Sized(Protocol):
    @property
    def nbytes(self) -> int: ...


T = TypeVar("T", bound=Sized)


class QueueClosed(Exception):
    """``put`` on a closed queue (the session is stopping)."""


class ByteQueue(Generic[T]):
    """FIFO of items with an ``nbytes`` attribute, holding at most ``max_bytes``."""

    def __init__(self, max_bytes: int = DEFAULT_QUEUE_BYTES) -> None:
        if max_bytes <= 0:
            raise ValueError(f"queue size must be positive, got {max_bytes}")
        self._max = int(max_bytes)
        self._items: deque[T] = deque()
        self._bytes = 0
        self._high_water = 0
        self._closed = False
        self._lock = threading.Lock()
        self._not_empty = threading.Condition(self._lock)
        self._not_full = threading.Condition(self._lock)

    # ------------------------------------------------------------ properties
    @property
    def max_bytes(self) -> int:
        return self._max

    @property
    def bytes(self) -> int:
        with self._lock:
            return self._bytes

    @property
    def high_water(self) -> int:
        """The most bytes the queue ever held at once."""
        with self._lock:
            return self._high_water

    @property
    def closed(self) -> bool:
        with self._lock:
            return self._closed

    def __len__(self) -> int:
        with self._lock:
            return len(self._items)

    # ------------------------------------------------------------ producers
    def _fits(self, nbytes: int) -> bool:
        return not self._items or self._bytes + nbytes <= self._max

    def _append(self, item: T, nbytes: int) -> None:
        self._items.append(item)
        self._bytes += nbytes
        if self._bytes > self._high_water:
            self._high_water = self._bytes
        self._not_empty.notify()

    def try_put(self, item: T) -> bool:
        """Enqueue without waiting; False when there is no room or the queue is closed."""
        nbytes = max(0, int(item.nbytes))
        with self._lock:
            if self._closed or not self._fits(nbytes):
                return False
            self._append(item, nbytes)
            return True

    def put(self, item: T, timeout: float | None = None) -> bool:
        """Enqueue, waiting up to ``timeout`` seconds for room (None: forever).

        Returns False on timeout; raises :class:`QueueClosed` when the queue is (or gets)
        closed while waiting.
        """
        nbytes = max(0, int(item.nbytes))
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._lock:
            while True:
                if self._closed:
                    raise QueueClosed("queue is closed")
                if self._fits(nbytes):
                    self._append(item, nbytes)
                    return True
                if deadline is None:
                    self._not_full.wait()
                else:
                    remaining = deadline - time.monotonic()
                    if remaining <= 0:
                        return False
                    self._not_full.wait(remaining)

    # ------------------------------------------------------------ consumer
    def get(self, timeout: float | None = None) -> T | None:
        """The oldest item, waiting up to ``timeout`` seconds (None: forever).

        Returns None on timeout, or when the queue is closed and empty (see :meth:`drained`).
        """
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._lock:
            while not self._items:
                if self._closed:
                    return None
                if deadline is None:
                    self._not_empty.wait()
                else:
                    remaining = deadline - time.monotonic()
                    if remaining <= 0:
                        return None
                    self._not_empty.wait(remaining)
            item = self._items.popleft()
            self._bytes -= max(0, int(item.nbytes))
            self._not_full.notify_all()
            return item

    def drained(self) -> bool:
        """True when the queue is closed and holds nothing more: the consumer can stop."""
        with self._lock:
            return self._closed and not self._items

    def close(self) -> None:
        """Refuse further puts and wake every waiter; queued items can still be got."""
        with self._lock:
            self._closed = True
            self._not_empty.notify_all()
            self._not_full.notify_all()

    def discard(self) -> list[T]:
        """Remove and return every queued item (after a writer failure)."""
        with self._lock:
            items = list(self._items)
            self._items.clear()
            self._bytes = 0
            self._not_full.notify_all()
            return items
