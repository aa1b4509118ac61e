"""The last seconds of a session for the clinician UI: what the live publisher hands its
listeners at every poll (a rolling window of tick rows and the session's events so far).

The publisher thread owns a :class:`LiveWindow` (no lock: only that thread writes it) and
gives each listener a :class:`LiveSnapshot` it builds once per poll; the snapshot's arrays are
copies, so a listener may keep it while the window moves on.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from control_core.signals import SAMPLE_PERIOD_S
from server.runtime.runtime import RUNTIME_RECORD_FIELDS
from server.station_service import StationStatus

WINDOW_S = 10.0
"""Seconds of ticks a snapshot holds (what the UI's plots show)."""

WINDOW_TICKS = round(WINDOW_S / SAMPLE_PERIOD_S)

EVENT_HISTORY = 256
"""The newest events a snapshot holds (a session logs a handful per phase)."""


@dataclass(frozen=True, slots=True)
class LiveSnapshot:
    """The station at one poll: its status, the window and the events, newest first."""

    status: StationStatus
    window: Mapping[str, np.ndarray]
    events: list[dict[str, Any]] = field(default_factory=list)


LiveListener = Callable[[LiveSnapshot], None]
"""Called on the publisher thread at every poll; must not block (hand the snapshot on)."""


class LiveWindow:
    """The rolling window of one session's tick rows and its event history."""

    def __init__(self, ticks: int = WINDOW_TICKS, events: int = EVENT_HISTORY) -> None:
        self._rows: deque[np.ndarray] = deque(maxlen=ticks)
        self._events: deque[dict[str, Any]] = deque(maxlen=events)
        self.session_id: int | None = None

    def restart(self, session_id: int) -> None:
        """A new session: forget the previous one's rows and events."""
        self.session_id = session_id
        self._rows.clear()
        self._events.clear()

    def add_rows(self, rows: np.ndarray) -> None:
        self._rows.extend(rows)

    def add_events(self, events: list[dict[str, Any]]) -> None:
        self._events.extend(events)

    def snapshot(self, status: StationStatus) -> LiveSnapshot:
        """Copies of the window (one array per recorded field, oldest first) and the events."""
        if self._rows:
            table = np.array(self._rows, dtype=float)
            window = {name: table[:, i] for i, name in enumerate(RUNTIME_RECORD_FIELDS)}
        else:
            window = {}
        return LiveSnapshot(status, window, list(reversed(self._events)))
