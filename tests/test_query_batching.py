"""server.batching: query results cut into bounded batches (pure logic, no grpc)."""

from __future__ import annotations

import itertools
from collections.abc import Iterator

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from server.batching import BatchLimits, batched

limits_st = st.builds(
    lambda first, extra, max_bytes, growth: BatchLimits(first, first + extra, max_bytes, growth),
    st.integers(1, 6),
    st.integers(0, 10),
    st.integers(1, 60),
    st.integers(1, 4),
)


@settings(max_examples=300, deadline=None)
@given(sizes=st.lists(st.integers(0, 30), max_size=60), limits=limits_st)
def test_runs_partition_the_input_within_the_bounds(sizes: list[int], limits: BatchLimits) -> None:
    items = list(enumerate(sizes))  # distinct items, so order and duplicates are visible
    out = list(batched(items, lambda it: it[1], limits))
    runs = [run for run, _ in out]
    assert [it for run in runs for it in run] == items  # everything, once, in order
    assert all(runs)  # never an empty run
    assert [last for _, last in out] == [i == len(out) - 1 for i in range(len(out))]
    cap = limits.first_count
    for k, run in enumerate(runs):
        total = sum(size for _, size in run)
        assert len(run) <= cap
        assert total <= limits.max_bytes or len(run) == 1  # only a lone item may exceed it
        if k + 1 < len(runs):  # a run ends early only when the next item would not fit
            nxt = runs[k + 1][0][1]
            assert (len(run) == cap or total >= limits.max_bytes
                    or total + nxt > limits.max_bytes)
        cap = min(cap * limits.growth, limits.max_count)


def test_counts_grow_from_the_first_batch_to_the_maximum() -> None:
    sizes = [len(run) for run, _ in batched(range(40), lambda _: 1, BatchLimits(2, 10, 1000, 3))]
    assert sizes == [2, 6, 10, 10, 10, 2]


def test_an_item_above_the_byte_bound_comes_alone() -> None:
    sizes = [5, 5, 100, 5, 5, 5]
    out = list(batched(sizes, lambda s: s, BatchLimits(10, 10, max_bytes=12)))
    assert [run for run, _ in out] == [[5, 5], [100], [5, 5], [5]]


def test_the_first_batch_needs_only_its_items_and_one_more() -> None:
    pulled: list[int] = []

    def lazy() -> Iterator[int]:
        for i in itertools.count():
            pulled.append(i)
            yield i

    runs = batched(lazy(), lambda _: 1, BatchLimits(first_count=3))
    first, last = next(runs)
    assert (first, last) == ([0, 1, 2], False)
    assert pulled == [0, 1, 2, 3]  # one look-ahead item, not the whole (endless) input


def test_items_before_a_failing_one_are_delivered_then_the_error() -> None:
    def failing() -> Iterator[int]:
        yield from range(5)
        raise OSError("disk gone")

    runs = batched(failing(), lambda _: 1, BatchLimits(first_count=2, max_count=100))
    assert next(runs) == ([0, 1], False)
    assert next(runs) == ([2, 3, 4], False)
    with pytest.raises(OSError, match="disk gone"):
        next(runs)


def test_an_error_on_the_first_item_propagates_without_a_batch() -> None:
    def failing() -> Iterator[int]:
        raise OSError("nothing readable")
        yield 0  # pragma: no cover  (makes this a generator)

    with pytest.raises(OSError, match="nothing readable"):
        next(batched(failing(), lambda _: 1))


def test_no_items_no_batches() -> None:
    assert list(batched([], lambda _: 1)) == []


def test_limits_are_checked_and_lowered() -> None:
    with pytest.raises(ValueError, match="first_count"):
        BatchLimits(first_count=0)
    with pytest.raises(ValueError, match="first_count"):
        BatchLimits(first_count=10, max_count=5)
    with pytest.raises(ValueError, match="max_bytes"):
        BatchLimits(max_bytes=0)
    base = BatchLimits(first_count=3, max_count=9, max_bytes=100, growth=2)
    assert base.within(40) == BatchLimits(3, 9, 40, 2)
    assert base.within(1000) == base
    assert base.within(-5).max_bytes == 1
