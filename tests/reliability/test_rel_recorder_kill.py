"""Case 1: kill -9 of a live Zenoh recording (simulate -> record, real processes) at seeded
moments, and power cuts (the file truncated past its last flush); after
``sensorvault recover`` every file opens with h5py and h5dump and holds every message the
recorder reported flushed (its ``--progress`` flush lines).

Each kill lands at a seeded random moment (after the first flush line), so also inside a
flush: a kill there can tear libhdf5's in-place B-tree / symbol-table rewrite, and recover
then rebuilds the file from the writer's journal (``recorder.journal``; deterministic
reproduction in ``tests/test_journal.py``). ``scripts/soak.py`` runs 20 such kills."""

from __future__ import annotations

from pathlib import Path

from faults import FLUSH_RE, recorder_kills

from recorder.commands.record import flush_line

KILLS = 3


def test_flush_line_format_is_what_the_crash_tests_parse() -> None:
    line = flush_line({"messages": 12, "bytes": 3456, "part": 0, "path": "/d/x.h5"})
    m = FLUSH_RE.search(line)
    assert m is not None and m.groups() == ("12", "3456", "0", "/d/x.h5")
    assert "msgs" in line  # --progress status lines all mention msgs


def test_recorder_killed_3_times_and_power_cut_loses_nothing_flushed(tmp_path: Path) -> None:
    out = recorder_kills(tmp_path, KILLS, seed=6, truncations=2, moment="random")
    print(out.line())
    assert out.times == KILLS
    assert out.details["problems"] == []
    assert out.lost == 0
    assert "recovered" in out.survived
