"""``sensorvault label``: add labels to a datum on a server (written into its HDF5 file)."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from recorder.errors import UsageError
from server.auth import bearer_metadata, token_from
from server.client import Client, new_label


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--server", required=True, metavar="HOST:PORT")
    parser.add_argument("--tls-ca", type=Path, default=None, help="CA certificate (PEM) for TLS")
    parser.add_argument("--uuid", required=True, metavar="U", help="the image or point cloud")
    parser.add_argument("--project", default="", metavar="UUID", help="(found when omitted)")
    parser.add_argument("--category", required=True, metavar="C")
    parser.add_argument("--instance", default="", metavar="UUID", help="instance uuid")
    parser.add_argument("--confidence", type=float, default=float("nan"), help="0..1")
    parser.add_argument(
        "--token", default=None, help="bearer token of the server (default: $SENSORVAULT_TOKEN)"
    )
    parser.add_argument("--json", action="store_true", help="print the result as JSON")
    parser.add_argument("names", nargs="+", metavar="NAME", help="label names to add")


def run(args: argparse.Namespace) -> int:
    if not math.isnan(args.confidence) and not 0.0 <= args.confidence <= 1.0:
        raise UsageError("--confidence must be within 0..1")
    labels = [new_label(n, args.instance, args.confidence) for n in args.names]
    metadata = bearer_metadata(token_from(args.token))
    with Client(args.server, metadata=metadata, tls_ca=args.tls_ca) as client:
        resp = client.add_labels(args.uuid, args.category, labels, project=args.project)
    if args.json:
        print(
            json.dumps(
                {
                    "project": resp.project,
                    "uuid": resp.data_uuid,
                    "labels": [{"category": lb.category, "name": lb.name} for lb in resp.labels],
                }
            )
        )
    else:
        shown = ", ".join(f"{lb.category}={lb.name}" for lb in resp.labels)
        print(f"{resp.data_uuid} (project {resp.project}): {shown}")
    return 0
