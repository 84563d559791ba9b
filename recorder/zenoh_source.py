"""Live source: ROS 2 topics published by rmw_zenoh, received with Zenoh callbacks.

A subscriber callback runs on a Zenoh thread and does the minimum: parse the key (cached),
copy the payload bytes, wrap them in an :class:`Envelope` and ``ingest.offer`` it; the
attachment's sequence number only feeds a counter of messages lost upstream (``missed``). It never
blocks and never raises; a refused offer is counted as dropped. Decoding happens later, in
the ingest pipeline. ``ingest.offer`` is therefore called from a non-asyncio thread and must
be thread-safe.

Start and end of a mission (nothing is lost silently):

* **ready**: :meth:`run` calls ``on_ready(info)`` once the subscribers are declared and, when
  the source connects to endpoints, a peer or router is connected (so the declarations are on
  their way to the publishers). ``sensorvault record --json-ready`` prints that as a JSON line;
  a publisher that waits for matching subscribers (``simulate --wait-subscribers``) then loses
  nothing at the start.
* **drain**: when ``stop`` is set, the subscribers stay declared until samples already in
  flight were delivered -- until no peer is connected any more (a publisher's session that
  closed has delivered everything: zenoh drains its transmit pipeline on close and the link
  is read in order) and the callbacks were quiet for ``PEERLESS_QUIET_S``, or the callbacks
  were quiet for ``drain_quiet_s``, at most ``drain_max_s``. A sample that still arrives
  after the drain ended is counted as dropped on its topic, never lost silently.
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import zenoh

from recorder.envelope import Encoding, Envelope
from recorder.errors import SourceError, UsageError
from recorder.rmw_zenoh import (
    KIND_PUBLISHER,
    all_topics_key,
    decode_attachment,
    liveliness_query_key,
    normalize_topic,
    parse_liveliness_key,
    parse_topic_key,
    subscription_key,
)
from recorder.zenoh_session import ZenohConfig, open_session

_KEY_CACHE_LIMIT = 4096
DRAIN_QUIET_S = 0.25  # stop draining once no sample arrived for this long
DRAIN_MAX_S = 1.0  # ... and after this long at most (a robot still publishing)
_POLL_S = 0.01
# With no peer left, the samples still in this process's receive pipeline come one callback
# after the other; a gap this long (far above a slow callback plus a GIL switch under load)
# means the pipeline is empty.
PEERLESS_QUIET_S = 0.1


class Ingest(Protocol):
    """The duck type a source feeds (written by the ingest module)."""

    def offer(self, env: Envelope) -> bool: ...

    async def put(self, env: Envelope) -> bool: ...


@dataclass(slots=True)
class TopicCounters:
    msgtype: str
    received: int = 0  # offered and accepted
    dropped: int = 0  # refused by the ingest (queue full), or arrived after the drain ended
    nbytes: int = 0  # payload bytes of accepted messages
    missed: int = 0  # gaps in the publishers' attachment sequence numbers (lost upstream)


class ZenohSource:
    """Subscribe to rmw_zenoh topics of one domain (all of them when ``topics`` is None)."""

    name = "zenoh"

    def __init__(
        self,
        session_or_config: zenoh.Session | ZenohConfig | zenoh.Config,
        domain: int = 0,
        topics: Sequence[str] | None = None,
        on_ready: Callable[[dict[str, Any]], None] | None = None,
        drain_quiet_s: float = DRAIN_QUIET_S,
        drain_max_s: float = DRAIN_MAX_S,
    ) -> None:
        if domain < 0:
            raise UsageError(f"domain id must be >= 0, got {domain}")
        self.domain = domain
        try:
            self.topics = sorted({normalize_topic(t) for t in topics}) if topics else None
        except ValueError as err:
            raise UsageError(str(err)) from err
        if isinstance(session_or_config, zenoh.Session):
            self._session: zenoh.Session | None = session_or_config
            self._owns_session = False
            self._config: ZenohConfig | zenoh.Config | None = None
        else:
            self._session = None
            self._owns_session = True
            self._config = session_or_config
        # Ready only once connected when we dial out (a listener may wait for ever for peers).
        self.needs_peer = isinstance(session_or_config, ZenohConfig) and bool(
            session_or_config.connect
        )
        self.on_ready = on_ready
        self.drain_quiet_s = drain_quiet_s
        self.drain_max_s = drain_max_s
        self._last_sample = 0.0  # time.monotonic() of the last sample callback
        self._lock = threading.Lock()
        self._keys: dict[str, tuple[str, str] | None] = {}
        self._last_seq: dict[tuple[str, bytes | None], int] = {}
        self._topic_set = frozenset(self.topics) if self.topics else None
        self.counters: dict[str, TopicCounters] = {}
        self.unparsable = 0  # samples whose key is not an rmw_zenoh data key
        self.errors = 0  # unexpected exceptions caught in the callback
        self._ingest: Ingest | None = None
        self._subscribers: list[Any] = []
        self._active = False

    # ------------------------------------------------------------ session
    @property
    def session(self) -> zenoh.Session:
        if self._session is None:
            assert self._config is not None
            self._session = open_session(self._config)
        return self._session

    def key_expressions(self) -> list[str]:
        if self.topics is None:
            return [all_topics_key(self.domain)]
        return [subscription_key(self.domain, t) for t in self.topics]

    # ------------------------------------------------------------ lifecycle
    def start(self, ingest: Ingest) -> None:
        """Declare the subscribers; samples flow to ``ingest.offer`` from now on."""
        if self._active:
            raise SourceError("ZenohSource already started")
        session = self.session
        self._ingest = ingest
        self._active = True
        try:
            for key in self.key_expressions():
                self._subscribers.append(session.declare_subscriber(key, self._on_sample))
        except Exception as err:
            self.stop()
            raise SourceError(f"cannot subscribe: {err}") from err

    def stop(self) -> None:
        """Undeclare every subscriber (idempotent); the session stays open."""
        self._active = False
        subscribers, self._subscribers = self._subscribers, []
        for sub in subscribers:
            with contextlib.suppress(Exception):
                sub.undeclare()

    def close(self) -> None:
        """Stop, and close the session if this source opened it."""
        self.stop()
        if self._owns_session and self._session is not None:
            with contextlib.suppress(Exception):
                self._session.close()
            self._session = None

    def peers(self) -> list[str]:
        """Zenoh ids of the peers and routers this session is connected to right now."""
        info = self.session.info
        return [str(z) for z in (*info.peers_zid(), *info.routers_zid())]

    def ready_info(self) -> dict[str, Any]:
        return {
            "ready": True,
            "source": self.name,
            "zid": str(self.session.zid()),
            "domain": self.domain,
            "subscriptions": self.key_expressions(),
            "peers": self.peers(),
        }

    def drain(self, stop_waiting: threading.Event | None = None) -> float:
        """Block until the samples in flight were delivered (see the module doc); seconds spent.

        Call while still subscribed, after the publishers stopped or were told to.
        """
        t0 = time.monotonic()
        while True:
            now = time.monotonic()
            quiet = now - max(self._last_sample, t0)
            if now - t0 >= self.drain_max_s or quiet >= self.drain_quiet_s:
                break
            if quiet >= PEERLESS_QUIET_S and not self.peers():
                break
            if stop_waiting is not None and stop_waiting.is_set():
                break
            time.sleep(_POLL_S)
        return time.monotonic() - t0

    async def run(self, ingest: Ingest, stop: asyncio.Event) -> None:
        """Receive until ``stop`` is set, drain, then undeclare everything (also on failure).

        Calls ``on_ready`` (if given) once subscribed and, when dialing out, connected.
        """
        try:
            self.start(ingest)
            if self.needs_peer:
                while not self.peers():
                    with contextlib.suppress(asyncio.TimeoutError):
                        await asyncio.wait_for(stop.wait(), _POLL_S * 5)
                    if stop.is_set():
                        break
            if self.on_ready is not None and not stop.is_set():
                self.on_ready(self.ready_info())
            await stop.wait()
            await asyncio.to_thread(self.drain)
        finally:
            self.close()

    # ------------------------------------------------------------ callback
    def _lookup(self, key: str) -> tuple[str, str] | None:
        try:
            return self._keys[key]
        except KeyError:
            pass
        parsed = parse_topic_key(key)
        value: tuple[str, str] | None = None
        if (
            parsed is not None
            and parsed.domain == self.domain
            and (self._topic_set is None or parsed.topic in self._topic_set)
        ):
            value = (parsed.topic, parsed.msgtype)
        if len(self._keys) < _KEY_CACHE_LIMIT:
            self._keys[key] = value
        return value

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            if sample.kind != zenoh.SampleKind.PUT:
                return
            if not self._active:
                self._count_late(str(sample.key_expr))
                return
            self._last_sample = time.monotonic()
            found = self._lookup(str(sample.key_expr))
            if found is None:
                with self._lock:
                    self.unparsable += 1
                return
            topic, msgtype = found
            payload = sample.payload.to_bytes()
            env = Envelope(
                topic=topic,
                msgtype=msgtype,
                payload=payload,
                encoding=Encoding.CDR,
                recv_ns=time.time_ns(),
                nbytes=len(payload),
            )
            att = sample.attachment
            seq = gid = None
            if att is not None:
                info = decode_attachment(att.to_bytes())
                seq, gid = info.sequence_number, info.source_gid
            ingest = self._ingest
            accepted = bool(ingest.offer(env)) if ingest is not None else False
            with self._lock:
                c = self.counters.get(topic)
                if c is None:
                    c = self.counters[topic] = TopicCounters(msgtype)
                if seq is not None:
                    last = self._last_seq.get((topic, gid))
                    if last is not None and seq > last + 1:
                        c.missed += seq - last - 1
                    self._last_seq[(topic, gid)] = seq
                if accepted:
                    c.received += 1
                    c.nbytes += len(payload)
                else:
                    c.dropped += 1
        except Exception:
            try:
                with self._lock:
                    self.errors += 1
            except Exception:
                pass

    def _count_late(self, key: str) -> None:
        """A sample that arrived after the drain: not stored, so counted as dropped."""
        found = self._lookup(key)
        with self._lock:
            if found is None:
                self.unparsable += 1
                return
            topic, msgtype = found
            c = self.counters.get(topic)
            if c is None:
                c = self.counters[topic] = TopicCounters(msgtype)
            c.dropped += 1

    # ------------------------------------------------------------ discovery
    def list_topics(self, timeout: float = 1.0) -> dict[str, str]:
        """Topics with a live rmw_zenoh publisher in this domain: ``{topic: msgtype}``.

        Blocks up to ``timeout`` seconds; from a coroutine use ``asyncio.to_thread``.
        """
        found: dict[str, str] = {}
        try:
            replies = self.session.liveliness().get(
                liveliness_query_key(self.domain), timeout=timeout
            )
            for reply in replies:
                ok = reply.ok
                if ok is None:
                    continue
                token = parse_liveliness_key(str(ok.key_expr))
                if (
                    token is not None
                    and token.kind == KIND_PUBLISHER
                    and token.domain == self.domain
                    and token.topic is not None
                    and token.msgtype is not None
                ):
                    found[token.topic] = token.msgtype
        except SourceError:
            raise
        except Exception as err:
            raise SourceError(f"liveliness query failed: {err}") from err
        return dict(sorted(found.items()))

    def missed_total(self) -> int:
        """Messages lost upstream: gaps in the publishers' sequence numbers, all topics."""
        with self._lock:
            return sum(c.missed for c in self.counters.values())

    def stats(self) -> dict[str, dict[str, int]]:
        with self._lock:
            return {
                t: {
                    "received": c.received,
                    "dropped": c.dropped,
                    "bytes": c.nbytes,
                    "missed": c.missed,
                }
                for t, c in sorted(self.counters.items())
            }
