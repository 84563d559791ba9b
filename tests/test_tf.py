"""server.tf: chains, interpolation (lerp + slerp), static edges, no extrapolation."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from recorder.model import TransformSeries
from server.errors import MissingTransform, NotFound
from server.tf import TfTree, quat_to_matrix, slerp

S = 1_000_000_000


def yaw_q(a: float) -> list[float]:
    return [0.0, 0.0, math.sin(a / 2), math.cos(a / 2)]


def series(parent: str, child: str, stamps: list[int], trans: list[list[float]],
           rots: list[list[float]], static: bool = False) -> TransformSeries:
    return TransformSeries(parent, child, static, np.asarray(stamps, dtype=np.int64),
                           np.asarray(trans, dtype=float), np.asarray(rots, dtype=float))


def tree() -> TfTree:
    return TfTree(
        [
            series("map", "odom", [0], [[10.0, 0, 0]], [yaw_q(0)], static=True),
            series("odom", "base_link", [1 * S, 3 * S], [[0.0, 0, 0], [2.0, 4, 0]],
                   [yaw_q(0), yaw_q(math.pi / 2)]),
            series("/base_link", "/camera", [0], [[1.0, 0, 0.5]], [yaw_q(0)], static=True),
            series("map", "island", [5 * S], [[0.0, 0, 0]], [yaw_q(0)]),
            series("x", "y", [0], [[0.0, 0, 0]], [yaw_q(0)], static=True),
        ],
        "map",
    )


def test_chain_at_a_sample_and_between_samples() -> None:
    tf = tree()
    at1 = tf.lookup("map", "camera", 1 * S)
    assert np.allclose(at1[:3, 3], [11.0, 0, 0.5])
    mid = tf.lookup("map", "base_link", 2 * S)
    assert np.allclose(mid[:3, 3], [11.0, 2.0, 0])  # 10 + lerp(0, 2), lerp(0, 4)
    assert np.allclose(mid[:3, :3], quat_to_matrix(np.array(yaw_q(math.pi / 4))))  # slerp
    cam = tf.lookup("map", "camera", 2 * S)
    c, s = math.cos(math.pi / 4), math.sin(math.pi / 4)
    assert np.allclose(cam[:3, 3], [11.0 + c * 1.0, 2.0 + s * 1.0, 0.5])
    at3 = tf.lookup("map", "camera", 3 * S)
    assert np.allclose(at3[:3, 3], [12.0, 5.0, 0.5])


def test_no_extrapolation_but_bounds_are_inclusive() -> None:
    tf = tree()
    tf.lookup("map", "camera", 1 * S)
    tf.lookup("map", "camera", 3 * S)
    for stamp in (1 * S - 1, 3 * S + 1):
        with pytest.raises(MissingTransform, match="only on"):
            tf.lookup("map", "camera", stamp)
    assert tf.time_range("camera") == (1 * S, 3 * S)
    # static chain: any time
    assert np.allclose(tf.lookup("odom", "map", -5 * S)[:3, 3], [-10.0, 0, 0])
    assert tf.time_range("odom") == (np.iinfo(np.int64).min, np.iinfo(np.int64).max)


def test_single_sample_dynamic_edge_only_at_its_stamp() -> None:
    tf = tree()
    assert np.allclose(tf.lookup("map", "island", 5 * S), np.eye(4))
    with pytest.raises(MissingTransform):
        tf.lookup("map", "island", 5 * S + 1)


def test_inverse_direction_and_missing_paths() -> None:
    tf = tree()
    fwd = tf.lookup("map", "camera", 2 * S + 123)
    back = tf.lookup("camera", "map", 2 * S + 123)
    assert np.allclose(fwd @ back, np.eye(4))
    with pytest.raises(MissingTransform, match="no transform chain"):
        tf.lookup("map", "y", 0)
    with pytest.raises(NotFound, match="unknown frame"):
        tf.lookup("map", "nowhere", 0)
    assert tf.frames() == ["base_link", "camera", "island", "map", "odom", "x", "y"]
    assert np.allclose(tf.lookup("camera", "camera", 0), np.eye(4))


def test_batched_equals_single_lookups() -> None:
    tf = tree()
    stamps = np.array([0, 1 * S, 1 * S + 7, 2 * S, 2_718_281_828, 3 * S, 3 * S + 1])
    mats, ok = tf.transforms_at("camera", stamps)
    assert ok.tolist() == [False, True, True, True, True, True, False]
    for m, stamp, good in zip(mats, stamps, ok, strict=True):
        if good:
            assert np.allclose(m, tf.lookup("map", "camera", int(stamp)))
    _, ok2 = tf.transforms_at("y", stamps)
    assert not ok2.any()


def test_slerp_takes_the_short_way_and_hits_the_ends() -> None:
    q0 = np.array([yaw_q(0.1)])
    q1 = -np.array([yaw_q(0.5)])  # same rotation, opposite sign
    mid = slerp(q0, q1, np.array([0.5]))
    assert np.allclose(quat_to_matrix(mid[0]), quat_to_matrix(np.array(yaw_q(0.3))))
    assert np.allclose(slerp(q0, q1, np.array([0.0])), q0)


def _qmul(a: list[float], b: list[float]) -> list[float]:
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return [aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz]


def _qrot(q: list[float], v: list[float]) -> list[float]:
    conj = [-q[0], -q[1], -q[2], q[3]]
    return _qmul(_qmul(q, [*v, 0.0]), conj)[:3]


@settings(max_examples=40, deadline=None)
@given(
    yaws=st.lists(st.floats(-3.1, 3.1), min_size=2, max_size=2),
    trans=st.lists(st.floats(-50, 50), min_size=6, max_size=6),
    frac=st.floats(0, 1),
    off=st.lists(st.floats(-5, 5), min_size=3, max_size=3),
)
def test_random_chain_matches_quaternion_composition(yaws: list[float], trans: list[float],
                                                     frac: float, off: list[float]) -> None:
    t0, t1 = 10 * S, 20 * S
    tf = TfTree(
        [
            series("map", "base", [t0, t1], [trans[:3], trans[3:]], [yaw_q(yaws[0]),
                                                                     yaw_q(yaws[1])]),
            series("base", "sensor", [0], [off], [[0.5, 0.5, 0.5, 0.5]], static=True),
        ],
        "map",
    )
    stamp = t0 + round(frac * (t1 - t0))
    f = (stamp - t0) / (t1 - t0)
    d = (yaws[1] - yaws[0] + math.pi) % (2 * math.pi) - math.pi  # shortest arc in yaw
    q = yaw_q(yaws[0] + f * d)
    tr = [a + f * (b - a) for a, b in zip(trans[:3], trans[3:], strict=True)]
    p_sensor = [0.3, -0.2, 1.0]
    p_base = [a + b for a, b in zip(_qrot([0.5, 0.5, 0.5, 0.5], p_sensor), off, strict=True)]
    expect = [a + b for a, b in zip(_qrot(q, p_base), tr, strict=True)]
    m = tf.lookup("map", "sensor", stamp)
    got = m @ np.array([*p_sensor, 1.0])
    assert np.allclose(got[:3], expect, atol=1e-7)
