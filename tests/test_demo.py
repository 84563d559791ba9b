"""``sensorvault demo`` end to end: simulate, record, serve, hand off, query, write PNGs.

Runs the real command as a subprocess (it starts its own children on loopback), checks the
exit code and the printed steps with their figures, decodes every PNG it wrote and compares
the pixels with what the synthetic robot published, checks labels.json against the files,
and that no child process outlived the demo.
"""

from __future__ import annotations

import json
import os
import re
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import numpy as np

from recorder.synthetic import RobotConfig, SyntheticRobot
from server.export.png import encode_png


def decode_png(blob: bytes) -> tuple[int, int, int, bytes]:
    """(width, height, color type, raw pixels) of an 8-bit, filter-0 PNG; checks every CRC."""
    assert blob[:8] == b"\x89PNG\r\n\x1a\n"
    pos, idat, ihdr = 8, b"", None
    while pos < len(blob):
        (length,) = struct.unpack(">I", blob[pos : pos + 4])
        kind, body = blob[pos + 4 : pos + 8], blob[pos + 8 : pos + 8 + length]
        (crc,) = struct.unpack(">I", blob[pos + 8 + length : pos + 12 + length])
        assert zlib.crc32(kind + body) == crc, kind
        if kind == b"IHDR":
            ihdr = struct.unpack(">IIBBBBB", body)
        elif kind == b"IDAT":
            idat += body
        pos += 12 + length
    assert ihdr is not None and kind == b"IEND"
    width, height, depth, color, _, _, _ = ihdr
    assert depth == 8
    channels = {0: 1, 2: 3, 4: 2, 6: 4}[color]
    raw = zlib.decompress(idat)
    row = width * channels
    assert len(raw) == height * (row + 1)
    rows = [raw[y * (row + 1) : (y + 1) * (row + 1)] for y in range(height)]
    assert all(r[0] == 0 for r in rows)  # filter type 0 throughout
    return width, height, color, b"".join(r[1:] for r in rows)


def test_png_writer_round_trip() -> None:
    px = bytes(range(256)) * 3
    pixels = np.frombuffer(px, dtype=np.uint8).reshape(16, 16, 3)
    w, h, color, raw = decode_png(encode_png(pixels, 2))
    assert (w, h, color, raw) == (16, 16, 2, px)


def _live_children(marker: str) -> list[str]:
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            cmd = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        if marker in cmd and "pytest" not in cmd:
            found.append(cmd)
    return found


def test_demo_runs_every_step_and_writes_the_recorded_pixels(tmp_path: Path) -> None:
    work = tmp_path / "demo"
    env = {k: v for k, v in os.environ.items() if k != "SENSORVAULT_TOKEN"}
    # the demo's server token starts with "-" here (token_urlsafe draws from A-Z a-z 0-9 - _):
    # it once reached serve as "--token -..." and argparse took it for an option
    run_demo = (
        "import secrets, sys; secrets.token_urlsafe = lambda n=None: '-dash-first-token'; "
        "from recorder.cli import main; sys.exit(main(sys.argv[1:]))"
    )
    res = subprocess.run(
        [sys.executable, "-c", run_demo, "demo", "--workdir", str(work), "--duration", "4"],
        capture_output=True,
        text=True,
        timeout=240,
        env=env,
    )
    assert res.returncode == 0, res.stdout + res.stderr
    out = res.stdout
    steps = re.findall(r"^\[(\d)/6\] (\w[\w-]*):", out, flags=re.M)
    assert steps == [
        ("1", "simulate"),
        ("2", "record"),
        ("3", "serve"),
        ("4", "handoff"),
        ("5", "query"),
        ("6", "sub-dataset"),
    ]
    rec = re.search(r"= ([\d.]+) MiB/s recorded", out)
    assert rec is not None and float(rec.group(1)) > 0
    hand = re.search(r"handoff: ([\d.]+) MiB in ([\d.]+) s", out)
    assert hand is not None and float(hand.group(1)) > 0
    query = re.search(r"query: .*: (\d+) result\(s\)", out)
    assert query is not None
    n_results = int(query.group(1))
    assert n_results > 0
    assert "every child process stopped" in out
    endpoint = re.search(r"publishing on (tcp/127\.0\.0\.1:\d+)", out)
    assert endpoint is not None
    assert _live_children(str(work)) == []  # record and serve name the workdir
    assert _live_children(endpoint.group(1)) == []  # simulate names its endpoint

    # the sub-dataset (server.export's folder format): one PNG per result, pixels as the
    # robot published them
    subset = work / "subset"
    doc = json.loads((subset / "labels.json").read_text())
    assert doc["format"] == "sensorvault-subset/1"  # the export's, not a demo-only writer
    items = doc["items"]
    assert len(items) == n_results == doc["count"] == doc["images"]
    assert all(item["pose"] is not None for item in items)
    pngs = sorted(p.relative_to(subset).as_posix() for p in subset.rglob("*.png"))
    assert pngs == sorted(item["file"] for item in items)
    robot = SyntheticRobot(RobotConfig(cameras=3))
    for item in items:
        assert any(lb["name"] for lb in item["labels"])
        camera = int(item["frame_id"].rsplit("_", 1)[1])
        w, h, color, raw = decode_png((work / "subset" / item["file"]).read_bytes())
        assert (w, h, color) == (item["intrinsics"]["width"], item["intrinsics"]["height"], 2)
        index = int.from_bytes(raw[:8], "little")
        expected = robot.image_data(camera, index)
        assert np.array_equal(np.frombuffer(raw, dtype=np.uint8), expected)
    # the server's copy of the recording is byte-identical to the robot's file
    robot_files = sorted((work / "robot").glob("*.h5"))
    server_files = sorted((work / "server").glob("*.h5"))
    assert [p.name for p in robot_files] == [p.name for p in server_files]
    for a, b in zip(robot_files, server_files, strict=True):
        assert a.read_bytes() == b.read_bytes()
