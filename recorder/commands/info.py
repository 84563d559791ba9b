"""``sensorvault info``: summarize a recorded HDF5 project.

Examples::

    sensorvault info /data/0b7c...e1.h5
    sensorvault info /data/0b7c...e1.h5 --json

Prints counts per data type and per topic (from the recorder's stats), the time range of the
data, the frames, drops, mission/part and whether the file was closed cleanly. Works on files
written by SEEREP itself too (then without topics).
"""

from __future__ import annotations

import argparse
import json
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from recorder import layout as L
from recorder.h5reader import ProjectReader
from recorder.model import Summary


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", type=Path, metavar="FILE", help="project file (<uuid>.h5)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def _topics(stats: dict[str, Any]) -> dict[str, dict[str, int]]:
    """Per-topic counters from the stats attribute (``{topic: {...}}`` or ``{"topics": ...}``)."""
    inner = stats.get("topics") if isinstance(stats.get("topics"), dict) else stats
    assert isinstance(inner, dict)
    return {t: dict(c) for t, c in inner.items() if isinstance(c, dict)}


def _iso(ns: int | None) -> str | None:
    if ns is None:
        return None
    return datetime.fromtimestamp(ns / 1e9, tz=UTC).isoformat(timespec="milliseconds")


def describe(
    summary: Summary, *, recovered: bool = False, journal: bool = False
) -> dict[str, Any]:
    """Everything ``info`` prints, as a JSON-ready dict (pure: no file access).

    ``journal``: whether the writer's sidecar journal (``<file>.journal``) lies beside the
    file: the file is being written, or its writer died and ``recover`` should run."""
    info = summary.info
    stamps: list[np.ndarray] = []
    for table in (summary.images, summary.pointclouds):
        if len(table):
            stamps.append(L.summary_stamps_ns(table))
    for series in summary.transforms:
        if not series.static and len(series.stamps_ns):
            stamps.append(series.stamps_ns)
    all_stamps = np.concatenate(stamps) if stamps else np.empty(0, np.int64)
    start = int(all_stamps.min()) if all_stamps.size else None
    end = int(all_stamps.max()) if all_stamps.size else None
    frames: set[str] = set()
    for table in (summary.images, summary.pointclouds, summary.intrinsics):
        frames.update(str(f) for f in table[L.COL_FRAME_ID].tolist())
    for series in summary.transforms:
        frames.update((series.parent, series.child))
    topics = _topics(info.stats)
    return {
        "file_uuid": info.uuid,
        "name": info.name,
        "project_frame": info.frame_id,
        "version": info.version,
        "mission": info.mission,
        "part": info.part,
        "closed_cleanly": info.closed_cleanly,
        "recovered": recovered,
        "journal": journal,
        "summary_tables": summary.from_summary_tables,
        "counts": {
            "images": len(summary.images),
            "pointclouds": len(summary.pointclouds),
            "cameraintrinsics": len(summary.intrinsics),
            "labels": len(summary.labels),
            "tf_series": sum(1 for s in summary.transforms if not s.static),
            "tf_static_series": sum(1 for s in summary.transforms if s.static),
            "transforms": int(sum(len(s.stamps_ns) for s in summary.transforms)),
        },
        "time_range": {
            "start_ns": start,
            "end_ns": end,
            "start": _iso(start),
            "end": _iso(end),
            "duration_s": (end - start) / 1e9 if start is not None and end is not None else None,
        },
        "frames": sorted(f for f in frames if f),
        "topics": topics,
        "dropped": int(sum(int(c.get("dropped", 0)) for c in topics.values())),
    }


def _journal_text(closed_cleanly: bool) -> str:
    if closed_cleanly:
        return "; a leftover journal lies beside it (sensorvault recover removes it)"
    return (
        "; its journal lies beside it: being written, or run sensorvault recover "
        "(it uses the journal)"
    )


def format_text(d: dict[str, Any]) -> str:
    c = d["counts"]
    lines = [
        f"project   {d['name']} ({d['file_uuid']}), frame {d['project_frame']}",
        f"mission   {d['mission'] or '-'} part {d['part']}",
        "state     "
        + ("closed cleanly" if d["closed_cleanly"] else "NOT closed cleanly")
        + (", recovered" if d["recovered"] else "")
        + (_journal_text(d["closed_cleanly"]) if d.get("journal") else ""),
        f"data      {c['images']} images, {c['pointclouds']} point clouds, "
        f"{c['cameraintrinsics']} camera intrinsics, {c['labels']} labels",
        f"tf        {c['transforms']} transforms in {c['tf_series']} tf + "
        f"{c['tf_static_series']} tf_static series",
    ]
    tr = d["time_range"]
    if tr["start"] is not None:
        lines.append(f"time      {tr['start']} .. {tr['end']} ({tr['duration_s']:.3f} s)")
    else:
        lines.append("time      (no stamped data)")
    lines.append(f"frames    {', '.join(d['frames']) or '-'}")
    if d["topics"]:
        lines.append(f"dropped   {d['dropped']}")
        lines.append("topics")
        width = max(len(t) for t in d["topics"])
        for topic, counts in sorted(d["topics"].items()):
            text = " ".join(f"{k}={v}" for k, v in counts.items())
            lines.append(f"  {topic:<{width}}  {text}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    with ProjectReader(args.file) as reader:
        summary = reader.index_tables()
        recovered = bool(reader.root_attr(L.ATTR_RECOVERED, False))
    d = describe(summary, recovered=recovered, journal=L.journal_path(args.file).exists())
    print(json.dumps(d, indent=2, sort_keys=True) if args.json else format_text(d))
    return 0
