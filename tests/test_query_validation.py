"""server.query: validation errors name the problem; normalization is canonical."""

from __future__ import annotations

import math

import pytest

from server.errors import InvalidArgument, MissingTransform, NotFound, ServerError
from server.query import DataKind, LabelFilter, Polygon, Query, TimeInterval

SQ = ((0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0))


@pytest.mark.parametrize(
    ("polygon", "needle"),
    [
        (Polygon(((0, 0), (1, 0)), 0, 1), "at least 3 vertices"),
        (Polygon(((0, 0), (1, 1), (1, 0), (0, 1)), 0, 1), "self-intersecting"),
        (Polygon(SQ, 0, -0.5), "negative"),
        (Polygon(SQ, math.inf, 1), "finite"),
        (Polygon(SQ, 0, math.nan), "finite"),
        (Polygon(((0, 0), (1, 0), (math.inf, 1)), 0, 1), "finite"),
        (Polygon(((0, 0), (1, 0), (2, 0)), 0, 1), "self-intersecting"),
        (Polygon(tuple((float(i), float(i % 2)) for i in range(2000)), 0, 1), "at most"),
        (Polygon((("a", 0), (1, 0), (0, 1)), 0, 1), "number pairs"),  # type: ignore[arg-type]
        (Polygon(((0, 0), (1e308, 0), (0, 1e308)), 0, 1), "vertex .* is outside"),
        (Polygon(((-2e12, 0), (1, 0), (0, 1)), 0, 1), "vertex .* is outside"),
        (Polygon(SQ, 1e308, 1), "must be within"),
        (Polygon(SQ, 0, 1e308), "must be within"),
        (Polygon(SQ, 1e12, 1e12), "must be within"),
    ],
)
@pytest.mark.filterwarnings("error")  # overflowing geometry warned (RuntimeWarning) and made NaN
def test_bad_polygons_are_invalid_arguments(polygon: Polygon, needle: str) -> None:
    with pytest.raises(InvalidArgument, match=needle):
        polygon.validate()
    with pytest.raises(InvalidArgument, match=needle):
        Query(polygon=polygon).validate()
    with pytest.raises(InvalidArgument, match=needle):
        Query(sensor_polygon=polygon).validate()


def test_polygon_normalization() -> None:
    closed = Polygon(((0, 0), (2, 0), (2, 2), (0, 0)), 1, 0)
    assert closed.validate().vertices == ((0.0, 0.0), (2.0, 0.0), (2.0, 2.0))
    concave = Polygon(((-3, -3), (3, -3), (0, -1), (3, 3), (-3, 3)), -1, 2).validate()
    assert concave.vertices[2] == (0.0, -1.0) and concave.z == -1.0 and concave.height == 2.0


def test_time_intervals() -> None:
    assert TimeInterval(5, 5).validate() == TimeInterval(5, 5)  # a single instant
    with pytest.raises(InvalidArgument, match="before it starts"):
        TimeInterval(6, 5).validate()
    with pytest.raises(InvalidArgument, match="before it starts"):
        Query(intervals=(TimeInterval(0, 1), TimeInterval(10, 9))).validate()


def test_uuids_are_canonical_and_checked() -> None:
    q = Query(projects=("A0000000-0000-0000-0000-00000000000B",),
              uuids=("{a0000000-0000-0000-0000-00000000000c}",),
              instance_uuids=("A0000000-0000-0000-0000-00000000000D", "not-a-uuid")).validate()
    assert q.projects == ("a0000000-0000-0000-0000-00000000000b",)
    assert q.uuids == ("a0000000-0000-0000-0000-00000000000c",)
    assert q.instance_uuids == ("a0000000-0000-0000-0000-00000000000d", "not-a-uuid")
    with pytest.raises(InvalidArgument, match="project"):
        Query(projects=("nope",)).validate()
    with pytest.raises(InvalidArgument, match="data uuid"):
        Query(uuids=("1234",)).validate()


def test_kinds_limits_and_labels() -> None:
    assert DataKind.parse("Image") is DataKind.IMAGE
    assert DataKind.parse("point_cloud") is DataKind.POINTCLOUD
    with pytest.raises(InvalidArgument, match="unknown data type"):
        DataKind.parse("video")
    with pytest.raises(InvalidArgument, match="unknown data type"):
        Query(kind="image").validate()  # type: ignore[arg-type]
    with pytest.raises(InvalidArgument, match="max_results"):
        Query(max_results=-1).validate()
    with pytest.raises(InvalidArgument, match="fully_inside needs a polygon"):
        Query(fully_inside=True).validate()
    assert LabelFilter("/camera0/detections", "car").validate() == LabelFilter(
        "camera0_detections", "car")
    with pytest.raises(InvalidArgument, match="label name"):
        LabelFilter("det", "").validate()
    with pytest.raises(InvalidArgument, match="usable"):
        LabelFilter("///", "car").validate()


def test_error_hierarchy() -> None:
    assert issubclass(MissingTransform, NotFound) and issubclass(NotFound, ServerError)
    assert InvalidArgument("x").exit_code == 2


def test_time_bounds_must_be_int64_integers() -> None:
    with pytest.raises(InvalidArgument, match="int64"):
        TimeInterval(0, 2**63).validate()
    with pytest.raises(InvalidArgument, match="int64"):
        TimeInterval(0.5, 1).validate()  # type: ignore[arg-type]
    assert TimeInterval(-(2**63), 2**63 - 1).validate().end_ns == 2**63 - 1
