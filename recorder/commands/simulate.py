"""``sensorvault simulate``: publish a synthetic robot over Zenoh in the rmw_zenoh format.

Example::

    sensorvault simulate --listen tcp/127.0.0.1:7447 --duration 10 --json

Stops after ``--duration`` seconds (default: until SIGINT/SIGTERM) and prints what it
published per topic (``--json``: one JSON object on stdout).
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import threading
import time
from types import FrameType
from typing import Any

import zenoh

from recorder.errors import UsageError
from recorder.synthetic import RobotConfig, SyntheticRobot
from recorder.zenoh_publisher import PublishReport, RmwZenohPublisher, publish_robot
from recorder.zenoh_session import ZenohConfig, build_config, open_session


def add_arguments(parser: argparse.ArgumentParser) -> None:
    net = parser.add_argument_group("zenoh")
    net.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    net.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="endpoint to connect to (repeatable)",
    )
    net.add_argument(
        "--mode", default="peer", choices=("peer", "client"), help="zenoh mode (default peer)"
    )
    net.add_argument("--domain", type=int, default=0, help="ROS domain id (default 0)")
    net.add_argument(
        "--wait-subscribers",
        type=float,
        default=0.0,
        metavar="S",
        help="wait up to S seconds for subscribers on every topic before publishing",
    )
    net.add_argument(
        "--linger",
        type=float,
        default=0.5,
        metavar="S",
        help="keep the session open S seconds after the last message (default 0.5; not needed "
        "for delivery: closing the session flushes what is queued)",
    )
    robot = parser.add_argument_group("robot")
    robot.add_argument("--cameras", type=int, default=3)
    robot.add_argument("--rate", type=float, default=15.0, help="camera rate, Hz (default 15)")
    robot.add_argument("--width", type=int, default=640)
    robot.add_argument("--height", type=int, default=480)
    robot.add_argument("--encoding", default="rgb8", help="image encoding (default rgb8)")
    robot.add_argument("--lidar", action=argparse.BooleanOptionalAction, default=True)
    robot.add_argument("--lidar-rate", type=float, default=10.0)
    robot.add_argument("--lidar-points", type=int, default=2048)
    robot.add_argument("--detections", action=argparse.BooleanOptionalAction, default=True)
    robot.add_argument("--tf-rate", type=float, default=50.0)
    robot.add_argument(
        "--tf-static-period",
        type=float,
        default=0.0,
        metavar="S",
        help="repeat /tf_static every S seconds (default 0: once at start)",
    )
    robot.add_argument("--path", default="circle", choices=("circle", "line"))
    robot.add_argument(
        "--start-ns", type=int, default=None, help="stamp of the first message (default: now)"
    )
    parser.add_argument(
        "--duration",
        type=float,
        default=None,
        metavar="S",
        help="seconds of robot time to publish (default: until interrupted)",
    )
    parser.add_argument(
        "--speed",
        type=float,
        default=1.0,
        help="pace as a multiple of real time; 0 = as fast as possible",
    )
    parser.add_argument("--json", action="store_true", help="print the report as one JSON object")


def robot_config(args: argparse.Namespace) -> RobotConfig:
    start_ns = args.start_ns if args.start_ns is not None else time.time_ns()
    try:
        return RobotConfig(
            cameras=args.cameras,
            rate_hz=args.rate,
            width=args.width,
            height=args.height,
            encoding=args.encoding,
            lidar=args.lidar,
            lidar_rate_hz=args.lidar_rate,
            lidar_points=args.lidar_points,
            detections=args.detections,
            tf_rate_hz=args.tf_rate,
            tf_static_period_s=args.tf_static_period,
            path=args.path,
            start_ns=start_ns,
        ).validate()
    except ValueError as err:
        raise UsageError(str(err)) from err


def _check(args: argparse.Namespace) -> None:
    if args.duration is not None and not args.duration > 0:
        raise UsageError(f"--duration must be > 0, got {args.duration}")
    if args.speed < 0 or not math.isfinite(args.speed):
        raise UsageError(f"--speed must be >= 0, got {args.speed}")
    if args.domain < 0:
        raise UsageError(f"--domain must be >= 0, got {args.domain}")
    if args.wait_subscribers < 0 or args.linger < 0:
        raise UsageError("--wait-subscribers and --linger must be >= 0")
    if not args.listen and not args.connect:
        raise UsageError("give at least one --listen or --connect endpoint")


def _print_report(report: PublishReport, as_json: bool) -> None:
    data = report.as_dict()
    if as_json:
        print(json.dumps(data, sort_keys=True), flush=True)
        return
    state = "interrupted" if report.interrupted else "done"
    print(
        f"simulate {state}: {data['messages']} messages, {data['bytes']} bytes "
        f"in {report.elapsed_s:.2f} s (max late {report.max_late_s * 1000:.1f} ms)"
    )
    for topic, t in data["topics"].items():
        print(f"  {topic:28s} {t['msgtype']:34s} {t['messages']:7d} msgs {t['bytes']:12d} B")


def run(args: argparse.Namespace) -> int:
    _check(args)
    robot = SyntheticRobot(robot_config(args))
    zconf = build_config(
        ZenohConfig(mode=args.mode, connect=tuple(args.connect), listen=tuple(args.listen))
    )
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    previous: dict[signal.Signals, Any] = {}
    try:
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, on_signal)
        report = _simulate(args, robot, zconf, stop)
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
    _print_report(report, args.json)
    if not report.matched and not args.json:
        print("sensorvault simulate: warning: not every topic had a subscriber", file=sys.stderr)
    return 0


def _simulate(
    args: argparse.Namespace, robot: SyntheticRobot, zconf: zenoh.Config, stop: threading.Event
) -> PublishReport:
    session = open_session(zconf)
    try:
        publisher = RmwZenohPublisher(session, domain=args.domain)
        try:
            report = publish_robot(
                publisher,
                robot,
                args.duration if args.duration is not None else math.inf,
                stop,
                speed=args.speed,
                wait_subscribers_s=args.wait_subscribers,
            )
            if not stop.is_set() and args.linger > 0:
                stop.wait(args.linger)
        finally:
            publisher.close()
    finally:
        session.close()
    return report
