#!/usr/bin/env python3
"""One command for the paper's experiments, with the peers run side by side in one run.

    python scripts/bench.py            # full run (~20 min on 2 cores), results/ + README
    python scripts/bench.py --quick    # a smoke run of a few seconds (CI), into a temp folder
    python scripts/bench.py --only fig4,handoff --out /tmp/r

Experiments (methods in ``shared/docs/benchmarks-reference.md``):

1. ``fig4``: write throughput per message size (:mod:`bench_fig4`);
2. ``convert``: bag conversion, experiment A (:mod:`bench_convert`);
3. ``live``: live recording over Zenoh, highest zero-drop rate (:mod:`bench_live`);
4. ``server``: load + index rate and query latency (:mod:`bench_server`);
5. ``handoff``: handoff MiB/s beside a socket copy (:mod:`bench_handoff`).

Each experiment writes ``<name>.csv`` and ``<name>.md`` per table and ``<name>.png`` per plot
(plots need matplotlib: ``pip install -e '.[bench]'``; without it they are skipped) into the
results folder, plus ``machine.json`` and ``SUMMARY.md`` (all tables, the machine, the plots).
``--readme`` replaces the ``## Benchmarks`` section at the end of README.md with SUMMARY.md.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from bench_report import (  # noqa: E402
    Plot,
    Spread,
    Table,
    have_matplotlib,
    machine_info,
    machine_line,
    markdown,
    save_plot,
    save_table,
)

RESULTS = HERE / "results"
README = HERE.parent / "README.md"
README_SECTION = "## Benchmarks"
Outcome = tuple[list[Table], list[Any]]


# ---------------------------------------------------------------- experiment 5 (small)
def handoff(mib: int, repeats: int, workdir: Path | None, log: Callable[[str], None]) -> Outcome:
    """Handoff over loopback beside a plain socket copy, interleaved (A B, then B A), to the
    page cache (tmpfs receivers) and durable (receivers on the work folder's disk, fsync);
    reuses bench_handoff."""
    from bench_handoff import MIB, handoff_once, make_project, socket_copy

    from server.handoff import CHUNK_SIZE

    modes = {"to page cache (tmpfs)": Path("/dev/shm"), "durable (disk, fsync)": workdir}
    table = Table(
        "handoff",
        f"Handoff over loopback: {mib} MiB project file, median of {repeats} interleaved runs, "
        f"{CHUNK_SIZE / MIB:g} MiB chunks; both receivers write, then fsync once",
        ["receiver", "transfer", "MiB/s", "min", "max", "/ socket copy"],
    )
    src = Path(tempfile.mkdtemp(prefix="bench_handoff_src_", dir="/dev/shm"))
    try:
        path = make_project(src, mib)
        size = path.stat().st_size / MIB
        for what, where in modes.items():
            base = Path(tempfile.mkdtemp(prefix="bench_handoff_", dir=where))
            sock: list[float] = []
            hand: list[dict[str, float]] = []
            over_grpc: list[dict[str, float]] = []
            order = ("socket", "bulk", "grpc")
            try:
                for i in range(repeats):  # A B C, then C B A
                    for kind in order if i % 2 == 0 else order[::-1]:
                        if kind == "socket":
                            sock.append(socket_copy(path, base))
                        else:
                            hand_kind = hand if kind == "bulk" else over_grpc
                            hand_kind.append(
                                handoff_once(path, base, CHUNK_SIZE, bulk=kind == "bulk"))
            finally:
                shutil.rmtree(base, ignore_errors=True)
            s = Spread.of([size / x for x in sock])
            h = Spread.of([size / x["total"] for x in hand])
            st = Spread.of([size / x["stream"] for x in hand])
            g = Spread.of([size / x["total"] for x in over_grpc])
            table.add(what, "plain socket copy (sendfile -> write + fsync)", s.median, s.lo,
                      s.hi, 1.0)
            table.add(what, "sensorvault handoff end to end (bulk side channel + BLAKE3, "
                      "verify, place, index)", h.median, h.lo, h.hi, h.median / s.median)
            table.add(what, "handoff, bulk streaming part only", st.median, st.lo, st.hi,
                      st.median / s.median)
            table.add(what, "handoff end to end, data over gRPC (--no-bulk)", g.median, g.lo,
                      g.hi, g.median / s.median)
            parts = {k: Spread.of([x[k] for x in hand]).median
                     for k in ("stream", "finish", "client_cpu", "server_cpu")}
            ratio = h.median / s.median
            table.notes.append(
                f"{what}: streaming {parts['stream']:.2f} s, server finish "
                f"{parts['finish']:.2f} s, CPU client {parts['client_cpu']:.2f} s + server "
                f"{parts['server_cpu']:.2f} s; target handoff >= 0.5 x socket copy -> "
                f"{ratio:.2f} x ({_met(ratio >= 0.5)})")
            log(f"  handoff {what}: socket copy {s.median:.0f} MiB/s, handoff "
                f"{h.median:.0f} MiB/s")
    finally:
        shutil.rmtree(src, ignore_errors=True)
    return [table], []


def _met(ok: bool) -> str:
    return "met" if ok else "MISSED"


# ---------------------------------------------------------------- registry
def experiments(quick: bool, workdir: Path | None) -> dict[str, Callable[[Callable[[str], None]],
                                                                        Outcome]]:
    import bench_convert
    import bench_fig4
    import bench_live
    import bench_server

    kib = bench_fig4.KIB
    out: dict[str, Callable[[Callable[[str], None]], Outcome]] = {}
    if quick:
        out["fig4"] = lambda log: bench_fig4.run(
            sizes=(10 * kib, 600 * kib), total=8 * bench_fig4.MIB, runs=2, workdir=workdir,
            log=log)
        out["convert"] = lambda log: bench_convert.run(seconds=2, repeats=1, workdir=workdir,
                                                       log=log)
        out["server"] = lambda log: bench_server.run(
            sizes=(300,), repeats=1, n_queries=10, grpc_queries=3, workdir=workdir, log=log)
        out["handoff"] = lambda log: handoff(16, 1, workdir, log)
        out["live"] = lambda log: bench_live.run(multiples=(1,), seconds=1, workdir=workdir,
                                                 log=log, storages=("disk",))
    else:
        out["fig4"] = lambda log: bench_fig4.run(runs=10, workdir=workdir, log=log)
        out["convert"] = lambda log: bench_convert.run(seconds=60, repeats=2, workdir=workdir,
                                                       log=log)
        out["server"] = lambda log: bench_server.run(workdir=workdir, log=log)
        out["handoff"] = lambda log: handoff(300, 3, workdir, log)
        out["live"] = lambda log: bench_live.run(multiples=(1, 2, 3, 5, 8, 10, 12),
                                                 seconds=30, workdir=workdir, log=log,
                                                 disk_multiples=(1, 2, 3, 5, 8, 10))
    return out


# ---------------------------------------------------------------- output
# what SUMMARY.md shows, in order: (table stems, plot stems) per experiment
SUMMARY_ORDER: tuple[tuple[str, tuple[str, ...], tuple[str, ...]], ...] = (
    ("fig4", ("fig4_targets", "fig4_write_throughput"),
     ("fig4_write_throughput", "fig4_whole_run")),
    ("convert", ("conversion",), ()),
    ("live", ("live_recording",), ()),
    ("server", ("server_load", "server_queries"), ()),
    ("handoff", ("handoff",), ()),
)


def summary_text(folder: Path, info: dict[str, Any], quick: bool, link_prefix: str = "") -> str:
    """Every table and plot present in ``folder`` (the latest run of each experiment) as
    markdown; plot links are ``link_prefix + name.png``."""
    runs = json.loads((folder / "runs.json").read_text()) if (folder / "runs.json").exists() else {}
    lines = [
        f"Machine: {machine_line(info)}. The machine is shared (other jobs ran beside the "
        "benchmark), so absolute figures are noisy; compare rows within one table, which ran "
        "interleaved in the same run.",
        "",
        "This machine's memory sets a ceiling on anything that writes a lot of new data. It is "
        "a VM (a Firecracker-style `-fc` kernel with a virtio balloon) that apparently hands "
        "guest memory that stayed free for more than a few seconds back to its host. Touching "
        "such memory again costs ~8-9 ms per MiB: filling a 3 GiB array took 24.6 s cold, "
        "0.69 s when repeated at once, and 28.5 s after 30 s idle (2026-12-15). New "
        "page-cache pages (cp's output, a recording) come from that memory. So copies and "
        "recordings of several GiB run at page-cache speed while recently freed memory "
        "lasts, and at ~110-125 MiB/s once it is used up. This is the likely cause of the "
        "wide spreads of cp and write(). Since 2026-12-15 the recorder writes the pixels of "
        "large payloads with direct I/O on a disk (recorder/directio.py; dd here: "
        "oflag=direct 1.1-1.2 GB/s beside conv=fsync 0.09-0.5 GB/s for 2 GiB), so on the disk "
        "its import and live rows are not bound by this; cp, rosbags-convert and the MCAP "
        "sink still write through the page cache, and on tmpfs the recorder does too.",
        "",
    ]
    for name, tables, plots in SUMMARY_ORDER:
        present = [t for t in tables if (folder / f"{t}.md").exists()]
        if not present:
            continue
        when = runs.get(name, {})
        if when:
            mode = " --quick" if when.get("quick") else ""
            only = when.get("only", bool(when.get("workdir")))  # older: --only went with it
            if only:  # the experiments named (older records: True, the one experiment)
                mode += f" --only {only if isinstance(only, str) else name}"
            where = ""
            if when.get("workdir"):
                mode += f" --workdir {when['workdir']}"
                where = f", outputs in {when['workdir']}" + (
                    " (tmpfs: no disk below)" if str(when["workdir"]).startswith("/dev/shm")
                    else "")
            lines += [f"*{name}: run {when['at']}, {when['seconds'] / 60:.1f} min "
                      f"(`python scripts/bench.py{mode}`){where}*", ""]
        for t in present:
            lines += [(folder / f"{t}.md").read_text().rstrip(), ""]
        for p in plots:
            if (folder / f"{p}.png").exists():
                lines += [f"![{p}]({link_prefix}{p}.png)", ""]
    return "\n".join(lines)


def update_readme(body: str, readme: Path = README) -> None:
    """Replace the ``## Benchmarks`` section (up to the next ``## `` heading) or append it."""
    text = readme.read_text()
    section = (
        f"{README_SECTION}\n\n"
        "`python scripts/bench.py` runs the paper's experiments with the peers side by side in "
        "one run (~20 min on 2 cores; `pip install -e '.[bench]'` adds matplotlib for the "
        "plots) and writes CSV and markdown tables and PNG plots to `scripts/results/`; "
        "`--quick` is a smoke run of a few seconds that CI executes (`tests/test_bench.py`). "
        "Methods are in the docstrings of `scripts/bench_*.py` and in "
        "`shared/docs/benchmarks-reference.md`. Every target of the benchmark issue is "
        "quoted under its table as met or MISSED, with where the time goes.\n\n"
        f"{body.rstrip()}\n"
    )
    start = text.find("\n" + README_SECTION + "\n")
    if start < 0:
        readme.write_text(text.rstrip("\n") + "\n\n" + section)
        return
    end = text.find("\n## ", start + 1)
    tail = "" if end < 0 else "\n" + text[end + 1 :]
    readme.write_text(text[: start + 1] + section + tail)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="smoke run of a few seconds (CI)")
    ap.add_argument("--only", default="", help="comma-separated experiments to run")
    ap.add_argument("--out", type=Path, default=None,
                    help="results folder (default: scripts/results, or a temp folder with "
                         "--quick)")
    ap.add_argument("--workdir", type=Path, default=None, help="scratch folder for outputs")
    ap.add_argument("--readme", action="store_true",
                    help="replace README's '## Benchmarks' section with the summary")
    ap.add_argument("--summary", action="store_true",
                    help="run nothing: rebuild SUMMARY.md (and README with --readme) from the "
                         "results folder")
    args = ap.parse_args(argv)
    tmp_out = None
    if args.out is None:
        if args.quick:
            tmp_out = Path(tempfile.mkdtemp(prefix="bench_quick_"))
        out = tmp_out or RESULTS
    else:
        out = args.out
    out.mkdir(parents=True, exist_ok=True)
    todo = experiments(args.quick, args.workdir)
    if args.summary:
        todo = {}
    if args.only:
        names = [n.strip() for n in args.only.split(",") if n.strip()]
        unknown = [n for n in names if n not in todo]
        if unknown:
            ap.error(f"unknown experiment(s) {unknown}; choose from {sorted(todo)}")
        todo = {n: todo[n] for n in names}
    info = machine_info()
    print(f"machine: {machine_line(info)}")
    if not have_matplotlib():
        print("matplotlib not installed: plots skipped (pip install -e '.[bench]')")
    started = time.perf_counter()
    done: dict[str, Outcome] = {}
    runs_path = out / "runs.json"
    runs = json.loads(runs_path.read_text()) if runs_path.exists() else {}
    failed: list[str] = []
    for name, fn in todo.items():
        os.sync()  # the previous experiment's dirty pages must not be written back during this one
        time.sleep(0 if args.quick else 3)
        t0 = time.perf_counter()
        print(f"[{name}] ...", flush=True)
        try:
            tables, plots = fn(lambda msg: print(msg, flush=True))
        except (Exception, SystemExit) as err:  # one broken experiment must not stop the rest
            print(f"[{name}] FAILED: {err}", flush=True)
            failed.append(name)
            continue
        for t in tables:
            save_table(t, out)
            print(markdown(t))
        for p in plots:
            if isinstance(p, Plot):
                save_plot(p, out)
        done[name] = (tables, plots)
        elapsed = time.perf_counter() - t0
        runs[name] = {"at": datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC"),
                      "seconds": round(elapsed, 1), "quick": args.quick,
                      "only": ",".join(todo) if args.only else False,
                      "workdir": str(args.workdir) if args.workdir else None}
        print(f"[{name}] {elapsed:.1f} s", flush=True)
    seconds = time.perf_counter() - started
    info["load_average_after"] = os.getloadavg()[0]
    (out / "machine.json").write_text(json.dumps(info, indent=2) + "\n")
    runs_path.write_text(json.dumps(runs, indent=2, sort_keys=True) + "\n")
    (out / "SUMMARY.md").write_text(summary_text(out, info, args.quick))
    print(f"results in {out} ({seconds:.1f} s)")
    if failed:
        print(f"FAILED experiments: {', '.join(failed)}")
    if args.readme and not failed:
        try:
            prefix = out.resolve().relative_to(README.parent).as_posix() + "/"
        except ValueError:
            prefix = out.resolve().as_posix() + "/"
        update_readme(summary_text(out, info, args.quick, prefix))
        print(f"README section '{README_SECTION}' updated")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
