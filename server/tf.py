"""The tf frame graph of one project: chains, interpolation, batched lookups.

Every :class:`~recorder.model.TransformSeries` is an edge ``parent -> child`` whose samples
give the pose of ``child`` in ``parent`` (``p_parent = R p_child + t``). A transform between
two frames is the product along the path of the (undirected) frame graph; when several paths
exist the one with the fewest edges wins (ties: the first found by breadth-first search in
sorted frame order).

Time: a static edge is valid at all times (its last sample counts). A dynamic edge is valid
on ``[first stamp, last stamp]`` inclusive: exactly at a sample its value is that sample,
between two samples translation is interpolated linearly and rotation by slerp (shortest
arc). Outside that range there is no value (no extrapolation): :meth:`TfTree.lookup` raises
:class:`~server.errors.MissingTransform`, the batched calls return ``ok = False``.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from recorder import layout
from recorder.model import TransformSeries
from server.errors import MissingTransform


@dataclass(slots=True)
class _Edge:
    parent: str
    child: str
    static: bool
    stamps: np.ndarray  # int64 [N], sorted
    translations: np.ndarray  # float64 [N, 3]
    rotations: np.ndarray  # float64 [N, 4] x, y, z, w (normalized)

    @property
    def time_range(self) -> tuple[int, int] | None:
        if self.static:
            return None
        return int(self.stamps[0]), int(self.stamps[-1])


def _series_of(e: _Edge) -> TransformSeries:
    return TransformSeries(e.parent, e.child, e.static, e.stamps, e.translations, e.rotations)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of quaternions (..., 4) given as x, y, z, w."""
    q = np.asarray(q, dtype=np.float64)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    norm = np.sqrt(x * x + y * y + z * z + w * w)  # written out: a 4-long reduce is slow
    x, y, z, w = x / norm, y / norm, z / norm, w / norm
    out = np.empty((*q.shape[:-1], 3, 3))
    out[..., 0, 0] = 1 - 2 * (y * y + z * z)
    out[..., 0, 1] = 2 * (x * y - z * w)
    out[..., 0, 2] = 2 * (x * z + y * w)
    out[..., 1, 0] = 2 * (x * y + z * w)
    out[..., 1, 1] = 1 - 2 * (x * x + z * z)
    out[..., 1, 2] = 2 * (y * z - x * w)
    out[..., 2, 0] = 2 * (x * z - y * w)
    out[..., 2, 1] = 2 * (y * z + x * w)
    out[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return out


def slerp(q0: np.ndarray, q1: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Shortest-arc spherical interpolation of unit quaternions (N, 4) at fractions t (N,)."""
    q0 = np.asarray(q0, dtype=np.float64)
    q1 = np.array(q1, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)[:, None]
    dot = (q0[:, 0] * q1[:, 0] + q0[:, 1] * q1[:, 1] + q0[:, 2] * q1[:, 2]
           + q0[:, 3] * q1[:, 3])[:, None]
    q1 = np.where(dot < 0, -q1, q1)
    dot = np.abs(dot)
    close = dot > 0.9995
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin_t = np.sin(theta)
    safe = np.where(close, 1.0, sin_t)
    w0 = np.where(close, 1.0 - t, np.sin((1.0 - t) * theta) / safe)
    w1 = np.where(close, t, np.sin(t * theta) / safe)
    q = w0 * q0 + w1 * q1
    norm = np.sqrt(q[:, 0] * q[:, 0] + q[:, 1] * q[:, 1] + q[:, 2] * q[:, 2]
                   + q[:, 3] * q[:, 3])
    return q / norm[:, None]


def to_matrix(r: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4x4 homogeneous matrices (..., 4, 4) from rotations (..., 3, 3) and translations."""
    out = np.zeros((*r.shape[:-2], 4, 4))
    out[..., :3, :3] = r
    out[..., :3, 3] = t
    out[..., 3, 3] = 1.0
    return out


_CONJ = np.array([-1.0, -1.0, -1.0, 1.0])


def _qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton products ``a * b`` of quaternions (x, y, z, w), (4,) or (N,4) each: the
    rotation of the product is ``R(a) @ R(b)``."""
    ax, ay, az, aw = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bx, by, bz, bw = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return np.stack([aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw,
                     aw * bw - ax * bx - ay * by - az * bz], axis=-1)


def _matvec(a: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``a @ v`` for (3,3) or (N,3,3) ``a`` and (3,) or (N,3) ``v``, element-wise."""
    return a[..., :, 0] * v[..., 0, None] + a[..., :, 1] * v[..., 1, None] \
        + a[..., :, 2] * v[..., 2, None]


class TfTree:
    """All transforms of one project, resolved to ``project_frame`` by default."""

    def __init__(self, series: Iterable[TransformSeries], project_frame: str) -> None:
        self.project_frame = layout.normalize_frame(project_frame)
        merged: dict[tuple[str, str, bool], list[TransformSeries]] = {}
        for s in series:
            key = (layout.normalize_frame(s.parent), layout.normalize_frame(s.child), s.static)
            merged.setdefault(key, []).append(s)
        self._edges: list[_Edge] = []
        for (parent, child, static), group in sorted(merged.items()):
            stamps = np.concatenate([np.asarray(g.stamps_ns, dtype=np.int64) for g in group])
            if stamps.size == 0:
                continue
            trans = np.concatenate(
                [np.asarray(g.translations, dtype=np.float64).reshape(-1, 3) for g in group]
            )
            rots = np.concatenate(
                [np.asarray(g.rotations, dtype=np.float64).reshape(-1, 4) for g in group]
            )
            norms = np.linalg.norm(rots, axis=1)
            good = np.isfinite(norms) & (norms > 0) & np.isfinite(trans).all(axis=1)
            if not good.all():
                stamps, trans, rots, norms = stamps[good], trans[good], rots[good], norms[good]
            rots = rots / norms[:, None]
            if stamps.size == 0:
                continue
            if stamps.size > 1 and not bool(np.all(stamps[1:] >= stamps[:-1])):
                order = np.argsort(stamps, kind="stable")  # recorded tf is mostly in order
                stamps, trans, rots = stamps[order], trans[order], rots[order]
            self._edges.append(_Edge(parent, child, static, stamps, trans, rots))
        # A dynamic edge shadows a static one for the same pair (it carries more information).
        dynamic_pairs = {(e.parent, e.child) for e in self._edges if not e.static}
        self._edges = [
            e for e in self._edges if not (e.static and (e.parent, e.child) in dynamic_pairs)
        ]
        self._adj: dict[str, list[tuple[str, int]]] = {}
        for i, e in enumerate(self._edges):
            self._adj.setdefault(e.parent, []).append((e.child, i))
            self._adj.setdefault(e.child, []).append((e.parent, i))
        for lst in self._adj.values():
            lst.sort()
        self._paths: dict[tuple[str, str], list[tuple[int, bool]] | None] = {}
        self._const: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}  # R, t, q
        self._identity: set[int] = set()  # static edges whose R, t are exactly I, 0

    # ------------------------------------------------------------ graph
    def frames(self) -> list[str]:
        """Every frame named by a transform, plus the project frame, sorted."""
        return sorted(set(self._adj) | {self.project_frame})

    def has_frame(self, frame: str) -> bool:
        f = layout.normalize_frame(frame)
        return f == self.project_frame or f in self._adj

    def path(self, target: str, source: str) -> list[tuple[int, bool]] | None:
        """Edges from ``source`` to ``target``: (edge index, True when walked child->parent)."""
        target, source = layout.normalize_frame(target), layout.normalize_frame(source)
        key = (target, source)
        if key in self._paths:
            return self._paths[key]
        result: list[tuple[int, bool]] | None = None
        if target == source:
            result = []
        elif target in self._adj and source in self._adj:
            prev: dict[str, tuple[str, int]] = {}
            seen = {target}
            todo = deque([target])
            while todo:
                f = todo.popleft()
                for g, ei in self._adj[f]:
                    if g not in seen:
                        seen.add(g)
                        prev[g] = (f, ei)
                        todo.append(g)
            if source in seen:
                result = []
                f = source
                while f != target:
                    g, ei = prev[f]  # g is one step closer to the target
                    edge = self._edges[ei]
                    result.append((ei, edge.child == f and edge.parent == g))
                    f = g
        self._paths[key] = result
        return result

    def edges(self) -> list[TransformSeries]:
        """Every edge of the graph as the lookups use it (cleaned, sorted samples; a static
        edge shadowed by a dynamic one for the same pair left out). Arrays are shared."""
        return [_series_of(e) for e in self._edges]

    def chain(self, source: str, target: str | None = None) -> list[TransformSeries] | None:
        """The edges of the path ``source -> target`` (default: the project frame), as
        :meth:`edges` gives them, from the source on; None when there is no path."""
        p = self.path(self.project_frame if target is None else target, source)
        if p is None:
            return None
        return [_series_of(self._edges[ei]) for ei, _ in p]

    def time_range(self, source: str, target: str | None = None) -> tuple[int, int] | None:
        """Inclusive stamp range where ``source -> target`` resolves; None when never.

        A chain of only static edges gives the full int64 range.
        """
        p = self.path(self.project_frame if target is None else target, source)
        if p is None:
            return None
        lo, hi = np.iinfo(np.int64).min, np.iinfo(np.int64).max
        for ei, _ in p:
            tr = self._edges[ei].time_range
            if tr is not None:
                lo, hi = max(lo, tr[0]), min(hi, tr[1])
        if lo > hi:
            return None
        return int(lo), int(hi)

    # ------------------------------------------------------------ evaluation
    @staticmethod
    def _edge_at(edge: _Edge, stamps: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """R (N,3,3), t (N,3), the quaternion (N,4) and ok (N,) of a dynamic edge with at
        least two samples at ``stamps`` (constant edges: :meth:`_edge_pose`)."""
        st = edge.stamps
        ok = (stamps >= st[0]) & (stamps <= st[-1])
        j = np.clip(np.searchsorted(st, stamps, side="right") - 1, 0, st.shape[0] - 2)
        s0, s1 = st[j], st[j + 1]
        den = (s1 - s0).astype(np.float64)
        num = (stamps - s0).astype(np.float64)
        with np.errstate(divide="ignore", invalid="ignore"):
            frac = np.where(den > 0, num / np.where(den > 0, den, 1.0), 1.0)
        frac = np.clip(frac, 0.0, 1.0)
        t0, t1 = edge.translations[j], edge.translations[j + 1]
        t = t0 + frac[:, None] * (t1 - t0)
        q = slerp(edge.rotations[j], edge.rotations[j + 1], frac)
        return quat_to_matrix(q), t, q, ok

    def _edge_pose(self, ei: int, stamps: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
        """An edge's R, t, quaternion at ``stamps`` and the validity mask: R (3,3), t (3,),
        q (4,) when the same at every stamp (a static edge, a one-sample dynamic one), else
        (N,3,3), (N,3), (N,4); ok None means valid everywhere. Constant matrices are
        computed once per edge."""
        edge = self._edges[ei]
        if edge.static or edge.stamps.shape[0] == 1:
            const = self._const.get(ei)
            if const is None:
                k = -1 if edge.static else 0
                const = self._const[ei] = (quat_to_matrix(edge.rotations[k]),
                                           edge.translations[k].copy(),
                                           edge.rotations[k].copy())
                if edge.static and np.array_equal(const[0], np.eye(3)) \
                        and not np.any(const[1]):
                    self._identity.add(ei)
            if edge.static:
                return const[0], const[1], const[2], None
            return const[0], const[1], const[2], stamps == edge.stamps[0]
        return self._edge_at(edge, stamps)

    def quat_at(self, source: str, stamps_ns: np.ndarray, target: str | None = None
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Batched ``target <- source`` transforms as unit quaternions (x, y, z, w) and
        translations: q, t and ok (N,) bool, where q is (4,) and t (3,) when the pose is the
        same at every stamp (a static chain), else (N,4) and (N,3). The rotation is
        ``quat_to_matrix(q)`` (what :meth:`pose_at` returns).

        Rows where ``ok`` is False hold garbage and must not be used. Each row's value
        depends on its own stamp only (element-wise arithmetic, no BLAS and no reductions
        across rows), so any subset of stamps gives bit-identical rows.
        """
        stamps = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
        n = stamps.shape[0]
        p = self.path(self.project_frame if target is None else target, source)
        q: np.ndarray = np.array([0.0, 0.0, 0.0, 1.0])
        t: np.ndarray = np.zeros(3)
        if p is None:
            return q, t, np.zeros(n, dtype=bool)
        ok = np.ones(n, dtype=bool)
        first = True
        for ei, up in p:  # from the source towards the target
            re, te, qe, oke = self._edge_pose(ei, stamps)
            if oke is not None:
                ok &= oke
            elif ei in self._identity:
                continue  # R = I, t = 0 (a static map -> odom, say): the product is q, t
            if up:  # child -> parent: p_parent = Re p + te
                if first:
                    q, t = qe, te
                else:
                    q, t = _qmul(qe, q), _matvec(re, t) + te
            else:  # parent -> child: p_child = Re^T (p - te)
                ret = np.swapaxes(re, -1, -2)
                qc = qe * _CONJ
                if first:
                    q, t = qc, _matvec(ret, -te)
                else:
                    q, t = _qmul(qc, q), _matvec(ret, t - te)
            first = False
        if q.ndim == 1:  # the cached arrays of an edge are not handed out
            q, t = q.copy(), t.copy()
        return q, t, ok

    def pose_at(self, source: str, stamps_ns: np.ndarray, target: str | None = None
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Batched ``target <- source`` transforms: R, t and ok (N,) bool, where R is (3,3)
        and t (3,) when the pose is the same at every stamp (a static chain), else (N,3,3)
        and (N,3) (broadcast those with ``np.broadcast_to`` for a per-row view); R is
        ``quat_to_matrix`` of :meth:`quat_at`'s quaternion. Rows where ``ok`` is False hold
        garbage; any subset of stamps gives bit-identical rows."""
        q, t, ok = self.quat_at(source, stamps_ns, target)
        return quat_to_matrix(q), t, ok

    def rt_at(self, source: str, stamps_ns: np.ndarray,
              target: str | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Batched ``target <- source`` transforms: R (N,3,3), t (N,3), ok (N,) bool
        (:meth:`pose_at` with every array per row).

        Rows where ``ok`` is False hold garbage and must not be used.
        """
        stamps = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
        n = stamps.shape[0]
        r, t, ok = self.pose_at(source, stamps, target)
        return (np.array(np.broadcast_to(r, (n, 3, 3))), np.array(np.broadcast_to(t, (n, 3))),
                ok)

    def transforms_at(self, source: str, stamps_ns: np.ndarray,
                      target: str | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Batched 4x4 ``target <- source`` transforms (N, 4, 4) and validity ``ok`` (N,)."""
        r, t, ok = self.rt_at(source, stamps_ns, target)
        return to_matrix(r, t), ok

    def lookup(self, target: str, source: str, stamp_ns: int) -> np.ndarray:
        """4x4 matrix mapping ``source`` points into ``target`` at ``stamp_ns``."""
        for f in (target, source):
            if not self.has_frame(f):
                raise MissingTransform(f"unknown frame {f!r}")
        if self.path(target, source) is None:
            raise MissingTransform(f"no transform chain from {source!r} to {target!r}")
        m, ok = self.transforms_at(source, np.asarray([stamp_ns], dtype=np.int64), target)
        if not ok[0]:
            rng = self.time_range(source, target)
            where = "never" if rng is None else f"only on [{rng[0]}, {rng[1]}] ns"
            raise MissingTransform(
                f"no transform from {source!r} to {target!r} at {stamp_ns} ns (known {where})"
            )
        return m[0]
