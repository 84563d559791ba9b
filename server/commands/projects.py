"""``sensorvault projects``: list the projects a server holds."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from server.api.v1 import meta_pb2
from server.client import Client
from server.timeparse import format_time_ns


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--server", required=True, metavar="HOST:PORT")
    parser.add_argument("--tls-ca", type=Path, default=None, help="CA certificate (PEM) for TLS")
    parser.add_argument("--json", action="store_true", help="one JSON object per line")


def project_json(p: meta_pb2.ProjectSummary) -> dict[str, object]:
    out: dict[str, object] = {
        "uuid": p.uuid,
        "name": p.name,
        "frame_id": p.frame_id,
        "images": p.image_count,
        "pointclouds": p.pointcloud_count,
        "missing_tf": p.missing_tf_count,
        "categories": {c.name: list(c.labels) for c in p.categories},
        "time_range_ns": [p.start_ns, p.end_ns] if p.has_time_range else None,
        "bbox": (
            [p.bbox.min.x, p.bbox.min.y, p.bbox.min.z, p.bbox.max.x, p.bbox.max.y, p.bbox.max.z]
            if p.has_bbox
            else None
        ),
        "from_summary_tables": p.from_summary_tables,
    }
    return out


def project_line(p: meta_pb2.ProjectSummary) -> str:
    when = (
        f"{format_time_ns(p.start_ns)} .. {format_time_ns(p.end_ns)}"
        if p.has_time_range
        else "no data"
    )
    cats = "; ".join(f"{c.name}: {', '.join(c.labels)}" for c in p.categories) or "no labels"
    return (
        f"{p.uuid}  {p.name!r}  frame={p.frame_id}  images={p.image_count}  "
        f"pointclouds={p.pointcloud_count}  missing_tf={p.missing_tf_count}  {when}  [{cats}]"
    )


def run(args: argparse.Namespace) -> int:
    with Client(args.server, tls_ca=args.tls_ca) as client:
        for p in client.projects():
            print(json.dumps(project_json(p)) if args.json else project_line(p), flush=True)
    return 0
