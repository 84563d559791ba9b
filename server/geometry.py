"""Pure geometry: extents, polygon checks, and the exact solid-vs-prism tests.

Conventions
-----------
* A transform ``T`` is a 4x4 homogeneous matrix mapping points of the source frame into the
  target frame: ``p_target = T @ [p_source, 1]``.
* An image's extent is its view pyramid in the camera's optical frame (x right, y down,
  z forward): point 0 is the apex (the camera origin), points 1..4 are the far corners for the
  pixel corners ``(0, 0), (w, 0), (w, h), (0, h)`` at depth ``distance`` along the optical
  axis (``corner = distance * K^-1 [u, v, 1]``), in that cyclic order.
* A point cloud's extent is its bounding box ``(min x, min y, min z, max x, max y, max z)``
  as 8 corners; corner ``i`` takes the max of axis ``k`` when bit ``k`` of ``i`` is set.
* A query prism is a simple polygon ``P`` in the xy plane extruded from ``z`` to ``z + h``
  (``h >= 0``); all sets are closed, so touching counts as intersecting.

Exact rules (up to floating point rounding)
-------------------------------------------
*Intersects*: ``P`` is triangulated by ear clipping (after dropping collinear vertices), so
the prism is the union of the convex triangular prisms ``T_k x [z, z+h]``. The convex hull
``C`` of the extent's points intersects the prism iff it intersects one of them, and two convex
polytopes are disjoint iff a separating axis exists among: the face normals of ``C``, the face
normals of the triangular prism (``z`` and the three side normals) and the cross products of
an edge direction of ``C`` with an edge direction of the prism (the three triangle edges and
``z``). This candidate set is complete also for flat solids (zero-height prism, flat boxes):
the in-plane normals ``z x e`` are among the cross products. Separation must be strict, so a
shared boundary point means "intersects".

*Fully inside*: ``C`` lies in ``P x [z, z+h]`` iff every point's z is in ``[z, z+h]`` and the
xy projection ``H`` of ``C`` lies in ``P``. Because ``P`` is simply connected, ``H`` (convex)
lies in ``P`` iff its boundary does, and the boundary of ``H`` is covered by the projected
edges of ``C``; every projected edge lies in ``H``. So the rule is: all z in range and every
projected edge of ``C`` lies in ``P``. Checking the vertices alone is NOT enough for a
non-convex ``P`` (an edge may cut across a notch). An edge with both end points in ``P`` lies
in ``P`` iff it does not cross the boundary of ``P`` properly and, where it only touches the
boundary (through a vertex of ``P`` or along an edge), every piece between consecutive contact
points has its midpoint in ``P``.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

MAX_POLYGON_VERTICES = 256  # validation is O(n^2), ear clipping O(n^2) numpy steps

# Index pairs of the extent topologies (see module docstring).
BOX_EDGES: tuple[tuple[int, int], ...] = tuple(
    (i, i | (1 << k)) for i in range(8) for k in range(3) if not i & (1 << k)
)
PYRAMID_EDGES: tuple[tuple[int, int], ...] = (
    (0, 1), (0, 2), (0, 3), (0, 4), (1, 2), (2, 3), (3, 4), (4, 1),
)  # fmt: skip


# ---------------------------------------------------------------- extents and transforms
def view_pyramid(k: Sequence[float] | np.ndarray, width: float, height: float,
                 distance: float) -> np.ndarray:
    """(5, 3): apex and the four far corners of a camera's view pyramid, optical frame."""
    km = np.asarray(k, dtype=np.float64).reshape(3, 3)
    pix = np.array(
        [[0.0, 0.0, 1.0], [width, 0.0, 1.0], [width, height, 1.0], [0.0, height, 1.0]]
    )
    rays = np.linalg.solve(km, pix.T).T  # K^-1 [u, v, 1]
    rays = rays / rays[:, 2:3]  # depth 1
    return np.vstack([np.zeros(3), rays * float(distance)])


def view_pyramids(ks: np.ndarray, widths: np.ndarray, heights: np.ndarray,
                  distances: np.ndarray) -> np.ndarray:
    """Batched :func:`view_pyramid`: ks (N, 9) -> (N, 5, 3)."""
    km = np.asarray(ks, dtype=np.float64).reshape(-1, 3, 3)
    n = km.shape[0]
    w = np.asarray(widths, dtype=np.float64)
    h = np.asarray(heights, dtype=np.float64)
    pix = np.zeros((n, 3, 4))
    pix[:, 0, 1] = w
    pix[:, 0, 2] = w
    pix[:, 1, 2] = h
    pix[:, 1, 3] = h
    pix[:, 2, :] = 1.0
    rays = np.linalg.solve(km, pix).transpose(0, 2, 1)  # (N, 4, 3)
    rays = rays / rays[:, :, 2:3]
    out = np.zeros((n, 5, 3))
    out[:, 1:, :] = rays * np.asarray(distances, dtype=np.float64)[:, None, None]
    return out


def box_corners(bbox6: Sequence[float] | np.ndarray) -> np.ndarray:
    """(8, 3) corners of an axis-aligned box ``(min x, min y, min z, max x, max y, max z)``."""
    return boxes_corners(np.asarray(bbox6, dtype=np.float64).reshape(1, 6))[0]


def boxes_corners(bboxes: np.ndarray) -> np.ndarray:
    """Batched :func:`box_corners`: (N, 6) -> (N, 8, 3)."""
    b = np.asarray(bboxes, dtype=np.float64)
    out = np.empty((b.shape[0], 8, 3))
    for i in range(8):
        for k in range(3):
            out[:, i, k] = b[:, 3 + k] if i & (1 << k) else b[:, k]
    return out


def apply(t: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Apply 4x4 transform(s) to points: (4,4)@(P,3) -> (P,3); (N,4,4)@(N,P,3) -> (N,P,3)."""
    t = np.asarray(t, dtype=np.float64)
    p = np.asarray(pts, dtype=np.float64)
    if t.ndim == 2:
        return p @ t[:3, :3].T + t[:3, 3]
    return np.einsum("nij,npj->npi", t[:, :3, :3], p) + t[:, None, :3, 3]


# ---------------------------------------------------------------- 2-D polygon helpers
def _cross2(ax: np.ndarray, ay: np.ndarray, bx: np.ndarray, by: np.ndarray) -> np.ndarray:
    return ax * by - ay * bx


def _next(a: np.ndarray) -> np.ndarray:
    """``np.roll(a, -1, axis=0)`` (the same array, without roll's general-case overhead)."""
    return np.concatenate((a[1:], a[:1]))


def signed_area(vertices: np.ndarray) -> float:
    v = np.asarray(vertices, dtype=np.float64)
    x, y = v[:, 0], v[:, 1]
    return float(0.5 * np.sum(x * _next(y) - _next(x) * y))


def _orient(ax: Any, ay: Any, bx: Any, by: Any, cx: Any, cy: Any) -> Any:
    """Sign of the turn a -> b -> c (+1 left, -1 right, 0 collinear), broadcasting."""
    return np.sign((bx - ax) * (cy - ay) - (by - ay) * (cx - ax))


def _on_segment(ax: Any, ay: Any, bx: Any, by: Any, px: Any, py: Any) -> Any:
    """Given collinearity, whether p lies within the closed segment a-b."""
    return (
        (np.minimum(ax, bx) <= px) & (px <= np.maximum(ax, bx))
        & (np.minimum(ay, by) <= py) & (py <= np.maximum(ay, by))
    )  # fmt: skip


def segments_intersect(p1: np.ndarray, p2: np.ndarray, q1: np.ndarray,
                       q2: np.ndarray) -> np.ndarray:
    """Closed segments p1-p2 and q1-q2 share a point (broadcasting over leading axes)."""
    o1 = _orient(p1[..., 0], p1[..., 1], p2[..., 0], p2[..., 1], q1[..., 0], q1[..., 1])
    o2 = _orient(p1[..., 0], p1[..., 1], p2[..., 0], p2[..., 1], q2[..., 0], q2[..., 1])
    o3 = _orient(q1[..., 0], q1[..., 1], q2[..., 0], q2[..., 1], p1[..., 0], p1[..., 1])
    o4 = _orient(q1[..., 0], q1[..., 1], q2[..., 0], q2[..., 1], p2[..., 0], p2[..., 1])
    proper = (o1 * o2 < 0) & (o3 * o4 < 0)
    touch = (
        ((o1 == 0) & _on_segment(p1[..., 0], p1[..., 1], p2[..., 0], p2[..., 1],
                                 q1[..., 0], q1[..., 1]))
        | ((o2 == 0) & _on_segment(p1[..., 0], p1[..., 1], p2[..., 0], p2[..., 1],
                                   q2[..., 0], q2[..., 1]))
        | ((o3 == 0) & _on_segment(q1[..., 0], q1[..., 1], q2[..., 0], q2[..., 1],
                                   p1[..., 0], p1[..., 1]))
        | ((o4 == 0) & _on_segment(q1[..., 0], q1[..., 1], q2[..., 0], q2[..., 1],
                                   p2[..., 0], p2[..., 1]))
    )
    return np.asarray(proper | touch)


def polygon_problem(vertices: Sequence[Sequence[float]] | np.ndarray) -> str | None:
    """Why ``vertices`` is not a simple polygon, or None when it is.

    Simple means: at least 3 vertices, finite coordinates, no zero-length edge, non-zero
    area, no two non-adjacent edges share a point, adjacent edges share only their vertex.
    """
    v = np.asarray(vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 2:
        return "polygon vertices must be (x, y) pairs"
    n = v.shape[0]
    if n < 3:
        return f"polygon needs at least 3 vertices, got {n}"
    if n > MAX_POLYGON_VERTICES:
        return f"polygon has {n} vertices, at most {MAX_POLYGON_VERTICES} are allowed"
    if not np.all(np.isfinite(v)):
        return "polygon coordinates must be finite"
    a = v
    b = _next(v)
    if np.any(np.all(a == b, axis=1)):
        i = int(np.flatnonzero(np.all(a == b, axis=1))[0])
        return f"polygon repeats vertex {i} ({a[i, 0]}, {a[i, 1]})"
    # Adjacent edges a_i->b_i and b_i->b_{i+1}: only the shared vertex may be common.
    c = _next(b)
    col = _orient(a[:, 0], a[:, 1], b[:, 0], b[:, 1], c[:, 0], c[:, 1]) == 0
    back = np.sum((b - a) * (c - b), axis=1) < 0
    if np.any(col & back):
        i = int(np.flatnonzero(col & back)[0])
        return f"polygon is self-intersecting (edges {i} and {(i + 1) % n} overlap)"
    if n > 3:
        ii, jj = np.triu_indices(n, k=2)
        keep = ~((ii == 0) & (jj == n - 1))
        ii, jj = ii[keep], jj[keep]
        hit = segments_intersect(a[ii], b[ii], a[jj], b[jj])
        if np.any(hit):
            k = int(np.flatnonzero(hit)[0])
            return f"polygon is self-intersecting (edges {ii[k]} and {jj[k]} meet)"
    if signed_area(v) == 0.0:
        return "polygon has zero area"
    return None


_WORK = 1 << 21  # elements per vectorized step (bounds temporary memory)


def points_in_polygon(pts: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Boundary-inclusive point-in-polygon for pts (..., 2) against a simple polygon (n, 2)."""
    p = np.asarray(pts, dtype=np.float64)
    shape = p.shape[:-1]
    p = p.reshape(-1, 2)
    a = np.asarray(poly, dtype=np.float64)
    step = max(1, _WORK // a.shape[0])
    if p.shape[0] <= step:
        return _pip(p, a).reshape(shape)
    out = np.concatenate([_pip(p[i:i + step], a) for i in range(0, p.shape[0], step)])
    return out.reshape(shape)


def _pip(p: np.ndarray, a: np.ndarray) -> np.ndarray:
    px, py = p[:, 0:1], p[:, 1:2]
    b = _next(a)
    ax, ay, bx, by = a[:, 0], a[:, 1], b[:, 0], b[:, 1]
    # crossing number (half-open rule on y)
    cond = (ay > py) != (by > py)
    with np.errstate(divide="ignore", invalid="ignore"):
        xint = ax + (py - ay) * (bx - ax) / (by - ay)
    crosses = cond & (px < xint)
    inside = (np.count_nonzero(crosses, axis=1) % 2) == 1
    col = _orient(ax, ay, bx, by, px, py) == 0  # (N, n); rarely any True
    rows, edges = np.nonzero(col)
    if rows.size:  # on the boundary: collinear with an edge and within it
        on = _on_segment(ax[edges], ay[edges], bx[edges], by[edges], px[rows, 0], py[rows, 0])
        inside[rows[on]] = True
    return np.asarray(inside)


def _turn(ax: float, ay: float, bx: float, by: float, cx: float, cy: float) -> int:
    """:func:`_orient` of Python floats (the same arithmetic: IEEE doubles, no fused ops)."""
    d = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)
    return (d > 0) - (d < 0)


@functools.lru_cache(maxsize=1024)
def _triangulate_cached(vertices: tuple[tuple[float, float], ...]) -> np.ndarray:
    # plain Python floats: a polygon has few vertices, numpy calls would cost far more
    v = np.asarray(vertices, dtype=np.float64)
    if signed_area(v) < 0:
        v = v[::-1]
    pts = [(float(x), float(y)) for x, y in v.tolist()]
    idx = list(range(len(pts)))
    # drop collinear vertices (they split an edge in two; the region is unchanged)
    changed = True
    while changed and len(idx) > 3:
        changed = False
        for k in range(len(idx)):
            i0, i1, i2 = idx[k - 1], idx[k], idx[(k + 1) % len(idx)]
            if _turn(*pts[i0], *pts[i1], *pts[i2]) == 0:
                del idx[k]
                changed = True
                break
    tris: list[tuple[int, int, int]] = []
    while len(idx) > 3:
        m = len(idx)
        found = False
        for k in range(m):
            i0, i1, i2 = idx[k - 1], idx[k], idx[(k + 1) % m]
            (x0, y0), (x1, y1), (x2, y2) = pts[i0], pts[i1], pts[i2]
            if _turn(x0, y0, x1, y1, x2, y2) <= 0:  # not a convex corner
                continue
            blocked = False
            for j in idx:
                if j in (i0, i1, i2):
                    continue
                ox, oy = pts[j]
                if (_turn(x0, y0, x1, y1, ox, oy) >= 0 and _turn(x1, y1, x2, y2, ox, oy) >= 0
                        and _turn(x2, y2, x0, y0, ox, oy) >= 0):
                    blocked = True
                    break
            if not blocked:
                tris.append((i0, i1, i2))
                del idx[k]
                found = True
                break
        if not found:
            raise ValueError(f"polygon could not be triangulated ({m} vertices left)")
    tris.append((idx[0], idx[1], idx[2]))
    return np.asarray([[pts[i] for i in t] for t in tris], dtype=np.float64)  # (T, 3, 2)


def triangulate(vertices: Sequence[Sequence[float]] | np.ndarray) -> np.ndarray:
    """Ear-clipping triangulation of a simple polygon: (T, 3, 2), counter-clockwise triangles.

    The union of the triangles is the polygon (collinear vertices are dropped first). Raises
    ValueError when no ear can be found (only for nearly degenerate input).
    """
    key = tuple((float(x), float(y)) for x, y in np.asarray(vertices, dtype=np.float64))
    return _triangulate_cached(key)


# ---------------------------------------------------------------- prisms
_ZHAT = np.array([0.0, 0.0, 1.0])

class PolygonLike(Protocol):
    @property
    def vertices(self) -> tuple[tuple[float, float], ...]: ...
    @property
    def z(self) -> float: ...
    @property
    def height(self) -> float: ...


@dataclass(frozen=True, slots=True)
class Prism:
    """A validated query prism prepared for the exact tests (counter-clockwise polygon)."""

    polygon: np.ndarray  # (n, 2)
    z0: float
    z1: float
    triangles: np.ndarray  # (T, 3, 2)
    xy_min: np.ndarray  # (2,)
    xy_max: np.ndarray  # (2,)
    # per triangle prism (triangle x [z0, z1]), for the separating-axis stage of
    # solids_intersect_prism: xy bounds, own face normals / edges / vertices, and the
    # vertices' extent along those normals
    tri_lo: np.ndarray  # (T, 2)
    tri_hi: np.ndarray  # (T, 2)
    tri_normals: np.ndarray  # (T, 4, 3): z, then the three side normals
    tri_edges: np.ndarray  # (T, 4, 3): the three xy edges, then z
    tri_verts: np.ndarray  # (T, 6, 3)
    tri_pb_min: np.ndarray  # (T, 4)
    tri_pb_max: np.ndarray  # (T, 4)
    samples: np.ndarray  # (Q, 3): vertices and triangle centres at the bottom, middle, top

    @property
    def bounds(self) -> tuple[float, float, float, float, float, float]:
        """Axis-aligned box (min x, min y, min z, max x, max y, max z)."""
        return (float(self.xy_min[0]), float(self.xy_min[1]), self.z0,
                float(self.xy_max[0]), float(self.xy_max[1]), self.z1)


@functools.lru_cache(maxsize=1024)
def _prism_cached(vertices: tuple[tuple[float, float], ...], z: float, height: float) -> Prism:
    v = np.asarray(vertices, dtype=np.float64)
    if signed_area(v) < 0:
        v = v[::-1].copy()
    z1 = z + height
    tris = triangulate(vertices)
    t = tris.shape[0]
    lo, hi = tris.min(axis=1), tris.max(axis=1)
    te = np.zeros((t, 3, 3))
    te[:, :, :2] = tris[:, [1, 2, 0]] - tris  # each triangle's edges
    side = np.zeros((t, 3, 3))
    side[:, :, 0], side[:, :, 1] = te[:, :, 1], -te[:, :, 0]
    zhat = np.broadcast_to(_ZHAT, (t, 1, 3))
    edges = np.concatenate([te, zhat], axis=1)
    normals = np.concatenate([zhat, side], axis=1)
    verts = np.zeros((t, 6, 3))
    verts[:, :3, :2], verts[:, 3:, :2] = tris, tris
    verts[:, :3, 2], verts[:, 3:, 2] = z, z1
    pb = np.matmul(verts, normals.transpose(0, 2, 1))  # (T, 6, 4)
    pb_min, pb_max = pb.min(axis=1), pb.max(axis=1)
    xy = np.vstack([v, tris.mean(axis=1)])
    zs = np.array([z, 0.5 * (z + z1), z1])
    grid = np.empty((xy.shape[0], zs.size, 3))
    grid[:, :, :2] = xy[:, None, :]
    grid[:, :, 2] = zs
    samples = grid.reshape(-1, 3)  # each xy at the three heights
    return Prism(v, z, z1, tris, v.min(axis=0), v.max(axis=0), lo, hi, normals, edges,
                 verts, pb_min, pb_max, samples)


def prism_of(polygon: PolygonLike | Prism) -> Prism:
    """The prepared :class:`Prism` of a (validated) polygon with ``vertices``, ``z``, ``height``."""
    if isinstance(polygon, Prism):
        return polygon
    key = tuple((float(x), float(y)) for x, y in polygon.vertices)
    return _prism_cached(key, float(polygon.z), float(polygon.height))


# ---------------------------------------------------------------- solids: axes
def _cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``np.cross`` of 3-vectors along the last axis (broadcasting), with the same products
    and differences, without its axis shuffling (which costs more for small arrays)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    np.subtract(a1 * b2, a2 * b1, out=out[..., 0])
    np.subtract(a2 * b0, a0 * b2, out=out[..., 1])
    np.subtract(a0 * b1, a1 * b0, out=out[..., 2])
    return out


def _solid_features(points: np.ndarray, kind: str | None) -> tuple[np.ndarray, np.ndarray]:
    """Edge directions (M, Ea, 3) and face normals (M, Fa, 3) of the solids' hulls.

    ``kind`` "box" / "pyramid" use the known topology; None uses every point pair as an edge
    and every triple's normal as a face normal (a superset, exact for any point set).
    """
    p = points
    if kind == "box":
        e = np.stack([p[:, 1] - p[:, 0], p[:, 2] - p[:, 0], p[:, 4] - p[:, 0]], axis=1)
        f = _cross3(e[:, [1, 2, 0]], e[:, [2, 0, 1]])
        return e, f
    if kind == "pyramid":
        ii = np.array([a for a, _ in PYRAMID_EDGES])
        jj = np.array([b for _, b in PYRAMID_EDGES])
        e = p[:, jj] - p[:, ii]
        apex_edges = p[:, 1:5] - p[:, 0:1]
        sides = _cross3(apex_edges, apex_edges[:, [1, 2, 3, 0]])
        base = _cross3(p[:, 2] - p[:, 1], p[:, 4] - p[:, 1])[:, None]
        return e, np.concatenate([sides, base], axis=1)
    n = p.shape[1]
    ii, jj = np.triu_indices(n, k=1)
    e = p[:, jj] - p[:, ii]
    trip = np.array([(a, b, c) for a in range(n) for b in range(a + 1, n)
                     for c in range(b + 1, n)], dtype=np.int64).reshape(-1, 3)
    if trip.size == 0:
        return e, np.zeros((p.shape[0], 0, 3))
    f = np.cross(p[:, trip[:, 1]] - p[:, trip[:, 0]], p[:, trip[:, 2]] - p[:, trip[:, 0]])
    return e, f


def _prism_samples_inside(p: np.ndarray, normals: np.ndarray, pr: Prism) -> np.ndarray:
    """(M,) bool: some sample point of the prism lies in the solid (a sound quick accept).

    A full-dimensional convex polytope is the intersection of the supporting half-spaces of
    its facet normals (both orientations are supporting, so the sign does not matter).
    Solids with a zero normal (flat or degenerate) are never accepted here.
    """
    q = pr.samples  # (Q, 3)
    nn = np.linalg.norm(normals, axis=2)  # (M, F)
    scale = np.max(np.abs(p), axis=(1, 2)) + 1.0
    full = np.all(nn > 1e-9 * scale[:, None] ** 2, axis=1)
    nt = normals.transpose(0, 2, 1)
    lo, hi = _solid_bounds(np.matmul(p, nt))  # (M, F): the solid's extent along each normal
    proj = np.matmul(q[None, :, :], nt)  # (M, Q, F)
    # a sample is inside when it lies within the extent along every normal (one normal at
    # a time: a reduction along the short last axis is slow)
    inside = (proj[:, :, 0] <= hi[:, None, 0]) & (proj[:, :, 0] >= lo[:, None, 0])
    for f in range(1, proj.shape[2]):
        inside &= (proj[:, :, f] <= hi[:, None, f]) & (proj[:, :, f] >= lo[:, None, f])
    return np.asarray(full & np.any(inside, axis=1))


def _chunked(fn: Any, points: np.ndarray, prism: PolygonLike | Prism,
             kind: str | None) -> np.ndarray:
    pr = prism_of(prism)
    p = np.asarray(points, dtype=np.float64)
    per = p.shape[1] * (8 * pr.polygon.shape[0] + 64)
    step = max(64, _WORK // per)
    if p.shape[0] <= step:
        return np.asarray(fn(p, pr, kind))
    return np.concatenate([fn(p[i:i + step], pr, kind) for i in range(0, p.shape[0], step)])


def solids_intersect_prism(points: np.ndarray, prism: PolygonLike | Prism,
                           kind: str | None = None) -> np.ndarray:
    """(M,) bool: the convex hull of each ``points[m]`` (M, P, 3) meets the closed prism.

    ``kind`` "box" / "pyramid" selects the known topology of those extents (faster); None
    works for any point set.
    """
    return _chunked(_intersect, points, prism, kind)


def _solid_bounds(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(M, 3) minimum and maximum of the points (M, P, 3) of each solid (element-wise over
    the few points: a reduction along the short axis is several times slower)."""
    lo = hi = p[:, 0]
    for k in range(1, p.shape[1]):
        lo, hi = np.minimum(lo, p[:, k]), np.maximum(hi, p[:, k])
    return lo, hi


def _intersect(p: np.ndarray, pr: Prism, kind: str | None) -> np.ndarray:
    m = p.shape[0]
    result = np.zeros(m, dtype=bool)
    if m == 0:
        return result
    lo, hi = _solid_bounds(p)
    zok = (lo[:, 2] <= pr.z1) & (hi[:, 2] >= pr.z0)
    zok &= (lo[:, 0] <= pr.xy_max[0]) & (lo[:, 1] <= pr.xy_max[1])
    zok &= (hi[:, 0] >= pr.xy_min[0]) & (hi[:, 1] >= pr.xy_min[1])
    # quick accept: a vertex of the solid inside the prism
    cand = np.flatnonzero(zok)
    if cand.size == 0:
        return result
    result[cand] = np.any(points_in_prism(p[cand].reshape(-1, 3), pr).reshape(
        cand.size, -1), axis=1)
    rest = np.flatnonzero(zok & ~result)  # the undecided solids; features of those only
    if rest.size == 0:
        return result
    pr_ = p[rest]
    edges, normals = _solid_features(pr_, kind)
    # quick accept: a sample point of the prism inside a (full-dimensional) solid
    inside = _prism_samples_inside(pr_, normals, pr)
    result[rest[inside]] = True
    keep = np.flatnonzero(~inside)
    if keep.size == 0:
        return result
    rest, pr_, edges, normals = rest[keep], pr_[keep], edges[keep], normals[keep]
    # separating axes against each triangle's prism, all (solid, triangle) pairs whose xy
    # boxes overlap at once; a solid meets the prism when it meets one triangle's prism
    rlo, rhi = lo[rest, :2], hi[rest, :2]
    near = (np.all(rlo[:, None, :] <= pr.tri_hi[None], axis=2)
            & np.all(rhi[:, None, :] >= pr.tri_lo[None], axis=2))  # (r, T)
    si, ti = np.nonzero(near)
    if si.size == 0:
        return result
    # stage 1: the triangle prism's own face normals (cheapest)
    pa = np.matmul(pr_[si], pr.tri_normals[ti].transpose(0, 2, 1))  # (k, P, 4)
    sep = (pa.max(axis=1) < pr.tri_pb_min[ti]) | (pr.tri_pb_max[ti] < pa.min(axis=1))
    ok = ~np.any(sep, axis=1)
    si, ti = si[ok], ti[ok]
    # stage 2: the solid's face normals and the edge cross products
    for start in range(0, si.size, 4096):
        s, t = si[start:start + 4096], ti[start:start + 4096]
        if start:  # solids met by an earlier chunk's pair need no more tests
            s_ok = ~result[rest[s]]
            s, t = s[s_ok], t[s_ok]
            if s.size == 0:
                continue
        cross = _cross3(edges[s][:, :, None, :], pr.tri_edges[t][:, None, :, :]).reshape(
            s.size, -1, 3)
        axes = np.concatenate([normals[s], cross], axis=1).transpose(0, 2, 1)
        pa = np.matmul(pr_[s], axes)  # (k, P, K)
        pb = np.matmul(pr.tri_verts[t], axes)  # (k, 6, K)
        sep = (pa.max(axis=1) < pb.min(axis=1)) | (pb.max(axis=1) < pa.min(axis=1))
        result[rest[s[~np.any(sep, axis=1)]]] = True
    return result


def _segment_inside(s0: np.ndarray, s1: np.ndarray, poly: np.ndarray) -> bool:
    """Closed segment s0-s1 (end points known to be in P, no proper crossing) lies in P."""
    d = s1 - s0
    dd = float(d @ d)
    if dd == 0.0:
        return True
    a = poly
    b = _next(poly)
    ts = [0.0, 1.0]
    for q in (a, b):
        o = _orient(s0[0], s0[1], s1[0], s1[1], q[:, 0], q[:, 1])
        on = (o == 0) & _on_segment(s0[0], s0[1], s1[0], s1[1], q[:, 0], q[:, 1])
        ts.extend((((q[on] - s0) @ d) / dd).tolist())
    tt = np.unique(np.clip(np.asarray(ts), 0.0, 1.0))
    mids = s0 + ((tt[:-1] + tt[1:]) / 2)[:, None] * d
    return bool(np.all(points_in_polygon(mids, poly)))


def solids_inside_prism(points: np.ndarray, prism: PolygonLike | Prism,
                        kind: str | None = None) -> np.ndarray:
    """(M,) bool: the convex hull of each ``points[m]`` (M, P, 3) lies in the closed prism."""
    return _chunked(_inside, points, prism, kind)


def _inside(p: np.ndarray, pr: Prism, kind: str | None) -> np.ndarray:
    m, npts = p.shape[0], p.shape[1]
    if m == 0:
        return np.zeros(0, dtype=bool)
    ok = np.all((p[:, :, 2] >= pr.z0) & (p[:, :, 2] <= pr.z1), axis=1)
    ok &= np.all(p[:, :, 0] >= pr.xy_min[0], axis=1) & np.all(p[:, :, 0] <= pr.xy_max[0], axis=1)
    ok &= np.all(p[:, :, 1] >= pr.xy_min[1], axis=1) & np.all(p[:, :, 1] <= pr.xy_max[1], axis=1)
    idx = np.flatnonzero(ok)
    if idx.size:
        ok[idx] = np.all(points_in_polygon(p[idx, :, :2], pr.polygon), axis=1)
    idx = np.flatnonzero(ok)
    if idx.size == 0:
        return ok
    if kind == "box":
        pairs = BOX_EDGES
    elif kind == "pyramid":
        pairs = PYRAMID_EDGES
    else:
        pairs = tuple((i, j) for i in range(npts) for j in range(i + 1, npts))
    ii = np.array([i for i, _ in pairs])
    jj = np.array([j for _, j in pairs])
    poly = pr.polygon
    qa, qb = poly, _next(poly)
    n = poly.shape[0]
    step = max(1, 2_000_000 // (len(pairs) * n))
    for start in range(0, idx.size, step):
        chunk = idx[start:start + step]
        s0 = p[chunk][:, ii, None, :2]  # (c, E, 1, 2)
        s1 = p[chunk][:, jj, None, :2]
        o1 = _orient(s0[..., 0], s0[..., 1], s1[..., 0], s1[..., 1], qa[:, 0], qa[:, 1])
        o2 = _orient(s0[..., 0], s0[..., 1], s1[..., 0], s1[..., 1], qb[:, 0], qb[:, 1])
        o3 = _orient(qa[:, 0], qa[:, 1], qb[:, 0], qb[:, 1], s0[..., 0], s0[..., 1])
        o4 = _orient(qa[:, 0], qa[:, 1], qb[:, 0], qb[:, 1], s1[..., 0], s1[..., 1])
        proper = (o1 * o2 < 0) & (o3 * o4 < 0)
        bad = np.any(proper, axis=(1, 2))
        touch = segments_intersect(s0, s1, qa, qb) & ~proper
        slow = np.any(touch, axis=2) & ~bad[:, None]  # (c, E)
        for ci, ei in zip(*np.nonzero(slow), strict=True):
            if bad[ci]:
                continue
            if not _segment_inside(s0[ci, ei, 0], s1[ci, ei, 0], poly):
                bad[ci] = True
        ok[chunk[bad]] = False
    return ok


def convex_intersects_prism(points: np.ndarray, polygon: PolygonLike | Prism) -> bool:
    """Exact: the convex hull of ``points`` (P, 3) meets ``polygon`` x [z, z + height]."""
    p = np.asarray(points, dtype=np.float64).reshape(1, -1, 3)
    return bool(solids_intersect_prism(p, polygon)[0])


def convex_inside_prism(points: np.ndarray, polygon: PolygonLike | Prism) -> bool:
    """Exact: the convex hull of ``points`` (P, 3) lies within ``polygon`` x [z, z + height]."""
    p = np.asarray(points, dtype=np.float64).reshape(1, -1, 3)
    return bool(solids_inside_prism(p, polygon)[0])


def points_in_prism(pts: np.ndarray, polygon: PolygonLike | Prism) -> np.ndarray:
    """(N,) bool: points (N, 3) in the closed prism (boundary inclusive)."""
    pr = prism_of(polygon)
    p = np.asarray(pts, dtype=np.float64).reshape(-1, 3)
    ok = (p[:, 2] >= pr.z0) & (p[:, 2] <= pr.z1)
    ok &= (p[:, 0] >= pr.xy_min[0]) & (p[:, 0] <= pr.xy_max[0])
    ok &= (p[:, 1] >= pr.xy_min[1]) & (p[:, 1] <= pr.xy_max[1])
    idx = np.flatnonzero(ok)
    if idx.size:
        ok[idx] = points_in_polygon(p[idx, :2], pr.polygon)
    return ok
