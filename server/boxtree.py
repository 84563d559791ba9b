"""A static packed R-tree over axis-aligned 3-D boxes, bulk loaded and searched with numpy.

Sort-Tile-Recursive packing: the boxes are sorted into vertical slabs by the x of their
centres, each slab by y, and cut into leaves of :data:`LEAF` consecutive boxes; runs of
:data:`FAN` consecutive leaves form the upper level. Building is two sorts and two
``reduceat`` passes (no Python loop per box, unlike inserting into ``rtree``); a search tests
the upper-level boxes, then the leaves under the hits, then the boxes of the hit leaves, all
vectorised. Intervals are closed: a box touching the search box is found (as ``rtree``).

Optionally every box carries an int64 stamp: the boxes are then first cut into groups of
about :data:`GROUP` consecutive stamps (quantiles of a sample) and packed within each group,
every node keeps the range of its stamps, and a search may pass stamp intervals, which prune
whole nodes (a robot's data near one place at one time share a node).

Pure: numpy only.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from recorder.summary_codec import row_dtype

LEAF = 32
FAN = 32
GROUP = 16 * LEAF * FAN  # boxes per stamp group (when the boxes carry stamps)


def _ranges(starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """Concatenation of ``arange(s, e)`` for every pair (vectorised)."""
    lens = ends - starts
    total = int(lens.sum())
    if total == 0:
        return np.zeros(0, dtype=np.int64)
    offs = np.cumsum(lens) - lens
    return np.repeat(starts - offs, lens) + np.arange(total, dtype=np.int64)


def _hits(mins: np.ndarray, maxs: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    return np.asarray(
        (mins[:, 0] <= hi[0]) & (maxs[:, 0] >= lo[0])
        & (mins[:, 1] <= hi[1]) & (maxs[:, 1] >= lo[1])
        & (mins[:, 2] <= hi[2]) & (maxs[:, 2] >= lo[2])
    )


def _overlap_spans(tmin: np.ndarray, tmax: np.ndarray, spans: np.ndarray) -> np.ndarray:
    """Mask of stamp ranges ``tmin..tmax`` meeting at least one closed span (rows of int64
    (k, 2)); a stamp itself is the range ``s..s``."""
    m = (tmin <= spans[0, 1]) & (tmax >= spans[0, 0])
    for a, b in spans[1:].tolist():
        m |= (tmin <= b) & (tmax >= a)
    return np.asarray(m)


def _groups(stamps: np.ndarray) -> np.ndarray:
    """Group number (0..) of each stamp: about :data:`GROUP` consecutive stamps per group,
    cut at quantiles of a sample (no full sort)."""
    n = stamps.size
    count = max(1, math.ceil(n / GROUP))
    if count == 1:
        return np.zeros(n, dtype=np.int64)
    sample = np.sort(stamps[:: max(1, n // 16384)])
    edges = sample[(np.arange(1, count) * sample.size) // count]
    return np.searchsorted(edges, stamps, side="right").astype(np.int64)


def _str_order(boxes: np.ndarray, rows: np.ndarray | None = None,
               groups: np.ndarray | None = None) -> np.ndarray:
    """Sort-Tile-Recursive order of the (n, 6) ``boxes`` (of their ``rows`` when given):
    slabs by centre x (quantiles of a sample), y within each slab; one argsort of a
    composite key. With ``groups``, (group, slab, y) order. Only the search speed depends
    on it."""

    def col(k: int) -> np.ndarray:
        return boxes[:, k] if rows is None else boxes[rows, k]

    with np.errstate(all="ignore"):  # in place where possible: fewer fresh temporaries
        cx = col(0)
        cx = np.add(cx, col(3), out=None if rows is None else cx)
        n = cx.shape[0]
        slabs = max(1, math.ceil(math.sqrt(math.ceil(n / LEAF))))
        sample = np.sort(cx[:: max(1, n // 16384)])
        edges = sample[(np.arange(1, slabs) * sample.size) // slabs]
        key = np.searchsorted(edges, cx).astype(np.float64)
        if groups is not None:
            key += groups * float(slabs)
        cy = np.add(col(1), col(4), out=cx)  # cx is no longer needed
        finite = np.isfinite(cy)
        y0 = float(cy[finite].min()) if finite.any() else 0.0
        span = (float(cy[finite].max()) - y0 if finite.any() else 0.0) * 1.0000001 + 1.0
        cy -= y0
        cy[~finite] = 0.0
        key *= span
        key += cy
    return np.argsort(key)


class BoxTree:
    """Boxes ``mins[i]..maxs[i]`` (float64[n, 3], finite) with ids ``ids[i]``; also
    :meth:`from_boxes` for one (n, 6) array."""

    def __init__(self, ids: np.ndarray, mins: np.ndarray, maxs: np.ndarray) -> None:
        mins = np.asarray(mins, dtype=np.float64).reshape(-1, 3)
        maxs = np.asarray(maxs, dtype=np.float64).reshape(-1, 3)
        self._pack(np.asarray(ids, dtype=np.int64).reshape(-1),
                   np.concatenate([mins, maxs], axis=1))

    @classmethod
    def from_boxes(cls, boxes: np.ndarray, ids: np.ndarray | None = None,
                   stamps: np.ndarray | None = None) -> BoxTree:
        """The tree of ``boxes`` (float64[n, 6]: min xyz, max xyz) with ids ``ids``
        (default: the row numbers 0..n-1) and optionally int64 ``stamps`` (one per box),
        which :meth:`search` can then restrict to intervals."""
        self = cls.__new__(cls)
        self._pack(None if ids is None else np.asarray(ids, dtype=np.int64).reshape(-1),
                   np.asarray(boxes, dtype=np.float64).reshape(-1, 6),
                   None if stamps is None else np.asarray(stamps, dtype=np.int64).reshape(-1))
        return self

    def _pack(self, ids: np.ndarray | None, boxes: np.ndarray,
              stamps: np.ndarray | None = None) -> None:
        # a NaN bound never passes a closed interval test, so such a box is never found;
        # the others are gathered once, in packed order (no copy of the valid rows first)
        nan_rows = np.isnan(boxes).any(axis=1)
        rows = np.flatnonzero(~nan_rows) if nan_rows.any() else None
        del nan_rows
        n = self.n = boxes.shape[0] if rows is None else rows.size
        if stamps is not None and rows is not None:
            stamps = stamps[rows]
        groups = None if stamps is None else _groups(stamps)
        order = _str_order(boxes, rows, groups) if n else np.zeros(0, dtype=np.int64)
        del groups
        take = order if rows is None else rows[order]
        # row ids as int32 when they fit (search results are int64): without ids they are
        # positions among all the boxes, valid or not
        if ids is None:
            rd = row_dtype(boxes.shape[0])
        elif ids.size == 0 or int(ids.min()) >= 0:
            rd = row_dtype(int(ids.max()) + 1 if ids.size else 0)
        else:
            rd = np.int64
        self.ids = (take if ids is None else ids[take]).astype(rd, copy=False)
        packed = boxes[take]  # one gather of whole rows; mins and maxs are views of it
        self.mins, self.maxs = packed[:, :3], packed[:, 3:]
        leaf_starts = np.arange(0, n, LEAF)
        if n:
            self.leaf_min = np.minimum.reduceat(self.mins, leaf_starts, axis=0)
            self.leaf_max = np.maximum.reduceat(self.maxs, leaf_starts, axis=0)
        else:
            self.leaf_min = self.leaf_max = np.zeros((0, 3))
        nleaf = leaf_starts.size
        top_starts = np.arange(0, nleaf, FAN)
        if nleaf:
            self.top_min = np.minimum.reduceat(self.leaf_min, top_starts, axis=0)
            self.top_max = np.maximum.reduceat(self.leaf_max, top_starts, axis=0)
        else:
            self.top_min = self.top_max = np.zeros((0, 3))
        self.nleaf = nleaf
        self.top_count = int(top_starts.size)  # upper-level nodes
        self.stamps: np.ndarray | None = None  # packed order, with node ranges below
        if stamps is not None and n:
            st = self.stamps = stamps[order]
            self.leaf_tmin = np.minimum.reduceat(st, leaf_starts)
            self.leaf_tmax = np.maximum.reduceat(st, leaf_starts)
            self.top_tmin = np.minimum.reduceat(self.leaf_tmin, top_starts)
            self.top_tmax = np.maximum.reduceat(self.leaf_tmax, top_starts)

    @property
    def has_stamps(self) -> bool:
        return self.stamps is not None

    def __len__(self) -> int:
        return self.n

    def search(self, lo: np.ndarray, hi: np.ndarray,
               spans: Sequence[tuple[int, int]] | None = None) -> np.ndarray:
        """Sorted ids of the boxes intersecting the closed box ``lo..hi`` (float[3] each)
        and, when ``spans`` is given (closed (start, end) stamp intervals; the tree must
        have stamps), whose stamp lies in at least one of them.

        The same as :meth:`boxes` of the :meth:`leaves` of the :meth:`tops` (a caller may
        look at the node levels first, e.g. to bound the work, and go on from there)."""
        lo, hi, sp = self._search_args(lo, hi, spans)
        return self._boxes(self._leaves(self._tops(lo, hi, sp), lo, hi, sp), lo, hi, sp)

    def _search_args(self, lo: np.ndarray, hi: np.ndarray,
                     spans: Sequence[tuple[int, int]] | np.ndarray | None
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        lo = np.asarray(lo, dtype=np.float64).reshape(3)
        hi = np.asarray(hi, dtype=np.float64).reshape(3)
        sp: np.ndarray | None = None
        if spans is not None:
            if self.n and self.stamps is None:
                raise ValueError("this tree holds no stamps to search spans of")
            sp = np.asarray(spans, dtype=np.int64).reshape(-1, 2)
        return lo, hi, sp

    def tops(self, lo: np.ndarray, hi: np.ndarray,
             spans: Sequence[tuple[int, int]] | np.ndarray | None = None) -> np.ndarray:
        """Upper-level nodes meeting the search (see :meth:`search`), ascending; each holds
        at most ``FAN`` leaves (one upper-level test per ``LEAF * FAN`` boxes)."""
        return self._tops(*self._search_args(lo, hi, spans))

    def _tops(self, lo: np.ndarray, hi: np.ndarray, sp: np.ndarray | None) -> np.ndarray:
        if self.n == 0 or (sp is not None and sp.shape[0] == 0):
            return np.zeros(0, dtype=np.int64)
        top = _hits(self.top_min, self.top_max, lo, hi)
        if sp is not None:
            top &= _overlap_spans(self.top_tmin, self.top_tmax, sp)
        return np.flatnonzero(top)

    def leaves(self, tops: np.ndarray, lo: np.ndarray, hi: np.ndarray,
               spans: Sequence[tuple[int, int]] | np.ndarray | None = None) -> np.ndarray:
        """Leaves under ``tops`` (from :meth:`tops`) meeting the search, ascending: one
        test per leaf under them; each leaf holds at most ``LEAF`` boxes."""
        return self._leaves(tops, *self._search_args(lo, hi, spans))

    def _leaves(self, tops: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                sp: np.ndarray | None) -> np.ndarray:
        if tops.size == 0:
            return np.zeros(0, dtype=np.int64)
        leaves = _ranges(tops * FAN, np.minimum((tops + 1) * FAN, self.nleaf))
        hit = _hits(self.leaf_min[leaves], self.leaf_max[leaves], lo, hi)
        if sp is not None:
            hit &= _overlap_spans(self.leaf_tmin[leaves], self.leaf_tmax[leaves], sp)
        return leaves[hit]

    def leaf_boxes(self, leaves: np.ndarray) -> int:
        """How many boxes ``leaves`` hold: what :meth:`boxes` tests, and at most finds."""
        if leaves.size == 0:
            return 0
        last = int(leaves[-1])  # leaves ascend; only the last leaf may be short
        return int(leaves.size) * LEAF - ((last + 1) * LEAF - min((last + 1) * LEAF, self.n))

    def boxes(self, leaves: np.ndarray, lo: np.ndarray, hi: np.ndarray,
              spans: Sequence[tuple[int, int]] | np.ndarray | None = None) -> np.ndarray:
        """Sorted ids of the boxes of ``leaves`` (from :meth:`leaves`) meeting the search."""
        return self._boxes(leaves, *self._search_args(lo, hi, spans))

    def _boxes(self, leaves: np.ndarray, lo: np.ndarray, hi: np.ndarray,
               sp: np.ndarray | None) -> np.ndarray:
        if leaves.size == 0:
            return np.zeros(0, dtype=np.int64)
        rows = _ranges(leaves * LEAF, np.minimum((leaves + 1) * LEAF, self.n))
        if sp is not None:  # the stamps first: one column, and most rows fail it
            assert self.stamps is not None
            st = self.stamps[rows]
            rows = rows[_overlap_spans(st, st, sp)]
        rows = rows[_hits(self.mins[rows], self.maxs[rows], lo, hi)]
        return np.sort(self.ids[rows]).astype(np.int64, copy=False)
