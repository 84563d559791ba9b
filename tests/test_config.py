"""TOML config, flag overrides, sizes and validation errors that name the key."""

from __future__ import annotations

from pathlib import Path

import pytest

from recorder import layout
from recorder.config import (
    RecordConfig,
    config_from_mapping,
    load_config,
    parse_size,
    parse_viewing_distance,
)
from recorder.errors import ConfigError, UsageError

FULL = """
source = "synthetic"
out = "/tmp/missions"
project_name = "trial"
project_frame = "/map"
duration = 12.5
max_size = "500M"
max_duration = 60
flush_interval = 0.5
queue_size = "64M"
topics = ["/camera0/image_raw", "tf"]
default_max_viewing_distance = 12.0

[zenoh]
connect = ["tcp/127.0.0.1:7447"]
domain = 3

[synthetic]
cameras = 2
rate = 10
lidar = true

[cameras.camera0]
max_viewing_distance = 8.0

[detections]
"/camera0/detections" = "people"
"""


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "rec.toml"
    p.write_text(text)
    return p


def test_defaults() -> None:
    cfg = RecordConfig()
    assert cfg.flush_interval == 1.0
    assert cfg.queue_size == 512 * 1024 * 1024
    assert cfg.project_frame == "map"
    assert cfg.max_viewing_distance("anything") == layout.DEFAULT_MAX_VIEWING_DISTANCE


def test_full_file(tmp_path: Path) -> None:
    cfg = load_config(write(tmp_path, FULL))
    assert cfg.source == "synthetic"
    assert cfg.out == Path("/tmp/missions")
    assert cfg.project_frame == "map"  # leading '/' stripped
    assert cfg.duration == 12.5
    assert cfg.max_size == 500 * 1024**2
    assert cfg.max_duration == 60.0
    assert cfg.queue_size == 64 * 1024**2
    assert cfg.topics == ["/camera0/image_raw", "/tf"]
    assert cfg.zenoh.connect == ["tcp/127.0.0.1:7447"] and cfg.zenoh.domain == 3
    assert (cfg.synthetic.cameras, cfg.synthetic.rate, cfg.synthetic.lidar) == (2, 10.0, True)
    assert cfg.synthetic.width == 640  # untouched default
    assert cfg.max_viewing_distance("camera0") == 8.0
    assert cfg.max_viewing_distance("camera1") == 12.0
    assert cfg.detections == {"/camera0/detections": "people"}


def test_flags_override_file_and_tables_merge(tmp_path: Path) -> None:
    flags = {
        "duration": 3,
        "max_size": 1000,
        "synthetic": {"cameras": 5},
        "cameras": {"camera1": {"max_viewing_distance": 4.0}},
    }
    cfg = load_config(write(tmp_path, FULL), flags)
    assert cfg.duration == 3.0
    assert cfg.max_size == 1000
    assert cfg.synthetic.cameras == 5
    assert cfg.synthetic.lidar is True  # from the file
    assert cfg.cameras == {"camera0": 8.0, "camera1": 4.0}
    assert cfg.project_name == "trial"


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ("bogus = 1", "bogus"),
        ("duration = -1", "duration"),
        ("duration = 'ten'", "duration"),
        ("flush_interval = 0", "flush_interval"),
        ("max_size = '12X'", "max_size"),
        ("max_size = -5", "max_size"),
        ("queue_size = true", "queue_size"),
        ("source = 'ftp'", "source"),
        ("topics = [1, 2]", "topics"),
        ("topics = ['/camera 0/image']", "topics"),
        ("topics = ['/a//b']", "topics"),
        ("topics = ['/a/b/']", "topics"),
        ("[detections]\n'/d e t' = 'x'", "detections./d e t"),
        ("[zenoh]\nport = 1", "zenoh.port"),
        ("[zenoh]\ndomain = -1", "zenoh.domain"),
        ("[synthetic]\ncameras = 1.5", "synthetic.cameras"),
        ("[synthetic]\nlidar = 'yes'", "synthetic.lidar"),
        ("[cameras.cam0]\nmax_viewing_distance = -2.0", "cameras.cam0.max_viewing_distance"),
        ("[cameras.cam0]\nfov = 2.0", "cameras.cam0.fov"),
        ("[detections]\n'/d' = 3", "detections./d"),
        ("[detections]\n'/d' = '///'", "detections./d"),
        ("cameras = 3", "cameras"),
    ],
)
def test_bad_values_name_the_key(tmp_path: Path, text: str, key: str) -> None:
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    message = str(info.value)
    assert key in message
    assert str(path) in message
    assert "\n" not in message


def test_missing_and_invalid_files(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "nope.toml")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(write(tmp_path, "duration = = 3"))
    with pytest.raises(ConfigError, match="directory"):
        load_config(tmp_path)
    assert issubclass(ConfigError, UsageError)


def test_flag_values_are_validated_too() -> None:
    with pytest.raises(ConfigError, match="max_duration"):
        config_from_mapping({"max_duration": -3})


@pytest.mark.parametrize(
    ("text", "n"),
    [
        ("1048576", 1048576),
        ("500M", 500 * 1024**2),
        ("2G", 2 * 1024**3),
        ("2g", 2 * 1024**3),
        ("1.5GiB", int(1.5 * 1024**3)),
        ("800MB", 800_000_000),
        ("64K", 65536),
        ("10B", 10),
    ],
)
def test_parse_size(text: str, n: int) -> None:
    assert parse_size(text) == n


@pytest.mark.parametrize("text", ["", "M", "12X", "-5M", "0", "1.2.3G"])
def test_parse_size_rejects(text: str) -> None:
    with pytest.raises(ValueError):
        parse_size(text)


def test_parse_viewing_distance() -> None:
    assert parse_viewing_distance("camera0=8") == ("camera0", 8.0)
    for bad in ["camera0", "=8", "camera0=x", "camera0=-1", "camera0=nan"]:
        with pytest.raises(ValueError):
            parse_viewing_distance(bad)
