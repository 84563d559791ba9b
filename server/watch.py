"""Pure decisions for ``sensorvault handoff --watch DIR``: which recordings to hand off now.

A recording is handed off once it is *closed* -- the recorder set ``layout.ATTR_CLOSED_CLEANLY``
and the superblock no longer says "open for writing" (the probe that finds this out lives in
``server.commands.handoff``) -- and it is *settled*: its size and mtime did not change between
two polls, or it was last modified at least ``settle_ns`` ago. A file that is still being
written is never picked, nor one with a journal beside it (``layout.journal_path``: its writer
never finished; ``sensorvault recover`` completes it). What was handed off is remembered in
``DIR/.sensorvault-handoff.json`` by name, size and mtime; a file that changed since (same
name, other size or mtime) is a candidate again, and the server decides (same content -> one
project; other content -> ALREADY_EXISTS).
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass
from typing import Final

from recorder import layout

STATE_FILE: Final = ".sensorvault-handoff.json"
STATE_VERSION: Final = 1
DEFAULT_SETTLE_NS: Final = 2_000_000_000


@dataclass(frozen=True, slots=True)
class FileFacts:
    """What one poll saw of a file in the watched folder."""

    name: str
    size: int
    mtime_ns: int
    closed: bool
    journaled: bool = False  # a writer's journal lies beside it: not finished


@dataclass(frozen=True, slots=True)
class HandedOff:
    """What the state file remembers of a recording that reached the server."""

    digest: str  # "<algorithm>:<hex>" of what the server verified (e.g. "blake3:...")
    size: int
    mtime_ns: int
    project_uuid: str


def is_recording_name(name: str) -> bool:
    return layout.project_uuid_from_filename(name) is not None


def to_hand_off(
    seen: Iterable[FileFacts],
    handed_off: Mapping[str, HandedOff],
    previous: Mapping[str, FileFacts],
    now_ns: int,
    settle_ns: int = DEFAULT_SETTLE_NS,
) -> list[str]:
    """Names (sorted) of closed, settled recordings not yet handed off in their current form."""
    picked = []
    for facts in seen:
        if not is_recording_name(facts.name) or not facts.closed or facts.journaled:
            continue
        before = previous.get(facts.name)
        unchanged = (
            before is not None and before.size == facts.size and before.mtime_ns == facts.mtime_ns
        )
        if not unchanged and now_ns - facts.mtime_ns < settle_ns:
            continue
        done = handed_off.get(facts.name)
        if done is not None and done.size == facts.size and done.mtime_ns == facts.mtime_ns:
            continue
        picked.append(facts.name)
    return sorted(picked)


def state_to_json(handed_off: Mapping[str, HandedOff]) -> str:
    body = {
        "version": STATE_VERSION,
        "handed_off": {name: asdict(rec) for name, rec in sorted(handed_off.items())},
    }
    return json.dumps(body, indent=2) + "\n"


def state_from_json(text: str) -> dict[str, HandedOff]:
    """Parses the state file; ValueError when it is not one this module wrote."""
    try:
        body = json.loads(text)
        if body.get("version") != STATE_VERSION:
            raise ValueError(f"unknown state version {body.get('version')!r}")
        return {
            str(name): HandedOff(
                # state files written before BLAKE3 hold a bare sha256
                digest=str(rec["digest"]) if "digest" in rec else f"sha256:{rec['sha256']}",
                size=int(rec["size"]),
                mtime_ns=int(rec["mtime_ns"]),
                project_uuid=str(rec["project_uuid"]),
            )
            for name, rec in body["handed_off"].items()
        }
    except (AttributeError, KeyError, TypeError, json.JSONDecodeError) as err:
        raise ValueError(f"malformed handoff state: {err}") from err
