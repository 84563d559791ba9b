"""Regenerate the committed gRPC/protobuf code from ``proto/server/api/v1/*.proto``.

Usage: ``python scripts/gen_proto.py [OUT_DIR]`` (default: the repository root, so the output
lands in ``server/api/v1/`` and imports read ``from server.api.v1 import query_pb2``).
``tests/test_proto_fresh.py`` regenerates into a temp dir and compares byte for byte.
"""

from __future__ import annotations

import sys
from pathlib import Path

from grpc_tools import protoc

ROOT = Path(__file__).resolve().parent.parent
PROTO_ROOT = ROOT / "proto"
PROTO_DIR = PROTO_ROOT / "server" / "api" / "v1"
GENERATED_SUFFIXES = ("_pb2.py", "_pb2.pyi", "_pb2_grpc.py")


def proto_files() -> list[Path]:
    return sorted(PROTO_DIR.glob("*.proto"))


def generate(out_dir: Path) -> list[Path]:
    """Run protoc into ``out_dir``; returns the generated files (relative to ``out_dir``)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    include = Path(protoc.__file__).resolve().parent / "_proto"
    args = [
        "grpc_tools.protoc",
        f"-I{PROTO_ROOT}",
        f"-I{include}",
        f"--python_out={out_dir}",
        f"--pyi_out={out_dir}",
        f"--grpc_python_out={out_dir}",
        *(str(p) for p in proto_files()),
    ]
    code = protoc.main(args)
    if code != 0:
        raise RuntimeError(f"protoc failed with exit code {code}")
    gen_dir = out_dir / "server" / "api" / "v1"
    return sorted(
        p.relative_to(out_dir)
        for p in gen_dir.iterdir()
        if p.name.endswith(GENERATED_SUFFIXES)
    )


def main(argv: list[str]) -> int:
    out = Path(argv[1]) if len(argv) > 1 else ROOT
    for path in generate(out):
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
