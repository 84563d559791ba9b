"""An independent exact oracle for the solid-vs-prism tests (rational arithmetic).

Written apart from ``server.geometry`` on purpose and by other means: every float is turned
into an exact :class:`fractions.Fraction`, the solid is clipped to the prism's z slab, the
result is projected to xy, and the 2-D convex hull is compared with the polygon by
point-in-polygon and segment intersection. Containment checks the 2-D hull's boundary
segments piece by piece. No separating axes, no triangulation.

``robust_*`` also report whether the answer is stable under tiny translations of the solid;
near-touching cases whose float evaluation may legitimately differ are reported unstable.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from fractions import Fraction as F

Pt2 = tuple[F, F]


def _f2(p: Sequence[float]) -> Pt2:
    return F(p[0]), F(p[1])


def orient(a: Pt2, b: Pt2, c: Pt2) -> F:
    return (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])


def on_segment(a: Pt2, b: Pt2, p: Pt2) -> bool:
    return (
        orient(a, b, p) == 0
        and min(a[0], b[0]) <= p[0] <= max(a[0], b[0])
        and min(a[1], b[1]) <= p[1] <= max(a[1], b[1])
    )


def segments_meet(p1: Pt2, p2: Pt2, q1: Pt2, q2: Pt2) -> bool:
    d1, d2 = orient(p1, p2, q1), orient(p1, p2, q2)
    d3, d4 = orient(q1, q2, p1), orient(q1, q2, p2)
    if ((d1 > 0 and d2 < 0) or (d1 < 0 and d2 > 0)) and (
        (d3 > 0 and d4 < 0) or (d3 < 0 and d4 > 0)
    ):
        return True
    return (
        on_segment(p1, p2, q1) or on_segment(p1, p2, q2)
        or on_segment(q1, q2, p1) or on_segment(q1, q2, p2)
    )  # fmt: skip


def proper_cross(p1: Pt2, p2: Pt2, q1: Pt2, q2: Pt2) -> bool:
    d1, d2 = orient(p1, p2, q1), orient(p1, p2, q2)
    d3, d4 = orient(q1, q2, p1), orient(q1, q2, p2)
    return d1 * d2 < 0 and d3 * d4 < 0


def point_in_polygon(p: Pt2, poly: list[Pt2]) -> bool:
    """Boundary inclusive, exact."""
    n = len(poly)
    inside = False
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        if on_segment(a, b, p):
            return True
        if (a[1] > p[1]) != (b[1] > p[1]):
            x = a[0] + (p[1] - a[1]) * (b[0] - a[0]) / (b[1] - a[1])
            if p[0] < x:
                inside = not inside
    return inside


def exact_pip(p: Sequence[float], poly: Sequence[Sequence[float]]) -> bool:
    """Boundary-inclusive point-in-polygon of float inputs, evaluated exactly."""
    return point_in_polygon(_f2(p), [_f2(v) for v in poly])


def hull2d(points: list[Pt2]) -> list[Pt2]:
    """Convex hull (counter-clockwise, no collinear points); 1 or 2 points when degenerate."""
    pts = sorted(set(points))
    if len(pts) <= 2:
        return pts

    def half(seq: list[Pt2]) -> list[Pt2]:
        out: list[Pt2] = []
        for p in seq:
            while len(out) >= 2 and orient(out[-2], out[-1], p) <= 0:
                out.pop()
            out.append(p)
        return out

    lower, upper = half(pts), half(pts[::-1])
    hull = lower[:-1] + upper[:-1]
    return hull if len(hull) >= 1 else pts[:1]


def _slab_xy(points: Sequence[Sequence[float]], z0: F, z1: F) -> list[Pt2]:
    """xy of the vertices of conv(points) clipped to z0 <= z <= z1 (a superset, exact)."""
    pts = [(F(p[0]), F(p[1]), F(p[2])) for p in points]
    out: list[Pt2] = [(x, y) for x, y, z in pts if z0 <= z <= z1]
    for i in range(len(pts)):
        for j in range(i + 1, len(pts)):
            a, b = pts[i], pts[j]
            for zc in {z0, z1}:
                if (a[2] - zc) * (b[2] - zc) < 0:
                    t = (zc - a[2]) / (b[2] - a[2])
                    out.append((a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])))
    return out


def _slab(z: float, height: float) -> tuple[F, F]:
    # The prism's top is the float sum z + height, exactly as a query states it.
    return F(z), F(float(z) + float(height))


def exact_intersects(points: Sequence[Sequence[float]], poly: Sequence[Sequence[float]],
                     z: float, height: float) -> bool:
    z0, z1 = _slab(z, height)
    s = _slab_xy(points, z0, z1)
    if not s:
        return False
    h = hull2d(s)
    pg = [_f2(v) for v in poly]
    if any(point_in_polygon(v, pg) for v in h):
        return True
    if len(h) >= 3 and any(point_in_polygon(v, h) for v in pg):
        return True
    hedges = [(h[i], h[(i + 1) % len(h)]) for i in range(len(h))] if len(h) >= 2 else []
    n = len(pg)
    return any(segments_meet(a, b, pg[i], pg[(i + 1) % n]) for a, b in hedges for i in range(n))


def _segment_in_polygon(a: Pt2, b: Pt2, pg: list[Pt2]) -> bool:
    if not (point_in_polygon(a, pg) and point_in_polygon(b, pg)):
        return False
    n = len(pg)
    d = (b[0] - a[0], b[1] - a[1])
    dd = d[0] * d[0] + d[1] * d[1]
    if dd == 0:
        return True
    ts = {F(0), F(1)}
    for i in range(n):
        q1, q2 = pg[i], pg[(i + 1) % n]
        if proper_cross(a, b, q1, q2):
            return False
        for q in (q1, q2):
            if on_segment(a, b, q):
                ts.add(((q[0] - a[0]) * d[0] + (q[1] - a[1]) * d[1]) / dd)
    tt = sorted(ts)
    for t0, t1 in itertools.pairwise(tt):
        t = (t0 + t1) / 2
        if not point_in_polygon((a[0] + t * d[0], a[1] + t * d[1]), pg):
            return False
    return True


def exact_inside(points: Sequence[Sequence[float]], poly: Sequence[Sequence[float]],
                 z: float, height: float) -> bool:
    z0, z1 = _slab(z, height)
    if not all(z0 <= F(p[2]) <= z1 for p in points):
        return False
    h = hull2d([_f2(p) for p in points])
    pg = [_f2(v) for v in poly]
    if len(h) == 1:
        return point_in_polygon(h[0], pg)
    edges = [(h[0], h[1])] if len(h) == 2 else [(h[i], h[(i + 1) % len(h)])
                                                 for i in range(len(h))]
    return all(_segment_in_polygon(a, b, pg) for a, b in edges)


def exact_point_in_prism(p: Sequence[float], poly: Sequence[Sequence[float]], z: float,
                         height: float) -> bool:
    z0, z1 = _slab(z, height)
    return z0 <= F(p[2]) <= z1 and point_in_polygon(_f2(p), [_f2(v) for v in poly])


def _shifted(points: Sequence[Sequence[float]], delta: float) -> list[list[list[float]]]:
    out = []
    for k in range(3):
        for sgn in (-1.0, 1.0):
            q = [list(map(float, p)) for p in points]
            for p in q:
                p[k] += sgn * delta
            out.append(q)
    return out


def _delta(points: Sequence[Sequence[float]], poly: Sequence[Sequence[float]]) -> float:
    scale = max([abs(float(c)) for p in points for c in p] + [abs(float(c)) for v in poly
                                                               for c in v] + [1.0])
    return 1e-7 * scale


def robust_intersects(points: Sequence[Sequence[float]], poly: Sequence[Sequence[float]],
                      z: float, height: float) -> tuple[bool, bool]:
    """(exact answer, stable under translations of the solid by a tiny delta)."""
    ans = exact_intersects(points, poly, z, height)
    d = _delta(points, poly)
    stable = all(exact_intersects(q, poly, z, height) == ans for q in _shifted(points, d))
    return ans, stable


def robust_inside(points: Sequence[Sequence[float]], poly: Sequence[Sequence[float]],
                  z: float, height: float) -> tuple[bool, bool]:
    ans = exact_inside(points, poly, z, height)
    d = _delta(points, poly)
    stable = all(exact_inside(q, poly, z, height) == ans for q in _shifted(points, d))
    return ans, stable


def robust_point_in_prism(p: Sequence[float], poly: Sequence[Sequence[float]], z: float,
                          height: float) -> tuple[bool, bool]:
    ans = exact_point_in_prism(p, poly, z, height)
    d = _delta([p], poly)
    stable = all(exact_point_in_prism(q[0], poly, z, height) == ans for q in _shifted([p], d))
    return ans, stable
