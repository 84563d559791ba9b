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
from typing import Any

import numpy as np

MAX_POLYGON_VERTICES = 1024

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


def signed_area(vertices: np.ndarray) -> float:
    v = np.asarray(vertices, dtype=np.float64)
    x, y = v[:, 0], v[:, 1]
    return float(0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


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
    b = np.roll(v, -1, axis=0)
    if np.any(np.all(a == b, axis=1)):
        i = int(np.flatnonzero(np.all(a == b, axis=1))[0])
        return f"polygon repeats vertex {i} ({a[i, 0]}, {a[i, 1]})"
    # Adjacent edges a_i->b_i and b_i->b_{i+1}: only the shared vertex may be common.
    c = np.roll(b, -1, axis=0)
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


def points_in_polygon(pts: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Boundary-inclusive point-in-polygon for pts (..., 2) against a simple polygon (n, 2)."""
    p = np.asarray(pts, dtype=np.float64)
    shape = p.shape[:-1]
    p = p.reshape(-1, 2)
    px, py = p[:, 0:1], p[:, 1:2]
    a = np.asarray(poly, dtype=np.float64)
    b = np.roll(a, -1, axis=0)
    ax, ay, bx, by = a[:, 0], a[:, 1], b[:, 0], b[:, 1]
    # crossing number (half-open rule on y)
    cond = (ay > py) != (by > py)
    with np.errstate(divide="ignore", invalid="ignore"):
        xint = ax + (py - ay) * (bx - ax) / (by - ay)
    crosses = cond & (px < xint)
    inside = (np.count_nonzero(crosses, axis=1) % 2) == 1
    on = (_orient(ax, ay, bx, by, px, py) == 0) & _on_segment(ax, ay, bx, by, px, py)
    return np.asarray(inside | np.any(on, axis=1)).reshape(shape)


@functools.lru_cache(maxsize=256)
def _triangulate_cached(vertices: tuple[tuple[float, float], ...]) -> np.ndarray:
    v = np.asarray(vertices, dtype=np.float64)
    if signed_area(v) < 0:
        v = v[::-1]
    idx = list(range(len(v)))
    # drop collinear vertices (they split an edge in two; the region is unchanged)
    changed = True
    while changed and len(idx) > 3:
        changed = False
        for k in range(len(idx)):
            i0, i1, i2 = idx[k - 1], idx[k], idx[(k + 1) % len(idx)]
            if _orient(v[i0, 0], v[i0, 1], v[i1, 0], v[i1, 1], v[i2, 0], v[i2, 1]) == 0:
                del idx[k]
                changed = True
                break
    tris: list[tuple[int, int, int]] = []
    while len(idx) > 3:
        m = len(idx)
        ring = np.asarray(idx)
        pr, nx = np.roll(ring, 1), np.roll(ring, -1)
        convex = _orient(v[pr, 0], v[pr, 1], v[ring, 0], v[ring, 1], v[nx, 0], v[nx, 1]) > 0
        found = False
        for k in np.flatnonzero(convex).tolist():
            i0, i1, i2 = int(pr[k]), int(ring[k]), int(nx[k])
            others = ring[(ring != i0) & (ring != i1) & (ring != i2)]
            ox, oy = v[others, 0], v[others, 1]
            s0 = _orient(v[i0, 0], v[i0, 1], v[i1, 0], v[i1, 1], ox, oy)
            s1 = _orient(v[i1, 0], v[i1, 1], v[i2, 0], v[i2, 1], ox, oy)
            s2 = _orient(v[i2, 0], v[i2, 1], v[i0, 0], v[i0, 1], ox, oy)
            blocked = (s0 >= 0) & (s1 >= 0) & (s2 >= 0)
            if not np.any(blocked):
                tris.append((i0, i1, i2))
                del idx[k]
                found = True
                break
        if not found:
            raise ValueError(f"polygon could not be triangulated ({m} vertices left)")
    tris.append((idx[0], idx[1], idx[2]))
    return np.asarray([[v[i] for i in t] for t in tris], dtype=np.float64)  # (T, 3, 2)


def triangulate(vertices: Sequence[Sequence[float]] | np.ndarray) -> np.ndarray:
    """Ear-clipping triangulation of a simple polygon: (T, 3, 2), counter-clockwise triangles.

    The union of the triangles is the polygon (collinear vertices are dropped first). Raises
    ValueError when no ear can be found (only for nearly degenerate input).
    """
    key = tuple((float(x), float(y)) for x, y in np.asarray(vertices, dtype=np.float64))
    return _triangulate_cached(key)
