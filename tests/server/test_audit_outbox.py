"""The audit outbox: submit never waits for the database; entries are written in order, with
the time they happened, once the database accepts them (SQLite locked, PostgreSQL stopped)."""

from __future__ import annotations

from collections.abc import Callable
from contextlib import AbstractContextManager
from datetime import UTC, datetime, timedelta

import pytest
from sqlalchemy.engine import URL
from sqlalchemy.orm import Session, sessionmaker

from server.db import repository
from server.db.models import User
from server.safety.events import EventKind, SafetyEvent
from server.services.audit_outbox import AuditOutbox, AuditRecord
from server.services.sessions import SessionService
from server.session_clock import SessionClock
from tests.server.database_faults import postgres_stopped, sqlite_locked
from tests.server.postgres import TemporaryPostgres
from tests.waiting import holds_within, wait_until

WRITE_WINDOW_S = 0.3
"""How long the test watches that nothing is written while the database is unavailable."""


@pytest.fixture
def unavailable(
    request: pytest.FixtureRequest, database_url: URL
) -> Callable[[], AbstractContextManager[None]]:
    """The database made unavailable the way its backend fails: SQLite locked by another
    connection, PostgreSQL stopped."""
    if database_url.get_backend_name() == "sqlite":
        path = database_url.database
        assert path is not None
        return lambda: sqlite_locked(path)
    server: TemporaryPostgres = request.getfixturevalue("postgres_server")
    return lambda: postgres_stopped(server)


def _actions(session_factory: sessionmaker[Session]) -> list[tuple[str, str, str, datetime]]:
    """The audit entries of the station's target ``station:test``, in the order written."""
    with session_factory() as db:
        return [
            (e.action, e.actor, e.target, e.at.replace(tzinfo=UTC) if e.at.tzinfo is None else e.at)
            for e in repository.list_audit(db, target="station:test")
        ]


def test_entries_wait_in_memory_and_are_written_in_order_when_the_database_is_back(
    session_factory: sessionmaker[Session],
    clinician: User,
    unavailable: Callable[[], AbstractContextManager[None]],
) -> None:
    outbox = AuditOutbox(session_factory).start()
    happened = datetime(2026, 1, 2, 3, 4, 5, tzinfo=UTC)
    records = [
        AuditRecord(
            action=f"test.step{i}",
            target="station:test",
            after={"i": i},
            actor="therapist" if i % 2 else "nobody-by-that-name",
            at=happened + timedelta(seconds=i),
        )
        for i in range(5)
    ]
    try:
        with unavailable():
            for record in records:
                outbox.submit(record)  # returns at once: nothing here waits for the database
            assert outbox.pending == 5
            assert not holds_within(lambda: outbox.written > 0, WRITE_WINDOW_S)
        wait_until(lambda: outbox.pending == 0, 30.0, what="the outbox to be written")
    finally:
        outbox.close()
    assert outbox.written == 5
    assert outbox.last_error is None
    assert _actions(session_factory) == [
        (f"test.step{i}", "therapist" if i % 2 else "system", "station:test", record.at)
        for i, record in enumerate(records)
    ]


def test_close_flushes_what_was_submitted(session_factory: sessionmaker[Session]) -> None:
    outbox = AuditOutbox(session_factory).start()
    for i in range(3):
        outbox.submit(AuditRecord(action=f"test.close{i}", target="station:test", after={}))
    outbox.close()
    assert [action for action, *_ in _actions(session_factory)] == [
        "test.close0",
        "test.close1",
        "test.close2",
    ]


def test_safety_events_are_audited_through_the_outbox_while_the_database_is_away(
    session_factory: sessionmaker[Session],
    clinician: User,
    unavailable: Callable[[], AbstractContextManager[None]],
) -> None:
    service = SessionService(session_factory, "station-x", None)
    fault = SafetyEvent(
        10012.5,  # on the runtime's clock; the session began at 10000 s of it
        EventKind.FAULT,
        "Emergency stop (therapist).",
        {"fault": "emergency_stop", "source": "therapist", "was_armed": True},
        tick=347,
        wall_time_s=datetime(2026, 1, 2, 3, 4, 5, tzinfo=UTC).timestamp(),
    )
    try:
        with unavailable():
            clock = SessionClock(10000.0, datetime(2026, 1, 2, 3, 3, 52, 500000, tzinfo=UTC))
            service._audit_event(7, fault, clock)  # the monitor's call: it must not wait
            assert service.audit.pending == 1
        wait_until(lambda: service.audit.pending == 0, 30.0, what="the fault to be audited")
    finally:
        service.close("test over")
    with session_factory() as db:
        [entry] = repository.list_audit(db, target="session:7")
    assert (entry.action, entry.actor, entry.station_id) == (
        "safety.fault",
        "therapist",
        "station-x",
    )
    assert entry.after == {
        "message": "Emergency stop (therapist).",
        "tick": 347,
        "t_s": 12.5,  # session time
        "fault": "emergency_stop",
        "source": "therapist",
        "was_armed": True,
    }
    at = entry.at if entry.at.tzinfo is not None else entry.at.replace(tzinfo=UTC)
    assert at == datetime(2026, 1, 2, 3, 4, 5, tzinfo=UTC)  # when it happened, not when written
