"""Recording configuration: a TOML file (``--config``) merged under the command-line flags.

Every setting a ``sensorvault record`` / ``import`` flag can give may also come from the file;
a flag that is given wins over the file. Example::

    source = "synthetic"            # zenoh | synthetic
    out = "/data/missions"
    project_name = "field-trial-3"
    project_frame = "map"
    duration = 600                  # seconds; absent: until Ctrl-C
    max_size = "2G"                 # split: at most this much data per file (K/M/G = 1024^n)
    max_duration = 300              # split every 300 s of receive time (bags: log time)
    flush_interval = 1.0            # seconds between HDF5 flushes
    queue_size = "512M"             # ingest queue bound, bytes
    pack_below = "256KiB"           # images smaller than this go to the packed store; 0 = off
    direct_io = "auto"              # large payloads with O_DIRECT: auto (not on tmpfs) | on | off
    topics = ["/camera0/image_raw"] # absent or empty: every topic
    default_max_viewing_distance = 10.0

    [zenoh]
    connect = ["tcp/127.0.0.1:7447"]
    listen = []
    domain = 0

    [synthetic]
    cameras = 3
    rate = 15.0
    width = 640
    height = 480
    lidar = false
    detections = false
    realtime = true

    [cameras.camera0]               # per camera (topic namespace), metres
    max_viewing_distance = 8.0

    [detections]                    # detection topic -> label category
    "/camera0/detections" = "people"

A camera is named by the namespace of its CameraInfo topic (``camera0`` for
``/camera0/camera_info``) or by its frame id. Cameras without an entry use
``default_max_viewing_distance``, which defaults to
``layout.DEFAULT_MAX_VIEWING_DISTANCE`` (10 m). ``pack_below`` defaults to
``layout.DEFAULT_PACK_BELOW`` (256 KiB): images without labels strictly smaller than it are
stored in the packed small-image store (fast, read by sensorvault's server and reader, not by
SEEREP); larger ones get SEEREP's group per message; ``0`` gives every image its SEEREP group.
``direct_io`` (``auto``, ``on``, ``off``; see ``recorder.directio``) writes the pixels of large
payloads past the page cache; ``auto`` does where the file system is not memory (tmpfs).
Unknown keys, wrong types and negative values
raise :class:`~recorder.errors.ConfigError` naming the key.
"""

from __future__ import annotations

import math
import re
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from recorder import layout
from recorder.byte_queue import DEFAULT_QUEUE_BYTES
from recorder.errors import ConfigError

SOURCES = ("zenoh", "synthetic", "bag")
DEFAULT_FLUSH_INTERVAL_S = 1.0
DEFAULT_PROJECT_FRAME = "map"
DEFAULT_ZENOH_CONNECT = "tcp/127.0.0.1:7447"

_SIZE_RE = re.compile(r"^\s*(\d+(?:\.\d+)?)\s*([KMGT]?)(i?B)?\s*$", re.IGNORECASE)
_BINARY = {"": 1, "K": 1024, "M": 1024**2, "G": 1024**3, "T": 1024**4}
_DECIMAL = {"": 1, "K": 1000, "M": 1000**2, "G": 1000**3, "T": 1000**4}


def parse_size(value: str | int, *, allow_zero: bool = False) -> int:
    """Bytes from ``500M``, ``2G``, ``1.5GiB``, ``800MB`` or a plain integer.

    ``K/M/G/T`` and ``KiB/MiB/...`` are powers of 1024; ``KB/MB/...`` powers of 1000.
    Raises ValueError for anything else or a non-positive size (0 passes with
    ``allow_zero``).
    """
    if isinstance(value, bool):
        raise ValueError(f"not a size: {value!r}")
    if isinstance(value, int):
        n = value
    else:
        m = _SIZE_RE.match(value)
        if not m:
            raise ValueError(f"not a size: {value!r} (use e.g. 500M, 2G, 1048576)")
        number, unit, suffix = m.group(1), m.group(2).upper(), (m.group(3) or "")
        table = _DECIMAL if suffix.upper() == "B" and unit else _BINARY
        n = int(float(number) * table[unit])
    if n < 0 or (n == 0 and not allow_zero):
        raise ValueError(f"size must be {'>= 0' if allow_zero else 'positive'}, got {value!r}")
    return n


def parse_pack_below(value: str | int) -> int:
    """The ``pack_below`` threshold: a size such as ``256KiB`` or ``0`` (packing off)."""
    return parse_size(value, allow_zero=True)


DIRECT_IO_CHOICES = {"auto": None, "on": True, "off": False}


def parse_direct_io(value: str) -> bool | None:
    """``auto`` / ``on`` / ``off`` -> None / True / False; ValueError otherwise."""
    try:
        return DIRECT_IO_CHOICES[value]
    except (KeyError, TypeError):
        raise ValueError(f"must be one of {', '.join(DIRECT_IO_CHOICES)}, got {value!r}"
                         ) from None


def parse_viewing_distance(value: str) -> tuple[str, float]:
    """``CAM=M`` -> (camera, metres); ValueError when malformed or not positive."""
    name, sep, metres = value.partition("=")
    name = name.strip()
    if not sep or not name:
        raise ValueError(f"expected CAMERA=METRES, got {value!r}")
    try:
        dist = float(metres)
    except ValueError:
        raise ValueError(f"expected CAMERA=METRES, got {value!r}") from None
    if not math.isfinite(dist) or dist <= 0:
        raise ValueError(f"viewing distance must be positive, got {value!r}")
    return name, dist


@dataclass(slots=True)
class ZenohConfig:
    connect: list[str] = field(default_factory=list)
    listen: list[str] = field(default_factory=list)
    domain: int = 0


@dataclass(slots=True)
class SyntheticConfig:
    cameras: int = 3
    rate: float = 15.0
    width: int = 640
    height: int = 480
    lidar: bool = False
    detections: bool = False
    realtime: bool = True


@dataclass(slots=True)
class RecordConfig:
    source: str = "zenoh"
    out: Path | None = None
    project_name: str = ""
    project_frame: str = DEFAULT_PROJECT_FRAME
    mission: str = ""
    duration: float | None = None
    max_size: int | None = None
    max_duration: float | None = None
    flush_interval: float = DEFAULT_FLUSH_INTERVAL_S
    queue_size: int = DEFAULT_QUEUE_BYTES
    # images without labels strictly smaller than this go to the packed store; 0 = off
    pack_below: int = layout.DEFAULT_PACK_BELOW
    direct_io: bool | None = None  # None = auto (recorder.directio.wanted)
    topics: list[str] = field(default_factory=list)  # empty: every topic
    default_max_viewing_distance: float = layout.DEFAULT_MAX_VIEWING_DISTANCE
    cameras: dict[str, float] = field(default_factory=dict)  # camera -> max viewing distance
    detections: dict[str, str] = field(default_factory=dict)  # detection topic -> category
    zenoh: ZenohConfig = field(default_factory=ZenohConfig)
    synthetic: SyntheticConfig = field(default_factory=SyntheticConfig)
    bags: list[Path] = field(default_factory=list)  # `import`: the input bags
    progress: bool = False  # status line every few seconds when stderr is not a TTY

    def max_viewing_distance(self, camera: str) -> float:
        return self.cameras.get(camera, self.default_max_viewing_distance)


# ---------------------------------------------------------------- validation helpers
def _where(key: str, origin: str) -> str:
    return f"{origin}: {key}" if origin else key


def _bad(key: str, origin: str, msg: str) -> ConfigError:
    return ConfigError(f"{_where(key, origin)}: {msg}")


def _str(v: Any, key: str, origin: str) -> str:
    if not isinstance(v, str):
        raise _bad(key, origin, f"expected a string, got {type(v).__name__}")
    return v


def _number(v: Any, key: str, origin: str, *, positive: bool = True) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise _bad(key, origin, f"expected a number, got {type(v).__name__}")
    f = float(v)
    if not math.isfinite(f):
        raise _bad(key, origin, f"expected a finite number, got {v!r}")
    if positive and f <= 0:
        raise _bad(key, origin, f"must be positive, got {v!r}")
    if f < 0:
        raise _bad(key, origin, f"must not be negative, got {v!r}")
    return f


def _int(v: Any, key: str, origin: str, *, minimum: int = 0) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise _bad(key, origin, f"expected an integer, got {type(v).__name__}")
    if v < minimum:
        raise _bad(key, origin, f"must be >= {minimum}, got {v!r}")
    return v


def _bool(v: Any, key: str, origin: str) -> bool:
    if not isinstance(v, bool):
        raise _bad(key, origin, f"expected true or false, got {type(v).__name__}")
    return v


def _size(v: Any, key: str, origin: str) -> int:
    if isinstance(v, bool) or not isinstance(v, int | str):
        raise _bad(key, origin, f"expected a size such as 500M or an integer, got {v!r}")
    try:
        return parse_size(v)
    except ValueError as err:
        raise _bad(key, origin, str(err)) from None


def _pack_below(v: Any, key: str, origin: str) -> int:
    if isinstance(v, bool) or not isinstance(v, int | str):
        raise _bad(key, origin, f"expected a size such as 256KiB, 0 or an integer, got {v!r}")
    try:
        return parse_pack_below(v)
    except ValueError as err:
        raise _bad(key, origin, str(err)) from None


def _str_list(v: Any, key: str, origin: str) -> list[str]:
    if isinstance(v, str):
        return [v]
    if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
        raise _bad(key, origin, "expected a list of strings")
    return list(v)


def _table(v: Any, key: str, origin: str) -> Mapping[str, Any]:
    if not isinstance(v, Mapping):
        raise _bad(key, origin, f"expected a table, got {type(v).__name__}")
    return v


def _unknown(keys: Any, allowed: set[str], prefix: str, origin: str) -> None:
    for k in keys:
        if k not in allowed:
            known = ", ".join(sorted(allowed))
            raise _bad(f"{prefix}{k}", origin, f"unknown key (known: {known})")


# A ROS topic name: '/'-separated parts of letters, digits and '_' (no spaces, no empty part).
_TOPIC_NAME = re.compile(r"/?[A-Za-z0-9_]+(?:/[A-Za-z0-9_]+)*")


def _topic(v: str, key: str, origin: str) -> str:
    if not v or not v.strip("/"):
        raise _bad(key, origin, f"not a topic name: {v!r}")
    if not _TOPIC_NAME.fullmatch(v):
        raise _bad(
            key,
            origin,
            f"not a valid ROS topic name: {v!r} ('/'-separated parts of letters, digits, '_')",
        )
    return v if v.startswith("/") else "/" + v


_TOP_KEYS = {
    "source",
    "out",
    "project_name",
    "project_frame",
    "mission",
    "duration",
    "max_size",
    "max_duration",
    "flush_interval",
    "queue_size",
    "pack_below",
    "direct_io",
    "topics",
    "default_max_viewing_distance",
    "cameras",
    "detections",
    "zenoh",
    "synthetic",
    "progress",
}
_ZENOH_KEYS = {"connect", "listen", "domain"}
_SYNTH_KEYS = {"cameras", "rate", "width", "height", "lidar", "detections", "realtime"}
_CAMERA_KEYS = {"max_viewing_distance"}


def config_from_mapping(
    data: Mapping[str, Any], *, origin: str = "", base: RecordConfig | None = None
) -> RecordConfig:
    """A validated RecordConfig from a TOML-shaped mapping, on top of ``base`` (defaults)."""
    cfg = replace(base) if base is not None else RecordConfig()
    cfg.cameras = dict(cfg.cameras)
    cfg.detections = dict(cfg.detections)
    cfg.zenoh = replace(cfg.zenoh)
    cfg.synthetic = replace(cfg.synthetic)
    _unknown(data, _TOP_KEYS, "", origin)
    for key, v in data.items():
        if key == "source":
            s = _str(v, key, origin)
            if s not in SOURCES:
                raise _bad(key, origin, f"must be one of {', '.join(SOURCES)}, got {s!r}")
            cfg.source = s
        elif key == "out":
            cfg.out = Path(_str(v, key, origin)).expanduser()
        elif key == "project_name":
            cfg.project_name = _str(v, key, origin)
        elif key == "project_frame":
            frame = layout.normalize_frame(_str(v, key, origin))
            if not frame:
                raise _bad(key, origin, "must not be empty")
            cfg.project_frame = frame
        elif key == "mission":
            cfg.mission = _str(v, key, origin)
        elif key == "duration":
            cfg.duration = _number(v, key, origin)
        elif key == "max_size":
            cfg.max_size = _size(v, key, origin)
        elif key == "max_duration":
            cfg.max_duration = _number(v, key, origin)
        elif key == "flush_interval":
            cfg.flush_interval = _number(v, key, origin)
        elif key == "queue_size":
            cfg.queue_size = _size(v, key, origin)
        elif key == "pack_below":
            cfg.pack_below = _pack_below(v, key, origin)
        elif key == "direct_io":
            try:
                cfg.direct_io = parse_direct_io(v)
            except ValueError as err:
                raise _bad(key, origin, str(err)) from None
        elif key == "topics":
            cfg.topics = [_topic(t, key, origin) for t in _str_list(v, key, origin)]
        elif key == "default_max_viewing_distance":
            cfg.default_max_viewing_distance = _number(v, key, origin)
        elif key == "progress":
            cfg.progress = _bool(v, key, origin)
        elif key == "cameras":
            for cam, table in _table(v, key, origin).items():
                t = _table(table, f"cameras.{cam}", origin)
                _unknown(t, _CAMERA_KEYS, f"cameras.{cam}.", origin)
                if "max_viewing_distance" in t:
                    k = f"cameras.{cam}.max_viewing_distance"
                    cfg.cameras[cam] = _number(t["max_viewing_distance"], k, origin)
        elif key == "detections":
            for topic, category in _table(v, key, origin).items():
                k = f"detections.{topic}"
                cat = _str(category, k, origin)
                try:
                    layout.label_category_name(cat)
                except ValueError as err:
                    raise _bad(k, origin, str(err)) from None
                cfg.detections[_topic(topic, k, origin)] = cat
        elif key == "zenoh":
            t = _table(v, key, origin)
            _unknown(t, _ZENOH_KEYS, "zenoh.", origin)
            if "connect" in t:
                cfg.zenoh.connect = _str_list(t["connect"], "zenoh.connect", origin)
            if "listen" in t:
                cfg.zenoh.listen = _str_list(t["listen"], "zenoh.listen", origin)
            if "domain" in t:
                cfg.zenoh.domain = _int(t["domain"], "zenoh.domain", origin)
        elif key == "synthetic":
            t = _table(v, key, origin)
            _unknown(t, _SYNTH_KEYS, "synthetic.", origin)
            sy = cfg.synthetic
            if "cameras" in t:
                sy.cameras = _int(t["cameras"], "synthetic.cameras", origin)
            if "rate" in t:
                sy.rate = _number(t["rate"], "synthetic.rate", origin)
            if "width" in t:
                sy.width = _int(t["width"], "synthetic.width", origin, minimum=1)
            if "height" in t:
                sy.height = _int(t["height"], "synthetic.height", origin, minimum=1)
            if "lidar" in t:
                sy.lidar = _bool(t["lidar"], "synthetic.lidar", origin)
            if "detections" in t:
                sy.detections = _bool(t["detections"], "synthetic.detections", origin)
            if "realtime" in t:
                sy.realtime = _bool(t["realtime"], "synthetic.realtime", origin)
    return cfg


def load_toml(path: str | Path) -> dict[str, Any]:
    """The parsed TOML file; ConfigError when missing, unreadable or not TOML."""
    p = Path(path)
    try:
        with p.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"config file not found: {p}") from None
    except IsADirectoryError:
        raise ConfigError(f"config file is a directory: {p}") from None
    except OSError as err:
        raise ConfigError(f"cannot read config file {p}: {err.strerror or err}") from None
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"config file {p} is not valid TOML: {err}") from None


def load_config(path: str | Path | None, flags: Mapping[str, Any] | None = None) -> RecordConfig:
    """Defaults, then the TOML file at ``path`` (if any), then ``flags`` (TOML-shaped, only
    the flags actually given). Flag values are validated like file values."""
    cfg = RecordConfig()
    if path is not None:
        cfg = config_from_mapping(load_toml(path), origin=f"config {path}", base=cfg)
    if flags:
        cfg = config_from_mapping(flags, origin="", base=cfg)
    return cfg
