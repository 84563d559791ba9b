"""``sensorvault recover``: make a project file readable after a crash.

Examples::

    sensorvault recover /data/0b7c...e1.h5
    sensorvault recover /data/0b7c...e1.h5 --json

Clears the "open for write" marks a killed writer leaves, pads a truncated file, sets aside
groups that do not read, rewrites the summary tables and marks the file recovered. A file
that was closed cleanly is left unchanged ("nothing to recover"). With the writer's journal
beside the file, every journaled message must survive the repair, else the file is rebuilt
from the journal and the damaged original kept as ``FILE.damaged`` (:mod:`recorder.rebuild`).
See :mod:`recorder.recover`.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from recorder.recover import recover


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", type=Path, metavar="FILE", help="project file (<uuid>.h5)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def run(args: argparse.Namespace) -> int:
    result = recover(args.file)
    print(json.dumps(result.to_dict(), indent=2, sort_keys=True) if args.json else result.message)
    return 0
