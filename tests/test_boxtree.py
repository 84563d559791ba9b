"""server.boxtree.BoxTree: the packed numpy R-tree finds exactly the boxes a full scan finds."""

from __future__ import annotations

import numpy as np
import pytest

from server.boxtree import FAN, GROUP, LEAF, BoxTree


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


def scan_spans(ids: np.ndarray, mins: np.ndarray, maxs: np.ndarray, stamps: np.ndarray,
               lo: np.ndarray, hi: np.ndarray, spans: list[tuple[int, int]]) -> np.ndarray:
    m = np.all(mins <= hi, axis=1) & np.all(maxs >= lo, axis=1)
    t = np.zeros(ids.size, dtype=bool)
    for a, b in spans:
        t |= (stamps >= a) & (stamps <= b)
    return np.sort(ids[m & t])


@pytest.mark.parametrize("n", [0, 5, LEAF * FAN + 3, 3 * GROUP + 123])
def test_search_with_stamp_spans_equals_a_full_scan(n: int) -> None:
    rng = np.random.default_rng(n + 1)
    # a random walk (place follows time, as a robot's data), some boxes far off, ties
    # and extreme stamps
    c = np.cumsum(rng.normal(0, 2.0, (n, 3)), axis=0)
    c[::97] = rng.uniform(-300, 300, (c[::97].shape[0], 3))
    h = rng.uniform(0, 10, (n, 3))
    mins, maxs = c - h, c + h
    stamps = np.sort(rng.integers(-10**12, 10**12, n)).astype(np.int64)
    if n > 10:
        stamps[3] = stamps[4]
        stamps[0], stamps[-1] = np.iinfo(np.int64).min, np.iinfo(np.int64).max
        mins[5, 0] = np.nan  # never found
    ids = rng.permutation(3 * n + 1)[:n].astype(np.int64)
    tree = BoxTree.from_boxes(np.concatenate([mins, maxs], axis=1), ids, stamps)
    assert tree.has_stamps == (n > 0)
    for _ in range(80):
        q = c[rng.integers(0, n)] if n else np.zeros(3)
        r = rng.uniform(0, 60, 3)
        lo, hi = q - r, q + r
        spans = []
        for _ in range(int(rng.integers(1, 4))):
            a = int(rng.integers(-2 * 10**12, 2 * 10**12))
            spans.append((a, a + int(rng.integers(0, 4 * 10**11))))
        if rng.random() < 0.1:
            spans.append((int(np.iinfo(np.int64).min), int(np.iinfo(np.int64).min)))
        got = tree.search(lo, hi, spans)
        assert got.dtype == np.int64
        assert np.array_equal(got, scan_spans(ids, mins, maxs, stamps, lo, hi, spans))
        # level by level: the same boxes; the hit leaves bound what the search finds
        tops = tree.tops(lo, hi, spans)
        leaves = tree.leaves(tops, lo, hi, spans)
        assert np.array_equal(tree.boxes(leaves, lo, hi, spans), got)
        assert got.size <= tree.leaf_boxes(leaves) <= min(leaves.size * LEAF, tree.n)
        assert tree.leaf_boxes(leaves) == sum(min(LEAF, tree.n - int(k) * LEAF) for k in leaves)
        assert leaves.size <= tops.size * FAN and tops.size <= tree.top_count
        assert np.array_equal(tree.search(lo, hi), scan(ids, mins, maxs, lo, hi))
    assert tree.search(np.full(3, -np.inf), np.full(3, np.inf), []).size == 0


def test_spans_need_a_tree_with_stamps() -> None:
    tree = BoxTree(np.array([7]), np.zeros((1, 3)), np.ones((1, 3)))
    assert not tree.has_stamps
    with pytest.raises(ValueError, match="no stamps"):
        tree.search(np.zeros(3), np.ones(3), [(0, 1)])
