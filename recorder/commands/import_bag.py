"""``sensorvault import``: convert ROS 1 bags / rosbag2 recordings into HDF5 projects.

Examples::

    sensorvault import run1.bag run2.bag --out /data --project-frame map
    sensorvault import mission.mcap --out /data --topic /camera/image_raw --json

Several ROS 1 ``.bag`` files form one mission (read in log-time order); a rosbag2 recording is
a folder, a ``.db3`` or a ``.mcap``. A file source waits for room in the queue, so an import
never drops a message. A progress bar goes to stderr when it is a terminal; ``--json``
prints one JSON object with the output path(s) on stdout.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from recorder.commands.record import add_common_arguments, common_flags, run_session
from recorder.config import load_config
from recorder.errors import UsageError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bags", nargs="+", metavar="BAG", help="bag file(s) or rosbag2 folder")
    add_common_arguments(parser)


def run(args: argparse.Namespace) -> int:
    flags: dict[str, Any] = common_flags(args)
    flags["source"] = "bag"
    config = load_config(args.config, flags)
    config.source = "bag"
    config.bags = [Path(b) for b in args.bags]
    if config.out is None:
        raise UsageError("no output directory: give --out DIR (or out = ... in the config)")
    for bag in config.bags:
        if not bag.exists():
            raise UsageError(f"bag not found: {bag}")
    if not config.project_name:
        first = config.bags[0]
        config.project_name = first.stem if first.suffix else first.name

    from recorder.bag_source import BagSource

    source = BagSource(config.bags, config.topics or None)
    return run_session(
        config,
        [source],
        as_json=args.json,
        title="import",
        total=source.total_messages,
    )
