"""The safety event log: every arming, disarming, limit change, fault and stop (docs/safety.md).

The supervisor and the runtime write here from whichever thread acts (the control thread at
tick boundaries, a caller's thread for an emergency stop); the session layer drains the log and
persists it to the session's event table and the audit log. The log itself never touches a
database or a socket (docs/architecture.md): it is a bounded, lock-protected deque plus callbacks.

Callbacks run on the emitting thread, often the control thread: they must return at once and
never block (e.g. ``loop.call_soon_threadsafe(queue.put_nowait, event)``). An exception in a
callback is counted (``callback_errors``) and swallowed, so a faulty subscriber can never stop a
fault from latching.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

DEFAULT_EVENT_CAPACITY = 10_000
"""Undrained events kept (our choice): hours of normal operation; when a session layer stops
draining, the oldest are dropped and counted (``dropped``) instead of growing without bound."""


class EventKind(StrEnum):
    """What happened (the ``kind`` column of the session's event log)."""

    ARMED = "armed"
    ARM_REFUSED = "arm_refused"
    DISARMED = "disarmed"
    FAULT = "fault"
    EMERGENCY_STOP = "emergency_stop"
    STIMULATOR_STOPPED = "stimulator_stopped"
    STOP_UNCONFIRMED = "stop_unconfirmed"
    DEVICE_EVENT = "device_event"
    LIMITS_CHANGED = "limits_changed"
    LIMITS_REFUSED = "limits_refused"
    PARAMETERS_CHANGED = "parameters_changed"
    PROTOCOL_LOADED = "protocol_loaded"
    PROTOCOL_ENDED = "protocol_ended"
    SETPOINTS_MANUAL = "setpoints_manual"
    SETPOINTS_PROTOCOL = "setpoints_protocol"
    """Manual setpoints released: the protocol continues where it waited."""
    PAUSED = "paused"
    RESUMED = "resumed"
    RUNTIME_STARTED = "runtime_started"
    RUNTIME_STOPPED = "runtime_stopped"
    RECORDING_STALLED = "recording_stalled"
    """Nothing was recorded for the grace while armed: the runtime paused and disarmed."""
    RESULTS_APPLIED = "results_applied"
    """A calibration or tuning phase's result now drives a muscle (store it now)."""


@dataclass(frozen=True, slots=True)
class SafetyEvent:
    """One entry: when (runtime clock and wall clock), what, a message for people, and data.

    ``t_s`` is the runtime's clock (monotonic, or virtual in headless runs), comparable with the
    tick records' time base only through ``tick``; ``wall_time_s`` is ``time.time()`` for the
    audit log (monotonic + wall-clock time stamps). ``data`` is
    JSON-ready (str, float, int, bool, None, lists and dicts of them).
    """

    t_s: float
    kind: EventKind
    message: str
    data: Mapping[str, Any] = field(default_factory=dict)
    tick: int = -1
    """The tick at whose boundary it happened (-1: outside a tick, e.g. before the first)."""
    wall_time_s: float = 0.0


class EventLog:
    """Thread-safe, bounded, drainable event queue with a callback hook."""

    def __init__(self, capacity: int = DEFAULT_EVENT_CAPACITY) -> None:
        self._lock = threading.Lock()
        self._events: deque[SafetyEvent] = deque(maxlen=capacity)
        self._callbacks: list[Callable[[SafetyEvent], None]] = []
        self.dropped = 0
        """Events lost because nobody drained the log (capacity reached)."""
        self.callback_errors = 0

    def emit(
        self,
        t_s: float,
        kind: EventKind,
        message: str,
        data: Mapping[str, Any] | None = None,
        *,
        tick: int = -1,
    ) -> SafetyEvent:
        """Append an event and notify the subscribers (on this thread); returns it."""
        event = SafetyEvent(t_s, kind, message, dict(data or {}), tick, time.time())
        with self._lock:
            if len(self._events) == self._events.maxlen:
                self.dropped += 1
            self._events.append(event)
            callbacks = tuple(self._callbacks)
        for callback in callbacks:
            try:
                callback(event)
            except Exception:  # a subscriber never blocks a latch
                self.callback_errors += 1
        return event

    def drain(self) -> list[SafetyEvent]:
        """Every event since the last drain, oldest first (the session layer persists them)."""
        with self._lock:
            events = list(self._events)
            self._events.clear()
        return events

    def subscribe(self, callback: Callable[[SafetyEvent], None]) -> Callable[[], None]:
        """Call ``callback(event)`` for every future event; returns the unsubscribe function."""
        with self._lock:
            self._callbacks.append(callback)

        def unsubscribe() -> None:
            with self._lock:
                if callback in self._callbacks:
                    self._callbacks.remove(callback)

        return unsubscribe
