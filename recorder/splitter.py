"""When to close the current file of a mission and start the next one (pure decisions).

A mission is split into several complete project files by size (bytes written into the
current file) and/or by duration (seconds since the current file was opened). A file is never
split before it holds at least one message, so a single message larger than ``max_size``
still lands somewhere and splitting always makes progress.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum


class SplitReason(Enum):
    SIZE = "size"
    DURATION = "duration"


@dataclass(frozen=True, slots=True)
class SplitPolicy:
    max_size: int | None = None  # bytes per file
    max_duration: float | None = None  # seconds per file

    def __post_init__(self) -> None:
        if self.max_size is not None and self.max_size <= 0:
            raise ValueError(f"max_size must be positive, got {self.max_size}")
        if self.max_duration is not None and self.max_duration <= 0:
            raise ValueError(f"max_duration must be positive, got {self.max_duration}")

    @property
    def enabled(self) -> bool:
        return self.max_size is not None or self.max_duration is not None

    def due(
        self, *, size: int, elapsed_s: float, messages: int, incoming: int = 0
    ) -> SplitReason | None:
        """Why the current file should be closed before writing the next message, or None.

        ``size``: bytes in the current file; ``elapsed_s``: seconds since it was opened;
        ``messages``: messages written into it; ``incoming``: bytes of the next message
        (a file is closed when the next message would take it past ``max_size``).
        """
        if messages <= 0:
            return None
        if self.max_size is not None and size + incoming > self.max_size:
            return SplitReason.SIZE
        if self.max_duration is not None and elapsed_s >= self.max_duration:
            return SplitReason.DURATION
        return None

    def next_deadline(self, elapsed_s: float) -> float | None:
        """Seconds until a duration split is due (None without max_duration)."""
        if self.max_duration is None:
            return None
        return max(0.0, self.max_duration - elapsed_s)
