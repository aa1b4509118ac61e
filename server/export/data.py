"""What every exporter writes: a session's metadata, its per-tick columns and its events.

Each file format is a pure function of (:class:`SessionMetadata`, columns, events) → file;
:func:`load_session` reads the three from the database for the DB-reading wrappers.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from datetime import datetime
from typing import Any

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from server.code_legends import legends_document
from server.db.errors import NotFoundError
from server.db.models import Event, StimulationSession, Subject
from server.db.recording import read_recording

Columns = Mapping[str, np.ndarray]
"""Per-tick signals by name, in record order, all of the same length (row i = tick i)."""


@dataclass(frozen=True, slots=True)
class SessionMetadata:
    """Who, where, what and when: the session row and its parameter snapshot."""

    session_id: int
    subject_code: str
    station_id: str
    state: str
    protocol: dict[str, Any]
    parameter_snapshot: dict[str, Any]
    created_at: datetime
    started_at: datetime | None = None
    ended_at: datetime | None = None
    end_reason: str | None = None
    first_tick: int = 0
    """The tick number of row 0 of the columns."""

    @property
    def start(self) -> datetime:
        """When the recording started: the session's start, or its creation if never run."""
        return self.started_at or self.created_at

    def to_json(self) -> dict[str, Any]:
        """JSON-ready (times as ISO 8601)."""
        return {
            key: value.isoformat() if isinstance(value, datetime) else value
            for key, value in asdict(self).items()
        }


@dataclass(frozen=True, slots=True)
class ExportEvent:
    """One entry of the session's event log: at session time ``t_s`` (seconds since the
    session's runtime started) and UTC wall time ``occurred_at`` (None if not recorded)."""

    t_s: float
    kind: str
    message: str = ""
    data: dict[str, Any] | None = None
    occurred_at: datetime | None = None

    def to_json(self) -> dict[str, Any]:
        """JSON-ready (``occurred_at`` as ISO 8601)."""
        document = asdict(self)
        document["occurred_at"] = None if self.occurred_at is None else self.occurred_at.isoformat()
        return document


@dataclass(frozen=True, slots=True)
class SessionData:
    """Everything an exporter needs."""

    metadata: SessionMetadata
    columns: dict[str, np.ndarray]
    events: list[ExportEvent]


def metadata_document(
    metadata: SessionMetadata, column_names: Sequence[str], events: Sequence[ExportEvent]
) -> dict[str, Any]:
    """The metadata every format carries: session, parameter snapshot, columns, the legends
    of the coded columns and events."""
    return {
        "session": metadata.to_json(),
        "columns": list(column_names),
        "legends": legends_document(),
        "events": [event.to_json() for event in events],
    }


def load_session(db: Session, session_id: int) -> SessionData:
    """Session ``session_id`` with its whole recording and event log, from the database."""
    stim_session = db.get(StimulationSession, session_id)
    if stim_session is None:
        raise NotFoundError(f"no session {session_id}")
    subject = db.get_one(Subject, stim_session.subject_id)
    recording = read_recording(db, session_id)
    rows = db.scalars(
        select(Event).where(Event.session_id == session_id).order_by(Event.t_s, Event.id)
    )
    metadata = SessionMetadata(
        session_id=stim_session.id,
        subject_code=subject.code,
        station_id=stim_session.station_id,
        state=stim_session.state.value,
        protocol=stim_session.protocol,
        parameter_snapshot=stim_session.parameter_snapshot,
        created_at=stim_session.created_at,
        started_at=stim_session.started_at,
        ended_at=stim_session.ended_at,
        end_reason=stim_session.end_reason,
        first_tick=recording.first_tick,
    )
    columns = {name: recording.column(name) for name in recording.column_names}
    events = [
        ExportEvent(row.t_s, row.kind, row.message, row.data, row.occurred_at) for row in rows
    ]
    return SessionData(metadata, columns, events)


def check_columns(columns: Columns) -> int:
    """The common length of ``columns`` (ValueError if they differ or there are none)."""
    lengths = {len(values) for values in columns.values()}
    if len(lengths) != 1:
        raise ValueError(f"columns must be non-empty and of one length, got lengths {lengths}")
    return lengths.pop()
