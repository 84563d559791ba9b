"""Per-topic recorder counters."""

from __future__ import annotations

import json
import threading

from recorder.stats import RecorderStats


def test_counts_per_topic_and_totals() -> None:
    s = RecorderStats()
    s.count_received("/a", 10)
    s.count_received("/a", 20)
    s.count_received("/a", 30, accepted=False)
    s.count_written("/a")
    s.count_skipped("/a")
    s.count_received("/b", 5)
    s.count_bad("/b")
    snap = s.snapshot()
    assert list(snap) == ["/a", "/b"]
    a = snap["/a"]
    assert (a.received, a.written, a.dropped, a.skipped, a.bad, a.bytes) == (3, 1, 1, 1, 0, 30)
    t = s.totals()
    assert (t.received, t.bad, t.bytes) == (4, 1, 35)


def test_snapshot_is_a_copy() -> None:
    s = RecorderStats()
    s.count_received("/a", 1)
    snap = s.snapshot()
    s.count_received("/a", 1)
    assert snap["/a"].received == 1
    assert s.topic("/a").received == 2
    assert s.topic("/missing").received == 0


def test_to_dict_is_json_ready() -> None:
    s = RecorderStats()
    s.count_received("/cam/image", 921600)
    s.count_written("/cam/image")
    s.note_queue_bytes(5000)
    s.note_queue_bytes(100)
    d = json.loads(json.dumps(s.to_dict()))
    assert d == {
        "/cam/image": {
            "received": 1,
            "written": 1,
            "dropped": 0,
            "skipped": 0,
            "bad": 0,
            "bytes": 921600,
        }
    }
    summary = s.summary_dict()
    assert summary["queue_high_water_bytes"] == 5000
    assert summary["totals"] == d["/cam/image"]


def test_thread_safe_counting() -> None:
    s = RecorderStats()

    def work() -> None:
        for _ in range(2000):
            s.count_received("/x", 1)
            s.count_written("/x")

    threads = [threading.Thread(target=work) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    x = s.topic("/x")
    assert (x.received, x.written, x.bytes) == (8000, 8000, 8000)
