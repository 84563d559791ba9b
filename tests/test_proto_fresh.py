"""The committed generated gRPC code must equal what protoc makes from proto/ now."""

from __future__ import annotations

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _gen_module():
    spec = importlib.util.spec_from_file_location("gen_proto", ROOT / "scripts" / "gen_proto.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_generated_code_is_fresh(tmp_path: Path) -> None:
    gen = _gen_module()
    fresh = gen.generate(tmp_path)
    assert fresh, "protoc generated nothing"
    committed_dir = ROOT / "server" / "api" / "v1"
    committed = sorted(
        p.relative_to(ROOT)
        for p in committed_dir.iterdir()
        if p.name.endswith(gen.GENERATED_SUFFIXES)
    )
    assert committed == fresh, "generated file set differs: run python scripts/gen_proto.py"
    for rel in fresh:
        assert (ROOT / rel).read_bytes() == (tmp_path / rel).read_bytes(), (
            f"{rel} is stale: run python scripts/gen_proto.py"
        )


def test_every_proto_has_generated_code() -> None:
    gen = _gen_module()
    for proto in gen.proto_files():
        stem = proto.stem
        for suffix in gen.GENERATED_SUFFIXES:
            assert (ROOT / "server" / "api" / "v1" / f"{stem}{suffix}").is_file()


def test_generated_code_is_stamped() -> None:
    for path in (ROOT / "server" / "api" / "v1").glob("*_pb2*.py"):
        assert "DO NOT EDIT" in path.read_text()[:400], path
