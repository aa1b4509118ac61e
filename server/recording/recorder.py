"""The recorder: every tick record of a session, from the ring buffer into the database.

docs/architecture.md: the control thread only appends records to the
:class:`~server.runtime.ring_buffer.RingBuffer`; the recorder reads them on its own threads and
commits them as chunks (:func:`server.db.recording.append_recording_chunk`), one transaction
per chunk, so that a killed process loses at most the rows not yet committed. The events
handed to :meth:`Recorder.add_events` (the session's monitor passes the supervisor's) go to the
session's event log in the same transactions, in order; while writes fail they wait in memory.

Two threads, so that a slow or unreachable database never makes the ring overrun:

* the **reader** copies new rows out of the ring every ``poll_interval_s`` (it never touches
  the database) into a bounded pending buffer;
* the **writer** commits a chunk when ``chunk_ticks`` rows are pending (at most one second of
  ticks) or the oldest pending row has waited ``flush_interval_s``.

Write errors are of three kinds (:func:`~server.db.write_errors.write_error_kind`):

* **transient** (connection refused, server restart, SQLite busy): an outage, retried with
  exponential backoff while the reader keeps buffering;
* **storage** (disk full, read-only file system or database, permission denied): a
  ``recording_fault`` at the first failure, not an outage that is silently retried; the writer
  then tries again every ``retry_max_s`` only to notice when space or rights are back;
* anything else (a chunk that does not continue the recording: a bug) stops the writer.

While a write fails, :attr:`RecorderStats.write_error` names it and
:meth:`Recorder.unrecorded_since_s` tells the session since when nothing was committed (on the
runtime's clock, ``now_s``), so that it pauses stimulation after its grace.

Nothing is lost silently. A tick that never reaches the database (the ring overran, or the
pending buffer filled during a long outage) is written as a row of NaN, so that row ``i`` of
the recording is still tick ``first_tick + i``, and a ``recording_dropped`` event says which
ticks and why; a full buffer or an error that retrying cannot cure is also a
``recording_fault`` event and :attr:`RecorderStats.fault`. Failing writes that ended (either
kind) are a ``recording_outage`` event (how long, how many attempts).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any, NamedTuple, Protocol

import numpy as np
from sqlalchemy.orm import Session

from control_core.errors import ParameterError
from control_core.signals import SAMPLE_PERIOD_S
from server.db.errors import NotFoundError
from server.db.models import Event, StimulationSession
from server.db.recording import append_recording_chunk, last_recording_chunk
from server.db.repository import add_event
from server.db.write_errors import STORAGE, TRANSIENT, describe_error, write_error_kind
from server.json_values import json_ready
from server.runtime.emg_ring import EmgRing
from server.runtime.ring_buffer import RingBuffer
from server.session_clock import SessionClock

logger = logging.getLogger(__name__)

MAX_CHUNK_TICKS = math.floor(1.0 / SAMPLE_PERIOD_S)
"""27 ticks = 0.972 s at Ta = 36 ms: a chunk never holds more than one second of ticks."""

DEFAULT_FLUSH_INTERVAL_S = 0.5
"""A pending row waits at most this long before it is committed (our choice): with the poll
interval and a commit it stays well inside the one second a crash may lose."""

DEFAULT_POLL_INTERVAL_S = 0.05
"""How often the reader copies rows out of the ring: 1-2 ticks, far within any ring capacity."""

DEFAULT_BUFFER_S = 300.0
"""Pending rows kept while the database is unreachable (our choice): five minutes of ticks,
about 5 MB for the 72-column tick record, enough to ride out a clinic server's restart."""

DEFAULT_RETRY_INITIAL_S = 0.1
DEFAULT_RETRY_MAX_S = 5.0
"""Backoff between attempts after a transient database error: doubling from 0.1 s to 5 s. After
a storage error the writer tries again every ``retry_max_s``, to notice that writing works."""

COMMIT_STALL_S = 1.0
"""A commit still running after this long counts as failing (a commit normally takes a few ms;
SQLite's busy timeout or a dead TCP peer can hold one for many seconds without an error)."""

DEFAULT_STOP_TIMEOUT_S = 10.0
"""How long :meth:`Recorder.stop` keeps trying to save what is pending before it gives up."""

EVENT_KIND_LENGTH = Event.__table__.c.kind.type.length  # type: ignore[attr-defined]  # a String
"""The event log's ``kind`` column width; longer kinds are cut so that they can be saved."""

RECORDING_DROPPED = "recording_dropped"
RECORDING_FAULT = "recording_fault"
RECORDING_OUTAGE = "recording_outage"
RECORDING_EVENT_KINDS = (RECORDING_DROPPED, RECORDING_FAULT, RECORDING_OUTAGE)
"""The kinds of event the recorder itself writes to the session's event log."""

DROP_RING_OVERRUN = "ring_overrun"
"""``reason`` of a drop: the reader fell behind the ring by more than its capacity."""
DROP_BUFFER_FULL = "buffer_full"
"""``reason`` of a drop: the database was unreachable until the pending buffer filled."""


RUNTIME_CLOCK_FIELD = "wake_s"
"""The tick record's time on the runtime's clock (its wake-up): what a session clock converts."""


class SourceEvent(Protocol):
    """What an event source yields (``server.safety.events.SafetyEvent`` is one)."""

    @property
    def t_s(self) -> float: ...
    @property
    def kind(self) -> str: ...
    @property
    def message(self) -> str: ...
    @property
    def data(self) -> Mapping[str, Any] | None: ...


SessionFactory = Callable[[], Session]


class SessionEvent(NamedTuple):
    """One row of the session's event log, as the recorder will save it."""

    t_s: float
    kind: str
    message: str = ""
    data: dict[str, Any] | None = None


@dataclass(frozen=True, slots=True)
class RecorderConfig:
    """Chunk policy, buffer bound and retry policy; the defaults are the station's."""

    chunk_ticks: int = MAX_CHUNK_TICKS
    flush_interval_s: float = DEFAULT_FLUSH_INTERVAL_S
    poll_interval_s: float = DEFAULT_POLL_INTERVAL_S
    buffer_ticks: int = math.ceil(DEFAULT_BUFFER_S / SAMPLE_PERIOD_S)
    retry_initial_s: float = DEFAULT_RETRY_INITIAL_S
    retry_max_s: float = DEFAULT_RETRY_MAX_S
    stop_timeout_s: float = DEFAULT_STOP_TIMEOUT_S
    time_field: str = "t"
    """The column holding the time of a tick (used to time the recorder's events); a ring
    without it times them as ``sequence × Ta``. With a :class:`SessionClock` it must be a
    time on the runtime's clock (:data:`RUNTIME_CLOCK_FIELD`), made session time by it."""

    def __post_init__(self) -> None:
        for name in ("chunk_ticks", "buffer_ticks"):
            if getattr(self, name) < 1:
                raise ParameterError(name, f"must be >= 1, got {getattr(self, name)}")
        for name in ("flush_interval_s", "poll_interval_s", "retry_initial_s", "stop_timeout_s"):
            if not getattr(self, name) > 0:
                raise ParameterError(name, f"must be > 0 s, got {getattr(self, name)}")
        if self.retry_max_s < self.retry_initial_s:
            raise ParameterError("retry_max_s", "must be >= retry_initial_s")


@dataclass(frozen=True, slots=True)
class RecorderStats:
    """A snapshot of what the recorder did; ``lag_ticks`` and ``oldest_pending_s`` are now."""

    rows_read: int
    rows_written: int
    """Ticks committed with their data (NaN rows for dropped ticks are not counted)."""
    rows_dropped: int
    rows_pending: int
    chunks_written: int
    events_written: int
    lag_ticks: int
    """Ticks in the ring that are not committed yet (read or not)."""
    oldest_pending_s: float
    """How long the oldest uncommitted row has waited since it was read (0 when none)."""
    max_commit_delay_s: float
    """The longest a row waited between being read and being committed, over the session."""
    db_errors: int
    last_error: str | None
    write_error: str | None
    """The error the last write attempt failed with (None once one succeeded)."""
    write_error_kind: str | None
    """:data:`TRANSIENT` or :data:`STORAGE` while ``write_error`` is set."""
    last_commit_s: float
    """When the last commit succeeded (the start, before the first), on the ``now_s`` clock."""
    fault: str | None
    """Why the recording is incomplete or stopped (None while everything is saved)."""
    running: bool


@dataclass(slots=True)
class _Segment:
    """Consecutive pending ticks from ``first``: data rows, or (``rows is None``) a gap."""

    first: int
    count: int
    rows: np.ndarray | None
    read_at: float


class _Work(NamedTuple):
    first: int
    rows: np.ndarray | None  # None: nothing due; NaN rows stand for dropped ticks
    data_rows: int
    read_at: float
    events: list[SessionEvent]


class Recorder:
    """Records ``ring`` to the session ``session_id`` through ``session_factory``.

    ``start_tick`` is the ring sequence number of the first tick to record; by default the
    recording continues where the session's saved recording ends (tick 0 for a new one).
    ``now_s`` stamps the commits (the runtime's clock, so that a virtual run is deterministic).
    With ``session_clock`` every event is saved at session time with its UTC wall time
    (``occurred_at``); the events handed in and the ring's ``time_field`` are then on the
    runtime's clock. Without it, times are saved as given and ``occurred_at`` is None.
    """

    def __init__(
        self,
        ring: RingBuffer | EmgRing,
        session_id: int,
        session_factory: SessionFactory,
        *,
        config: RecorderConfig | None = None,
        start_tick: int | None = None,
        now_s: Callable[[], float] = time.monotonic,
        session_clock: SessionClock | None = None,
    ) -> None:
        self.ring = ring
        self.session_id = session_id
        self.session_clock = session_clock
        self.config = config or RecorderConfig()
        self._factory = session_factory
        self._now_s = now_s
        self._start_tick = start_tick
        self._columns = list(ring.fields)
        self._time_column = (
            ring.column(self.config.time_field) if self.config.time_field in ring.fields else None
        )
        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)  # pending data, commits, stop, flush
        self._read_lock = threading.Lock()  # one reader at a time: the thread or flush()
        self._segments: deque[_Segment] = deque()
        self._events: deque[SessionEvent] = deque()
        self._pending_rows = 0
        self._next_read = 0
        self._next_sequence = 0
        self._committed_next = 0  # the tick after the last committed one
        self._last_t_s = 0.0
        self._overflow_first: int | None = None
        self._outage: tuple[float, float, int] | None = None  # (since, t_s, attempts)
        self._force = False
        self._stopping = False
        self._reader_done = False
        self._stop_reading = threading.Event()
        self._stop_requested_at: float | None = None
        self._threads: list[threading.Thread] = []
        self._rows_read = self._rows_written = self._rows_dropped = 0
        self._chunks_written = self._events_written = self._db_errors = 0
        self._max_commit_delay_s = 0.0
        self._last_error: str | None = None
        self._write_error: str | None = None
        self._write_error_kind: str | None = None
        self._attempt_started: float | None = None  # monotonic, while a commit runs
        self._last_commit_s = now_s()
        self._fault: str | None = None
        self._writer_alive = False

    # --- public API ------------------------------------------------------------------------------

    def start(self) -> Recorder:
        """Find where the recording continues (raises if the session does not exist), then
        start the reader and writer threads; returns ``self``."""
        if self._threads:
            raise RuntimeError("this recorder was already started; a recorder runs once")
        with self._factory() as db:
            if db.get(StimulationSession, self.session_id) is None:
                raise NotFoundError(f"no session {self.session_id}")
            self._next_sequence, saved_end = self._resume(db)
        first = saved_end if self._start_tick is None else self._start_tick
        self._next_read = self._committed_next = first
        self._last_commit_s = self._now_s()
        self._writer_alive = True
        self._threads = [
            threading.Thread(target=self._guard(self._read_loop), name="recorder-reader"),
            threading.Thread(target=self._guard(self._write_loop), name="recorder-writer"),
        ]
        for thread in self._threads:
            thread.daemon = True  # a crash must not hang on us; stop() is the orderly way
            thread.start()
        return self

    def flush(self, timeout_s: float = 10.0) -> RecorderStats:
        """Commit every row in the ring now and every pending event; for tests and the API.

        Raises :class:`TimeoutError` if that did not happen within ``timeout_s``.
        """
        self._read_once()
        target = self._next_read
        deadline = time.monotonic() + timeout_s
        with self._changed:
            self._force = True
            self._changed.notify_all()
            while self._committed_next < target or self._events:
                remaining = deadline - time.monotonic()
                if remaining <= 0 or not self._writer_alive:
                    raise TimeoutError(
                        f"recorder of session {self.session_id}: ticks up to {target} not "
                        f"committed within {timeout_s} s ({self._last_error or self._fault})"
                    )
                self._changed.wait(remaining)
        return self.stats()

    def stop(self) -> RecorderStats:
        """Read the ring a last time, commit everything, stop the threads; returns the stats.

        Gives up after ``stop_timeout_s`` if the database stays unreachable; what could not be
        saved is then counted in ``rows_pending`` and named in ``fault``.
        """
        self._stop_requested_at = time.monotonic()
        self._stop_reading.set()
        for thread in self._threads:
            thread.join()
        return self.stats()

    def add_events(self, events: Iterable[SourceEvent]) -> None:
        """Save ``events`` in the session's event log with the next commit, in this order.

        Never blocks on the database: while writes fail they wait here (see
        :meth:`take_unsaved_events` for those a stopped recorder could not save).
        """
        saveable = [self._session_time(_session_event(event)) for event in events]
        if saveable:
            with self._changed:
                self._events.extend(saveable)
                self._changed.notify_all()

    def take_unsaved_events(self) -> list[SessionEvent]:
        """After :meth:`stop`: the events it could not save, oldest first (now the caller's)."""
        with self._changed:
            events = list(self._events)
            self._events.clear()
        return events

    def unrecorded_since_s(self) -> float | None:
        """None while the recording works; else when its last commit succeeded (``now_s``).

        It does not work when the last write failed, a commit has been running for longer
        than :data:`COMMIT_STALL_S`, or a thread of it is not running (crashed or stopped).
        """
        with self._lock:
            attempt = self._attempt_started
            stalled = attempt is not None and time.monotonic() - attempt > COMMIT_STALL_S
            running = bool(self._threads) and all(t.is_alive() for t in self._threads)
            if self._write_error is None and not stalled and running:
                return None
            return self._last_commit_s

    def stats(self) -> RecorderStats:
        """What the recorder did so far."""
        with self._lock:
            oldest = self._oldest_read_at()
            return RecorderStats(
                rows_read=self._rows_read,
                rows_written=self._rows_written,
                rows_dropped=self._rows_dropped,
                rows_pending=self._pending_rows,
                chunks_written=self._chunks_written,
                events_written=self._events_written,
                lag_ticks=self.ring.written - self._committed_next,
                oldest_pending_s=0.0 if oldest is None else time.monotonic() - oldest,
                max_commit_delay_s=self._max_commit_delay_s,
                db_errors=self._db_errors,
                last_error=self._last_error,
                write_error=self._write_error,
                write_error_kind=self._write_error_kind,
                last_commit_s=self._last_commit_s,
                fault=self._fault,
                running=any(thread.is_alive() for thread in self._threads),
            )

    # --- reader ----------------------------------------------------------------------------------

    def _read_loop(self) -> None:
        try:
            while not self._stop_reading.wait(self.config.poll_interval_s):
                self._read_once()
            self._read_once()  # the rows written before stop() was called
        finally:
            with self._changed:
                self._reader_done = True
                self._changed.notify_all()

    def _read_once(self) -> None:
        with self._read_lock:
            batch = self.ring.read(self._next_read)
            now = time.monotonic()
            with self._changed:
                first_t_s = self._time_of(batch.rows[0], batch.first) if len(batch.rows) else None
                if batch.dropped:
                    self._drop(self._next_read, batch.dropped, DROP_RING_OVERRUN, now, first_t_s)
                if len(batch.rows):
                    self._accept(batch.first, batch.rows, now)
                    self._last_t_s = self._time_of(batch.rows[-1], batch.next - 1)
                self._next_read = batch.next
                self._rows_read += len(batch.rows)
                self._changed.notify_all()

    def _accept(self, first: int, rows: np.ndarray, now: float) -> None:
        """Buffer ``rows`` (ticks from ``first``), as far as the buffer bound allows."""
        room = max(self.config.buffer_ticks - self._pending_rows, 0)
        kept = rows[:room]
        if len(kept):
            self._end_overflow(first, self._time_of(kept[0], first))
            self._segments.append(_Segment(first, len(kept), kept, now))
            self._pending_rows += len(kept)
        if len(kept) < len(rows):
            lost_first = first + len(kept)
            t_s = self._time_of(rows[len(kept)], lost_first)
            if self._overflow_first is None:
                self._overflow_first = lost_first
                self._set_fault(
                    f"recording buffer full ({self.config.buffer_ticks} ticks) while the database "
                    f"was unreachable ({self._last_error}); ticks from {lost_first} on are lost "
                    "until it is back",
                    t_s,
                    {"first_tick": lost_first, "buffer_ticks": self.config.buffer_ticks},
                )
            self._add_gap(lost_first, len(rows) - len(kept), now)

    def _end_overflow(self, next_kept: int, t_s: float) -> None:
        if self._overflow_first is not None:
            first, self._overflow_first = self._overflow_first, None
            self._event_dropped(first, next_kept - first, DROP_BUFFER_FULL, t_s)

    def _drop(self, first: int, count: int, reason: str, now: float, t_s: float | None) -> None:
        self._add_gap(first, count, now)
        self._event_dropped(first, count, reason, self._last_t_s if t_s is None else t_s)

    def _add_gap(self, first: int, count: int, now: float) -> None:
        self._rows_dropped += count
        last = self._segments[-1] if self._segments else None
        if last is not None and last.rows is None and last.first + last.count == first:
            last.count += count
        else:
            self._segments.append(_Segment(first, count, None, now))

    def _event_dropped(self, first: int, count: int, reason: str, t_s: float) -> None:
        message = f"ticks {first}..{first + count - 1} were lost ({reason}); saved as NaN rows"
        logger.error("recorder of session %d: %s", self.session_id, message)
        self._events.append(
            SessionEvent(
                t_s,
                RECORDING_DROPPED,
                message,
                {"first_tick": first, "count": count, "reason": reason},
            )
        )

    def _time_of(self, row: np.ndarray, sequence: int) -> float:
        if self._time_column is None:
            return sequence * SAMPLE_PERIOD_S
        value = float(row[self._time_column])
        if not math.isfinite(value):
            return self._last_t_s
        clock = self.session_clock
        return value if clock is None else clock.session_time_s(value)

    def _session_time(self, event: SessionEvent) -> SessionEvent:
        """``event`` (timed on the runtime's clock) at session time, with the session clock."""
        clock = self.session_clock
        return event if clock is None else event._replace(t_s=clock.session_time_s(event.t_s))

    # --- writer ----------------------------------------------------------------------------------

    def _write_loop(self) -> None:
        try:
            attempts = 0
            while True:
                work = self._next_work()
                if work is None:
                    return
                try:
                    self._attempt(work)
                except Exception as error:
                    kind = write_error_kind(error)
                    if kind is None:
                        self._unrecoverable(error)
                        return
                    attempts += 1
                    self._note_failure(error, kind, attempts)
                    if not self._back_off(kind, attempts):
                        self._give_up()
                        return
                    continue
                attempts = 0
                self._committed(work)
        finally:
            with self._changed:
                self._writer_alive = False
                self._changed.notify_all()

    def _back_off(self, kind: str, attempts: int) -> bool:
        """Wait before the next attempt; False once stop() has waited ``stop_timeout_s`` (at
        once for a storage error: freeing space is nothing a stop can wait for)."""
        delay = min(self.config.retry_initial_s * 2 ** (attempts - 1), self.config.retry_max_s)
        if kind == STORAGE:
            delay = self.config.retry_max_s  # only to notice that writing works again
        if self._stop_requested_at is None:
            self._stop_reading.wait(delay)  # stop() cuts a backoff short
            return True
        remaining = self._stop_requested_at + self.config.stop_timeout_s - time.monotonic()
        if remaining <= 0 or kind == STORAGE:
            return False
        time.sleep(min(delay, remaining))
        return True

    def _next_work(self) -> _Work | None:
        """Wait until a chunk or events are due; None when stopped and everything is saved."""
        with self._changed:
            while True:
                self._stopping = self._reader_done
                due = self._due()
                if due is not None:
                    return due
                if self._stopping and not self._segments and not self._events:
                    return None
                oldest = self._oldest_read_at()
                timeout = (
                    None
                    if oldest is None
                    else max(oldest + self.config.flush_interval_s - time.monotonic(), 0.0)
                )
                self._changed.wait(timeout)

    def _due(self) -> _Work | None:
        """The next chunk (and the pending events) if one is due now; called under the lock."""
        head = self._segments[0] if self._segments else None
        flush_all = self._force or self._stopping
        if head is not None and head.rows is None:  # a gap: write its NaN rows at once
            count = min(head.count, self.config.chunk_ticks)
            rows = np.full((count, len(self._columns)), np.nan)
            return _Work(head.first, rows, 0, head.read_at, list(self._events))
        if head is not None:
            waited = time.monotonic() - head.read_at
            if (
                flush_all
                or self._pending_rows >= self.config.chunk_ticks
                or waited >= self.config.flush_interval_s
            ):
                return self._take_rows(head)
        if head is None and self._force:
            self._force = False  # everything read so far is committed
        if self._events:
            return _Work(self._committed_next, None, 0, 0.0, list(self._events))
        return None

    def _take_rows(self, head: _Segment) -> _Work:
        """Up to ``chunk_ticks`` data rows from the head, across segments, up to a gap."""
        blocks: list[np.ndarray] = []
        taken = 0
        for segment in self._segments:
            if segment.rows is None or taken == self.config.chunk_ticks:
                break
            block = segment.rows[: self.config.chunk_ticks - taken]
            blocks.append(block)
            taken += len(block)
        rows = np.concatenate(blocks) if len(blocks) > 1 else blocks[0]
        return _Work(head.first, rows, taken, head.read_at, list(self._events))

    def _attempt(self, work: _Work) -> None:
        """:meth:`_commit`, timed (see :meth:`unrecorded_since_s`)."""
        with self._lock:
            self._attempt_started = time.monotonic()
        try:
            self._commit(work)
        finally:
            with self._lock:
                self._attempt_started = None

    def _commit(self, work: _Work) -> None:
        """One transaction: the chunk (if any) and the pending events."""
        with self._factory() as db, db.begin():
            save_events(db, self.session_id, work.events, self.session_clock)
            if work.rows is not None:
                self._append_chunk(db, self._next_sequence, work.first, work.rows)

    # --- what is saved (a sibling recorder, e.g. the raw eEMG one, overrides these) -------

    def _resume(self, db: Session) -> tuple[int, int]:
        """(the next chunk's sequence, the ring sequence number the saved chunks end at)."""
        last = last_recording_chunk(db, self.session_id)
        if last is None:
            return 0, 0
        return last.sequence + 1, last.first_tick + last.tick_count

    def _append_chunk(self, db: Session, sequence: int, first: int, rows: np.ndarray) -> None:
        """Add the chunk of ring rows ``first`` .. (NaN rows: lost ticks) to ``db``."""
        append_recording_chunk(
            db,
            session_id=self.session_id,
            sequence=sequence,
            first_tick=first,
            column_names=self._columns,
            values=rows,
        )

    def _committed(self, work: _Work) -> None:
        """Remove what ``work`` saved from the pending buffers."""
        now = time.monotonic()
        with self._changed:
            self._last_commit_s = self._now_s()
            for _ in work.events:
                self._events.popleft()
            self._events_written += len(work.events)
            if self._outage is not None:
                since, t_s, attempts = self._outage
                self._outage = None
                duration = now - since
                what = (
                    "the database was unreachable"
                    if self._write_error_kind == TRANSIENT
                    else "writes failed"
                )
                self._events.append(
                    SessionEvent(
                        t_s,
                        RECORDING_OUTAGE,
                        f"{what} for {duration:.1f} s "
                        f"({attempts} failed attempts: {self._last_error}); saved since",
                        {
                            "duration_s": duration,
                            "attempts": attempts,
                            "error": self._last_error,
                            "kind": self._write_error_kind,
                        },
                    )
                )
            self._write_error = self._write_error_kind = None
            if work.rows is not None:
                self._next_sequence += 1
                self._chunks_written += 1
                self._rows_written += work.data_rows
                self._committed_next = work.first + len(work.rows)
                if work.data_rows:
                    self._max_commit_delay_s = max(self._max_commit_delay_s, now - work.read_at)
                self._pop_rows(len(work.rows))
            self._changed.notify_all()

    def _pop_rows(self, count: int) -> None:
        while count:
            head = self._segments[0]
            used = min(count, head.count)
            if head.rows is not None:
                head.rows = head.rows[used:]
                self._pending_rows -= used
            head.first += used
            head.count -= used
            count -= used
            if head.count == 0:
                self._segments.popleft()

    def _note_failure(self, error: Exception, kind: str, attempts: int) -> None:
        message = describe_error(error)
        logger.warning(
            "recorder of session %d: %s write error (attempt %d), retrying: %s",
            self.session_id,
            kind,
            attempts,
            message,
        )
        with self._changed:
            self._db_errors += 1
            self._last_error = self._write_error = message
            first_of_kind = self._write_error_kind != kind
            self._write_error_kind = kind
            if self._outage is None:
                self._outage = (time.monotonic(), self._last_t_s, 0)
            since, t_s, _ = self._outage
            self._outage = (since, t_s, attempts)
            if kind == STORAGE and first_of_kind:
                self._set_fault(
                    f"recording cannot be written: {message}; ticks wait in memory "
                    f"(up to {self.config.buffer_ticks}) until it can",
                    self._last_t_s,
                    {"error": message, "kind": kind, "next_tick": self._committed_next},
                )

    def _unrecoverable(self, error: Exception) -> None:
        logger.error(
            "recorder of session %d stopped by an error retrying cannot cure",
            self.session_id,
            exc_info=error,
        )
        with self._changed:
            self._last_error = self._write_error = describe_error(error)
            self._set_fault(
                f"recording stopped: {self._last_error}",
                self._last_t_s,
                {"error": self._last_error, "next_tick": self._committed_next},
            )
        self._save_pending_events()

    def _give_up(self) -> None:
        with self._changed:
            while not self._reader_done:  # its last read (after stop) counts as unsaved too
                self._changed.wait()
            self._set_fault(
                f"stopped with {self._pending_rows} ticks unsaved: writing still failed "
                f"when the recording stopped ({self._last_error})",
                self._last_t_s,
                {"unsaved_ticks": self._pending_rows, "next_tick": self._committed_next},
            )

    def _save_pending_events(self) -> None:
        """Best effort: the error that stopped the chunks may not stop the events."""
        with self._changed:
            events = list(self._events)
        try:
            self._commit(_Work(self._committed_next, None, 0, 0.0, events))
        except Exception:  # the fault is already logged and in the stats
            logger.exception("recorder of session %d: events not saved", self.session_id)
        else:
            self._committed(_Work(self._committed_next, None, 0, 0.0, events))

    # --- helpers ---------------------------------------------------------------------------------

    def _set_fault(self, message: str, t_s: float, data: dict[str, Any]) -> None:
        """Called under the lock: record the fault in the stats and as an event."""
        logger.error("recorder of session %d: %s", self.session_id, message)
        self._fault = message
        self._events.append(SessionEvent(t_s, RECORDING_FAULT, message, data))

    def _oldest_read_at(self) -> float | None:
        return self._segments[0].read_at if self._segments else None

    def _guard(self, loop: Callable[[], None]) -> Callable[[], None]:
        """Run ``loop``; a bug in it becomes a fault in the stats instead of a silent death."""

        def run() -> None:
            try:
                loop()
            except Exception as error:
                logger.exception("recorder of session %d crashed", self.session_id)
                with self._changed:
                    self._fault = f"recorder crashed: {error!r}"
                    self._changed.notify_all()

        return run


def save_events(
    db: Session,
    session_id: int,
    events: Iterable[SessionEvent],
    session_clock: SessionClock | None = None,
) -> None:
    """Add ``events`` (at session time) to the session's event log in ``db``'s transaction, in
    this order; with ``session_clock`` each with its UTC wall time."""
    for event in events:
        add_event(
            db,
            session_id=session_id,
            t_s=event.t_s,
            kind=event.kind,
            message=event.message,
            data=event.data,
            occurred_at=None if session_clock is None else session_clock.utc(event.t_s),
        )


def _session_event(event: SourceEvent) -> SessionEvent:
    """What the event log can store: a ``kind`` that fits its column and JSON-ready data.

    A source event that also carries the runtime's ``tick`` (the safety event log's do) keeps
    it in ``data``, so that an export can place it on the tick axis.
    """
    data: dict[str, Any] = dict(event.data or {})
    tick = getattr(event, "tick", None)
    if tick is not None:
        data.setdefault("tick", tick)
    data = json_ready(data)
    t_s = float(event.t_s)
    return SessionEvent(
        t_s=t_s if math.isfinite(t_s) else 0.0,
        kind=str(event.kind)[:EVENT_KIND_LENGTH] or "event",
        message=str(event.message),
        data=data or None,
    )
