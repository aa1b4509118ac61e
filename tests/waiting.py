"""Waiting on a condition with a deadline: how tests meet threads, ptys and subprocesses.

No test sleeps and hopes; it polls a condition briefly and fails with a clear message at the
deadline, so a slow machine makes a test slower, never wrong.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterable
from typing import TypeVar

import pytest

DEFAULT_TIMEOUT_S = 10.0
"""Generous: a condition that holds returns at once; only a failing test waits this long."""

POLL_S = 0.002

T = TypeVar("T")


def wait_until(
    predicate: Callable[[], bool],
    timeout_s: float = DEFAULT_TIMEOUT_S,
    *,
    what: str = "the condition",
) -> float:
    """Seconds until ``predicate`` held; fails the test at the deadline."""
    start = time.monotonic()
    while not predicate():
        if time.monotonic() - start > timeout_s:
            pytest.fail(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(POLL_S)
    return time.monotonic() - start


def holds_within(predicate: Callable[[], bool], timeout_s: float) -> bool:
    """Whether ``predicate`` becomes true within ``timeout_s`` (to show that something does
    *not* happen: the whole time is waited)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(POLL_S)
    return predicate()


def gathered(into: list[T], more: Iterable[T]) -> list[T]:
    """``into`` after appending ``more``: for a predicate that collects while it waits."""
    into.extend(more)
    return into


def held(
    call: Callable[[], T], timeout_s: float = DEFAULT_TIMEOUT_S
) -> tuple[threading.Event, Callable[[], T]]:
    """``call``, made to wait until the returned event is set: a thread that runs it stops at a
    known point until the test lets it go (failing if the test never does)."""
    release = threading.Event()

    def held_call() -> T:
        assert release.wait(timeout_s), f"not released within {timeout_s} s"
        return call()

    return release, held_call
