"""Live Zenoh on loopback: `sensorvault simulate` against a ZenohSource, message by message."""

from __future__ import annotations

import asyncio
import json
import signal
import threading
import time
from collections import defaultdict
from typing import Any

import numpy as np
import pytest
import zenoh

from recorder import rmw_zenoh as rz
from recorder.cli import main
from recorder.envelope import Encoding, Envelope
from recorder.ros_types import TYPESTORE, rihs01
from recorder.synthetic import NS, RobotConfig, SyntheticRobot
from recorder.zenoh_publisher import RmwZenohPublisher, is_matched
from recorder.zenoh_session import open_session
from recorder.zenoh_source import ZenohSource
from tests.zenoh_util import loopback_endpoint, peer_config, sensorvault, stop_process, wait_until

START_NS = 1_750_000_000 * NS
SIM_CONFIG = RobotConfig(cameras=2, width=160, height=120, start_ns=START_NS)
SIM_ARGS = ["--cameras", "2", "--width", "160", "--height", "120", "--start-ns", str(START_NS)]


class CollectingIngest:
    """Accepts everything; offer is called from Zenoh threads."""

    def __init__(self) -> None:
        self.items: list[Envelope] = []
        self.put_calls = 0

    def offer(self, env: Envelope) -> bool:
        self.items.append(env)
        return True

    async def put(self, env: Envelope) -> bool:
        self.put_calls += 1
        return True


class RefusingIngest:
    """offer always refuses; put would block forever (it must never be called)."""

    def __init__(self) -> None:
        self.offers = 0
        self.put_calls = 0
        self.threads: set[str] = set()
        self._never = threading.Event()

    def offer(self, env: Envelope) -> bool:
        self.offers += 1
        self.threads.add(threading.current_thread().name)
        return False

    async def put(self, env: Envelope) -> bool:
        self.put_calls += 1
        await asyncio.to_thread(self._never.wait)
        return True


class ExplodingIngest(CollectingIngest):
    """Raises on the first offers, then accepts."""

    def __init__(self, failures: int) -> None:
        super().__init__()
        self.failures = failures

    def offer(self, env: Envelope) -> bool:
        if self.failures > 0:
            self.failures -= 1
            raise RuntimeError("ingest exploded")
        return super().offer(env)


def _decode(env: Envelope) -> Any:
    return TYPESTORE.deserialize_cdr(env.payload, env.msgtype)  # type: ignore[arg-type]


def _by_topic(items: list[Any], topic_of: Any) -> dict[str, list[Any]]:
    out: dict[str, list[Any]] = defaultdict(list)
    for item in items:
        out[topic_of(item)].append(item)
    return out


# ---------------------------------------------------------------- simulate vs robot
def test_simulate_publishes_exactly_the_synthetic_robot() -> None:
    ep = loopback_endpoint()
    source = ZenohSource(peer_config(listen=[ep]))
    ingest = CollectingIngest()
    attachments: list[tuple[str, bytes | None]] = []

    def on_raw(sample: zenoh.Sample) -> None:
        att = sample.attachment
        attachments.append((str(sample.key_expr), att.to_bytes() if att is not None else None))

    async def main() -> tuple[dict[str, Any], str]:
        stop = asyncio.Event()
        task = asyncio.create_task(source.run(ingest, stop))
        await asyncio.sleep(0)  # subscribers are declared synchronously in run()
        raw_sub = source.session.declare_subscriber("0/**", on_raw)
        proc = sensorvault(
            "simulate", "--connect", ep, "--wait-subscribers", "20", "--duration", "1.0",
            "--json", *SIM_ARGS,
        )  # fmt: skip
        try:
            out, err = await asyncio.to_thread(proc.communicate, timeout=120)
        finally:
            stop_process(proc)
        assert proc.returncode == 0, err
        report = json.loads(out)
        total = report["messages"]
        await asyncio.to_thread(wait_until, lambda: len(ingest.items) >= total, 20.0)
        raw_sub.undeclare()
        stop.set()
        await task
        return report, err

    report, _ = asyncio.run(main())
    robot = SyntheticRobot(SIM_CONFIG)
    expected = list(robot.messages(1.0))
    assert report["matched"] is True and report["interrupted"] is False
    assert report["start_ns"] == START_NS
    assert {t: v["messages"] for t, v in report["topics"].items()} == robot.expected_counts(1.0)

    got = _by_topic(ingest.items, lambda e: e.topic)
    want = _by_topic(expected, lambda m: m.topic)
    assert set(got) == set(want) == set(robot.topics())
    assert len(ingest.items) == len(expected)
    assert ingest.put_calls == 0
    for topic, msgs in want.items():
        envs = got[topic]
        assert len(envs) == len(msgs), topic
        for k, (env, m) in enumerate(zip(envs, msgs, strict=True)):
            assert env.msgtype == m.msgtype
            assert env.encoding is Encoding.CDR
            assert env.nbytes == len(env.payload)
            assert env.payload == bytes(TYPESTORE.serialize_cdr(m.msg, m.msgtype))
            decoded: Any = TYPESTORE.deserialize_cdr(env.payload, env.msgtype)
            if hasattr(decoded, "header"):
                stamp = decoded.header.stamp.sec * NS + decoded.header.stamp.nanosec
                assert stamp == m.stamp_ns
            if m.msgtype == "sensor_msgs/msg/Image":
                cam = int(topic.split("_")[1].split("/")[0])
                np.testing.assert_array_equal(decoded.data, robot.image_data(cam, k))
    assert source.stats() == {
        t: {"received": len(v), "dropped": 0, "bytes": sum(e.nbytes for e in v), "missed": 0}
        for t, v in got.items()
    }
    assert source.unparsable == 0 and source.errors == 0

    # Keys carry the type hash; attachments are the current rmw_zenoh format.
    seqs: dict[str, list[int]] = defaultdict(list)
    for key, raw in attachments:
        parsed = rz.parse_topic_key(key)
        assert parsed is not None
        assert parsed.type_hash == rihs01(parsed.msgtype)
        att = rz.decode_attachment(raw)
        assert att.source_gid is not None and len(att.source_gid) == rz.GID_SIZE
        assert att.source_timestamp is not None and att.source_timestamp > 0
        assert att.sequence_number is not None
        seqs[parsed.topic].append(att.sequence_number)
    for topic, numbers in seqs.items():
        assert numbers == list(range(1, len(want[topic]) + 1)), topic


def test_list_topics_then_sigterm_stops_simulate_cleanly() -> None:
    ep = loopback_endpoint()
    proc = sensorvault("simulate", "--listen", ep, "--json", "--rate", "5", *SIM_ARGS)
    source = ZenohSource(peer_config(connect=[ep]))
    ingest = CollectingIngest()
    robot = SyntheticRobot(SIM_CONFIG)
    try:
        found: dict[str, str] = {}

        def all_listed() -> bool:
            found.update(source.list_topics(timeout=0.5))
            return found == robot.topics()

        assert wait_until(all_listed, 30.0), found
        source.start(ingest)
        assert wait_until(lambda: len(ingest.items) >= 20, 30.0)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
    finally:
        stop_process(proc)
        source.close()
    assert proc.returncode == 0, err
    assert "Traceback" not in err
    report = json.loads(out)
    assert report["interrupted"] is True
    for topic, counters in source.stats().items():
        assert counters["received"] <= report["topics"][topic]["messages"]


# ---------------------------------------------------------------- the callback path
def _publisher_session(ep: str) -> zenoh.Session:
    return open_session(peer_config(listen=[ep]))


def test_refusing_ingest_never_blocks_the_callback() -> None:
    ep = loopback_endpoint()
    pub_session = _publisher_session(ep)
    source = ZenohSource(peer_config(connect=[ep]))
    ingest = RefusingIngest()
    robot = SyntheticRobot(RobotConfig(cameras=1, width=16, height=8))
    n = 300

    async def main() -> None:
        stop = asyncio.Event()
        task = asyncio.create_task(source.run(ingest, stop))
        await asyncio.sleep(0)
        pub = RmwZenohPublisher(pub_session)
        pub.declare("/tf", "tf2_msgs/msg/TFMessage")
        assert await asyncio.to_thread(pub.wait_for_subscribers, 20.0)
        for i in range(n):
            pub.publish("/tf", "tf2_msgs/msg/TFMessage", robot.tf_message(START_NS + i))
        pub_session.put("0/not/an/rmw/key", b"x")
        assert await asyncio.to_thread(
            wait_until, lambda: source.stats().get("/tf", {}).get("dropped") == n, 20.0
        )
        assert await asyncio.to_thread(wait_until, lambda: source.unparsable == 1, 20.0)
        stop.set()
        await asyncio.wait_for(task, 10.0)
        pub.close()

    try:
        asyncio.run(main())
    finally:
        source.close()
        pub_session.close()
    assert ingest.offers == n
    assert ingest.put_calls == 0
    assert threading.main_thread().name not in ingest.threads  # offers came from Zenoh
    assert source.stats() == {"/tf": {"received": 0, "dropped": n, "bytes": 0, "missed": 0}}
    assert source.errors == 0


def test_exceptions_in_ingest_are_contained() -> None:
    ep = loopback_endpoint()
    pub_session = _publisher_session(ep)
    source = ZenohSource(peer_config(connect=[ep]))
    ingest = ExplodingIngest(failures=3)
    try:
        pub = RmwZenohPublisher(pub_session)
        source.start(ingest)
        pub.declare("/tf", "tf2_msgs/msg/TFMessage")
        assert pub.wait_for_subscribers(20.0)
        robot = SyntheticRobot(RobotConfig(cameras=0, lidar=False))
        for i in range(10):
            pub.publish("/tf", "tf2_msgs/msg/TFMessage", robot.tf_message(START_NS + i))
        ok = wait_until(lambda: len(ingest.items) == 7 and source.errors == 3, 20.0)
        assert ok, (len(ingest.items), source.errors, ingest.failures, source.stats())
        pub.close()
    finally:
        source.close()
        pub_session.close()


def test_topic_filter_and_humble_keys() -> None:
    ep = loopback_endpoint()
    pub_session = _publisher_session(ep)
    source = ZenohSource(peer_config(connect=[ep]), topics=["chatter/"])
    ingest = CollectingIngest()
    string = TYPESTORE.types["std_msgs/msg/String"]
    try:
        source.start(ingest)
        assert source.key_expressions() == ["0/chatter/*/*"]
        humble = rz.topic_key(0, "/chatter", "std_msgs/msg/String", None)
        other = rz.topic_key(0, "/other", "std_msgs/msg/String", None)
        domain1 = rz.topic_key(1, "/chatter", "std_msgs/msg/String", None)
        pub = pub_session.declare_publisher(humble)
        assert wait_until(lambda: is_matched(pub), 20.0)
        payloads = [
            bytes(TYPESTORE.serialize_cdr(string(data=f"hello {i}"), "std_msgs/msg/String"))
            for i in range(5)
        ]
        for i, p in enumerate(payloads):
            pub_session.put(other, p)
            pub_session.put(domain1, p)
            pub.put(p, attachment=rz.encode_legacy_attachment(i, 0, bytes(16)) if i else None)
        assert wait_until(lambda: len(ingest.items) >= 5, 20.0)
        pub.undeclare()
    finally:
        source.close()
        pub_session.close()
    assert [e.topic for e in ingest.items] == ["/chatter"] * 5
    assert [e.payload for e in ingest.items] == payloads
    assert {e.msgtype for e in ingest.items} == {"std_msgs/msg/String"}
    texts = [_decode(e).data for e in ingest.items]
    assert texts == [f"hello {i}" for i in range(5)]


# ---------------------------------------------------------------- CLI errors
@pytest.mark.parametrize(
    "args",
    [
        ["--duration", "-1", "--listen", "tcp/127.0.0.1:9"],
        ["--duration", "1"],
        ["--cameras", "-2", "--listen", "tcp/127.0.0.1:9"],
        ["--encoding", "yuv", "--listen", "tcp/127.0.0.1:9"],
        ["--listen", "no-protocol"],
        ["--speed", "-1", "--listen", "tcp/127.0.0.1:9"],
        ["--rate", "fast", "--listen", "tcp/127.0.0.1:9"],
    ],
)
def test_simulate_bad_usage(args: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    handlers = (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM))
    code: int | str | None
    try:
        code = main(["simulate", *args])
    except SystemExit as exc:  # argparse
        code = exc.code
    out, err = capsys.readouterr()
    assert code == 2, (out, err)
    assert len(err.strip().splitlines()) == 1, err
    assert "Traceback" not in err and out == ""
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == handlers


def test_simulate_bad_usage_subprocess() -> None:
    proc = sensorvault("simulate", "--listen", "tcp/127.0.0.1:9", "--width", "0")
    try:
        out, err = proc.communicate(timeout=60)
    finally:
        stop_process(proc)
    assert proc.returncode == 2
    assert err.startswith("sensorvault simulate: error: image size")
    assert len(err.strip().splitlines()) == 1 and out == ""


def test_simulate_port_in_use_is_one_line_error() -> None:
    ep = loopback_endpoint()
    holder = open_session(peer_config(listen=[ep]))
    try:
        proc = sensorvault("simulate", "--listen", ep, "--duration", "1")
        out, err = proc.communicate(timeout=60)
    finally:
        stop_process(proc)
        holder.close()
    assert proc.returncode == 1
    assert err.startswith("sensorvault simulate: error: cannot open Zenoh session")
    assert "Address already in use" in err and ".rs:" not in err
    assert len(err.strip().splitlines()) == 1 and out == ""


def test_sequence_gaps_are_counted_as_missed() -> None:
    ep = loopback_endpoint()
    pub_session = _publisher_session(ep)
    source = ZenohSource(peer_config(connect=[ep]))
    ingest = CollectingIngest()
    key = rz.topic_key(0, "/chatter", "std_msgs/msg/String", None)
    gid_a, gid_b = bytes(range(16)), bytes(range(1, 17))
    sent = [(gid_a, 1), (gid_a, 2), (gid_a, 5), (gid_b, 1), (gid_b, 2), (gid_a, 6), (gid_a, 10)]
    sent += [(gid_b, 1)]  # a restarted publisher starts again at 1: no gap
    try:
        source.start(ingest)
        pub = pub_session.declare_publisher(key)
        assert wait_until(lambda: is_matched(pub), 20.0)
        for gid, seq in sent:
            pub.put(b"\x00\x01\x00\x00", attachment=rz.encode_attachment(seq, 0, gid))
        assert wait_until(lambda: len(ingest.items) == len(sent), 20.0)
        pub.undeclare()
    finally:
        source.close()
        pub_session.close()
    assert source.stats()["/chatter"]["missed"] == (5 - 2 - 1) + (10 - 6 - 1)


def test_wait_subscribers_with_a_recorder_of_one_topic() -> None:
    """Some topics never match: simulate starts once the subscriber's topics matched."""
    ep = loopback_endpoint()
    source = ZenohSource(peer_config(listen=[ep]), topics=["/camera_1/image_raw"])
    ingest = CollectingIngest()
    source.start(ingest)
    proc = sensorvault(
        "simulate", "--connect", ep, "--wait-subscribers", "600", "--duration", "0.5",
        "--json", *SIM_ARGS,
    )  # fmt: skip
    try:
        out, err = proc.communicate(timeout=120)  # far less than --wait-subscribers
        report = json.loads(out)
        n = report["topics"]["/camera_1/image_raw"]["messages"]
        assert wait_until(lambda: len(ingest.items) >= n, 20.0)
    finally:
        stop_process(proc)
        source.close()
    assert proc.returncode == 0, err
    assert report["matched"] is False
    assert n == SyntheticRobot(SIM_CONFIG).expected_image_count(0.5)
    assert [e.topic for e in ingest.items] == ["/camera_1/image_raw"] * n  # none lost at start
    robot = SyntheticRobot(SIM_CONFIG)
    for k, env in enumerate(ingest.items):
        assert _decode(env).data.tobytes() == robot.image_data(1, k).tobytes()


def test_is_matched_follows_the_remote_subscriber() -> None:
    """The start-of-mission bug: MatchingStatus is always truthy; is_matched reads .matching."""
    ep = loopback_endpoint()
    pub_session = _publisher_session(ep)
    sub_session = open_session(peer_config(connect=[ep]))
    try:
        pub = pub_session.declare_publisher(rz.topic_key(0, "/tf", "tf2_msgs/msg/TFMessage", None))
        assert bool(pub.matching_status) is True  # the object, whatever the state
        assert not is_matched(pub)
        sub = sub_session.declare_subscriber("0/**", lambda sample: None)
        assert wait_until(lambda: is_matched(pub), 20.0)
        sub.undeclare()
        assert wait_until(lambda: not is_matched(pub), 20.0)
        pub.undeclare()
    finally:
        sub_session.close()
        pub_session.close()


class SlowIngest(CollectingIngest):
    """Takes 5 ms per message: the callbacks lag behind a burst."""

    def offer(self, env: Envelope) -> bool:
        time.sleep(0.005)
        return super().offer(env)


def test_stop_drains_the_samples_in_flight() -> None:
    """A burst published right before the robot exits and the recorder stops is kept whole."""
    ep = loopback_endpoint()
    pub_session = _publisher_session(ep)
    ready: list[dict[str, Any]] = []
    source = ZenohSource(peer_config(connect=[ep]), on_ready=ready.append)
    ingest = SlowIngest()
    robot = SyntheticRobot(RobotConfig(cameras=0, lidar=False))
    n = 100

    async def main() -> None:
        stop = asyncio.Event()
        task = asyncio.create_task(source.run(ingest, stop))
        assert await asyncio.to_thread(wait_until, lambda: bool(ready), 20.0)
        pub = RmwZenohPublisher(pub_session)
        pub.declare("/tf", "tf2_msgs/msg/TFMessage")
        assert await asyncio.to_thread(pub.wait_for_subscribers, 20.0)
        for i in range(n):
            pub.publish("/tf", "tf2_msgs/msg/TFMessage", robot.tf_message(START_NS + i))
        pub.close()
        pub_session.close()  # the robot exits ...
        assert len(ingest.items) < n  # ... while its last messages are still on their way
        stop.set()  # ... and the recorder is stopped at once
        await asyncio.wait_for(task, 20.0)

    try:
        asyncio.run(main())
    finally:
        source.close()
    assert ready[0]["ready"] is True and ready[0]["peers"]
    assert ready[0]["subscriptions"] == ["0/**"]
    assert len(ingest.items) == n, source.stats()
    assert source.stats()["/tf"] == {
        "received": n, "dropped": 0, "bytes": sum(e.nbytes for e in ingest.items), "missed": 0
    }  # fmt: skip
