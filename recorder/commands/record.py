"""``sensorvault record``: record live Zenoh topics or a synthetic robot into HDF5 projects.

Examples::

    sensorvault record --source zenoh --connect tcp/127.0.0.1:7447 --all --out /data
    sensorvault record --source synthetic --cameras 3 --rate 15 --duration 10 --out /tmp/rec
    sensorvault record --config robot.toml --max-size 2G --json

Every flag may also come from a TOML file (``--config``, see :mod:`recorder.config`); flags
win. Output files are ``<out>/<project-uuid>.h5``; with ``--max-size`` / ``--max-duration`` a
mission is split into several complete files sharing the mission attribute. Ctrl-C / SIGTERM
stop cleanly. With ``--json`` the result is one JSON object on stdout; the live status goes to
stderr (only when it is a terminal, or as lines with ``--progress``). With ``--json-ready``
(zenoh) a first JSON line tells that the recorder is subscribed (and connected, when it dials
out): a publisher that waits for matching subscribers loses nothing from then on. On
SIGINT/SIGTERM the messages still in flight are drained before the subscribers go.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from recorder.config import (
    DEFAULT_ZENOH_CONNECT,
    RecordConfig,
    load_config,
    parse_pack_below,
    parse_size,
    parse_viewing_distance,
)
from recorder.display import StatusDisplay, choose_mode
from recorder.errors import UsageError
from recorder.layout import DEFAULT_PACK_BELOW
from recorder.session import RecordingSession, Source

MIB = 1024 * 1024


# ---------------------------------------------------------------- argparse types
def _size_arg(text: str) -> int:
    try:
        return parse_size(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def _pack_below_arg(text: str) -> int:
    try:
        return parse_pack_below(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not v > 0 or v == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text!r}")
    return v


def _nonneg_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text!r}")
    return v


def _positive_int(text: str) -> int:
    v = _nonneg_int(text)
    if v == 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text!r}")
    return v


def _viewing_distance_arg(text: str) -> tuple[str, float]:
    try:
        return parse_viewing_distance(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


# ---------------------------------------------------------------- shared flags
def add_common_arguments(parser: argparse.ArgumentParser) -> None:
    """Flags shared by ``record`` and ``import`` (all default to None: 'not given')."""
    parser.add_argument("--config", metavar="FILE", help="TOML config file; flags override it")
    parser.add_argument("--out", metavar="DIR", help="output directory for <uuid>.h5 files")
    parser.add_argument("--project-name", metavar="N", help="project name (root attribute)")
    parser.add_argument(
        "--project-frame", metavar="F", help="common map frame of the project (default: map)"
    )
    parser.add_argument(
        "--topic", action="append", metavar="T", help="record only this topic (repeatable)"
    )
    parser.add_argument(
        "--max-size",
        type=_size_arg,
        metavar="B",
        help="split so that a file holds at most B bytes of data (500M, 2G)",
    )
    parser.add_argument(
        "--max-duration",
        type=_positive_float,
        metavar="S",
        help="split every S seconds of receive time (a bag's log time)",
    )
    parser.add_argument(
        "--flush-interval", type=_positive_float, metavar="S", help="seconds between flushes"
    )
    parser.add_argument(
        "--queue-size", type=_size_arg, metavar="B", help="ingest queue bound (default 512M)"
    )
    parser.add_argument(
        "--pack-below",
        type=_pack_below_arg,
        metavar="B",
        help=f"images without labels smaller than B bytes go to the packed small-image store "
        f"(fast; read by sensorvault, not by SEEREP); larger ones get SEEREP's group per "
        f"message; 0 = SEEREP's layout for every image (default {DEFAULT_PACK_BELOW // 1024}KiB)",
    )
    parser.add_argument(
        "--direct-io",
        choices=("auto", "on", "off"),
        help="write the pixels of large payloads with O_DIRECT, past the page cache: auto = "
        "unless the output is on a memory file system such as tmpfs (default auto)",
    )
    parser.add_argument(
        "--max-viewing-distance",
        action="append",
        type=_viewing_distance_arg,
        metavar="CAM=M",
        help="max viewing distance of one camera in metres (repeatable; default 10)",
    )
    parser.add_argument(
        "--progress",
        action="store_true",
        default=None,
        help="print a status line every few seconds when stderr is not a terminal, and a "
        "'flushed N msgs' line after each flush",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON result on stdout")


def common_flags(args: argparse.Namespace) -> dict[str, Any]:
    """The TOML-shaped mapping of the common flags that were given."""
    flags: dict[str, Any] = {}
    for attr, key in (
        ("out", "out"),
        ("project_name", "project_name"),
        ("project_frame", "project_frame"),
        ("max_size", "max_size"),
        ("max_duration", "max_duration"),
        ("flush_interval", "flush_interval"),
        ("queue_size", "queue_size"),
        ("pack_below", "pack_below"),
        ("direct_io", "direct_io"),
        ("progress", "progress"),
    ):
        value = getattr(args, attr, None)
        if value is not None:
            flags[key] = value
    if getattr(args, "topic", None):
        flags["topics"] = list(args.topic)
    if getattr(args, "max_viewing_distance", None):
        flags["cameras"] = {
            cam: {"max_viewing_distance": dist} for cam, dist in args.max_viewing_distance
        }
    return flags


def make_display_factory(
    config: RecordConfig, *, title: str, total: Callable[[], int | None] | None = None
) -> Callable[[RecordingSession], StatusDisplay]:
    mode = choose_mode(progress=config.progress)

    def factory(session: RecordingSession) -> StatusDisplay:
        return StatusDisplay(
            session.stats,
            mode=mode,
            queue_bytes=lambda: session.queue.bytes,
            total_messages=total() if total is not None else None,
            title=title,
        )

    return factory


def report(result: dict[str, Any], *, as_json: bool) -> None:
    """The result: one JSON object on stdout, or a short human summary."""
    if as_json:
        json.dump(result, sys.stdout, sort_keys=True)
        sys.stdout.write("\n")
        sys.stdout.flush()
        return
    for f in result["files"]:
        print(
            f"{f['path']}  part {f['part']}  {f['records']} records  "
            f"{f['file_size'] / MIB:.1f} MiB"
        )
    t = result["totals"]
    print(
        f"{t['written']} messages written, {t['dropped']} dropped, "
        f"{result.get('missed', 0)} missed upstream, {t['bad']} bad, "
        f"{t['skipped']} skipped ({t.get('unsupported', 0)} of unsupported types) "
        f"in {result['duration_s']:.1f} s "
        f"({result['messages_per_s']:.1f} msg/s, {result['mib_per_s']:.1f} MiB/s); "
        f"stopped: {result['stopped_by']}"
    )


def flush_line(info: dict[str, Any]) -> str:
    """The ``--progress`` line printed after each flush: what the file durably holds."""
    return (
        f"flushed {info['messages']} msgs ({info['bytes']} B) "
        f"part {info['part']} to {info['path']}"
    )


def print_ready(info: dict[str, Any]) -> None:
    """``--json-ready``: the source is subscribed; messages matched from now on are recorded."""
    print(json.dumps(info, sort_keys=True), flush=True)


def print_flush(info: dict[str, Any]) -> None:
    print(flush_line(info), file=sys.stderr, flush=True)


def run_session(
    config: RecordConfig,
    sources: list[Source],
    *,
    as_json: bool,
    title: str,
    total: Callable[[], int | None] | None = None,
) -> int:
    session = RecordingSession(
        config,
        sources,
        display_factory=make_display_factory(config, title=title, total=total),
        on_flush=print_flush if config.progress else None,
    )
    result = session.run_sync()
    report(result, as_json=as_json)
    return 0


# ---------------------------------------------------------------- record
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--source", choices=("zenoh", "synthetic"), help="where messages come from (zenoh)"
    )
    add_common_arguments(parser)
    parser.add_argument("--all", action="store_true", help="record every topic (the default)")
    parser.add_argument(
        "--json-ready",
        action="store_true",
        help="print one JSON line on stdout once subscribed (and, with --connect, connected "
        "to a peer), before the result; zenoh source only",
    )
    parser.add_argument(
        "--duration", type=_positive_float, metavar="S", help="stop after S seconds"
    )
    z = parser.add_argument_group("zenoh source")
    z.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help=f"Zenoh endpoint to connect to (default {DEFAULT_ZENOH_CONNECT})",
    )
    z.add_argument(
        "--listen", action="append", metavar="ENDPOINT", help="Zenoh endpoint to listen on"
    )
    z.add_argument("--domain", type=_nonneg_int, metavar="N", help="ROS domain id (default 0)")
    s = parser.add_argument_group("synthetic source")
    s.add_argument("--cameras", type=_nonneg_int, metavar="N", help="number of cameras (3)")
    s.add_argument("--rate", type=_positive_float, metavar="HZ", help="camera rate (15)")
    s.add_argument("--width", type=_positive_int, metavar="PX", help="image width (640)")
    s.add_argument("--height", type=_positive_int, metavar="PX", help="image height (480)")
    s.add_argument("--lidar", action="store_true", default=None, help="add a lidar")
    s.add_argument("--detections", action="store_true", default=None, help="add detections")
    s.add_argument(
        "--no-realtime",
        dest="realtime",
        action="store_false",
        default=None,
        help="generate as fast as the writer takes it (never drops)",
    )


def config_from_args(args: argparse.Namespace) -> RecordConfig:
    flags = common_flags(args)
    if args.source is not None:
        flags["source"] = args.source
    if args.duration is not None:
        flags["duration"] = args.duration
    if args.all:
        if args.topic:
            raise UsageError("--all and --topic exclude each other")
        flags["topics"] = []
    zenoh: dict[str, Any] = {}
    if args.connect:
        zenoh["connect"] = list(args.connect)
    if args.listen:
        zenoh["listen"] = list(args.listen)
    if args.domain is not None:
        zenoh["domain"] = args.domain
    if zenoh:
        flags["zenoh"] = zenoh
    synthetic: dict[str, Any] = {}
    for name in ("cameras", "rate", "width", "height", "lidar", "detections", "realtime"):
        value = getattr(args, name)
        if value is not None:
            synthetic[name] = value
    if synthetic:
        flags["synthetic"] = synthetic
    config = load_config(args.config, flags)
    if config.source == "bag":
        raise UsageError("record takes --source zenoh or synthetic; use `sensorvault import`")
    if config.out is None:
        raise UsageError("no output directory: give --out DIR (or out = ... in the config)")
    if config.source == "zenoh":
        if not config.zenoh.connect and not config.zenoh.listen:
            config.zenoh.connect = [DEFAULT_ZENOH_CONNECT]
        from recorder.zenoh_session import check_endpoint

        for endpoint in (*config.zenoh.connect, *config.zenoh.listen):
            check_endpoint(endpoint)
    return config


def check_synthetic_topics(topics: list[str], sources: list[Source]) -> None:
    """A ``--topic`` the synthetic robot does not publish would record nothing: refuse it."""
    from recorder.synthetic_source import SyntheticSource

    for src in sources:
        if not isinstance(src, SyntheticSource):
            continue
        published = src.robot.topics()
        unknown = [t for t in topics if t not in published]
        if unknown:
            raise UsageError(
                f"--topic {unknown[0]}: the synthetic robot publishes no such topic "
                f"(it publishes {', '.join(sorted(published))})"
            )


def run(args: argparse.Namespace) -> int:
    config = config_from_args(args)
    config.out = Path(config.out) if config.out is not None else None
    from recorder.session import build_sources

    if args.json_ready and config.source != "zenoh":
        raise UsageError("--json-ready needs --source zenoh")
    try:
        sources = build_sources(config)
    except ValueError as err:
        raise UsageError(str(err)) from None
    check_synthetic_topics(config.topics, sources)
    if args.json_ready:
        for src in sources:
            if hasattr(src, "on_ready"):
                src.on_ready = print_ready
    return run_session(config, sources, as_json=args.json, title=f"record ({config.source})")
