"""The byte-bounded ingest queue and the Ingest front door (drops counted, never blocking)."""

from __future__ import annotations

import asyncio
import threading

import pytest

from recorder.byte_queue import ByteQueue, QueueClosed
from recorder.envelope import Encoding, Envelope
from recorder.ingest import Ingest
from recorder.stats import RecorderStats


def env(topic: str = "/cam/image", nbytes: int = 100, i: int = 0) -> Envelope:
    return Envelope(topic, "sensor_msgs/msg/Image", i, Encoding.OBJECT, i, nbytes)


def test_fifo_and_byte_accounting() -> None:
    q: ByteQueue[Envelope] = ByteQueue(1000)
    for i in range(3):
        assert q.try_put(env(nbytes=100 * (i + 1), i=i))
    assert len(q) == 3
    assert q.bytes == 600
    got = [q.get(timeout=0) for _ in range(3)]
    assert [e.payload for e in got if e is not None] == [0, 1, 2]
    assert q.bytes == 0
    assert q.high_water == 600


def test_try_put_refuses_when_full_without_waiting() -> None:
    q: ByteQueue[Envelope] = ByteQueue(250)
    assert q.try_put(env(nbytes=100))
    assert q.try_put(env(nbytes=100))
    assert not q.try_put(env(nbytes=100))  # would hold 300 > 250
    assert q.try_put(env(nbytes=50))  # exactly full
    assert q.bytes == 250
    assert len(q) == 3


def test_oversized_item_is_accepted_only_when_empty() -> None:
    q: ByteQueue[Envelope] = ByteQueue(100)
    assert q.try_put(env(nbytes=500))
    assert not q.try_put(env(nbytes=1))
    q.get(timeout=0)
    assert q.try_put(env(nbytes=1))


def test_put_waits_for_room_made_by_a_consumer() -> None:
    q: ByteQueue[Envelope] = ByteQueue(100)
    q.try_put(env(nbytes=100, i=0))
    done = threading.Event()

    def producer() -> None:
        q.put(env(nbytes=100, i=1))
        done.set()

    t = threading.Thread(target=producer)
    t.start()
    assert not done.wait(0.05)  # still waiting: no room
    first = q.get(timeout=1)
    t.join(5)
    assert done.is_set()
    assert first is not None and first.payload == 0
    second = q.get(timeout=1)
    assert second is not None and second.payload == 1


def test_put_times_out_and_close_wakes_waiters() -> None:
    q: ByteQueue[Envelope] = ByteQueue(100)
    q.try_put(env(nbytes=100))
    assert q.put(env(nbytes=100), timeout=0.01) is False
    errors: list[BaseException] = []

    def producer() -> None:
        try:
            q.put(env(nbytes=100))
        except QueueClosed as err:
            errors.append(err)

    t = threading.Thread(target=producer)
    t.start()
    q.close()
    t.join(5)
    assert not t.is_alive()
    assert len(errors) == 1
    assert not q.try_put(env(nbytes=1))
    # what was queued before close is still delivered, then get reports the end
    assert q.get(timeout=0) is not None
    assert q.drained()
    assert q.get(timeout=None) is None


def test_get_times_out_on_empty_queue() -> None:
    q: ByteQueue[Envelope] = ByteQueue(100)
    assert q.get(timeout=0.01) is None
    assert not q.drained()


def test_discard_returns_items_and_frees_room() -> None:
    q: ByteQueue[Envelope] = ByteQueue(200)
    q.try_put(env("/a", 100))
    q.try_put(env("/b", 100))
    items = q.discard()
    assert [e.topic for e in items] == ["/a", "/b"]
    assert q.bytes == 0 and len(q) == 0


def test_rejects_non_positive_capacity() -> None:
    with pytest.raises(ValueError):
        ByteQueue(0)


def test_offer_counts_drops_per_topic_while_writer_is_paused() -> None:
    """A paused writer: the queue fills, offer refuses at once and counts the drop per topic."""
    q: ByteQueue[Envelope] = ByteQueue(1000)
    stats = RecorderStats()
    ingest = Ingest(q, stats)
    results = [ingest.offer(env("/cam0/image", 300, i)) for i in range(5)]
    results += [ingest.offer(env("/tf", 10, i)) for i in range(3)]
    assert results == [True, True, True, False, False, True, True, True]
    cam = stats.topic("/cam0/image")
    assert (cam.received, cam.dropped, cam.bytes) == (5, 2, 900)
    tf = stats.topic("/tf")
    assert (tf.received, tf.dropped, tf.bytes) == (3, 0, 30)
    # the writer resumes: room again
    q.get(timeout=0)
    assert ingest.offer(env("/cam0/image", 300))
    assert stats.topic("/cam0/image").received == 6


def test_offer_from_many_threads_never_blocks_and_loses_no_count() -> None:
    q: ByteQueue[Envelope] = ByteQueue(10_000)
    stats = RecorderStats()
    ingest = Ingest(q, stats)

    def burst(topic: str) -> None:
        for i in range(500):
            ingest.offer(env(topic, 100, i))

    threads = [threading.Thread(target=burst, args=(f"/t{k}",)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(10)
    totals = stats.totals()
    assert totals.received == 2000
    assert totals.received - totals.dropped == len(q) == 100  # queue holds exactly 100 items
    assert q.bytes == 10_000


def test_offer_after_close_is_ignored() -> None:
    q: ByteQueue[Envelope] = ByteQueue(1000)
    stats = RecorderStats()
    ingest = Ingest(q, stats)
    q.close()
    assert not ingest.offer(env())
    assert stats.totals().received == 0


def test_async_put_waits_without_blocking_the_loop() -> None:
    q: ByteQueue[Envelope] = ByteQueue(100)
    stats = RecorderStats()
    ingest = Ingest(q, stats)
    ticks: list[int] = []

    async def main() -> None:
        assert await ingest.put(env(nbytes=100, i=0))
        putter = asyncio.create_task(ingest.put(env(nbytes=100, i=1)))
        for k in range(5):  # the loop keeps running while the put waits
            await asyncio.sleep(0.01)
            ticks.append(k)
        assert not putter.done()
        await asyncio.to_thread(q.get, 1.0)
        assert await asyncio.wait_for(putter, 5)

    asyncio.run(main())
    assert ticks == [0, 1, 2, 3, 4]
    c = stats.topic("/cam/image")
    assert (c.received, c.dropped) == (2, 0)


def test_async_put_returns_false_when_closed_while_waiting() -> None:
    q: ByteQueue[Envelope] = ByteQueue(100)
    ingest = Ingest(q, RecorderStats())

    async def main() -> bool:
        await ingest.put(env(nbytes=100))
        putter = asyncio.create_task(ingest.put(env(nbytes=100)))
        await asyncio.sleep(0.02)
        q.close()
        return await asyncio.wait_for(putter, 5)

    assert asyncio.run(main()) is False


def test_topic_filter_ignores_other_topics() -> None:
    q: ByteQueue[Envelope] = ByteQueue(1000)
    stats = RecorderStats()
    ingest = Ingest(q, stats, topics=["/keep"])
    assert ingest.offer(env("/keep", 10))
    assert ingest.offer(env("/other", 10))
    assert asyncio.run(ingest.put(env("/other", 10)))
    assert len(q) == 1
    assert list(stats.snapshot()) == ["/keep"]
