"""The ``sensorvault`` console script: one parser, one module per subcommand.

Each command module exposes ``add_arguments(parser)`` and ``run(args) -> int``. Modules are
imported lazily, so ``sensorvault record`` on a robot never imports the server.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from recorder import __version__
from recorder.errors import SensorvaultError

INTERNAL_ERROR_EXIT = 70  # EX_SOFTWARE: a bug, not bad input

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("server.commands.demo", "simulate, record, hand off, serve and query on loopback"),
    "record": ("recorder.commands.record", "record live Zenoh topics or a synthetic robot"),
    "import": ("recorder.commands.import_bag", "import ROS 1 / ROS 2 bags into HDF5 projects"),
    "simulate": ("recorder.commands.simulate", "publish a synthetic robot over Zenoh"),
    "info": ("recorder.commands.info", "summarize a recorded HDF5 project"),
    "recover": ("recorder.commands.recover", "make a file readable after a crash"),
    "serve": ("server.commands.serve", "load projects and answer gRPC queries"),
    "query": ("server.commands.query", "query a server for images and point clouds"),
    "projects": ("server.commands.projects", "list the projects of a server"),
    "label": ("server.commands.label", "add labels to data on a server"),
    "handoff": ("server.commands.handoff", "stream finished recordings to a server"),
}


class _Parser(argparse.ArgumentParser):
    """argparse that reports bad usage as one line and exit code 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser(
    argv: Sequence[str] | None = None,
) -> tuple[argparse.ArgumentParser, dict[str, object]]:
    """The parser; only the chosen command's module is imported (all of them for --help)."""
    parser = _Parser(
        prog="sensorvault",
        description="Record ROS sensor streams into SEEREP-compatible HDF5, serve and query them.",
    )
    parser.add_argument("--version", action="version", version=f"sensorvault {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    modules: dict[str, object] = {}
    args = list(sys.argv[1:] if argv is None else argv)
    wanted = args[0] if args and args[0] in COMMANDS else None
    for name, (module_name, help_text) in COMMANDS.items():
        if wanted is not None and name != wanted:
            sub.add_parser(name, help=help_text)
            continue
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as err:
            if err.name is not None and module_name.startswith(err.name):
                continue  # command not built yet / not installed
            if wanted == name:
                raise
            continue
        sp = sub.add_parser(name, help=help_text, description=help_text)
        module.add_arguments(sp)
        modules[name] = module
    return parser, modules


def main(argv: Sequence[str] | None = None) -> int:
    parser, modules = build_parser(argv)
    args = parser.parse_args(argv)
    if not args.command:
        parser.print_help(sys.stderr)
        return 2
    module = modules[args.command]
    try:
        return int(module.run(args) or 0)  # type: ignore[attr-defined]
    except SensorvaultError as err:
        print(f"sensorvault {args.command}: error: {err}", file=sys.stderr)
        return err.exit_code
    except KeyboardInterrupt:
        print(f"sensorvault {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception as err:  # last resort: one line, never a traceback
        text = str(err).splitlines()[0] if str(err) else ""
        print(
            f"sensorvault {args.command}: internal error: {type(err).__name__}: {text}",
            file=sys.stderr,
        )
        return INTERNAL_ERROR_EXIT


if __name__ == "__main__":
    sys.exit(main())
