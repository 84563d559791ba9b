"""Publish ROS 2 messages over Zenoh the way rmw_zenoh does (used by ``sensorvault simulate``).

Each topic gets a publisher on ``<domain>/<topic>/<dds type>/<RIHS01 hash>``, a liveliness
token under ``@ros2_lv`` (so ``ros2 topic list`` style discovery sees it), and every sample
carries the rmw_zenoh attachment (sequence number from 1, source timestamp, 16-byte gid).
"""

from __future__ import annotations

import contextlib
import hashlib
import math
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import zenoh

from recorder import rmw_zenoh
from recorder.errors import SourceError
from recorder.ros_types import TYPESTORE, rihs01
from recorder.synthetic import NS, SyntheticRobot

DEFAULT_NODE = "sensorvault_sim"


@dataclass(slots=True)
class _Topic:
    topic: str
    msgtype: str
    key: str
    publisher: Any
    token: Any
    gid: bytes
    sequence: int = 0
    nbytes: int = 0


@dataclass(slots=True)
class PublishReport:
    """What a simulation published."""

    start_ns: int
    duration_s: float
    elapsed_s: float = 0.0
    interrupted: bool = False
    matched: bool = True  # every publisher had a subscriber before the first message
    max_late_s: float = 0.0  # worst lateness of a publish against its due time
    topics: dict[str, dict[str, Any]] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        total = sum(t["messages"] for t in self.topics.values())
        return {
            "start_ns": self.start_ns,
            "duration_s": self.duration_s if math.isfinite(self.duration_s) else None,
            "elapsed_s": round(self.elapsed_s, 6),
            "interrupted": self.interrupted,
            "matched": self.matched,
            "max_late_s": round(self.max_late_s, 6),
            "messages": total,
            "bytes": sum(t["bytes"] for t in self.topics.values()),
            "topics": self.topics,
        }


def _as_buffer(data: memoryview | bytes | bytearray) -> bytes | bytearray:
    """What zenoh's put accepts without a copy when possible (rosbags returns a memoryview)."""
    if isinstance(data, memoryview):
        base = data.obj
        if isinstance(base, bytes | bytearray) and data.nbytes == len(base):
            return base
        return data.tobytes()
    return data


def is_matched(publisher: Any) -> bool:
    """Whether a remote subscriber's declaration reached this publisher's session.

    zenoh's ``matching_status`` is a MatchingStatus object, always truthy: read ``.matching``.
    (Testing the object itself made ``--wait-subscribers`` return at once and lose the first
    ~0.5 s of every topic.) Once true, puts are routed to that subscriber; with RELIABLE and
    BLOCK none is dropped, and closing the session flushes what is still queued.
    """
    status = publisher.matching_status
    return bool(getattr(status, "matching", status))


class RmwZenohPublisher:
    """One simulated ROS node publishing topics in the rmw_zenoh wire format."""

    def __init__(
        self,
        session: zenoh.Session,
        domain: int = 0,
        node: str = DEFAULT_NODE,
        congestion_control: zenoh.CongestionControl = zenoh.CongestionControl.BLOCK,
    ) -> None:
        self.session = session
        self.domain = domain
        self.node = node
        self.congestion_control = congestion_control
        self._zid = str(session.zid())
        self._topics: dict[str, _Topic] = {}
        self._next_id = 1
        try:
            self._node_token = session.liveliness().declare_token(
                rmw_zenoh.node_token_key(domain, self._zid, 0, node)
            )
        except Exception as err:
            raise SourceError(f"cannot declare liveliness token: {err}") from err

    def declare(self, topic: str, msgtype: str) -> None:
        """Declare a publisher and its liveliness token for ``topic`` (idempotent)."""
        topic = rmw_zenoh.normalize_topic(topic)
        if topic in self._topics:
            return
        type_hash = rihs01(msgtype)
        key = rmw_zenoh.topic_key(self.domain, topic, msgtype, type_hash)
        token_key = rmw_zenoh.publisher_token_key(
            self.domain, self._zid, 0, self._next_id, self.node, topic, msgtype, type_hash
        )
        self._next_id += 1
        try:
            publisher = self.session.declare_publisher(
                key,
                congestion_control=self.congestion_control,
                reliability=zenoh.Reliability.RELIABLE,
            )
            token = self.session.liveliness().declare_token(token_key)
        except Exception as err:
            raise SourceError(f"cannot declare publisher for {topic}: {err}") from err
        gid = hashlib.sha256(token_key.encode()).digest()[: rmw_zenoh.GID_SIZE]
        self._topics[topic] = _Topic(topic, msgtype, key, publisher, token, gid)

    def publish(self, topic: str, msgtype: str, msg: Any) -> int:
        """Serialize and put one message; returns the payload size in bytes."""
        entry = self._topics.get(topic)
        if entry is None:
            self.declare(topic, msgtype)
            entry = self._topics[rmw_zenoh.normalize_topic(topic)]
        payload = _as_buffer(TYPESTORE.serialize_cdr(msg, msgtype))
        entry.sequence += 1
        attachment = rmw_zenoh.encode_attachment(entry.sequence, time.time_ns(), entry.gid)
        entry.publisher.put(payload, attachment=attachment)
        entry.nbytes += len(payload)
        return len(payload)

    def all_matched(self) -> bool:
        """Whether every declared publisher has a matching subscriber right now."""
        return all(is_matched(t.publisher) for t in self._topics.values())

    def any_matched(self) -> bool:
        return any(is_matched(t.publisher) for t in self._topics.values())

    def wait_for_subscribers(
        self,
        timeout_s: float,
        stop: threading.Event | None = None,
        settle_s: float = 1.0,
    ) -> bool:
        """Wait for subscribers; True when every declared publisher has one.

        Gives up after ``timeout_s``; once some publisher has a subscriber, waits at most
        ``settle_s`` more for the rest (a recorder of a few topics never matches them all; a
        subscriber's declarations arrive together, so the others match within milliseconds).
        """
        deadline = time.monotonic() + timeout_s
        settling = False
        while not self.all_matched():
            now = time.monotonic()
            if stop is not None and stop.is_set():
                return False
            if not settling and self.any_matched():
                settling = True
                deadline = min(deadline, now + settle_s)
            if now >= deadline:
                return False
            time.sleep(min(0.01, deadline - now))
        return True

    def stats(self) -> dict[str, dict[str, Any]]:
        return {
            t.topic: {"msgtype": t.msgtype, "key": t.key, "messages": t.sequence, "bytes": t.nbytes}
            for t in sorted(self._topics.values(), key=lambda t: t.topic)
        }

    def close(self) -> None:
        """Undeclare every publisher and token (the session stays open)."""
        for entry in self._topics.values():
            for obj in (entry.publisher, entry.token):
                with contextlib.suppress(Exception):
                    obj.undeclare()
        with contextlib.suppress(Exception):
            self._node_token.undeclare()


def _warm_up(robot: SyntheticRobot) -> None:
    """Build and serialize one message per topic, so the first real ones are not late.

    rosbags compiles a type's serializer on first use; that and the first image pattern
    cost some 10-20 ms each.
    """
    pending = set(robot.topics())
    for m in robot.messages(1.0):
        if m.topic in pending:
            TYPESTORE.serialize_cdr(m.msg, m.msgtype)
            pending.discard(m.topic)
            if not pending:
                return


def publish_robot(
    publisher: RmwZenohPublisher,
    robot: SyntheticRobot,
    duration_s: float,
    stop: threading.Event,
    speed: float = 1.0,
    wait_subscribers_s: float = 0.0,
) -> PublishReport:
    """Publish ``duration_s`` of the robot, paced at ``speed`` x real time (0: no pacing).

    Returns early (``interrupted``) when ``stop`` is set.
    """
    report = PublishReport(start_ns=robot.config.start_ns, duration_s=duration_s)
    for topic, msgtype in robot.topics().items():
        publisher.declare(topic, msgtype)
    _warm_up(robot)
    if wait_subscribers_s > 0:
        report.matched = publisher.wait_for_subscribers(wait_subscribers_s, stop)
    else:
        report.matched = publisher.all_matched()
    start_ns = robot.config.start_ns
    t0 = time.monotonic()
    for m in robot.messages(duration_s):
        if stop.is_set():
            report.interrupted = True
            break
        if speed > 0:
            due = t0 + (m.stamp_ns - start_ns) / NS / speed
            delay = due - time.monotonic()
            if delay > 0:
                if stop.wait(delay):
                    report.interrupted = True
                    break
            else:
                report.max_late_s = max(report.max_late_s, -delay)
        publisher.publish(m.topic, m.msgtype, m.msg)
    report.elapsed_s = time.monotonic() - t0
    report.topics = publisher.stats()
    return report
