"""Experiment 1, the paper's Fig. 4: write throughput per message size, writers side by side.

Method (``shared/docs/benchmarks-reference.md``): ``total`` bytes per run (250 MiB), message k
holds bytes [k*size, (k+1)*size) of a real recording (the test bags, concatenated, wrapping
around), the last message cut to the remainder. Timed: only the write call of each message,
summed (``write s``); beside it the whole run, open to close with fsync (``run s``). Runs are
interleaved across writers (A B C A B C ...); each run writes a fresh file that is deleted
afterwards. Messages (bytes / Image records) are built before the clock starts.

Writers: plain ``write()`` of the bytes (the limit), Python mcap with Zstd (its default),
uncompressed chunked, uncompressed unchunked, the rosbags rosbag2 writer (MCAP storage), and
ours: :class:`recorder.h5writer.ProjectWriter` writing Image messages, in its default mode
(``ours``: what ``sensorvault record`` / ``import`` use, ``layout.DEFAULT_PACK_BELOW`` = 256 KiB:
smaller images go to the packed small-image store, larger ones get SEEREP's group) and with
``pack_below=0`` (``ours SEEREP only``: a group per message at every size).

Usage::

    python scripts/bench_fig4.py [--runs 10] [--total 250M] [--sizes 10K,600K,1M]
                                 [--writers "write(),mcap chunked,ours"] [--out DIR]
"""

from __future__ import annotations

import os
import shutil
import tempfile
import time
import uuid as uuid_mod
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from bench_report import Plot, Series, Spread, Table, markdown, save_table

from recorder import h5writer, layout
from recorder.fsync import fsync_path
from recorder.h5writer import ProjectWriter
from recorder.model import Header, Image

KIB = 1024
MIB = 1024 * KIB
GIB = 1024 * MIB
SIZES = (10 * KIB, 100 * KIB, 200 * KIB, 600 * KIB, MIB, 4 * MIB, 6 * MIB, 10 * MIB)
TOTAL = 250 * MIB
_BESIDE = Path(__file__).resolve().parents[2] / "shared" / "testdata"
TESTDATA = Path(
    os.environ.get("SENSORVAULT_TESTDATA")
    or (_BESIDE if _BESIDE.is_dir() else "/work/shared/testdata")
)
T0 = 1_700_000_000 * 1_000_000_000

Messages = list[bytes]
# a writer: (folder, messages, images) -> (summed write seconds, whole-run seconds)
Writer = Callable[[Path, Messages, list[Image]], tuple[float, float]]


def recording_bytes(folder: Path = TESTDATA) -> np.ndarray:
    """The bytes of the real test recordings, concatenated (sorted by name)."""
    parts = [p.read_bytes() for p in sorted(folder.glob("*.bag"))]
    if not parts:
        raise SystemExit(f"no .bag files in {folder}")
    return np.frombuffer(b"".join(parts), dtype=np.uint8)


def slices(source: np.ndarray, size: int, total: int) -> Messages:
    """Message k = source bytes [k*size, (k+1)*size) modulo len(source); last one cut."""
    n = len(source)
    out: Messages = []
    pos = 0
    while pos < total:
        length = min(size, total - pos)
        start = pos % n
        idx = (start + np.arange(length)) % n if start + length > n else None
        out.append(source[idx].tobytes() if idx is not None else source[start : start + length]
                   .tobytes())
        pos += length
    return out


def images_of(messages: Messages) -> list[Image]:
    return [
        Image(
            uuid=str(uuid_mod.uuid4()),
            header=Header(T0 + i * 1_000_000, "camera", i),
            height=1,
            width=len(m),
            encoding="mono8",
            is_bigendian=False,
            step=len(m),
            data=m,
        )
        for i, m in enumerate(messages)
    ]


# ---------------------------------------------------------------- writers
def raw_write(folder: Path, msgs: Messages, _: list[Image]) -> tuple[float, float]:
    clock = time.perf_counter
    t_run = clock()
    busy = 0.0
    with open(folder / "raw.bin", "wb", buffering=0) as f:
        for m in msgs:
            t = clock()
            f.write(m)
            busy += clock() - t
        os.fsync(f.fileno())
    return busy, clock() - t_run


def _mcap(compression: str, chunking: bool) -> Writer:
    def run(folder: Path, msgs: Messages, _: list[Image]) -> tuple[float, float]:
        from mcap.writer import CompressionType
        from mcap.writer import Writer as McapWriter

        clock = time.perf_counter
        t_run = clock()
        busy = 0.0
        with open(folder / "out.mcap", "wb") as f:
            w = McapWriter(
                f, compression=CompressionType[compression], use_chunking=chunking
            )
            w.start(profile="ros1", library="bench")
            schema = w.register_schema("sensor_msgs/Image", "ros1msg", b"uint8[] data")
            channel = w.register_channel("/camera/image_raw", "ros1", schema)
            for i, m in enumerate(msgs):
                stamp = T0 + i * 1_000_000
                t = clock()
                w.add_message(channel, stamp, m, stamp, i)
                busy += clock() - t
            w.finish()
            f.flush()
            os.fsync(f.fileno())
        return busy, clock() - t_run

    return run


def rosbags_mcap(folder: Path, msgs: Messages, _: list[Image]) -> tuple[float, float]:
    from rosbags.rosbag2 import StoragePlugin
    from rosbags.rosbag2 import Writer as Writer2
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    clock = time.perf_counter
    t_run = clock()
    busy = 0.0
    out = folder / "bag2"
    w = Writer2(out, version=9, storage_plugin=StoragePlugin.MCAP)
    w.open()
    conn = w.add_connection("/camera/image_raw", "sensor_msgs/msg/Image", typestore=store)
    for i, m in enumerate(msgs):
        stamp = T0 + i * 1_000_000
        t = clock()
        w.write(conn, stamp, m)
        busy += clock() - t
    w.close()
    for p in out.iterdir():
        fsync_path(p)
    return busy, clock() - t_run


def _ours(pack_below: int | None, aio: bool = True, templates: bool = True) -> Writer:
    """Our writer; ``pack_below`` None = its default (the one record and import use);
    ``aio`` False: payloads written behind by a Python thread (A/B of ``--ab-behind``);
    ``templates`` False: image groups made attribute by attribute, not copied from a
    template (A/B of ``--ab-templates``)."""
    kw: dict[str, Any] = {} if pack_below is None else {"pack_below": pack_below}

    def run(folder: Path, _: Messages, images: list[Image]) -> tuple[float, float]:
        h5writer._BEHIND_AIO = aio
        h5writer._TEMPLATES = templates
        try:
            return _run(folder, images)
        finally:
            h5writer._BEHIND_AIO = True
            h5writer._TEMPLATES = True

    def _run(folder: Path, images: list[Image]) -> tuple[float, float]:
        clock = time.perf_counter
        t_run = clock()
        pid = str(uuid_mod.uuid4())
        w = ProjectWriter(folder / layout.file_name(pid), project_uuid=pid, name="bench",
                          frame_id="map", **kw)
        busy = 0.0
        for img in images:
            t = clock()
            w.write_image(img)
            busy += clock() - t
        w.close()  # pending packed block, summary tables, fsync
        return busy, clock() - t_run

    return run


WRITERS: dict[str, Writer] = {
    "write()": raw_write,
    "mcap zstd": _mcap("ZSTD", True),
    "mcap chunked": _mcap("NONE", True),
    "mcap unchunked": _mcap("NONE", False),
    "rosbags mcap": rosbags_mcap,
    "ours": _ours(None),
    "ours SEEREP only": _ours(0),
}
OURS = ("ours", "ours SEEREP only")
# --ab-behind: ours with the Python write-behind thread (before 2026-12-15 06:00), beside ours
AB_BEHIND: dict[str, Writer] = {"ours thread behind": _ours(None, aio=False)}
# --ab-templates: ours with image groups made attribute by attribute (before 2026-12-15
# 08:30), beside ours
AB_TEMPLATES: dict[str, Writer] = {"ours no templates": _ours(None, templates=False)}


def size_label(size: int) -> str:
    return f"{size // MIB} MiB" if size >= MIB else f"{size // KIB} KiB"


def run(
    sizes: tuple[int, ...] = SIZES,
    total: int = TOTAL,
    runs: int = 10,
    workdir: Path | None = None,
    log: Callable[[str], None] = print,
    writers: dict[str, Writer] | None = None,
) -> tuple[list[Table], list[Plot]]:
    chosen = WRITERS if writers is None else writers
    source = recording_bytes()
    base = Path(tempfile.mkdtemp(prefix="bench_fig4_", dir=workdir))
    write_s: dict[tuple[int, str], list[float]] = {}
    run_s: dict[tuple[int, str], list[float]] = {}
    try:
        for size in sizes:
            msgs = slices(source, size, total)
            images = images_of(msgs)
            for r in range(runs):
                for name, writer in chosen.items():
                    folder = base / f"{r}_{len(write_s)}"
                    folder.mkdir()
                    try:
                        busy, whole = writer(folder, msgs, images)
                    finally:
                        shutil.rmtree(folder, ignore_errors=True)
                    write_s.setdefault((size, name), []).append(busy)
                    run_s.setdefault((size, name), []).append(whole)
            med = {n: Spread.of([total / s / GIB for s in write_s[(size, n)]]).median
                   for n in chosen}
            log(f"  fig4 {size_label(size):>7}: " + "  ".join(
                f"{n} {v:.2f}" for n, v in med.items()) + " GiB/s")
            for name in (n for n in (*OURS, *AB_BEHIND, *AB_TEMPLATES)
                         if n in chosen and "write()" in chosen):
                # per interleaved run: the same run's write() beside it (less drift than
                # the ratio of the medians on a machine whose load changes)
                per_run = Spread.of([w / o for o, w in zip(write_s[(size, name)],
                                                           write_s[(size, "write()")],
                                                           strict=True)])
                log(f"  fig4 {size_label(size):>7}: {name} / write() per run: median "
                    f"{per_run.median:.2f} (p25-p75 {per_run.p25:.2f}-{per_run.p75:.2f})")
            del msgs, images
    finally:
        shutil.rmtree(base, ignore_errors=True)
    return _tables(sizes, total, runs, write_s, run_s, list(chosen))


def _tables(
    sizes: tuple[int, ...],
    total: int,
    runs: int,
    write_s: dict[tuple[int, str], list[float]],
    run_s: dict[tuple[int, str], list[float]],
    names: list[str],
) -> tuple[list[Table], list[Plot]]:
    detail = Table(
        "fig4_write_throughput",
        f"Write throughput (Fig. 4): {total / MIB:.0f} MiB per run, {runs} interleaved runs, "
        "GiB/s of the summed write calls (median, IQR) and of the whole run (open to close, "
        "fsync included)",
        ["size", "writer", "write GiB/s", "p25", "p75", "min", "max", "run GiB/s",
         "write s", "run s"],
    )
    ratios = Table(
        "fig4_targets",
        "Fig. 4 targets: ours vs the peers, ratio of median write throughput in one run",
        ["size", "writer", "GiB/s", "/ mcap chunked (>= 1)",
         "/ write() (>= 0.9 from 600 KiB)", "/ mcap zstd (>= 3)", "met"],
    )
    series: dict[str, Series] = {n: Series(n, [], [], [], []) for n in names}
    for size in sizes:
        gib: dict[str, float] = {}
        for name in names:
            w = write_s[(size, name)]
            sp = Spread.of([total / s / GIB for s in w])
            rs = Spread.of(run_s[(size, name)])
            ws = Spread.of(w)
            detail.add(size_label(size), name, sp.median, sp.p25, sp.p75, sp.lo, sp.hi,
                       total / rs.median / GIB, ws.median, rs.median)
            gib[name] = sp.median
            s = series[name]
            s.x.append(size / KIB)
            s.y.append(sp.median)
            assert s.lo is not None and s.hi is not None
            s.lo.append(sp.p25)
            s.hi.append(sp.p75)
        peers = ("mcap chunked", "write()", "mcap zstd")
        for name in (n for n in OURS if n in gib and all(p in gib for p in peers)):
            o = gib[name]
            r_chunk, r_raw = o / gib["mcap chunked"], o / gib["write()"]
            r_zstd = o / gib["mcap zstd"]
            ok = r_chunk >= 1 and r_zstd >= 3 and (size < 600 * KIB or r_raw >= 0.9)
            ratios.add(size_label(size), name, o, r_chunk, r_raw, r_zstd, "yes" if ok else "no")
    ratios.notes += [
        "ours = the recorder's default, what `sensorvault record` / `import` write "
        "(`layout.DEFAULT_PACK_BELOW` = 256 KiB): images below 256 KiB go to the packed "
        "small-image store (`sensorvault/packed/images`: 8 MiB blocks; parts >= 32 KiB written "
        "straight from the message buffers with a pwrite each, smaller ones copied into a 1 MiB "
        "staging buffer written with one pwrite per MiB; ~10 us of Python per image), 256 KiB "
        "and up get "
        "SEEREP's group per message; ours SEEREP only = `--pack-below 0`, a group at every size",
        "a SEEREP group (group + 10 attributes + `rawdata` dataset) costs ~110-130 us of "
        "libhdf5 and Python per message with direct libhdf5 calls (recorder/h5capi.py: the "
        "group a copy (H5Ocopy) of a template per stream cached in an in-memory file, with "
        "stamp and seq rewritten, ~40 us less than group and attributes made one by one; no "
        "ctypes argument conversion, the GIL kept); write() "
        "of 600 KiB into the page cache takes ~200 us. The pixels of payloads >= 64 KiB are "
        "written behind (recorder/writebehind.py): H5Dwrite of the first byte allocates the "
        "space exactly where a full write would (so the layout and h5dump -p -H are "
        "unchanged, and the group's symbol-table node stays before the pixels), one pwrite "
        "of the whole payload by glibc's AIO thread (aio_write; C, so it never waits for the "
        "GIL between payloads) writes them while the next message's metadata is made (four "
        "pending at most, beyond two at most 16 MiB of them, so a moment's stall of either "
        "thread does not stop the other: 600 KiB 0.59 -> 0.84, 1 MiB 0.72 -> 0.81 of "
        "write() against two pending, interleaved on 2026-12-15; flush and close wait for "
        "them). The overlap needs the second core: our two threads then run side by side "
        "(the writer thread's ~110-130 us of metadata per 600 KiB message beside the AIO "
        "thread's copy); with another process busy on one core they share the other and "
        "the metadata adds to the copy (ours / write() then ~0.5 at 600 KiB, measured "
        "before the templates and the queue of four). Earlier A/B, glibc AIO against a "
        "Python write-behind thread (which waits for the GIL between payloads), other core "
        "idle: 0.92 vs 0.81 at 600 KiB, 0.97 vs 0.92 at 1 MiB",
        "write() here is one syscall copying into the page cache (~1.5-3.5 GiB/s, noisy on a "
        "shared machine); all ratios are of medians of the same interleaved run",
    ]
    plot = Plot(
        "fig4_write_throughput",
        f"Write throughput, {total / MIB:.0f} MiB per run (median, IQR; {runs} runs)",
        "message size",
        "GiB/s (summed write calls)",
        list(series.values()),
        xticks=[(s / KIB, size_label(s)) for s in sizes],
    )
    run_series = []
    for name in names:
        rs_y = [total / Spread.of(run_s[(size, name)]).median / GIB for size in sizes]
        run_series.append(Series(name, [s / KIB for s in sizes], rs_y))
    plot_run = Plot(
        "fig4_whole_run",
        f"Whole-run throughput, open to close with fsync ({total / MIB:.0f} MiB, median)",
        "message size",
        "GiB/s (whole run)",
        run_series,
        xticks=[(s / KIB, size_label(s)) for s in sizes],
    )
    return [detail, ratios], [plot, plot_run]


def describe() -> dict[str, Any]:
    return {"writers": list(WRITERS), "sizes": [size_label(s) for s in SIZES]}


def _size_arg(text: str) -> int:
    from recorder.config import parse_size

    return parse_size(text)


def main(argv: list[str] | None = None) -> int:
    import argparse

    p = argparse.ArgumentParser(description="Fig. 4 write throughput, writers interleaved")
    p.add_argument("--runs", type=int, default=10, help="interleaved runs per size (10)")
    p.add_argument("--total", type=_size_arg, default=TOTAL, help="bytes per run (250M)")
    p.add_argument("--sizes", default=",".join(f"{s // KIB}K" for s in SIZES),
                   help="message sizes, comma separated (10K,...,10M)")
    p.add_argument("--writers", default=",".join(WRITERS),
                   help=f"writers, comma separated (all: {', '.join(WRITERS)})")
    p.add_argument("--dir", type=Path, default=None, help="work directory (temp files)")
    p.add_argument("--out", type=Path, default=None, help="also save CSV + markdown here")
    p.add_argument("--ab-behind", action="store_true",
                   help="add 'ours thread behind' (payloads written behind by a Python "
                        "thread instead of the C library's AIO thread), interleaved")
    p.add_argument("--ab-templates", action="store_true",
                   help="add 'ours no templates' (image groups made attribute by attribute "
                        "instead of copied from a cached template), interleaved")
    args = p.parse_args(argv)
    names = [n.strip() for n in args.writers.split(",") if n.strip()]
    known = {**WRITERS, **AB_BEHIND, **AB_TEMPLATES}
    if args.ab_behind:
        names += [n for n in AB_BEHIND if n not in names]
    if args.ab_templates:
        names += [n for n in AB_TEMPLATES if n not in names]
    unknown = [n for n in names if n not in known]
    if unknown:
        p.error(f"unknown writer(s) {unknown}; known: {', '.join(WRITERS)}")
    sizes = tuple(_size_arg(t) for t in args.sizes.split(","))
    tables, _ = run(sizes=sizes, total=args.total, runs=args.runs, workdir=args.dir,
                    writers={n: known[n] for n in names})
    for table in tables:
        print(f"\n### {table.title}\n\n{markdown(table)}")
        if args.out is not None:
            save_table(table, args.out)
    return 0


if __name__ == "__main__":
    import sys

    sys.exit(main())
