"""Cases 2 and 3: a full disk while recording (live Zenoh) and while receiving a handoff
(RLIMIT_FSIZE in the subprocess); the server killed (kill -9, real processes) during a
handoff, during label writes and during load. The soak repeats them more often."""

from __future__ import annotations

from pathlib import Path

from faults import (
    disk_full_handoff,
    disk_full_recording,
    server_kill_handoff,
    server_kill_labels,
    server_kill_load,
)


def test_disk_full_while_recording_live_zenoh(tmp_path: Path) -> None:
    out = disk_full_recording(tmp_path)
    print(out.line())
    assert out.details["problems"] == [] and out.lost == 0


def test_disk_full_while_receiving_a_handoff_2_uploads(tmp_path: Path) -> None:
    out = disk_full_handoff(tmp_path)
    print(out.line())
    assert out.details["problems"] == [] and out.lost == 0


def test_server_killed_2_times_during_a_handoff_resumes(tmp_path: Path) -> None:
    out = server_kill_handoff(tmp_path, kills=2, seed=11)
    print(out.line())
    assert out.lost == 0
    assert out.details["attempts"] >= 3
    assert all(offset > 0 for offset in out.details["resumed"])  # resumed, not restarted


def test_server_killed_2_times_during_label_writes(tmp_path: Path) -> None:
    out = server_kill_labels(tmp_path, kills=2, seed=12)
    print(out.line())
    assert out.details["acked"] > 0
    assert out.details["torn"] == 0 and out.details["missing"] == 0
    assert out.lost == 0


def test_server_killed_2_times_during_load(tmp_path: Path) -> None:
    out = server_kill_load(tmp_path, kills=2, seed=13)
    print(out.line())
    assert out.lost == 0
