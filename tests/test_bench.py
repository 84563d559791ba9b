"""scripts/bench.py: the pure helpers, and the --quick smoke run (CI) end to end.

No timing is asserted: the smoke run checks that every experiment ran and wrote its tables.
"""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"
sys.path.insert(0, str(SCRIPTS))

import bench  # noqa: E402
import bench_fig4  # noqa: E402
import bench_live  # noqa: E402
from bench_report import Spread, Table, markdown  # noqa: E402


def test_slices_are_sequential_wrapping_and_cut_at_the_total() -> None:
    source = np.arange(10, dtype=np.uint8)
    msgs = bench_fig4.slices(source, size=4, total=11)
    assert msgs == [bytes([0, 1, 2, 3]), bytes([4, 5, 6, 7]), bytes([8, 9, 0])]
    # message k holds bytes [k*size, (k+1)*size) modulo the source length
    msgs = bench_fig4.slices(source, size=3, total=30)
    joined = b"".join(msgs)
    assert len(msgs) == 10 and joined == bytes(source.tolist()) * 3


def test_slices_larger_than_the_source_repeat_it() -> None:
    source = np.arange(5, dtype=np.uint8)
    [msg] = bench_fig4.slices(source, size=12, total=12)
    assert msg == bytes([0, 1, 2, 3, 4] * 2 + [0, 1])


def test_spread_median_quartiles_extremes() -> None:
    sp = Spread.of([5.0, 1.0, 3.0, 2.0, 4.0])
    assert (sp.median, sp.p25, sp.p75, sp.lo, sp.hi, sp.n) == (3.0, 2.0, 4.0, 1.0, 5.0, 5)
    one = Spread.of([7.0])
    assert one.median == one.lo == one.hi == 7.0


def test_table_rejects_a_row_of_the_wrong_width_and_renders_markdown() -> None:
    t = Table("x", "X", ["a", "b"])
    t.add("ours", 1234.5)
    with pytest.raises(ValueError):
        t.add("only one")
    t.notes.append("a note")
    assert markdown(t) == "| a | b |\n|---|---|\n| ours | 1,234 |\n\n- a note\n"


def test_update_readme_replaces_only_its_own_section(tmp_path: Path) -> None:
    readme = tmp_path / "README.md"
    readme.write_text("# title\n\nintro\n")
    bench.update_readme("first body", readme)
    text = readme.read_text()
    assert text.startswith("# title\n\nintro\n\n## Benchmarks\n") and "first body" in text
    readme.write_text(readme.read_text() + "\n## Later\n\nkept\n")
    bench.update_readme("second body", readme)
    text = readme.read_text()
    assert "first body" not in text and "second body" in text
    assert text.startswith("# title\n\nintro\n") and text.endswith("## Later\n\nkept\n")
    assert text.count("## Benchmarks") == 1


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open() as fh:
        return list(csv.DictReader(fh))


@pytest.mark.slow
def test_quick_run_writes_every_table(tmp_path: Path) -> None:
    out = tmp_path / "results"
    proc = subprocess.run(
        [sys.executable, str(SCRIPTS / "bench.py"), "--quick", "--out", str(out),
         "--workdir", str(tmp_path)],
        capture_output=True, text=True, timeout=240, check=False,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    fig4 = _rows(out / "fig4_write_throughput.csv")
    writers = {r["writer"] for r in fig4}
    assert writers == set(bench_fig4.WRITERS)
    assert all(float(r["write GiB/s"]) > 0 and float(r["run s"]) >= float(r["write s"])
               for r in fig4)
    assert {r["tool"] for r in _rows(out / "conversion.csv")} == {
        "cp of the bag", "dd oflag=direct of the bag", "rosbags iterate", "rosbags-convert to MCAP",
        "sensorvault import"}
    load = _rows(out / "server_load.csv")
    assert {r["summary tables"] for r in load} == {"yes", "no (group scan)"}
    queries = _rows(out / "server_queries.csv")
    assert [r["query"] for r in queries] == ["spatial", "temporal", "semantic", "combined"]
    handoff = _rows(out / "handoff.csv")
    assert len(handoff) == 8 and len({r["receiver"] for r in handoff}) == 2
    live = _rows(out / "live_recording.csv")
    assert {r["sink"] for r in live} == {"ours", "mcap sink"}
    summary = (out / "SUMMARY.md").read_text()
    assert "Machine:" in summary and "### Write throughput" in summary
    assert not list(tmp_path.glob("bench_*")), "scratch folders left behind"


@pytest.mark.parametrize("multiple", [0.5, 1, 2, 3, 5, 7, 8, 10, 12])
def test_live_ladder_keeps_lero_images_and_scales_images_per_second(multiple: float) -> None:
    cameras, hz, width, height = bench_live.ladder(multiple)
    assert (width, height) == (640, 480)
    assert cameras * hz == pytest.approx(45.0 * multiple)
    assert cameras >= 3 and hz <= 30.0


def test_live_rate_without_drops_counts_only_when_the_publisher_kept_pace() -> None:
    assert bench_live._verdict({"ok": True, "paced": True}) == "yes"
    assert bench_live._verdict({"ok": True, "paced": False}) == "no drops, publisher behind"
    assert bench_live._verdict({"ok": False, "paced": True}) == "no"


def test_summary_header_names_the_command_each_experiment_ran_with(tmp_path: Path) -> None:
    (tmp_path / "handoff.md").write_text("### handoff table\n")
    (tmp_path / "conversion.md").write_text("### conversion table\n")
    (tmp_path / "server_load.md").write_text("### load table\n")
    runs = {
        "handoff": {"at": "T1", "seconds": 60.0, "quick": False, "only": True, "workdir": None},
        "convert": {"at": "T2", "seconds": 120.0, "quick": False, "only": False,
                    "workdir": None},
        "server": {"at": "T3", "seconds": 6.0, "quick": True, "only": True,
                   "workdir": "/dev/shm"},
        "live": {"at": "T4", "seconds": 600.0, "quick": False, "only": "live,server",
                 "workdir": None},
    }
    (tmp_path / "runs.json").write_text(json.dumps(runs))
    (tmp_path / "live_recording.md").write_text("### live table\n")
    text = bench.summary_text(tmp_path, bench.machine_info(), quick=False)
    assert "*live: run T4, 10.0 min (`python scripts/bench.py --only live,server`)*" in text
    assert "*handoff: run T1, 1.0 min (`python scripts/bench.py --only handoff`)*" in text
    assert "*convert: run T2, 2.0 min (`python scripts/bench.py`)*" in text
    assert ("*server: run T3, 0.1 min (`python scripts/bench.py --quick --only server "
            "--workdir /dev/shm`), outputs in /dev/shm (tmpfs: no disk below)*") in text
