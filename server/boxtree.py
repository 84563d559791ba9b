"""A static packed R-tree over axis-aligned 3-D boxes, bulk loaded and searched with numpy.

Sort-Tile-Recursive packing: the boxes are sorted into vertical slabs by the x of their
centres, each slab by y, and cut into leaves of :data:`LEAF` consecutive boxes; runs of
:data:`FAN` consecutive leaves form the upper level. Building is two sorts and two
``reduceat`` passes (no Python loop per box, unlike inserting into ``rtree``); a search tests
the upper-level boxes, then the leaves under the hits, then the boxes of the hit leaves, all
vectorised. Intervals are closed: a box touching the search box is found (as ``rtree``).

Pure: numpy only.
"""

from __future__ import annotations

import math

import numpy as np

LEAF = 32
FAN = 32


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


def _str_order(mins: np.ndarray, maxs: np.ndarray) -> np.ndarray:
    """Sort-Tile-Recursive order: slabs by centre x (quantiles of a sample), y within each
    slab; one argsort of a composite key. Only the search speed depends on it."""
    n = mins.shape[0]
    with np.errstate(all="ignore"):  # in place where possible: fewer fresh temporaries
        cx = np.add(mins[:, 0], maxs[:, 0])
        slabs = max(1, math.ceil(math.sqrt(math.ceil(n / LEAF))))
        sample = np.sort(cx[:: max(1, n // 16384)])
        edges = sample[(np.arange(1, slabs) * sample.size) // slabs]
        key = np.searchsorted(edges, cx).astype(np.float64)
        cy = np.add(mins[:, 1], maxs[:, 1], out=cx)  # cx is no longer needed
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
    def from_boxes(cls, boxes: np.ndarray, ids: np.ndarray | None = None) -> BoxTree:
        """The tree of ``boxes`` (float64[n, 6]: min xyz, max xyz) with ids ``ids``
        (default: the row numbers 0..n-1)."""
        self = cls.__new__(cls)
        self._pack(None if ids is None else np.asarray(ids, dtype=np.int64).reshape(-1),
                   np.asarray(boxes, dtype=np.float64).reshape(-1, 6))
        return self

    def _pack(self, ids: np.ndarray | None, boxes: np.ndarray) -> None:
        # a NaN bound never passes a closed interval test, so such a box is never found
        if np.isnan(boxes).any():
            ok = np.flatnonzero(~np.isnan(boxes).any(axis=1))
            ids, boxes = (ok if ids is None else ids[ok]), boxes[ok]
        n = self.n = boxes.shape[0]
        order = _str_order(boxes[:, :3], boxes[:, 3:]) if n else np.zeros(0, dtype=np.int64)
        self.ids = order if ids is None else ids[order]
        packed = boxes[order]  # one gather of whole rows; mins and maxs are views of it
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

    def __len__(self) -> int:
        return self.n

    def search(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """Sorted ids of the boxes intersecting the closed box ``lo..hi`` (float[3] each)."""
        lo = np.asarray(lo, dtype=np.float64).reshape(3)
        hi = np.asarray(hi, dtype=np.float64).reshape(3)
        if self.n == 0:
            return np.zeros(0, dtype=np.int64)
        tops = np.flatnonzero(_hits(self.top_min, self.top_max, lo, hi))
        if tops.size == 0:
            return np.zeros(0, dtype=np.int64)
        leaves = _ranges(tops * FAN, np.minimum((tops + 1) * FAN, self.nleaf))
        leaves = leaves[_hits(self.leaf_min[leaves], self.leaf_max[leaves], lo, hi)]
        if leaves.size == 0:
            return np.zeros(0, dtype=np.int64)
        rows = _ranges(leaves * LEAF, np.minimum((leaves + 1) * LEAF, self.n))
        rows = rows[_hits(self.mins[rows], self.maxs[rows], lo, hi)]
        return np.sort(self.ids[rows])
