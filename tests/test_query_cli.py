"""The query/projects/label commands against a real ``sensorvault serve`` subprocess."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from server.auth import TOKEN_ENV
from server.timeparse import format_time_ns
from tests.server_data import INSTANCE, SEC, T0, Scene, write_scene

CLI = [sys.executable, "-m", "recorder.cli"]


@contextlib.contextmanager
def serving(folder: Path, *extra: str) -> Iterator[dict]:
    """``sensorvault serve`` on a free port; yields its ready line; SIGTERM, exit 0 at the end."""
    env = {k: v for k, v in os.environ.items() if k != TOKEN_ENV}
    proc = subprocess.Popen(
        [*CLI, "serve", "--data", str(folder), "--listen", "127.0.0.1:0", "--json-ready", *extra],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert line, proc.stderr.read() if proc.stderr else "server printed nothing"
        yield json.loads(line)
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            code = proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
            raise
        stderr = proc.stderr.read() if proc.stderr else ""
        assert code == 0, stderr
        assert "stopped" in stderr


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, Scene, dict]]:
    folder = tmp_path_factory.mktemp("served")
    scene = write_scene(folder, "cli")
    (folder / "0d0e0f10-1112-4314-8516-171819202122.h5").write_bytes(b"corrupt")
    with serving(folder) as ready:
        yield f"127.0.0.1:{ready['port']}", scene, ready


def cli(*args: str) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if k != TOKEN_ENV}
    return subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=60, env=env)


def json_lines(text: str) -> list[dict]:
    return [json.loads(line) for line in text.splitlines() if line.strip()]


def test_ready_line_reports_the_load(served: tuple[str, Scene, dict]) -> None:
    _, _, ready = served
    assert ready["event"] == "ready" and ready["port"] > 0
    assert ready["projects"] == 1 and ready["data"] == 9
    assert ready["summary_tables"] == "all"
    assert [s["file"] for s in ready["skipped"]] == ["0d0e0f10-1112-4314-8516-171819202122.h5"]
    assert "sensorvault.v1.QueryService" in ready["services"]


def test_query_json_filters(served: tuple[str, Scene, dict]) -> None:
    address, scene, _ = served
    proc = cli(
        "query",
        "--server",
        address,
        "--json",
        "--sort-time",
        "--type",
        "image",
        "--from",
        str(T0 + 2 * SEC),
        "--to",
        format_time_ns(T0 + 6 * SEC),
        "--label",
        "detections=car",
    )
    assert proc.returncode == 0, proc.stderr
    rows = json_lines(proc.stdout)
    assert [r["uuid"] for r in rows] == [scene.images[1], scene.images[3]]
    first = rows[0]
    assert set(first) >= {"uuid", "project", "type", "stamp_ns", "frame_id", "labels"}
    assert (first["project"], first["type"], first["stamp_ns"], first["frame_id"]) == (
        scene.project,
        "image",
        T0 + 2 * SEC,
        "camera",
    )
    assert first["labels"][0]["category"] == "detections"
    assert first["labels"][0]["name"] == "car"


def test_query_polygon_limit_and_text_lines(served: tuple[str, Scene, dict]) -> None:
    address, scene, _ = served
    proc = cli(
        "query",
        "--server",
        address,
        "--project",
        scene.project,
        "--polygon",
        "-20,-20 30,-20 30,20 -20,20",
        "--z",
        "-5",
        "--height",
        "20",
        "--fully-inside",
        "--sort-time",
        "--limit",
        "3",
    )
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert len(lines) == 3
    assert lines[0].startswith(scene.images[0]) and "labels=detections=person" in lines[0]
    assert lines[1].startswith(scene.clouds[0]) and "pointcloud" in lines[1]
    proc = cli("query", "--server", address, "--instance", INSTANCE, "--json")
    assert [r["uuid"] for r in json_lines(proc.stdout)] == [scene.images[0]]


def test_query_sensor_polygon_selects_by_sensor_position(served: tuple[str, Scene, dict]) -> None:
    # the base drives from x=0 (T0) to x=10 (T0+10 s); the camera sits 1 m above it and the
    # images are taken every 2 s, so the camera is at x = 0, 2, 4, 6, 8
    address, scene, _ = served
    base = ["query", "--server", address, "--json", "--sort-time", "--type", "image"]
    proc = cli(*base, "--sensor-polygon", "3,-1 7,-1 7,1 3,1", "--sensor-z", "0",
               "--sensor-height", "2")
    assert proc.returncode == 0, proc.stderr
    assert [r["uuid"] for r in json_lines(proc.stdout)] == scene.images[2:4]
    proc = cli(*base, "--sensor-polygon", "3,-1 7,-1 7,1 3,1", "--sensor-z", "1.5",
               "--sensor-height", "2")  # above the camera
    assert proc.returncode == 0, proc.stderr
    assert json_lines(proc.stdout) == []


def test_projects_command(served: tuple[str, Scene, dict]) -> None:
    address, scene, _ = served
    proc = cli("projects", "--server", address, "--json")
    assert proc.returncode == 0, proc.stderr
    [p] = json_lines(proc.stdout)
    assert (p["uuid"], p["name"], p["images"], p["pointclouds"]) == (
        scene.project,
        "scene cli",
        6,
        3,
    )
    assert p["categories"] == {"detections": ["car", "person"], "objects": ["tree"]}
    assert p["time_range_ns"] == [T0, T0 + 20 * SEC]
    text = cli("projects", "--server", address)
    assert scene.project in text.stdout and "images=6" in text.stdout


def test_label_then_query(served: tuple[str, Scene, dict]) -> None:
    address, scene, _ = served
    proc = cli(
        "label",
        "--server",
        address,
        "--uuid",
        scene.images[3],
        "--category",
        "review",
        "blurry",
        "dark",
    )
    assert proc.returncode == 0, proc.stderr
    assert "review=blurry" in proc.stdout and "review=dark" in proc.stdout
    proc = cli("query", "--server", address, "--label", "review=dark", "--json")
    assert [r["uuid"] for r in json_lines(proc.stdout)] == [scene.images[3]]


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--polygon", "0,0 1,1 1,0 0,1", "--z", "0", "--height", "1"], "INVALID_ARGUMENT"),
        (["--polygon", "0,0 1,0", "--z", "0", "--height", "1"], "INVALID_ARGUMENT"),
        (["--polygon", "0,0 1,0 1,1", "--z", "0", "--height", "-1"], "INVALID_ARGUMENT"),
        (["--project", "00000000-0000-4000-8000-000000000000"], "NOT_FOUND"),
        (["--project", "nope"], "INVALID_ARGUMENT"),
        (["--from", "10", "--to", "5"], "before"),
        (["--from", "yesterday", "--to", "5"], "ISO-8601"),
        (["--polygon", "0,0 1,0 x", "--z", "0", "--height", "1"], "not x,y"),
        (["--label", "justaname"], "CATEGORY=NAME"),
        (["--sensor-polygon", "0,0 1,0 1,1"], "--sensor-polygon needs --sensor-z"),
        (["--sensor-z", "1"], "--sensor-z and --sensor-height need --sensor-polygon"),
        (["--limit", "4294967296"], "--limit must be between 0 and 4294967295"),
        (["--limit", "-1"], "--limit must be between 0"),
    ],
)
def test_query_errors_are_one_line(
    served: tuple[str, Scene, dict], args: list[str], needle: str
) -> None:
    address, _, _ = served
    proc = cli("query", "--server", address, *args)
    assert proc.returncode != 0
    assert proc.stdout == ""
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert needle in lines[0] and "Traceback" not in proc.stderr


def test_label_unknown_uuid_and_unreachable_server(served: tuple[str, Scene, dict]) -> None:
    address, _, _ = served
    proc = cli(
        "label",
        "--server",
        address,
        "--uuid",
        "00000000-0000-4000-8000-000000000001",
        "--category",
        "c",
        "x",
    )
    assert proc.returncode != 0 and "NOT_FOUND" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
    proc = cli("projects", "--server", "127.0.0.1:1")
    assert proc.returncode != 0 and "UNAVAILABLE" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1


def test_token_guards_labels(tmp_path: Path) -> None:
    scene = write_scene(tmp_path, "token")
    with serving(tmp_path, "--token", "s3cret") as ready:
        address = f"127.0.0.1:{ready['port']}"
        assert "sensorvault.v1.HandoffService" in ready["services"]
        args = ["label", "--server", address, "--uuid", scene.images[0], "--category", "c"]
        denied = cli(*args, "x")
        assert denied.returncode != 0 and "UNAUTHENTICATED" in denied.stderr
        wrong = cli(*args, "--token", "guess", "x")
        assert wrong.returncode != 0 and "UNAUTHENTICATED" in wrong.stderr
        ok = cli(*args, "--token", "s3cret", "x")
        assert ok.returncode == 0, ok.stderr
        assert "c=x" in ok.stdout
        # Reading stays open.
        assert cli("projects", "--server", address).returncode == 0


def test_limit_at_the_uint32_bound_is_accepted(served: tuple[str, Scene, dict]) -> None:
    address, _, ready = served
    proc = cli("query", "--server", address, "--json", "--limit", "4294967295")
    assert proc.returncode == 0, proc.stderr
    assert len(json_lines(proc.stdout)) == ready["data"]


@pytest.mark.parametrize("mib", ["0", "2048", "99999999999"])
def test_serve_refuses_message_limits_grpc_cannot_hold(tmp_path: Path, mib: str) -> None:
    proc = cli("serve", "--data", str(tmp_path), "--max-message-mib", mib)
    assert proc.returncode == 2
    assert proc.stderr.strip() == (
        f"sensorvault serve: error: --max-message-mib must be between 1 and 2047, got {mib}"
    )


def test_a_second_server_cannot_share_the_port(tmp_path: Path) -> None:
    with serving(tmp_path) as ready:
        port = ready["port"]
        proc = cli("serve", "--data", str(tmp_path), "--listen", f"127.0.0.1:{port}")
        assert proc.returncode == 2
        assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr
        assert f"cannot listen on 127.0.0.1:{port}" in proc.stderr


def test_serve_refuses_a_busy_port_in_one_line(tmp_path: Path) -> None:
    import socket

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        proc = cli("serve", "--data", str(tmp_path), "--listen", f"127.0.0.1:{port}")
    assert proc.returncode == 2
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert f"cannot listen on 127.0.0.1:{port}" in proc.stderr
