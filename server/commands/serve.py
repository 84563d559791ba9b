"""``sensorvault serve``: load a data folder and answer gRPC queries until SIGINT/SIGTERM."""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import os
import signal
import sys
from pathlib import Path

# gRPC core logs bind failures itself; the command reports them as one line instead. Must be
# set before grpc is imported; GRPC_VERBOSITY=debug still works when a user sets it.
os.environ.setdefault("GRPC_VERBOSITY", "NONE")

from recorder.errors import UsageError
from server.app import DEFAULT_LISTEN, RunningServer, parse_listen, serve
from server.loader import LoadReport
from server.vault import DEFAULT_MAX_MESSAGE_BYTES, MIB

MAX_MESSAGE_MIB = (2**31 - 1) // MIB  # gRPC message limits are C ints


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", required=True, type=Path, help="folder of <uuid>.h5 projects")
    parser.add_argument(
        "--listen",
        default=DEFAULT_LISTEN,
        help=f"HOST:PORT to listen on (default {DEFAULT_LISTEN}; port 0 picks a free port)",
    )
    parser.add_argument(
        "--max-message-mib",
        type=int,
        default=DEFAULT_MAX_MESSAGE_BYTES // MIB,
        help="gRPC send/receive message limit in MiB (default %(default)s)",
    )
    parser.add_argument(
        "--json-ready",
        action="store_true",
        help="print the ready line as one JSON object (with the bound port and the load report)",
    )
    parser.add_argument(
        "--token",
        default=None,
        help="bearer token the writing services (handoff, labels) require "
        "(default: $SENSORVAULT_TOKEN; open when neither is set)",
    )
    parser.add_argument(
        "--no-handoff", action="store_true", help="do not accept project files over gRPC"
    )
    parser.add_argument(
        "--no-bulk",
        action="store_true",
        help="do not offer bulk handoff transfers (a side TCP port on the same host); "
        "clients then stream the file over gRPC",
    )
    parser.add_argument(
        "--bulk-port",
        type=int,
        default=0,
        metavar="PORT",
        help="TCP port of the bulk handoff transfers, on the --listen host (default 0: a free "
        "port; give one to open it in a firewall)",
    )
    parser.add_argument("--tls-cert", type=Path, default=None, help="TLS certificate (PEM)")
    parser.add_argument("--tls-key", type=Path, default=None, help="TLS private key (PEM)")
    parser.add_argument(
        "--max-upload-gib",
        type=float,
        default=64.0,
        help="largest project file the handoff accepts, GiB (default %(default)s)",
    )
    parser.add_argument("--verbose", "-v", action="store_true", help="log every loaded file")


def ready_line(running: RunningServer, report: LoadReport, as_json: bool) -> str:
    if as_json:
        return json.dumps(
            {
                "event": "ready",
                "address": running.address,
                "port": running.port,
                "services": running.services,
                **report.to_dict(),
            }
        )
    return f"sensorvault serve: ready on {running.address}: {report.describe()}"


def run(args: argparse.Namespace) -> int:
    parse_listen(args.listen)
    if not args.data.is_dir():
        raise UsageError(f"--data {args.data} is not a folder")
    if not 0 < args.max_message_mib <= MAX_MESSAGE_MIB:
        raise UsageError(
            f"--max-message-mib must be between 1 and {MAX_MESSAGE_MIB}, got {args.max_message_mib}"
        )
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="sensorvault serve: %(message)s",
        stream=sys.stderr,
    )

    def on_ready(running: RunningServer, report: LoadReport) -> None:
        print(ready_line(running, report, args.json_ready), flush=True)

    from server.auth import TokenInterceptor, token_from

    if (args.tls_cert is None) != (args.tls_key is None):
        raise UsageError("--tls-cert and --tls-key go together")
    extra = []
    listeners = []
    if not args.no_handoff:
        from server.grpc_handoff import handoff_services

        if args.max_upload_gib <= 0:
            raise UsageError("--max-upload-gib must be positive")
        bulk = None
        if not args.no_bulk:
            from server.bulk_listener import BulkListener

            bulk = BulkListener(
                tls_cert=args.tls_cert, tls_key=args.tls_key, port=args.bulk_port
            )
            listeners.append(bulk)
        extra.append(handoff_services(int(args.max_upload_gib * (1 << 30)), bulk=bulk))
    interceptors = [TokenInterceptor(token_from(args.token))]
    credentials = None
    if args.tls_cert is not None:
        from server.auth import server_credentials

        credentials = server_credentials(args.tls_cert, args.tls_key)

    async def main() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        await serve(
            args.data,
            args.listen,
            max_message_bytes=args.max_message_mib * MIB,
            stop=stop,
            on_ready=on_ready,
            interceptors=interceptors,
            extra_services=extra,
            credentials=credentials,
            listeners=listeners,
        )

    asyncio.run(main())
    print("sensorvault serve: stopped", file=sys.stderr, flush=True)
    return 0
