"""server.geometry: extents, polygon checks and the exact solid-vs-prism tests.

The randomized cases compare with ``tests/exact_geometry.py``, an independent exact
(rational) oracle built by other means (slab clipping + 2-D hulls, no separating axes).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from server import geometry as g
from server.query import Polygon
from server.tf import quat_to_matrix
from tests.exact_geometry import (
    exact_intersects,
    exact_pip,
    robust_inside,
    robust_intersects,
)

K = [500.0, 0.0, 320.0, 0.0, 400.0, 240.0, 0.0, 0.0, 1.0]
SQUARE = ((0.0, 0.0), (4.0, 0.0), (4.0, 4.0), (0.0, 4.0))
# A "U": the notch 1 < x < 3, 1 < y <= 4 is outside.
U_SHAPE = ((0.0, 0.0), (4.0, 0.0), (4.0, 4.0), (3.0, 4.0), (3.0, 1.0), (1.0, 1.0), (1.0, 4.0),
           (0.0, 4.0))


def poly(vertices: tuple[tuple[float, float], ...], z: float = 0.0, h: float = 1.0) -> Polygon:
    return Polygon(vertices, z, h).validate()


def box(*b: float) -> np.ndarray:
    return g.box_corners(b)


# ---------------------------------------------------------------- extents
def test_view_pyramid_projects_back_to_the_pixel_corners() -> None:
    pts = g.view_pyramid(K, 640, 480, 7.5)
    assert pts.shape == (5, 3)
    assert np.allclose(pts[0], 0.0)
    km = np.asarray(K).reshape(3, 3)
    pix = (km @ pts[1:].T).T
    assert np.allclose(pix[:, 2], 7.5)
    assert np.allclose(pix[:, :2] / pix[:, 2:], [[0, 0], [640, 0], [640, 480], [0, 480]])


def test_batched_view_pyramids_equal_single() -> None:
    ks = np.array([K, [300.0, 0, 100, 0, 310.0, 90, 0, 0, 1]])
    out = g.view_pyramids(ks, np.array([640, 200]), np.array([480, 180]), np.array([7.5, 2.0]))
    assert np.allclose(out[0], g.view_pyramid(ks[0], 640, 480, 7.5))
    assert np.allclose(out[1], g.view_pyramid(ks[1], 200, 180, 2.0))


def test_box_corners_bits_pick_the_max() -> None:
    c = box(-1, -2, -3, 1, 2, 3)
    for i in range(8):
        assert tuple(c[i]) == tuple(
            [(1, 2, 3)[k] if i & (1 << k) else (-1, -2, -3)[k] for k in range(3)]
        )
    assert len(g.BOX_EDGES) == 12


def test_apply_matches_matrix_product() -> None:
    t = np.eye(4)
    t[:3, :3] = quat_to_matrix(np.array([0.1, 0.2, 0.3, 0.9]))
    t[:3, 3] = [1, -2, 3]
    pts = np.random.default_rng(1).normal(size=(6, 3))
    ref = (t @ np.c_[pts, np.ones(6)].T).T[:, :3]
    assert np.allclose(g.apply(t, pts), ref)
    assert np.allclose(g.apply(np.stack([t, t]), np.stack([pts, pts])), np.stack([ref, ref]))


# ---------------------------------------------------------------- polygons
@pytest.mark.parametrize(
    ("vertices", "needle"),
    [
        (((0, 0), (1, 0)), "at least 3"),
        (((0, 0), (1, 1), (1, 0), (0, 1)), "self-intersecting"),  # bow tie
        (((0, 0), (2, 0), (2, 2), (1, 0), (0, 2)), "self-intersecting"),  # vertex on an edge
        (((0, 0), (2, 0), (1, 0), (1, 1)), "self-intersecting"),  # spike back along an edge
        (((0, 0), (1, 0), (1, 0), (0, 1)), "repeats"),
        (((0, 0), (1, 0), (2, 0)), "self-intersecting"),
        (((0, 0), (math.nan, 0), (0, 1)), "finite"),
        (((0, 0), (4, 0), (4, 4), (2, 0), (0, 4)), "self-intersecting"),  # touches bottom edge
    ],
)
def test_polygon_problems_are_named(vertices: tuple[tuple[float, float], ...],
                                    needle: str) -> None:
    problem = g.polygon_problem(vertices)
    assert problem is not None and needle in problem


@pytest.mark.parametrize(
    "vertices",
    [
        SQUARE,
        U_SHAPE,
        ((-5.0, -5.0), (-1.0, -5.0), (-3.0, -4.0), (-1.0, -1.0), (-5.0, -1.0)),
        ((0, 0), (1, 0), (2, 0), (2, 2), (0, 2)),  # collinear vertex is fine
        tuple(reversed(U_SHAPE)),
    ],
)
def test_simple_polygons_triangulate_into_their_area(
    vertices: tuple[tuple[float, float], ...],
) -> None:
    assert g.polygon_problem(vertices) is None
    tris = g.triangulate(vertices)
    areas = [g.signed_area(t) for t in tris]
    assert all(a > 0 for a in areas)
    assert math.isclose(sum(areas), abs(g.signed_area(np.asarray(vertices, float))))
    centroids = tris.mean(axis=1)
    pg = [(float(x), float(y)) for x, y in vertices]
    assert all(exact_pip(c, pg) for c in centroids)


def test_points_in_polygon_boundary_inclusive() -> None:
    pts = np.array([[2, 0.5], [2, 2], [1, 2], [0, 0], [3, 2.5], [4.0000001, 2], [2, 1]])
    assert g.points_in_polygon(pts, np.asarray(U_SHAPE)).tolist() == [
        True, False, True, True, True, False, True,
    ]  # fmt: skip


# ---------------------------------------------------------------- exact tests, fixed cases
def test_touching_counts_as_intersecting() -> None:
    sq = poly(SQUARE, 0.0, 1.0)
    assert g.convex_intersects_prism(box(4, 1, 0, 5, 2, 1), sq)  # face on the side face
    assert g.convex_intersects_prism(box(4, 4, 1, 5, 5, 2), sq)  # one corner point only
    assert g.convex_intersects_prism(box(1, 1, -1, 2, 2, 0), sq)  # under the floor, touching
    assert not g.convex_intersects_prism(box(np.nextafter(4, 5), 1, 0, 5, 2, 1), sq)
    assert not g.convex_intersects_prism(box(1, 1, np.nextafter(1, 2), 2, 2, 3), sq)


def test_zero_height_prism_and_flat_boxes() -> None:
    flat = poly(SQUARE, 0.5, 0.0)
    assert g.convex_intersects_prism(box(1, 1, 0, 2, 2, 1), flat)
    assert g.convex_intersects_prism(box(1, 1, 0.5, 2, 2, 0.5), flat)  # coplanar, overlapping
    assert not g.convex_intersects_prism(box(1, 1, 0.6, 2, 2, 0.6), flat)
    assert g.convex_inside_prism(box(1, 1, 0.5, 2, 2, 0.5), flat)
    assert not g.convex_inside_prism(box(1, 1, 0.5, 5, 2, 0.5), flat)
    seg = box(-1, 2, 0.5, 5, 2, 0.5)  # a segment across the square
    assert g.convex_intersects_prism(seg, flat)
    assert not g.convex_intersects_prism(box(-1, 5, 0.5, 5, 5, 0.5), flat)


def test_non_convex_polygon_notch() -> None:
    u = poly(U_SHAPE, 0.0, 1.0)
    in_notch = box(1.5, 2, 0.2, 2.5, 3, 0.8)
    assert not g.convex_intersects_prism(in_notch, u)
    bridge = box(0.5, 2, 0.2, 3.5, 3, 0.8)  # spans the notch: corners in both arms
    assert g.convex_intersects_prism(bridge, u)
    assert all(g.points_in_polygon(bridge[:, :2], u.vertices))
    assert not g.convex_inside_prism(bridge, u)  # vertices inside, an edge crosses the notch
    assert g.convex_inside_prism(box(0.2, 0.2, 0.2, 3.8, 0.8, 0.8), u)
    # The bottom of the notch: a box lying exactly on the notch edge y = 1, x in [1, 3].
    assert g.convex_inside_prism(box(1, 0.5, 0, 3, 1, 1), u)
    assert g.convex_intersects_prism(box(1.5, 1, 0, 2.5, 2, 1), u)  # touches the notch floor


def test_inside_needs_more_than_vertices_on_the_boundary() -> None:
    # Triangle notch cut from the top of a square; a triangle equal to the notch has all its
    # vertices on the boundary but lies outside (except its boundary).
    notch = poly(((0, 0), (3, 0), (3, 3), (2, 3), (1.5, 2), (1, 3), (0, 3)), 0, 1)
    tri = np.array([[1, 3, 0.5], [2, 3, 0.5], [1.5, 2, 0.5]], dtype=float)
    assert g.convex_intersects_prism(tri, notch)
    assert not g.convex_inside_prism(tri, notch)
    assert g.convex_inside_prism(np.array([[1.0, 3, 0.5], [1.5, 2, 0.5], [0.5, 1, 0.5]]),
                                 notch)


def test_pyramid_topology_matches_generic() -> None:
    pyr = g.view_pyramid(K, 640, 480, 5.0)
    t = np.eye(4)
    t[:3, :3] = quat_to_matrix(np.array([0.5, -0.5, 0.5, -0.5]))  # optical frame, looking +x
    t[:3, 3] = [0, 2, 0.5]
    pts = g.apply(t, pyr)
    sq = poly(SQUARE, 0.0, 1.0)
    far = poly(((10, 0), (12, 0), (12, 4), (10, 4)), 0, 1)
    assert g.solids_intersect_prism(pts[None], sq, "pyramid")[0]
    assert not g.solids_intersect_prism(pts[None], far, "pyramid")[0]
    assert exact_intersects(pts, sq.vertices, 0, 1) and not exact_intersects(
        pts, far.vertices, 0, 1)


# ---------------------------------------------------------------- randomized vs the oracle
@st.composite
def star_polygons(draw: st.DrawFn) -> Polygon:
    n = draw(st.integers(3, 9))
    cx = draw(st.floats(-20, 20))
    cy = draw(st.floats(-20, 20))
    gaps = draw(st.lists(st.floats(0.6, 1.0), min_size=n, max_size=n))  # each gap < pi
    radii = draw(st.lists(st.floats(0.3, 6.0), min_size=n, max_size=n))
    total = sum(gaps)
    ang, verts = draw(st.floats(0, 2 * math.pi)), []
    for gap, r in zip(gaps, radii, strict=True):
        ang += 2 * math.pi * gap / total
        verts.append((cx + r * math.cos(ang), cy + r * math.sin(ang)))
    z = draw(st.floats(-3, 3))
    h = draw(st.sampled_from([0.0, 0.5, 2.0, 6.0, 6.0]))
    return Polygon(tuple(verts), z, h).validate()


@st.composite
def solids(draw: st.DrawFn, near: Polygon) -> tuple[str, np.ndarray]:
    kind = draw(st.sampled_from(["box", "pyramid"]))
    q = np.array(draw(st.lists(st.floats(-1, 1), min_size=4, max_size=4)))
    if np.linalg.norm(q) < 1e-3:
        q = np.array([0.0, 0.0, 0.0, 1.0])
    t = np.eye(4)
    t[:3, :3] = quat_to_matrix(q)
    small = draw(st.booleans())  # a small solid placed inside the polygon, or anywhere near
    if small:
        tris = g.triangulate(near.vertices)
        tri = tris[draw(st.integers(0, len(tris) - 1))]
        w = np.array(draw(st.lists(st.floats(0.05, 1.0), min_size=3, max_size=3)))
        at = (w / w.sum()) @ tri
        t[:3, 3] = [at[0], at[1], near.z + near.height * draw(st.floats(0, 1))]
        scale = draw(st.sampled_from([0.01, 0.1, 0.4]))
    else:
        centre = np.asarray(near.vertices).mean(axis=0)
        t[:3, 3] = [
            centre[0] + draw(st.floats(-6, 6)),
            centre[1] + draw(st.floats(-6, 6)),
            near.z + draw(st.floats(-4, 6)),
        ]
        scale = 1.0
    if kind == "box":
        lo = [scale * v for v in draw(st.lists(st.floats(-3, 0), min_size=3, max_size=3))]
        size = draw(st.lists(st.sampled_from([0.0, 0.3, 1.0, 2.5, 5.0]), min_size=3,
                             max_size=3))
        pts = g.box_corners([*lo, *(a + scale * s for a, s in zip(lo, size, strict=True))])
    else:
        pts = g.view_pyramid(K, draw(st.integers(16, 640)), draw(st.integers(16, 480)),
                             scale * draw(st.floats(0.5, 8)))
    return kind, g.apply(t, pts)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_intersects_and_inside_match_the_exact_oracle(data: st.DataObject) -> None:
    pg = data.draw(star_polygons())
    kind, pts = data.draw(solids(pg))
    fast = bool(g.solids_intersect_prism(pts[None], pg, kind)[0])
    generic = g.convex_intersects_prism(pts, pg)
    ans, stable = robust_intersects(pts.tolist(), pg.vertices, pg.z, pg.height)
    event(f"intersects={ans} stable={stable}")
    if stable:
        assert fast == ans and generic == ans
    inside_fast = bool(g.solids_inside_prism(pts[None], pg, kind)[0])
    inside_generic = g.convex_inside_prism(pts, pg)
    ians, istable = robust_inside(pts.tolist(), pg.vertices, pg.z, pg.height)
    event(f"inside={ians} stable={istable}")
    if istable:
        assert inside_fast == ians and inside_generic == ians
    if inside_fast:
        assert fast


@settings(max_examples=60, deadline=None)
@given(pg=star_polygons(), data=st.data())
def test_batched_tests_equal_one_by_one(pg: Polygon, data: st.DataObject) -> None:
    shapes = [data.draw(solids(pg)) for _ in range(6)]
    for kind in ("box", "pyramid"):
        pts = [p for k, p in shapes if k == kind]
        if not pts:
            continue
        arr = np.stack(pts)
        assert g.solids_intersect_prism(arr, pg, kind).tolist() == [
            g.convex_intersects_prism(p, pg) for p in pts
        ]
        assert g.solids_inside_prism(arr, pg, kind).tolist() == [
            bool(g.solids_inside_prism(p[None], pg, kind)[0]) for p in pts
        ]


@settings(max_examples=100, deadline=None)
@given(pg=star_polygons(), pts=st.lists(st.tuples(st.floats(-30, 30), st.floats(-30, 30)),
                                        min_size=1, max_size=20))
def test_points_in_polygon_matches_exact(pg: Polygon, pts: list[tuple[float, float]]) -> None:
    exact = [exact_pip(p, pg.vertices) for p in pts]
    assert g.points_in_polygon(np.asarray(pts), np.asarray(pg.vertices)).tolist() == exact


def test_chunked_evaluation_equals_one_pass(monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(7)
    u = poly(U_SHAPE, 0.0, 1.0)
    lo = rng.uniform(-1, 4, size=(3000, 3))
    boxes = g.boxes_corners(np.hstack([lo, lo + rng.uniform(0, 1.5, size=(3000, 3))]))
    one = g.solids_intersect_prism(boxes, u, "box"), g.solids_inside_prism(boxes, u, "box")
    pts = rng.uniform(-1, 5, size=(5000, 2))
    pip = g.points_in_polygon(pts, np.asarray(U_SHAPE))
    monkeypatch.setattr(g, "_WORK", 512)
    assert np.array_equal(g.solids_intersect_prism(boxes, u, "box"), one[0])
    assert np.array_equal(g.solids_inside_prism(boxes, u, "box"), one[1])
    assert np.array_equal(g.points_in_polygon(pts, np.asarray(U_SHAPE)), pip)
    assert one[0].any() and not one[0].all() and one[1].any()
