"""The recorder on SQLite and PostgreSQL: every tick exactly once and in order, chunk cadence,
nothing lost on stop, drops and database outages recorded, supervisor events persisted."""

from __future__ import annotations

import math
import sqlite3
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any, cast

import numpy as np
import pytest
from sqlalchemy import Engine, create_engine, func, select
from sqlalchemy.engine import URL
from sqlalchemy.orm import Session, sessionmaker

from server.db import make_engine, make_session_factory
from server.db.errors import NotFoundError
from server.db.models import Event, RecordingChunk, User
from server.db.recording import Recording, read_recording
from server.db.write_errors import STORAGE, TRANSIENT
from server.recording import (
    RECORDING_DROPPED,
    RECORDING_FAULT,
    RECORDING_OUTAGE,
    Recorder,
    RecorderConfig,
)
from server.recording.recorder import (
    COMMIT_STALL_S,
    EVENT_KIND_LENGTH,
    MAX_CHUNK_TICKS,
)
from server.runtime.ring_buffer import RingBuffer
from server.session_clock import SessionClock
from tests import budgets
from tests.server.loopback import free_port
from tests.server.recordings import FAST, open_session
from tests.waiting import wait_until

FIELDS = ("t", "tick", "theta", "lambda_hat1")
DEADLINE_S = 10.0


def synthetic_rows(first: int, count: int) -> np.ndarray:
    """Ticks ``first`` .. ``first + count - 1`` of a deterministic stream (columns FIELDS)."""
    tick = np.arange(first, first + count, dtype=np.float64)
    return np.column_stack([tick * 0.036, tick, np.sin(tick / 9.0), (tick % 11) / 10.0])


def append_rows(ring: RingBuffer, rows: np.ndarray) -> None:
    for row in rows:
        ring.append(dict(zip(ring.fields, row, strict=True)))


def saved(factory: sessionmaker[Session], session_id: int) -> Recording:
    with factory() as db:
        return read_recording(db, session_id)


def session_events(factory: sessionmaker[Session], session_id: int) -> list[Event]:
    with factory() as db:
        return list(db.scalars(select(Event).where(Event.session_id == session_id)))


def chunk_counts(factory: sessionmaker[Session], session_id: int) -> list[tuple[int, int, int]]:
    """(sequence, first_tick, tick_count) of every saved chunk, in order."""
    with factory() as db:
        query = (
            select(RecordingChunk.sequence, RecordingChunk.first_tick, RecordingChunk.tick_count)
            .where(RecordingChunk.session_id == session_id)
            .order_by(RecordingChunk.sequence)
        )
        return [cast(tuple[int, int, int], tuple(row)) for row in db.execute(query)]


@pytest.fixture
def session_id(session_factory: sessionmaker[Session], clinician: User, subject_code: str) -> int:
    return open_session(session_factory, clinician, subject_code)


class SwitchableFactory:
    """A session factory whose database can be made unreachable (a real connection error)."""

    def __init__(self, factory: sessionmaker[Session], unreachable: Engine) -> None:
        self._up = factory
        self._down = make_session_factory(unreachable)
        self.outage = False

    def __call__(self) -> Session:
        return self._down() if self.outage else self._up()


@pytest.fixture
def switchable(
    session_factory: sessionmaker[Session], database_url: URL, tmp_path: Path
) -> Iterator[SwitchableFactory]:
    if database_url.get_backend_name() == "sqlite":
        unreachable_url = database_url.set(database=str(tmp_path / "missing" / "db.sqlite3"))
    else:
        unreachable_url = database_url.set(port=free_port())  # nothing listens there
    unreachable = make_engine(unreachable_url)
    try:
        yield SwitchableFactory(session_factory, unreachable)
    finally:
        unreachable.dispose()


@pytest.fixture
def read_only(
    session_factory: sessionmaker[Session], database_url: URL
) -> Iterator[SwitchableFactory]:
    """The same database, switchable to read-only (a real storage error on each backend)."""
    if database_url.get_backend_name() == "sqlite":
        engine = make_engine(f"sqlite:///file:{database_url.database}?mode=ro&uri=true")
    else:
        engine = create_engine(
            database_url, connect_args={"options": "-c default_transaction_read_only=on"}
        )
    try:
        yield SwitchableFactory(session_factory, engine)
    finally:
        engine.dispose()


def test_every_row_is_written_once_in_order_and_stop_loses_nothing(
    session_factory: sessionmaker[Session], session_id: int
) -> None:
    """Only full chunks are due (the flush interval is long): the tail must come from stop()."""
    total = 1000
    ring = RingBuffer(FIELDS, capacity=4096)
    config = RecorderConfig(flush_interval_s=60.0, poll_interval_s=0.005)
    recorder = Recorder(ring, session_id, session_factory, config=config).start()
    expected = synthetic_rows(0, total)
    for start in range(0, total, 20):  # a live stream, read by many polls
        append_rows(ring, expected[start : start + 20])
        time.sleep(0.002)
    stats = recorder.stop()

    assert (stats.rows_written, stats.rows_dropped, stats.rows_pending) == (total, 0, 0)
    assert stats.fault is None
    assert not stats.running
    recording = saved(session_factory, session_id)
    assert recording.first_tick == 0
    np.testing.assert_array_equal(recording.values, expected)
    chunks = chunk_counts(session_factory, session_id)
    full, tail = divmod(total, MAX_CHUNK_TICKS)
    assert [count for _, _, count in chunks] == [MAX_CHUNK_TICKS] * full + [tail]
    assert [sequence for sequence, _, _ in chunks] == list(range(len(chunks)))
    assert [first for _, first, _ in chunks] == list(range(0, total, MAX_CHUNK_TICKS))
    assert stats.chunks_written == len(chunks)


@pytest.mark.timing
def test_a_tick_is_committed_within_one_second_at_the_control_rate(
    session_factory: sessionmaker[Session], session_id: int
) -> None:
    """The station's policy (default config) at Ta = 36 ms, wall clock: append time of each
    tick against the time it became visible to another connection."""
    ticks, period_s = 56, 0.036
    ring = RingBuffer(FIELDS, capacity=256)
    recorder = Recorder(ring, session_id, session_factory).start()
    appended_at: list[float] = []

    def produce() -> None:
        start = time.monotonic()
        for i, row in enumerate(synthetic_rows(0, ticks)):
            time.sleep(max(start + i * period_s - time.monotonic(), 0.0))
            ring.append(dict(zip(FIELDS, row, strict=True)))
            appended_at.append(time.monotonic())

    producer = threading.Thread(target=produce)
    producer.start()
    visible_at: dict[int, float] = {}
    committed = 0
    deadline = time.monotonic() + DEADLINE_S
    while committed < ticks and time.monotonic() < deadline:
        with session_factory() as db:
            end = db.scalar(
                select(func.max(RecordingChunk.first_tick + RecordingChunk.tick_count)).where(
                    RecordingChunk.session_id == session_id
                )
            )
        now = time.monotonic()
        for tick in range(committed, end or 0):
            visible_at[tick] = now
        committed = max(committed, end or 0)
        time.sleep(0.01)
    producer.join()
    stats = recorder.stop()

    assert committed == ticks
    delays = [visible_at[tick] - appended_at[tick] for tick in range(ticks)]
    assert max(delays) <= budgets.TICK_COMMIT_S, f"slowest tick took {max(delays):.3f} s to commit"
    assert stats.max_commit_delay_s <= budgets.TICK_COMMIT_S
    assert all(count * period_s <= 1.0 for _, _, count in chunk_counts(session_factory, session_id))


def test_rows_the_ring_overwrote_are_an_event_and_nan_rows(
    session_factory: sessionmaker[Session], session_id: int
) -> None:
    ring = RingBuffer(FIELDS, capacity=16)
    append_rows(ring, synthetic_rows(0, 50))  # 34 rows are gone before the recorder reads
    recorder = Recorder(ring, session_id, session_factory, config=FAST, start_tick=0).start()
    recorder.flush()
    append_rows(ring, synthetic_rows(50, 10))
    stats = recorder.stop()

    assert (stats.rows_dropped, stats.rows_written) == (34, 26)
    values = saved(session_factory, session_id).values
    assert values.shape == (60, len(FIELDS))
    assert np.isnan(values[:34]).all()
    np.testing.assert_array_equal(values[34:], synthetic_rows(34, 26))
    (event,) = session_events(session_factory, session_id)
    assert event.kind == RECORDING_DROPPED
    assert event.data == {"first_tick": 0, "count": 34, "reason": "ring_overrun"}
    assert event.t_s == pytest.approx(34 * 0.036)  # the first tick after the gap


def test_a_database_outage_within_the_buffer_loses_nothing(
    switchable: SwitchableFactory, session_factory: sessionmaker[Session], session_id: int
) -> None:
    ring = RingBuffer(FIELDS, capacity=256)
    recorder = Recorder(ring, session_id, switchable, config=FAST).start()
    append_rows(ring, synthetic_rows(0, 30))
    recorder.flush()
    assert recorder.unrecorded_since_s() is None
    switchable.outage = True
    append_rows(ring, synthetic_rows(30, 100))
    wait_until(lambda: recorder.stats().db_errors >= 3, what="three failed attempts")
    during = recorder.stats()
    assert during.rows_pending == 100  # buffered, the ring never overran
    assert (during.write_error_kind, during.fault) == (TRANSIENT, None)  # an outage, no fault
    assert recorder.unrecorded_since_s() == during.last_commit_s
    switchable.outage = False
    recorder.flush()
    assert recorder.unrecorded_since_s() is None
    stats = recorder.stop()

    assert (stats.rows_written, stats.rows_dropped, stats.fault) == (130, 0, None)
    np.testing.assert_array_equal(saved(session_factory, session_id).values, synthetic_rows(0, 130))
    (outage,) = session_events(session_factory, session_id)
    assert outage.kind == RECORDING_OUTAGE
    assert outage.data["attempts"] >= 3
    assert outage.data["duration_s"] > 0
    assert "OperationalError" in outage.data["error"]


def test_an_outage_beyond_the_buffer_is_a_fault_with_the_lost_ticks_named(
    switchable: SwitchableFactory, session_factory: sessionmaker[Session], session_id: int
) -> None:
    ring = RingBuffer(FIELDS, capacity=256)
    config = RecorderConfig(**{**_fields(FAST), "buffer_ticks": 40})
    recorder = Recorder(ring, session_id, switchable, config=config).start()
    append_rows(ring, synthetic_rows(0, 30))
    recorder.flush()
    switchable.outage = True
    append_rows(ring, synthetic_rows(30, 10))
    wait_until(lambda: recorder.stats().db_errors >= 1, what="a failed attempt")
    append_rows(ring, synthetic_rows(40, 90))
    wait_until(lambda: recorder.stats().rows_read == 130, what="the reader to read every row")
    fault = recorder.stats().fault  # visible at once, before the database is back
    assert fault is not None
    assert "OperationalError" in fault
    switchable.outage = False
    wait_until(lambda: recorder.stats().rows_pending == 0, what="the backlog to be saved")
    append_rows(ring, synthetic_rows(130, 10))
    recorder.flush()
    stats = recorder.stop()

    assert (stats.rows_written, stats.rows_dropped) == (80, 60)
    assert "buffer full" in stats.fault
    values = saved(session_factory, session_id).values
    np.testing.assert_array_equal(values[:70], synthetic_rows(0, 70))
    assert np.isnan(values[70:130]).all()
    np.testing.assert_array_equal(values[130:], synthetic_rows(130, 10))
    events = {event.kind: event for event in session_events(session_factory, session_id)}
    assert set(events) == {RECORDING_FAULT, RECORDING_DROPPED, RECORDING_OUTAGE}
    assert events[RECORDING_FAULT].data == {"first_tick": 70, "buffer_ticks": 40}
    assert events[RECORDING_DROPPED].data == {
        "first_tick": 70,
        "count": 60,
        "reason": "buffer_full",
    }


@dataclass(frozen=True)
class _SourceEvent:
    """Shaped like server.safety.events.SafetyEvent."""

    t_s: float
    kind: str
    message: str
    data: dict[str, Any] = field(default_factory=dict)
    tick: int = -1


def test_a_storage_error_is_a_fault_at_once_and_nothing_waiting_is_lost(
    read_only: SwitchableFactory, session_factory: sessionmaker[Session], session_id: int
) -> None:
    ring = RingBuffer(FIELDS, capacity=256)
    recorder = Recorder(ring, session_id, read_only, config=FAST).start()
    append_rows(ring, synthetic_rows(0, 30))
    recorder.flush()
    read_only.outage = True
    append_rows(ring, synthetic_rows(30, 40))
    wait_until(lambda: recorder.stats().write_error is not None, what="a failed write")
    failing = recorder.stats()
    assert failing.write_error_kind == STORAGE
    assert "read" in failing.write_error.lower()  # readonly / read-only transaction
    assert failing.fault is not None  # at the first failure, not after retries
    assert "cannot be written" in failing.fault
    assert recorder.unrecorded_since_s() == failing.last_commit_s
    recorder.add_events([_SourceEvent(2.0, "fault", "λ̂ invalid")])  # waits in memory
    wait_until(lambda: recorder.stats().db_errors >= 2, what="a second attempt")

    read_only.outage = False  # writable again: everything waiting is saved, in order
    recorder.flush()
    assert recorder.unrecorded_since_s() is None
    np.testing.assert_array_equal(saved(session_factory, session_id).values, synthetic_rows(0, 70))
    events = sorted(session_events(session_factory, session_id), key=lambda event: event.id)
    assert [event.kind for event in events] == [RECORDING_FAULT, "fault", RECORDING_OUTAGE]
    assert events[2].data["kind"] == STORAGE

    # Read-only again at the end: stop gives up at once and hands over what it could not save.
    read_only.outage = True
    append_rows(ring, synthetic_rows(70, 5))
    recorder.add_events([_SourceEvent(3.0, "disarmed", "session stopped")])
    stats = recorder.stop()
    assert stats.rows_pending == 5
    assert "5 ticks unsaved" in stats.fault
    unsaved = recorder.take_unsaved_events()
    # (whether the write failed before or after "disarmed" arrived depends on the threads)
    assert sorted(event.kind for event in unsaved) == ["disarmed", RECORDING_FAULT, RECORDING_FAULT]
    assert "ticks unsaved" in unsaved[-1].message
    assert recorder.take_unsaved_events() == []
    assert recorder.unrecorded_since_s() is not None  # stopped: nothing records


@contextmanager
def write_locked(engine: Engine, database_url: URL) -> Iterator[None]:
    """Another connection holds the write lock: a commit waits (no error) until it ends."""
    if database_url.get_backend_name() == "sqlite":
        blocker = sqlite3.connect(str(database_url.database), isolation_level=None)
        blocker.execute("BEGIN EXCLUSIVE")
        try:
            yield
        finally:
            blocker.execute("ROLLBACK")
            blocker.close()
        return
    with engine.connect() as connection, connection.begin() as transaction:
        connection.exec_driver_sql("LOCK TABLE recording_chunks IN EXCLUSIVE MODE")
        yield
        transaction.rollback()


def test_a_commit_held_by_a_lock_counts_as_failing_until_it_lands(
    engine: Engine,
    database_url: URL,
    session_factory: sessionmaker[Session],
    session_id: int,
) -> None:
    ring = RingBuffer(FIELDS, capacity=256)
    recorder = Recorder(ring, session_id, session_factory, config=FAST).start()
    append_rows(ring, synthetic_rows(0, 30))
    recorder.flush()
    with write_locked(engine, database_url):
        append_rows(ring, synthetic_rows(30, 30))
        waited_s = wait_until(
            lambda: recorder.unrecorded_since_s() is not None, what="the held commit to count"
        )
        assert waited_s >= COMMIT_STALL_S
        held = recorder.stats()
        assert held.write_error is None  # no error: the commit only waits
        assert recorder.unrecorded_since_s() == held.last_commit_s
    recorder.flush()
    assert recorder.unrecorded_since_s() is None
    recorder.stop()
    np.testing.assert_array_equal(saved(session_factory, session_id).values, synthetic_rows(0, 60))


def test_supervisor_events_are_persisted_and_made_saveable(
    session_factory: sessionmaker[Session], session_id: int
) -> None:
    ring = RingBuffer(FIELDS, capacity=64)
    recorder = Recorder(ring, session_id, session_factory, config=FAST).start()
    recorder.add_events(
        [
            _SourceEvent(1.5, "armed", "armed by therapist", {"channels": (1, 2)}, tick=41),
            _SourceEvent(2.0, "fault", "λ̂ invalid", {"value": math.nan, "obj": object}),
        ]
    )
    recorder.add_events([_SourceEvent(2.5, "x" * 40, "a kind too long for the column")])
    stats = recorder.stop()

    events = sorted(session_events(session_factory, session_id), key=lambda event: event.id)
    assert [(event.t_s, event.kind) for event in events] == [
        (1.5, "armed"),
        (2.0, "fault"),
        (2.5, "x" * EVENT_KIND_LENGTH),
    ]
    assert events[0].data == {"channels": [1, 2], "tick": 41}
    assert events[1].data["value"] is None
    assert "object" in events[1].data["obj"]
    assert stats.events_written == 3
    assert recorder.take_unsaved_events() == []


def test_with_a_session_clock_every_event_is_saved_at_session_time_and_utc(
    session_factory: sessionmaker[Session], session_id: int
) -> None:
    origin_s, utc_origin = 5000.0, datetime(2026, 5, 4, 10, 0, tzinfo=UTC)
    clock = SessionClock(origin_s, utc_origin)  # session time 0 at 5000 s of the runtime's clock
    ring = RingBuffer(FIELDS, capacity=16)
    rows = synthetic_rows(0, 50)
    rows[:, 0] += origin_s  # "t" on the runtime's clock, as wake_s is
    append_rows(ring, rows)  # 34 rows are gone before the recorder reads
    config = replace(FAST, time_field="t")
    recorder = Recorder(
        ring, session_id, session_factory, config=config, start_tick=0, session_clock=clock
    ).start()
    recorder.add_events([_SourceEvent(origin_s + 1.5, "armed", "armed by therapist", tick=41)])
    recorder.stop()

    events = sorted(session_events(session_factory, session_id), key=lambda event: event.t_s)
    assert [(event.kind, event.t_s) for event in events] == [
        (RECORDING_DROPPED, pytest.approx(34 * 0.036)),  # the first tick after the gap
        ("armed", 1.5),
    ]
    for event in events:
        assert event.occurred_at == utc_origin + timedelta(seconds=event.t_s)


def test_recording_an_unknown_session_fails_at_start(
    session_factory: sessionmaker[Session],
) -> None:
    with pytest.raises(NotFoundError):
        Recorder(RingBuffer(FIELDS, 8), 999_999, session_factory).start()


def test_a_second_recorder_continues_the_recording(
    session_factory: sessionmaker[Session], session_id: int
) -> None:
    ring = RingBuffer(FIELDS, capacity=256)
    append_rows(ring, synthetic_rows(0, 40))
    Recorder(ring, session_id, session_factory, config=FAST).start().stop()
    append_rows(ring, synthetic_rows(40, 40))
    stats = Recorder(ring, session_id, session_factory, config=FAST).start().stop()

    assert stats.rows_written == 40
    np.testing.assert_array_equal(saved(session_factory, session_id).values, synthetic_rows(0, 80))


def _fields(config: RecorderConfig) -> dict[str, Any]:
    return {name: getattr(config, name) for name in config.__dataclass_fields__}
