"""The live publisher's window for the clinician UI: the last 10 s of ticks, field by field,
and the session's events newest first; a new session starts empty."""

from __future__ import annotations

import numpy as np

from server.runtime.runtime import RUNTIME_RECORD_FIELDS
from server.services.live_window import WINDOW_TICKS, LiveWindow
from server.station_service import StationStatus

STATUS = StationStatus("s", 1, True, "armed", True, False, [], 0, None, None)


def _rows(first: int, count: int) -> np.ndarray:
    """Rows whose every field holds the row's number."""
    return np.repeat(
        np.arange(first, first + count, dtype=float)[:, None], len(RUNTIME_RECORD_FIELDS), 1
    )


def test_the_window_keeps_the_last_ten_seconds_of_every_field_oldest_first() -> None:
    assert WINDOW_TICKS == 278  # 10 s at Ta = 36 ms
    window = LiveWindow()
    window.restart(1)
    window.add_rows(_rows(0, 200))
    window.add_rows(_rows(200, 200))
    snapshot = window.snapshot(STATUS)
    assert set(snapshot.window) == set(RUNTIME_RECORD_FIELDS)
    theta = snapshot.window["theta"]
    assert theta.tolist() == list(np.arange(400 - WINDOW_TICKS, 400, dtype=float))
    window.add_rows(_rows(400, 1))
    assert theta[-1] == 399.0  # a snapshot is a copy: it does not move with the window


def test_events_come_newest_first_and_a_new_session_starts_empty() -> None:
    window = LiveWindow(events=3)
    window.restart(1)
    window.add_events([{"tick": 1}, {"tick": 2}])
    window.add_events([{"tick": 3}, {"tick": 4}])
    assert [event["tick"] for event in window.snapshot(STATUS).events] == [4, 3, 2]
    window.restart(2)
    window.add_rows(_rows(0, 1))
    window.restart(3)
    snapshot = window.snapshot(STATUS)
    assert snapshot.window == {}
    assert snapshot.events == []
