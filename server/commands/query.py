"""``sensorvault query``: ask a server for images and point clouds; one line per datum."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from recorder.errors import UsageError
from server.api.v1 import common_pb2, query_pb2
from server.client import Client
from server.query import DataKind, LabelFilter, Polygon, Query, TimeInterval
from server.timeparse import TimeParseError, format_time_ns, parse_time_ns

UINT32_MAX = 2**32 - 1  # QueryRequest.max_results is a uint32

_KINDS = {"image": DataKind.IMAGE, "pointcloud": DataKind.POINTCLOUD}
_TYPE_NAMES = {common_pb2.DATA_TYPE_IMAGE: "image", common_pb2.DATA_TYPE_POINTCLOUD: "pointcloud"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--server", required=True, metavar="HOST:PORT")
    parser.add_argument("--tls-ca", type=Path, default=None, help="CA certificate (PEM) for TLS")
    parser.add_argument(
        "--connect-timeout", type=float, default=30.0, metavar="S",
        help="seconds to wait for the server to connect (default 30)",
    )
    parser.add_argument("--project", action="append", default=[], metavar="UUID")
    parser.add_argument("--type", choices=sorted(_KINDS), help="image or pointcloud only")
    parser.add_argument("--polygon", metavar='"x,y x,y x,y ..."', help="polygon in the xy plane")
    parser.add_argument("--z", type=float, default=None, help="prism bottom (with --polygon)")
    parser.add_argument("--height", type=float, default=None, help="prism height (>= 0)")
    parser.add_argument("--fully-inside", action="store_true", help="extent within the prism")
    parser.add_argument(
        "--sensor-polygon", metavar='"x,y x,y x,y ..."', default=None,
        help="the sensor's origin (camera or lidar position) lies in this xy polygon",
    )
    parser.add_argument("--sensor-z", type=float, default=None, help="sensor prism bottom")
    parser.add_argument("--sensor-height", type=float, default=None, help="sensor prism height")
    parser.add_argument(
        "--from", dest="from_", action="append", default=[], metavar="T",
        help="interval start: integer ns or ISO-8601 (pairs with the next --to)",
    )
    parser.add_argument("--to", action="append", default=[], metavar="T", help="interval end")
    parser.add_argument("--label", action="append", default=[], metavar="CATEGORY=NAME")
    parser.add_argument("--all-labels", action="store_true", help="every --label must match")
    parser.add_argument("--uuid", action="append", default=[], metavar="U", help="data uuid")
    parser.add_argument("--instance", action="append", default=[], metavar="U")
    parser.add_argument("--limit", type=int, default=0, metavar="N", help="at most N results")
    parser.add_argument("--sort-time", action="store_true", help="order by stamp, then uuid")
    parser.add_argument("--json", action="store_true", help="one JSON object per line")
    parser.add_argument(
        "--out", metavar="PATH", default=None,
        help="write the matches with payloads as a sub-dataset: PATH.h5 (project in the same "
        "layout), PATH.mcap (ROS 2) or PATH/ (PNG/.npy files + labels.json)",
    )
    parser.add_argument(
        "--format", choices=["h5", "mcap", "folder"], default=None,
        help="sub-dataset format when PATH's suffix does not tell it (with --out DIR/, h5 "
        "writes DIR/<new uuid>.h5)",
    )


def parse_polygon(
    text: str, z: float | None, height: float | None, flag: str = "--polygon",
    z_flag: str = "--z", height_flag: str = "--height",
) -> Polygon:
    """``"x,y x,y x,y"`` with ``--z`` and ``--height`` -> Polygon (validated by the server)."""
    vertices = []
    for token in text.split():
        parts = token.split(",")
        try:
            if len(parts) != 2:
                raise ValueError
            vertices.append((float(parts[0]), float(parts[1])))
        except ValueError:
            raise UsageError(f"{flag} vertex {token!r} is not x,y") from None
    if z is None or height is None:
        raise UsageError(f"{flag} needs {z_flag} and {height_flag}")
    return Polygon(vertices=tuple(vertices), z=z, height=height)


def parse_intervals(starts: list[str], ends: list[str]) -> tuple[TimeInterval, ...]:
    if len(starts) != len(ends):
        raise UsageError(f"give --from and --to in pairs ({len(starts)} --from, {len(ends)} --to)")
    intervals = []
    for a, b in zip(starts, ends, strict=True):
        try:
            start, end = parse_time_ns(a), parse_time_ns(b)
        except TimeParseError as err:
            raise UsageError(str(err)) from None
        if end < start:
            raise UsageError(f"--to {b} is before --from {a}")
        intervals.append(TimeInterval(start, end))
    return tuple(intervals)


def parse_labels(values: list[str]) -> tuple[LabelFilter, ...]:
    out = []
    for value in values:
        category, sep, name = value.partition("=")
        if not sep or not category or not name:
            raise UsageError(f"--label {value!r} is not CATEGORY=NAME")
        out.append(LabelFilter(category, name))
    return tuple(out)


def build_query(args: argparse.Namespace) -> Query:
    if args.polygon is None and (args.z is not None or args.height is not None):
        raise UsageError("--z and --height need --polygon")
    if args.sensor_polygon is None and (
        args.sensor_z is not None or args.sensor_height is not None
    ):
        raise UsageError("--sensor-z and --sensor-height need --sensor-polygon")
    if not 0 <= args.limit <= UINT32_MAX:
        raise UsageError(f"--limit must be between 0 and {UINT32_MAX}, got {args.limit}")
    return Query(
        projects=tuple(args.project),
        kind=_KINDS[args.type] if args.type else None,
        polygon=parse_polygon(args.polygon, args.z, args.height) if args.polygon else None,
        fully_inside=args.fully_inside,
        sensor_polygon=(
            parse_polygon(args.sensor_polygon, args.sensor_z, args.sensor_height,
                          "--sensor-polygon", "--sensor-z", "--sensor-height")
            if args.sensor_polygon else None
        ),
        intervals=parse_intervals(args.from_, args.to),
        labels=parse_labels(args.label),
        must_have_all_labels=args.all_labels,
        uuids=tuple(args.uuid),
        instance_uuids=tuple(args.instance),
        max_results=args.limit,
        sort_by_time=args.sort_time,
    )


def result_json(res: query_pb2.Result) -> dict[str, object]:
    labels = []
    for lb in res.labels:
        item: dict[str, object] = {"category": lb.category, "name": lb.name}
        if lb.instance_uuid:
            item["instance_uuid"] = lb.instance_uuid
        if lb.HasField("confidence"):
            item["confidence"] = round(float(lb.confidence), 6)
        labels.append(item)
    return {
        "uuid": res.uuid,
        "project": res.project,
        "type": _TYPE_NAMES.get(res.type, "unknown"),
        "stamp_ns": res.stamp_ns,
        "frame_id": res.frame_id,
        "labels": labels,
        "missing_tf": res.missing_tf,
    }


def result_line(res: query_pb2.Result) -> str:
    labels = ",".join(f"{lb.category}={lb.name}" for lb in res.labels) or "-"
    return (
        f"{res.uuid}  {_TYPE_NAMES.get(res.type, 'unknown'):<10}  "
        f"{format_time_ns(res.stamp_ns)}  {res.frame_id or '-'}  project={res.project}  "
        f"labels={labels}{'  missing-tf' if res.missing_tf else ''}"
    )


def export_line(report: dict[str, object]) -> str:
    """One line about a written sub-dataset (``--out``)."""
    text = (
        f"sensorvault query: wrote {report.get('results', 0)} results as {report['format']} "
        f"to {report.get('path')} ({report.get('file_bytes', 0):,} bytes, "
        f"{report.get('seconds', 0):.2f} s)"
    )
    if "project_uuid" in report:
        text += f"; project {report['project_uuid']}"
    if "serve_as" in report:
        text += f" (a server loads it as {report['serve_as']})"
    return text


def run(args: argparse.Namespace) -> int:
    query = build_query(args)
    if args.format is not None and args.out is None:
        raise UsageError("--format needs --out PATH")
    if not args.connect_timeout > 0:
        raise UsageError(f"--connect-timeout must be positive, got {args.connect_timeout}")
    if args.out is not None:
        with Client(args.server, tls_ca=args.tls_ca, timeout=args.connect_timeout) as client:
            report = client.export(query, args.out, args.format)
        print(json.dumps(report) if args.json else export_line(report), flush=True)
        return 0
    with Client(args.server, tls_ca=args.tls_ca, timeout=args.connect_timeout) as client:
        for res in client.query(query):
            print(json.dumps(result_json(res)) if args.json else result_line(res), flush=True)
    return 0
