"""Session time: seconds since a session's runtime started, and the UTC wall time of it.

The runtime stamps its events on its own clock (monotonic, or virtual in headless runs), which
means nothing outside the process. When a session's runtime begins, the session service reads
that clock and the UTC wall clock once, together (:meth:`SessionClock.read`); every event saved,
streamed or exported is then given as session time (``t_s``: runtime clock − the origin) and
UTC wall time (``occurred_at``: the UTC origin + session time). The control thread never reads
the wall clock for this. Session time 0 is when the runtime began, at the session's first
arming; its first tick follows once the devices have started (on the virtual clock: one period
later), and tick k of the recording runs at its ``wake_s`` − the origin, about k × Ta after
the first (later by the periods overruns skipped).
On the virtual clock a run goes faster than real time, so its UTC times are the times the
events would have had at real speed, counted from the real start.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta

from server.runtime.clock import Clock


@dataclass(frozen=True, slots=True)
class SessionClock:
    """The origin of a session's time on its runtime's clock and on the UTC wall clock."""

    runtime_origin_s: float
    """The runtime's clock at session time 0 (seconds)."""
    utc_origin: datetime
    """The UTC wall time at session time 0 (timezone-aware)."""

    @classmethod
    def read(cls, clock: Clock) -> SessionClock:
        """Session time 0 is now: ``clock`` and the wall clock, read back to back."""
        runtime_s = clock.now_ns() / 1e9
        return cls(runtime_s, datetime.fromtimestamp(time.time(), UTC))

    def session_time_s(self, runtime_s: float) -> float:
        """The session time of ``runtime_s`` (a time on the runtime's clock)."""
        return runtime_s - self.runtime_origin_s

    def utc(self, session_time_s: float) -> datetime:
        """The UTC wall time at ``session_time_s``."""
        return self.utc_origin + timedelta(seconds=session_time_s)
