"""The live view: decimated tick records and events from the runtime to any number of clients.

docs/architecture.md and docs/decisions.md: the control thread only writes the ring (and
appends each event to the live view's bounded deque, ``LiveView.events``); one
publisher thread reads them every :data:`POLL_INTERVAL_S`, keeps every :data:`DECIMATION`-th
tick (by sequence number, so a row is always the same tick of the session's recording) and
hands each message to every client's bounded asyncio queue with
``loop.call_soon_threadsafe``; a full queue drops its oldest message. A slow client therefore
loses stale live data, never the recording (the recorder reads the ring on its own) and never
slows the control thread or the other clients.

The wire format (JSON text messages ``schema``, ``ticks``, ``events``, ``status``) is described
field by field in docs/live-stream.md and, as JSON Schemas, by ``GET /api/v1/live/schema``
(:mod:`server.api.live_messages`). Each poll sends, in this order: the new rows (one ``ticks``
message), the new events (one ``events`` message), then the status if it changed. Event times
are session time and UTC wall time (:mod:`server.session_clock`), never the runtime's clock.

The same thread feeds the clinician UI: at every poll each listener (:meth:`LivePublisher.listen`)
is handed one :class:`~server.services.live_window.LiveSnapshot` (the last 10 s of ticks, the
status, the events newest first), built once for all of them; a listener only hands it on, so
the UI's tabs never slow the WebSocket clients. Polls run on a fixed schedule (not a pause after
each), so the rate is the poll rate whatever a poll costs, and a late poll is not made up for.
The schedule keeps in step with the control loop's ticks (:func:`next_poll`): a poll, and the
UI work it sets off, falls between two ticks, not on one.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from control_core.signals import SAMPLE_PERIOD_S
from server.code_legends import legends_document
from server.json_values import json_ready
from server.runtime.runtime import RUNTIME_RECORD_FIELDS
from server.safety.events import SafetyEvent
from server.services.live_window import LiveListener, LiveWindow
from server.session_clock import SessionClock
from server.station_service import LiveView, Station, StationStatus

DECIMATION = 3
"""Every 3rd tick: ≈ 9.3 Hz at Ta = 36 ms, smooth for a plot, a third of the bandwidth."""

POLL_TICKS = 2
"""Control periods between two polls of the publisher."""

POLL_INTERVAL_S = POLL_TICKS * SAMPLE_PERIOD_S
"""How often the publisher reads the ring (72 ms, 13.9 Hz): every poll brings a new tick, so
the UI's live numbers can change 13.9 times a second, above its 10 Hz goal with a margin for a
late poll; a WebSocket message still holds at most one decimated row (every 3rd tick), and a
poll without one sends none."""

POLL_PHASE_S = SAMPLE_PERIOD_S / 4
"""While a session runs on the wall clock, polls fall this long (9 ms) after a tick's deadline:
the tick is computed by then (about 1 ms), and the UI's refreshes that follow the poll (a few
ms) end long before the next deadline, so the control thread does not wake up to a GIL that the
UI's threads hold."""

CLIENT_QUEUE_MESSAGES = 64
"""Messages a client may fall behind (≈ 6 s) before its oldest are dropped."""

FIELDS = ("seq", *RUNTIME_RECORD_FIELDS)

logger = logging.getLogger(__name__)


@dataclass(eq=False)
class Subscription:
    """One client's queue on its event loop; ``dropped`` counts messages it lost."""

    loop: asyncio.AbstractEventLoop
    queue: asyncio.Queue[str] = field(
        default_factory=lambda: asyncio.Queue(maxsize=CLIENT_QUEUE_MESSAGES)
    )
    dropped: int = 0

    def offer(self, message: str) -> None:
        """Put ``message``, dropping the oldest when full (runs on the client's loop)."""
        if self.queue.full():
            self.queue.get_nowait()
            self.dropped += 1
        self.queue.put_nowait(message)


def next_poll(
    previous: float, now: float, period: float, tick_deadline: float | None = None
) -> float:
    """When the poll after the one due at ``previous`` is due (``now``: the time it ended).

    One ``period`` later; while ticks run on the same clock (``tick_deadline``: the newest
    tick's deadline), moved to the nearest :data:`POLL_PHASE_S` after a tick deadline (by at
    most half a control period). A poll that ends past the next one's time skips to the next
    time still ahead: polls are never made up for.
    """
    due = previous + period
    if tick_deadline is not None:
        ticks = round((due - tick_deadline - POLL_PHASE_S) / SAMPLE_PERIOD_S)
        due = tick_deadline + POLL_PHASE_S + ticks * SAMPLE_PERIOD_S
    if due <= now:
        due += math.floor((now - due) / period + 1.0) * period
    return due


def _number(value: float) -> float | None:
    return value if math.isfinite(value) else None


def event_message(event: SafetyEvent, clock: SessionClock) -> dict[str, Any]:
    """One entry of an ``events`` message: session time and UTC, never the runtime's clock."""
    t_s = clock.session_time_s(event.t_s)
    return {
        "t_s": t_s,
        "occurred_at": clock.utc(t_s).isoformat(),
        "tick": event.tick,
        "kind": event.kind.value,
        "message": event.message,
        "data": json_ready(dict(event.data)),
    }


class LivePublisher:
    """The publisher thread between the station's ring and the WebSocket clients."""

    def __init__(
        self,
        station: Station,
        *,
        decimation: int = DECIMATION,
        poll_interval_s: float = POLL_INTERVAL_S,
        in_step: bool = True,
        recording_problem: Callable[[], str | None] = lambda: None,
    ) -> None:
        """``in_step``: polls keep in step with the ticks (:func:`next_poll`); False only to
        measure what that is worth (bench/ui_latency.py)."""
        self.station = station
        self.in_step = in_step
        self.recording_problem = recording_problem
        self.decimation = decimation
        self.poll_interval_s = poll_interval_s
        self.schema = json.dumps(
            {
                "type": "schema",
                "fields": list(FIELDS),
                "decimation": decimation,
                "period_s": SAMPLE_PERIOD_S,
                "legends": legends_document(),
            }
        )
        self._lock = threading.Lock()
        self._subscriptions: list[Subscription] = []
        self._stopping = threading.Event()
        self._thread: threading.Thread | None = None
        self._ring: object | None = None
        self._next = 0
        self._status: dict[str, object] | None = None
        self.status_text: str | None = None
        """The last status message (a new client gets it after the schema)."""
        self.messages = 0
        """Messages published so far (to all clients)."""
        self.window = LiveWindow()
        self._listeners: list[LiveListener] = []
        self.tick_deadline: float | None = None
        """The newest tick's deadline on this thread's clock (``time.monotonic``) at the last
        poll; None while no runtime ticks on the wall clock."""

    def listen(self, listener: LiveListener) -> None:
        """Call ``listener`` with a snapshot at every poll from now on (on this thread)."""
        with self._lock:
            self._listeners.append(listener)

    def unlisten(self, listener: LiveListener) -> None:
        with self._lock:
            if listener in self._listeners:
                self._listeners.remove(listener)

    def subscribe(self, loop: asyncio.AbstractEventLoop) -> Subscription:
        """A new client on ``loop`` (its queue receives every message from now on)."""
        subscription = Subscription(loop)
        with self._lock:
            self._subscriptions.append(subscription)
        return subscription

    def unsubscribe(self, subscription: Subscription) -> None:
        with self._lock:
            if subscription in self._subscriptions:
                self._subscriptions.remove(subscription)

    def start(self) -> LivePublisher:
        self._thread = threading.Thread(target=self._run, name="live-publisher", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stopping.set()
        if self._thread is not None:
            self._thread.join()

    def _run(self) -> None:
        due = time.monotonic()
        while True:
            due = next_poll(due, time.monotonic(), self.poll_interval_s, self.tick_deadline)
            if self._stopping.wait(max(0.0, due - time.monotonic())):
                return
            self.publish_once()

    def publish_once(self) -> None:
        """Read what the ring holds since the last call and fan it out."""
        view = self.station.view
        # The status before the rows: if it says the runtime stopped, every row it wrote is
        # read below.
        status = self.station.status()
        latest = status.latest
        wall_clock = view is not None and not view.runtime.clock.virtual
        self.tick_deadline = (
            latest["wake_s"] - latest["lateness_s"]
            if self.in_step and wall_clock and status.running and latest is not None
            else None
        )
        if view is not None and status.session_id == view.session_id:
            self._publish_view(view, status)
        # else a session began in between: its view next time
        self._notify(status)

    def _publish_view(self, view: LiveView, status: StationStatus) -> None:
        if view.ring is not self._ring:
            self._ring, self._next = view.ring, 0  # a new session: its ticks from 0
            self.window.restart(view.session_id)
        batch = view.ring.read(self._next)
        self._next = batch.next
        self.window.add_rows(batch.rows)
        rows = [
            [float(seq), *(_number(float(x)) for x in row)]
            for seq, row in enumerate(batch.rows, start=batch.first)
            if seq % self.decimation == 0
        ]
        if rows:
            self._send({"type": "ticks", "session_id": view.session_id, "rows": rows})
        if view.events:
            events = [
                event_message(view.events.popleft(), view.session_clock)
                for _ in range(len(view.events))
            ]
            self.window.add_events(events)
            self._send({"type": "events", "session_id": view.session_id, "events": events})
        current: dict[str, object] = {
            "type": "status",
            "session_id": status.session_id,
            "running": status.running,
            "supervisor": status.supervisor,
            "phase": status.phase,
            "recording": self.recording_problem(),
        }
        if current != self._status:
            self._status = current
            self.status_text = self._send(current)

    def _notify(self, status: StationStatus) -> None:
        with self._lock:
            listeners = list(self._listeners)
        if not listeners:
            return
        snapshot = self.window.snapshot(status)
        for listener in listeners:
            try:
                listener(snapshot)
            except Exception:  # a listener's bug must not stop the live stream
                logger.exception("live listener %r failed", listener)

    def _send(self, message: dict[str, object]) -> str:
        text = json.dumps(message, allow_nan=False)
        self.messages += 1
        with self._lock:
            subscriptions = list(self._subscriptions)
        for subscription in subscriptions:
            try:
                subscription.loop.call_soon_threadsafe(subscription.offer, text)
            except RuntimeError:  # its loop closed: the client is gone
                self.unsubscribe(subscription)
        return text
