"""Cutting a stream of query results into batches (pure logic: no grpc, no files).

The ``*Batched`` query rpcs send several results per message, which removes most of the
per-message cost of a gRPC stream. :func:`batched` cuts an iterable into consecutive runs:

* the first run holds at most ``first_count`` items, so the first message leaves early (a
  ``with_data`` query loads each payload from disk); every following run may hold
  ``growth`` times as many as the previous one, up to ``max_count``;
* a run holds at most ``max_bytes`` (the items' ``size``), except that an item larger than
  that alone comes alone in its run, so huge payloads still stream one by one;
* runs are never empty, and their concatenation is the input in its order.

It looks one item ahead, so each run comes with ``last``: True when no item follows (the
caller then needs no further round trip to learn that the stream has ended). When the input
raises, the items before the failing one are still delivered (as a run with ``last`` False),
then the error propagates.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import TypeVar

T = TypeVar("T")

MIB = 1 << 20


@dataclass(frozen=True, slots=True)
class BatchLimits:
    """Bounds of the runs :func:`batched` makes (see the module docstring)."""

    first_count: int = 64
    max_count: int = 1024
    max_bytes: int = 4 * MIB
    growth: int = 4

    def __post_init__(self) -> None:
        if self.first_count < 1 or self.max_count < self.first_count:
            raise ValueError(
                f"need 1 <= first_count <= max_count, got {self.first_count}, {self.max_count}"
            )
        if self.max_bytes < 1 or self.growth < 1:
            raise ValueError(f"need max_bytes >= 1 and growth >= 1, got {self.max_bytes}, "
                             f"{self.growth}")

    def within(self, max_bytes: int) -> BatchLimits:
        """These limits with the byte bound lowered to at most ``max_bytes`` (at least 1)."""
        return BatchLimits(self.first_count, self.max_count, max(1, min(self.max_bytes,
                                                                        max_bytes)),
                           self.growth)


_END = object()


def batched(
    items: Iterable[T], size: Callable[[T], int], limits: BatchLimits = BatchLimits()
) -> Iterator[tuple[list[T], bool]]:
    """Consecutive runs of ``items`` as ``(run, last)`` pairs; see the module docstring."""
    it = iter(items)
    count_cap = limits.first_count
    run: list[T] = []
    run_bytes = 0
    ahead: object = next(it, _END)
    while ahead is not _END:
        item: T = ahead  # type: ignore[assignment]
        nbytes = size(item)
        if run and run_bytes + nbytes > limits.max_bytes:
            yield run, False  # `item` follows
            run, run_bytes = [], 0
            count_cap = min(count_cap * limits.growth, limits.max_count)
        run.append(item)
        run_bytes += nbytes
        try:
            ahead = next(it, _END)
        except Exception:
            yield run, False  # what came before the failing item, then the error
            raise
        if ahead is _END:
            break
        if len(run) >= count_cap or run_bytes >= limits.max_bytes:
            yield run, False
            run, run_bytes = [], 0
            count_cap = min(count_cap * limits.growth, limits.max_count)
    if run:
        yield run, True
