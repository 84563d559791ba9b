"""server.boxtree.BoxTree: the packed numpy R-tree finds exactly the boxes a full scan finds."""

from __future__ import annotations

import numpy as np
import pytest

from server.boxtree import FAN, LEAF, BoxTree


def scan(ids: np.ndarray, mins: np.ndarray, maxs: np.ndarray, lo: np.ndarray,
         hi: np.ndarray) -> np.ndarray:
    m = np.all(mins <= hi, axis=1) & np.all(maxs >= lo, axis=1)
    return np.sort(ids[m])


@pytest.mark.parametrize("n", [0, 1, LEAF - 1, LEAF * FAN + 7, 20_000])
def test_search_equals_a_full_scan(n: int) -> None:
    rng = np.random.default_rng(n)
    c = rng.uniform(-500, 500, (n, 3))
    h = rng.uniform(0, 40, (n, 3))
    mins, maxs = c - h, c + h
    if n > 10:  # points, infinite and NaN bounds
        maxs[:3] = mins[:3]
        mins[3, 0], maxs[4, 1] = -np.inf, np.inf
        mins[5, 2] = np.nan
    ids = rng.permutation(10 * n + 1)[:n].astype(np.int64)
    tree = BoxTree(ids, mins, maxs)
    boxes = np.concatenate([mins, maxs], axis=1)
    packed = BoxTree.from_boxes(boxes, ids)  # one (n, 6) array
    by_row = BoxTree.from_boxes(boxes)  # ids default to the row numbers
    for _ in range(60):
        q = rng.uniform(-600, 600, 3)
        r = rng.uniform(0, 120, 3)
        lo, hi = q - r, q + r
        got = tree.search(lo, hi)
        assert got.dtype == np.int64
        assert np.array_equal(got, scan(ids, mins, maxs, lo, hi))
        assert np.array_equal(packed.search(lo, hi), got)
        assert np.array_equal(by_row.search(lo, hi), scan(np.arange(n), mins, maxs, lo, hi))
    everything = tree.search(np.full(3, -np.inf), np.full(3, np.inf))
    assert np.array_equal(everything, scan(ids, mins, maxs, np.full(3, -np.inf),
                                           np.full(3, np.inf)))
    assert len(tree) == n - (1 if n > 10 else 0)  # the NaN box is never found


def test_intervals_are_closed() -> None:
    tree = BoxTree(np.array([7]), np.array([[0.0, 0.0, 0.0]]), np.array([[1.0, 1.0, 1.0]]))
    assert tree.search(np.array([1.0, 1.0, 1.0]), np.array([2.0, 2.0, 2.0])).tolist() == [7]
    assert tree.search(np.array([-1.0, -1.0, -1.0]), np.zeros(3)).tolist() == [7]
    assert tree.search(np.array([1.0, 1.0, 1.0 + 1e-9]), np.full(3, 2.0)).tolist() == []
