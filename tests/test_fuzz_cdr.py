"""Random, truncated and bit-flipped payloads of every supported type never crash the router."""

from __future__ import annotations

import bagmaker as bm
import numpy as np
from bagmaker import FakeSink
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from recorder import ros_types as rt
from recorder.envelope import Encoding, Envelope
from recorder.router import MessageRouter, RouteResult


def _samples() -> dict[str, object]:
    return {
        rt.IMAGE: bm.image_msg(bm.T0, "cam", width=4, height=3),
        rt.COMPRESSED_IMAGE: bm.compressed_image_msg(
            bm.T0, "cam", bm.png_bytes(bm.pixels(4, 3, 3, 0))
        ),
        rt.CAMERA_INFO: bm.camera_info_msg(bm.T0, "cam"),
        rt.POINTCLOUD2: bm.pointcloud_msg(bm.T0, "lidar", np.ones((5, 3), dtype=np.float32)),
        rt.TF_MESSAGE: bm.tf_msg([bm.transform_stamped(bm.T0, "a", "b", (1.0, 2.0, 3.0))]),
        rt.DETECTION2D_ARRAY: bm.detection2d_array_msg(bm.T0, "cam", [([("x", 0.5)], "id")]),
        rt.DETECTION3D_ARRAY: bm.detection3d_array_msg(bm.T0, "lidar", [([("y", 0.5)], "")]),
    }


SAMPLES = _samples()
TYPES = sorted(SAMPLES)
VALID_CDR = {t: bm.serialize(bm.Rec("/t", t, 0, m)) for t, m in SAMPLES.items()}
ROS1_TYPES = [rt.IMAGE, rt.CAMERA_INFO, rt.POINTCLOUD2, rt.TF_MESSAGE]
VALID_ROS1 = {
    t: bm.serialize(bm.Rec("/t", t, 0, bm_ros1), ros1=True)
    for t, bm_ros1 in (
        (rt.IMAGE, bm.image_msg(bm.T0, "cam", width=4, height=3, ros1=True)),
        (rt.CAMERA_INFO, bm.camera_info_msg(bm.T0, "cam", ros1=True)),
        (rt.POINTCLOUD2, bm.pointcloud_msg(bm.T0, "l", np.ones((5, 3)), ros1=True)),
        (
            rt.TF_MESSAGE,
            bm.tf_msg([bm.transform_stamped(bm.T0, "a", "b", (1, 2, 3), ros1=True)], ros1=True),
        ),
    )
}

FAST = settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _route(msgtype: str, payload: bytes, encoding: Encoding = Encoding.CDR) -> RouteResult:
    router = MessageRouter(FakeSink())
    result = router.route(Envelope("/fuzz", msgtype, payload, encoding, 0, len(payload)))
    counts = router.close()
    c = counts.per_topic["/fuzz"]
    assert c["written"] + c["skipped"] + c["bad"] == 1, c
    assert c["pending"] == 0
    return result


def test_valid_samples_are_written() -> None:
    for msgtype, raw in VALID_CDR.items():
        assert _route(msgtype, raw) in (RouteResult.WRITTEN, RouteResult.HELD), msgtype
    for msgtype, raw in VALID_ROS1.items():
        assert _route(msgtype, raw, Encoding.ROS1) in (RouteResult.WRITTEN, RouteResult.HELD)


@FAST
@given(st.sampled_from(TYPES), st.binary(max_size=600))
def test_random_cdr_never_raises(msgtype: str, body: bytes) -> None:
    # with a valid encapsulation header most of the time so decoding gets past it
    for payload in (b"\x00\x01\x00\x00" + body, body):
        _route(msgtype, payload)


@FAST
@given(st.sampled_from(TYPES), st.data())
def test_truncated_cdr_is_bad(msgtype: str, data: st.DataObject) -> None:
    raw = VALID_CDR[msgtype]
    cut = data.draw(st.integers(min_value=0, max_value=len(raw) - 1))
    assert _route(msgtype, raw[:cut]) is RouteResult.BAD


@FAST
@given(st.sampled_from(TYPES), st.data())
def test_bitflipped_cdr_never_raises(msgtype: str, data: st.DataObject) -> None:
    raw = bytearray(VALID_CDR[msgtype])
    for _ in range(data.draw(st.integers(min_value=1, max_value=4))):
        pos = data.draw(st.integers(min_value=0, max_value=len(raw) - 1))
        raw[pos] ^= 1 << data.draw(st.integers(min_value=0, max_value=7))
    _route(msgtype, bytes(raw))


@FAST
@given(st.sampled_from(ROS1_TYPES), st.data())
def test_truncated_and_random_ros1_never_raise(msgtype: str, data: st.DataObject) -> None:
    raw = VALID_ROS1[msgtype]
    cut = data.draw(st.integers(min_value=0, max_value=len(raw) - 1))
    assert _route(msgtype, raw[:cut], Encoding.ROS1) is RouteResult.BAD
    _route(msgtype, data.draw(st.binary(max_size=400)), Encoding.ROS1)
