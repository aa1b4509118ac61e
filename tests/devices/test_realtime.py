"""Real-time scheduling of a thread: granted where the host permits it, refused cleanly elsewhere.

Each case runs on a thread of its own that ends at once, so nothing of the test process is left
real-time.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable
from typing import TypeVar

import pytest

from devices.realtime import (
    BACKGROUND_RR_PRIORITY,
    lower_to_background,
    request_background_realtime,
    request_fifo,
)

T = TypeVar("T")
CONTROL_PRIORITY = 50


def on_a_thread(work: Callable[[], T]) -> T:
    """``work()`` on a new thread; its result."""
    results: list[T] = []
    thread = threading.Thread(target=lambda: results.append(work()))
    thread.start()
    thread.join()
    return results[0]


def policy() -> tuple[int, int]:
    """The calling thread's (policy, priority)."""
    return os.sched_getscheduler(0), os.sched_getparam(0).sched_priority


def test_the_background_priority_is_round_robin_at_the_lowest_real_time_priority() -> None:
    def background() -> tuple[bool, tuple[int, int], tuple[int, int]]:
        granted = request_background_realtime()
        inherited = on_a_thread(policy)  # a thread it starts
        return granted, policy(), inherited

    granted, own, inherited = on_a_thread(background)
    if granted:
        assert own == inherited == (os.SCHED_RR, BACKGROUND_RR_PRIORITY)
        assert os.sched_get_priority_min(os.SCHED_RR) == BACKGROUND_RR_PRIORITY
    else:  # the host refuses real-time scheduling: the thread keeps the default policy
        assert own == inherited == (os.SCHED_OTHER, 0)


def lowered() -> tuple[int, int]:
    lower_to_background()
    return policy()


def test_a_worker_of_the_control_thread_goes_down_to_the_background_priority() -> None:
    def worker_of_the_control_thread() -> tuple[bool, tuple[int, int]]:
        if not request_fifo(CONTROL_PRIORITY):
            return False, policy()
        return True, on_a_thread(lowered)

    fifo, worker = on_a_thread(worker_of_the_control_thread)
    if not fifo:
        pytest.skip("the host refuses SCHED_FIFO (needs CAP_SYS_NICE or RLIMIT_RTPRIO)")
    assert worker == (os.SCHED_RR, BACKGROUND_RR_PRIORITY)
