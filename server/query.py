"""The query model and its exact semantics.

A :class:`Query` is the intersection (AND) of its filters; a filter left empty (``()``,
``None``) does not restrict. No filter at all selects every datum of every project.

Filters
-------
``projects``
    Project uuids; empty = all projects. An unknown project uuid is an error (NotFound, raised
    by the catalog), not an empty result.
``kind``
    :class:`DataKind` or None for images and point clouds alike.
``polygon``
    A :class:`Polygon`: simple polygon ``P`` (convex or not) in the project frame's xy plane,
    extruded from ``z`` to ``z + height``. A datum matches when its extent in the project frame
    (an image's view pyramid, a cloud's bounding box, both as convex solids, transformed with
    the tf at the datum's stamp) intersects the closed prism (touching counts), or, with
    ``fully_inside``, lies entirely within it. See ``server.geometry`` for the exact rules.
``sensor_polygon``
    A :class:`Polygon`; the datum's sensor origin (camera or lidar position in the project
    frame) must lie in the closed prism.
``intervals``
    :class:`TimeInterval` s, both bounds inclusive, on the header stamp in nanoseconds; the
    datum matches if its stamp is in at least one of them (union).
``labels``
    :class:`LabelFilter` s. A datum matches a filter when it has a label with that name in
    that category (an empty category matches the name in any category). With
    ``must_have_all_labels`` the datum must match every filter, else at least one.
``uuids``
    Data uuids; the datum's uuid must be one of them (unknown uuids simply match nothing).
``instance_uuids``
    The datum must carry a label whose instance uuid is one of them.

Data without tf (or images without intrinsics) have no extent: they never match ``polygon``
(nor, without tf, ``sensor_polygon``), but they do match queries without a spatial filter;
the index lists them in ``missing_tf``.

Order and limits
----------------
Without ``sort_by_time`` results are ordered by (uuid, project uuid); with it by
(stamp_ns, uuid, project uuid). Both orders are total, hence deterministic. ``max_results``
(0 = no limit) keeps the first results of that order, so it is applied after sorting.
``with_data`` only asks the serving layer to attach payloads; it never changes the result set.
"""

from __future__ import annotations

import enum
import functools
import math
import operator
from dataclasses import dataclass, replace

from recorder import layout
from server import geometry
from server.errors import InvalidArgument

_INT64_MIN, _INT64_MAX = -(2**63), 2**63 - 1
# Largest |coordinate| (metres) a polygon may use: far beyond any map, far below where the
# prism's normals and areas overflow to inf/NaN (1e308 made NaN geometry).
MAX_COORDINATE = 1e12


class DataKind(enum.Enum):
    IMAGE = "image"
    POINTCLOUD = "pointcloud"

    @classmethod
    def parse(cls, value: str) -> DataKind:
        """``image`` / ``pointcloud`` (case-insensitive; ``point_cloud`` too)."""
        key = value.strip().lower().replace("_", "").replace("-", "")
        for kind in cls:
            if kind.value == key:
                return kind
        raise InvalidArgument(f"unknown data type {value!r} (expected image or pointcloud)")


@dataclass(frozen=True, slots=True)
class Polygon:
    """Simple polygon ``vertices`` in the xy plane, extruded from ``z`` to ``z + height``.

    A closing vertex equal to the first one is accepted and dropped by :meth:`validate`.
    """

    vertices: tuple[tuple[float, float], ...]
    z: float
    height: float

    def validate(self) -> Polygon:
        """The normalized polygon (float tuples, no closing vertex); raises InvalidArgument.

        Valid results are cached: a query is validated where it is decoded and again by the
        catalog, and the simplicity test is quadratic in the vertex count."""
        try:
            return _validated_polygon(self.vertices, self.z, self.height)
        except TypeError:  # unhashable parts (lists): validate without the cache
            return _validate_polygon(self.vertices, self.z, self.height)


@functools.lru_cache(maxsize=1024)
def _validated_polygon(vertices: tuple[tuple[float, float], ...], z: float,
                       height: float) -> Polygon:
    return _validate_polygon(vertices, z, height)


def _validate_polygon(vertices: tuple[tuple[float, float], ...], z: float,
                      height: float) -> Polygon:
    try:
        verts = tuple((float(x), float(y)) for x, y in vertices)
    except (TypeError, ValueError) as err:
        raise InvalidArgument(f"polygon vertices must be (x, y) number pairs: {err}") from err
    if len(verts) > 3 and verts[0] == verts[-1]:
        verts = verts[:-1]
    if not (math.isfinite(z) and math.isfinite(height)):
        raise InvalidArgument("polygon z and height must be finite")
    if height < 0:
        raise InvalidArgument(f"polygon height must not be negative, got {height}")
    if abs(z) > MAX_COORDINATE or abs(z + height) > MAX_COORDINATE:
        raise InvalidArgument(
            f"polygon z ({z}) and z + height ({z + height}) must be "
            f"within +-{MAX_COORDINATE:g}"
        )
    big = next(
        (v for v in verts if any(math.isfinite(c) and abs(c) > MAX_COORDINATE for c in v)),
        None,
    )
    if big is not None:  # before the geometry, whose arithmetic would overflow
        raise InvalidArgument(
            f"polygon vertex {big} is outside +-{MAX_COORDINATE:g} (coordinates in metres)"
        )
    problem = geometry.polygon_problem(verts)
    if problem is not None:
        raise InvalidArgument(problem)
    try:
        geometry.triangulate(verts)
    except ValueError as err:
        raise InvalidArgument(str(err)) from err
    return Polygon(verts, float(z), float(height))


@dataclass(frozen=True, slots=True)
class TimeInterval:
    """Closed interval ``[start_ns, end_ns]`` of header stamps in nanoseconds."""

    start_ns: int
    end_ns: int

    def validate(self) -> TimeInterval:
        bounds = []
        for v in (self.start_ns, self.end_ns):
            try:
                iv = operator.index(v)
            except TypeError:
                iv = None
            if iv is None or not _INT64_MIN <= iv <= _INT64_MAX:
                raise InvalidArgument(f"time {v!r} is not an int64 nanosecond stamp")
            bounds.append(iv)
        start, end = bounds
        if end < start:
            raise InvalidArgument(f"time interval ends ({end}) before it starts ({start})")
        return TimeInterval(start, end)


@dataclass(frozen=True, slots=True)
class LabelFilter:
    """Label ``name`` in ``category`` (sanitized like the layout does); "" = any category."""

    category: str
    name: str

    def validate(self) -> LabelFilter:
        if not self.name:
            raise InvalidArgument("a label filter needs a label name")
        category = self.category
        if category:
            try:
                category = layout.label_category_name(category)
            except ValueError as err:
                raise InvalidArgument(str(err)) from err
        return LabelFilter(category, self.name)


def _canonical(value: str, what: str) -> str:
    try:
        return layout.canonical_uuid(value)
    except (ValueError, AttributeError, TypeError) as err:
        raise InvalidArgument(f"{what} {value!r} is not a uuid") from err


@dataclass(frozen=True, slots=True)
class Query:
    """A spatio-temporal-semantic query; see the module docstring for the semantics."""

    projects: tuple[str, ...] = ()
    kind: DataKind | None = None
    polygon: Polygon | None = None
    fully_inside: bool = False
    sensor_polygon: Polygon | None = None
    intervals: tuple[TimeInterval, ...] = ()
    labels: tuple[LabelFilter, ...] = ()
    must_have_all_labels: bool = False
    uuids: tuple[str, ...] = ()
    instance_uuids: tuple[str, ...] = ()
    max_results: int = 0
    sort_by_time: bool = False
    with_data: bool = False

    def validate(self) -> Query:
        """The normalized query (canonical uuids, validated parts); raises InvalidArgument."""
        if self.kind is not None and not isinstance(self.kind, DataKind):
            raise InvalidArgument(f"unknown data type {self.kind!r}")
        if self.max_results < 0:
            raise InvalidArgument(f"max_results must not be negative, got {self.max_results}")
        if self.fully_inside and self.polygon is None:
            raise InvalidArgument("fully_inside needs a polygon")
        return replace(
            self,
            projects=tuple(_canonical(p, "project") for p in self.projects),
            polygon=None if self.polygon is None else self.polygon.validate(),
            sensor_polygon=None if self.sensor_polygon is None else self.sensor_polygon.validate(),
            intervals=tuple(i.validate() for i in self.intervals),
            labels=tuple(lf.validate() for lf in self.labels),
            uuids=tuple(_canonical(u, "data uuid") for u in self.uuids),
            instance_uuids=tuple(
                _canonical(u, "instance uuid") if _is_uuid(u) else u for u in self.instance_uuids
            ),
        )

    @property
    def is_spatial(self) -> bool:
        return self.polygon is not None or self.sensor_polygon is not None


def _is_uuid(value: str) -> bool:
    try:
        layout.canonical_uuid(value)
    except (ValueError, AttributeError, TypeError):
        return False
    return True
