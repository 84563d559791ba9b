"""Open a Zenoh session from a small, explicit configuration.

The recorder and the simulator talk peer to peer over explicit endpoints; multicast and
gossip scouting are off unless asked for, so nothing leaves the endpoints that were given.
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from dataclasses import dataclass, field

import zenoh

from recorder.errors import SourceError, UsageError

MODES = ("peer", "client", "router")


@dataclass(frozen=True, slots=True)
class ZenohConfig:
    mode: str = "peer"
    connect: tuple[str, ...] = field(default_factory=tuple)
    listen: tuple[str, ...] = field(default_factory=tuple)
    multicast_scouting: bool = False
    gossip_scouting: bool = False

    @classmethod
    def of(
        cls,
        connect: Sequence[str] | None = None,
        listen: Sequence[str] | None = None,
        mode: str = "peer",
    ) -> ZenohConfig:
        return cls(mode=mode, connect=tuple(connect or ()), listen=tuple(listen or ()))


def check_endpoint(endpoint: str) -> str:
    """``<proto>/<address>`` such as ``tcp/127.0.0.1:7447``; UsageError otherwise."""
    proto, sep, address = endpoint.partition("/")
    if not sep or not proto or not address or not proto.isalpha():
        raise UsageError(f"bad Zenoh endpoint {endpoint!r} (expected e.g. tcp/127.0.0.1:7447)")
    return endpoint


def build_config(cfg: ZenohConfig) -> zenoh.Config:
    """A zenoh.Config holding exactly the settings of ``cfg``."""
    if cfg.mode not in MODES:
        raise UsageError(f"bad Zenoh mode {cfg.mode!r} (expected one of {', '.join(MODES)})")
    for endpoint in (*cfg.connect, *cfg.listen):
        check_endpoint(endpoint)
    conf = zenoh.Config()
    try:
        conf.insert_json5("mode", json.dumps(cfg.mode))
        conf.insert_json5("connect/endpoints", json.dumps(list(cfg.connect)))
        conf.insert_json5("listen/endpoints", json.dumps(list(cfg.listen)))
        conf.insert_json5("scouting/multicast/enabled", json.dumps(cfg.multicast_scouting))
        conf.insert_json5("scouting/gossip/enabled", json.dumps(cfg.gossip_scouting))
    except Exception as err:  # zenoh raises ZError for unknown or bad values
        raise UsageError(f"bad Zenoh configuration: {err}") from err
    return conf


def open_session(cfg: ZenohConfig | zenoh.Config) -> zenoh.Session:
    """Open a session; SourceError when Zenoh refuses (port taken, bad endpoint...)."""
    conf = cfg if isinstance(cfg, zenoh.Config) else build_config(cfg)
    try:
        return zenoh.open(conf)
    except Exception as err:
        raise SourceError(f"cannot open Zenoh session: {_short(err)}") from err


def _short(err: Exception) -> str:
    """zenoh's message without the Rust source locations (`` at /root/.cargo/...rs:61.``)."""
    text = re.sub(r"\s+at\s+\S+\.rs:\d+\.?", "", str(err))
    return " ".join(text.split())
