"""The live publisher's schedule (``next_poll``), on a fake clock: a poll every two control
periods (13.9 Hz, each bringing a new tick), POLL_PHASE_S after a tick's deadline while ticks
run (on the wall clock: the publisher's own time base), and a late poll skips ahead on the same
grid instead of being made up for."""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import Any, cast

import pytest

from control_core.signals import SAMPLE_PERIOD_S
from server.services.live import (
    POLL_INTERVAL_S,
    POLL_PHASE_S,
    POLL_TICKS,
    LivePublisher,
    next_poll,
)
from server.station_service import Station, StationStatus

FIRST_TICK_S = 0.0123
"""The fake runtime's first deadline: an arbitrary phase against the publisher's start."""
POLL_COST_S = 0.004
"""How long each fake poll takes."""


def _latest_deadline(now: float) -> float:
    """The deadline of the newest tick at ``now`` on the fake runtime's grid."""
    return FIRST_TICK_S + math.floor((now - FIRST_TICK_S) / SAMPLE_PERIOD_S) * SAMPLE_PERIOD_S


def _polls(seconds: float, start: float = 0.5) -> list[float]:
    """The times polls are due over ``seconds`` of ticks, each one told the newest deadline."""
    due, polls = start, []
    while due < start + seconds:
        polls.append(due)
        now = due + POLL_COST_S
        due = next_poll(due, now, POLL_INTERVAL_S, _latest_deadline(now))
    return polls


def _phase(t: float) -> float:
    """How long after the tick deadline before it ``t`` lies."""
    return (t - FIRST_TICK_S) % SAMPLE_PERIOD_S


def test_without_ticks_a_poll_follows_one_period_after_the_last() -> None:
    assert pytest.approx(0.072) == POLL_INTERVAL_S
    assert next_poll(10.0, 10.004, POLL_INTERVAL_S) == pytest.approx(10.072)


def test_polls_come_two_ticks_apart_a_quarter_period_after_a_tick() -> None:
    polls = _polls(10.0)
    # 13.9 polls a second, above the UI's 10 Hz (10 s hold 139 periods, one more by the phase).
    assert len(polls) in (139, 140)
    # The first poll is where the publisher started; from the second on, in step with ticks.
    assert _phase(polls[1]) == pytest.approx(POLL_PHASE_S)
    assert all(_phase(t) == pytest.approx(POLL_PHASE_S) for t in polls[1:])
    gaps = [b - a for a, b in itertools.pairwise(polls[1:])]
    assert gaps == pytest.approx([POLL_INTERVAL_S] * len(gaps))
    # Moving into step shifts the first gap by less than half a tick.
    assert abs(polls[1] - polls[0] - POLL_INTERVAL_S) <= SAMPLE_PERIOD_S / 2
    # Every poll after the first finds exactly POLL_TICKS new ticks.
    counts = [
        round((_latest_deadline(b) - _latest_deadline(a)) / SAMPLE_PERIOD_S)
        for a, b in itertools.pairwise(polls[1:])
    ]
    assert set(counts) == {POLL_TICKS}


def test_a_late_poll_skips_to_the_next_time_ahead_on_the_same_grid() -> None:
    due = 1.0 + FIRST_TICK_S + POLL_PHASE_S  # in step
    now = due + 0.3  # this poll took 300 ms
    following = next_poll(due, now, POLL_INTERVAL_S, _latest_deadline(now))
    assert now < following <= now + POLL_INTERVAL_S
    assert _phase(following) == pytest.approx(POLL_PHASE_S)
    # Without ticks too: never one already past, none made up for.
    alone = next_poll(due, now, POLL_INTERVAL_S)
    assert now < alone <= now + POLL_INTERVAL_S
    assert (alone - due) / POLL_INTERVAL_S == pytest.approx(round((alone - due) / POLL_INTERVAL_S))


@dataclass
class _Clock:
    virtual: bool


@dataclass
class _Runtime:
    clock: _Clock


@dataclass
class _View:
    runtime: _Runtime
    session_id: int = 2  # not the status's session: the poll reads no ring


@dataclass
class _Station:
    """A station whose newest tick woke 0.5 ms after its deadline at 10 s."""

    view: _View
    running: bool = True

    def status(self) -> StationStatus:
        latest = {"wake_s": 10.0005, "lateness_s": 0.0005}
        return StationStatus("s", 1, self.running, "armed", True, False, [], 7, None, latest)


def _deadline_seen(*, virtual: bool = False, running: bool = True, in_step: bool = True) -> Any:
    station = _Station(_View(_Runtime(_Clock(virtual))), running)
    publisher = LivePublisher(cast(Station, station), in_step=in_step)
    publisher.publish_once()
    return publisher.tick_deadline


def test_a_poll_takes_the_newest_tick_s_deadline_only_from_a_running_wall_clock_runtime() -> None:
    assert _deadline_seen() == pytest.approx(10.0)
    assert _deadline_seen(virtual=True) is None  # another time base than the publisher's
    assert _deadline_seen(running=False) is None
    assert _deadline_seen(in_step=False) is None  # the bench's comparison
