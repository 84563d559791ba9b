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
            "unsupported": 0,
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


# ---------------------------------------------------------------- display (pure parts)
def test_status_rows_and_line() -> None:
    from recorder.display import status_line, status_rows

    s = RecorderStats()
    for _ in range(3):
        s.count_received("/cam", 1024 * 1024)
        s.count_written("/cam")
    s.count_received("/cam", 1024 * 1024, accepted=False)
    s.count_received("/tf", 0)
    s.count_skipped("/tf")
    rows = status_rows(s.snapshot())
    assert rows == [
        ("/cam", 4, 3, 1, 3.0),
        ("/tf", 1, 0, 0, 0.0),
        ("total", 5, 3, 1, 3.0),
    ]
    line = status_line(s.snapshot(), 2.0, queue_bytes=512 * 1024, total_messages=10)
    assert "5/10 msgs" in line  # written + skipped + bad + dropped
    assert "3 written" in line and "1 dropped" in line
    assert "1.5 MiB/s" in line and "queue 0.5 MiB" in line
    assert "\n" not in line


def test_display_modes() -> None:
    import io

    from recorder.display import StatusDisplay, choose_mode

    class Tty(io.StringIO):
        def isatty(self) -> bool:
            return True

    assert choose_mode(progress=False, stream=io.StringIO()) == "off"
    assert choose_mode(progress=True, stream=io.StringIO()) == "lines"
    assert choose_mode(progress=False, stream=Tty()) == "live"

    s = RecorderStats()
    s.count_received("/cam", 10)
    buf = io.StringIO()
    d = StatusDisplay(s, mode="lines", stream=buf)
    d.start()
    d.update()
    d.stop()
    lines = buf.getvalue().splitlines()
    assert len(lines) == 2 and all("msgs" in ln for ln in lines)

    quiet = io.StringIO()
    off = StatusDisplay(s, mode="off", stream=quiet)
    off.start()
    off.update()
    off.stop()
    assert quiet.getvalue() == ""

    tty = Tty()
    live = StatusDisplay(s, mode="live", stream=tty, title="rec")
    live.start()
    live.update()
    live.stop()
    assert "/cam" in tty.getvalue()
    bar = Tty()
    progress = StatusDisplay(s, mode="live", stream=bar, total_messages=4, title="import")
    progress.start()
    progress.update()
    progress.stop()
    assert "import" in bar.getvalue()
