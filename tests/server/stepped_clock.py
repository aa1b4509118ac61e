"""A monotonic clock that moves only when the test says so (for time-based logic, no sleeps)."""

from __future__ import annotations


class SteppedClock:
    """Monotonic seconds, advanced by the test."""

    def __init__(self, start_s: float = 1000.0) -> None:
        self.now_s = start_s

    def __call__(self) -> float:
        return self.now_s

    def advance(self, seconds: float) -> None:
        self.now_s += seconds
