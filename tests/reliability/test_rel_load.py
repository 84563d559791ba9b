"""Case 5, quick: 8 concurrent query clients (spatial / temporal / semantic metadata queries
and payload queries) plus handoffs in progress, a few seconds against a small server; no call
fails. The soak (scripts/soak.py) runs 32 clients for 60 s against >= 1M data and reports
p99 latency and server RSS; timings are reported, never asserted."""

from __future__ import annotations

from pathlib import Path

from faults import load_case


def test_8_clients_and_a_handoff_for_3_s_without_errors(tmp_path: Path) -> None:
    out = load_case(tmp_path, clients=8, seconds=3.0, n_meta=5000, seed=2)
    print(out.line())
    assert out.details["errors"] == []
    assert out.details["queries"] > 8 and out.details["data"] >= 5000
    assert out.lost == 0
