"""Case 1: kill -9 of a live Zenoh recording (simulate -> record, real processes) at seeded
moments, and power cuts (the file truncated past its last flush); after
``sensorvault recover`` every file opens with h5py and h5dump and holds every message the
recorder reported flushed (its ``--progress`` flush lines).

Here each kill lands right after a flush line (between two flushes: what the writer
promises). A kill INSIDE a flush can leave /images unreadable (libhdf5 updates the v1 B-tree
in place before the new symbol-table node is on disk: "bad symbol table node signature");
``scripts/soak.py`` kills at fully random moments and reports such losses."""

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
    out = recorder_kills(tmp_path, KILLS, seed=6, truncations=2, moment="after_flush")
    print(out.line())
    assert out.times == KILLS
    assert out.details["problems"] == []
    assert out.lost == 0
    assert "recovered" in out.survived
