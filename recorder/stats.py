"""Per-topic counters of a recording, shared by the sources, the writer thread and the display.

Counters (all per topic):

- ``received``: messages a source handed to the ingest (accepted or not)
- ``dropped``: refused because the byte-bounded queue was full (live sources only)
- ``written``: messages whose records reached the HDF5 writer
- ``skipped``: understood but not stored (a type the recorder does not record, a duplicate
  CameraInfo, a topic not selected)
- ``unsupported``: the part of ``skipped`` whose type the recorder does not record (shown
  apart so a duplicate CameraInfo is not mistaken for a lost type)
- ``bad``: could not be decoded or converted
- ``bytes``: payload bytes of the messages accepted into the queue

``received == dropped + written + skipped + bad`` (and ``unsupported <= skipped``) once the
queue is drained. The queue's high
water mark (bytes) is kept beside the topics. :meth:`RecorderStats.to_dict` gives the JSON
object stored in the root attribute ``layout.ATTR_STATS`` and printed by the CLI.
"""

from __future__ import annotations

import threading
from dataclasses import asdict, dataclass

COUNTERS = ("received", "written", "dropped", "skipped", "unsupported", "bad", "bytes")


@dataclass(slots=True)
class TopicCounts:
    received: int = 0
    written: int = 0
    dropped: int = 0
    skipped: int = 0
    unsupported: int = 0
    bad: int = 0
    bytes: int = 0

    def copy(self) -> TopicCounts:
        return TopicCounts(**asdict(self))

    def add(self, other: TopicCounts) -> None:
        for name in COUNTERS:
            setattr(self, name, getattr(self, name) + getattr(other, name))


class RecorderStats:
    """Thread-safe per-topic counters; every method may be called from any thread."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._topics: dict[str, TopicCounts] = {}
        self._queue_high_water = 0

    def _get(self, topic: str) -> TopicCounts:
        counts = self._topics.get(topic)
        if counts is None:
            counts = self._topics[topic] = TopicCounts()
        return counts

    # ------------------------------------------------------------ counting
    def count_received(self, topic: str, nbytes: int = 0, *, accepted: bool = True) -> None:
        """One message arrived; ``accepted=False`` counts it as dropped at the same time."""
        with self._lock:
            c = self._get(topic)
            c.received += 1
            if accepted:
                c.bytes += int(nbytes)
            else:
                c.dropped += 1

    def count_dropped(self, topic: str, n: int = 1) -> None:
        with self._lock:
            self._get(topic).dropped += n

    def count_written(self, topic: str, n: int = 1) -> None:
        with self._lock:
            self._get(topic).written += n

    def count_skipped(self, topic: str, n: int = 1, *, unsupported: bool = False) -> None:
        """``unsupported``: skipped because the recorder does not record the type."""
        with self._lock:
            c = self._get(topic)
            c.skipped += n
            if unsupported:
                c.unsupported += n

    def count_bad(self, topic: str, n: int = 1) -> None:
        with self._lock:
            self._get(topic).bad += n

    def note_queue_bytes(self, nbytes: int) -> None:
        """Raise the queue high-water mark to ``nbytes`` if it is higher."""
        with self._lock:
            if nbytes > self._queue_high_water:
                self._queue_high_water = int(nbytes)

    # ------------------------------------------------------------ reading
    @property
    def queue_high_water(self) -> int:
        with self._lock:
            return self._queue_high_water

    def snapshot(self) -> dict[str, TopicCounts]:
        """A consistent copy of every topic's counters, sorted by topic."""
        with self._lock:
            return {t: self._topics[t].copy() for t in sorted(self._topics)}

    def topic(self, topic: str) -> TopicCounts:
        with self._lock:
            c = self._topics.get(topic)
            return c.copy() if c is not None else TopicCounts()

    def totals(self) -> TopicCounts:
        total = TopicCounts()
        for counts in self.snapshot().values():
            total.add(counts)
        return total

    def to_dict(self) -> dict[str, dict[str, int]]:
        """``{topic: {counter: value}}`` -- the per-topic part of the stats attribute."""
        return {t: asdict(c) for t, c in self.snapshot().items()}

    def summary_dict(self) -> dict[str, object]:
        """Topics, totals and the queue high-water mark, for ``--json`` and the result."""
        return {
            "topics": self.to_dict(),
            "totals": asdict(self.totals()),
            "queue_high_water_bytes": self.queue_high_water,
        }
