"""The identification phase's result, stored when its session ends.

A protocol's ``identification`` phase (server.protocol_schemas) excites the subject; once the
session has ended (its recording flushed and its end stored), the rows of that phase are
identified by :func:`server.services.session_identification.identify_session`, as the REST
route does for any recorded session, and saved as a new, **inactive** identification version
with its provenance (the session, the ticks used, the excitation, the fit's quality, the
method :data:`METHOD`). A ``redo`` verdict is kept too (inactive, its verdict in the
provenance: the clinician sees it and repeats the phase); a fit without a plausible parameter
set, or a phase that did not complete (:data:`COMPLETE_FRACTION`), stores nothing and says why
in the log.

Either way the session's event log gets one :data:`OUTCOME_EVENT` saying what came of it (the
version stored, or why none was), in the transaction that stores the version: a user waiting for
the result (the clinician UI's identification step) reads it with :func:`phase_outcome` and
tells "still fitting" from "nothing will come", in any tab and after a restart.

It runs on its own thread (seconds of fitting), never the control thread or a request's.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np
from sqlalchemy.orm import Session, sessionmaker

from control_core.errors import ParameterError
from control_core.pipeline import PHASE_CODES, PipelinePhase
from control_core.signals import SAMPLE_PERIOD_S
from server.db import repository
from server.db.errors import NotFoundError
from server.db.models import ModelIdentification, StimulationSession, User
from server.db.recording import read_recording
from server.services.errors import StateConflictError
from server.services.session_identification import IdentificationOptions, identify_session
from server.services.session_queries import list_events

logger = logging.getLogger(__name__)

METHOD = "identification phase of the session"
"""The provenance ``method`` of an identification stored here."""

COMPLETE_FRACTION = 0.9
"""The phase counts as completed when at least this share of its ticks ran closed-loop (the
λ-loops close a few ticks into it, after the ramp to v_min)."""

OUTCOME_EVENT = "identification_phase_result"
"""The kind of the session event that says what the identification phase stored; its data:
``version`` (None: nothing stored) and ``verdict``."""


@dataclass(frozen=True, slots=True)
class PhaseOutcome:
    """What came of a session's identification phase: the version stored (None: none) and the
    event's message (the verdict and its reason, or why nothing was stored)."""

    version: int | None
    message: str


def identification_phases(snapshot: dict[str, Any]) -> list[dict[str, Any]]:
    """The identification phases of a session's protocol snapshot."""
    phases = snapshot.get("protocol", {}).get("phases", [])
    return [phase for phase in phases if phase.get("kind") == PipelinePhase.IDENTIFICATION.value]


def _completed(db: Session, session_id: int, phases: list[dict[str, Any]]) -> str | None:
    """Why the identification rows of the session do not make a completed phase (None: they
    do)."""
    recording = read_recording(db, session_id)
    codes = recording.column("phase")
    ran = int((codes == PHASE_CODES[PipelinePhase.IDENTIFICATION]).sum())
    from server.protocol_schemas import Identification  # noqa: PLC0415 - no cycle at import

    planned = max(
        round(Identification.model_validate(phase).excitation().duration_s / SAMPLE_PERIOD_S)
        for phase in phases
    )
    if ran < COMPLETE_FRACTION * planned:
        return f"the identification phase ran {ran} of its {planned} ticks"
    return None


def _last_t_s(db: Session, session_id: int) -> float:
    """The session time of the recording's last tick (0 without one): when the outcome is
    logged."""
    try:
        times = read_recording(db, session_id).column("t")
    except NotFoundError:
        return 0.0
    finite = times[np.isfinite(times)]
    return float(finite[-1]) if finite.size else 0.0


def _identify(
    db: Session, session_id: int, phases: list[dict[str, Any]], clinician_id: int
) -> tuple[ModelIdentification | None, str]:
    """The version stored from the session's identification phase (None: none) and the
    outcome's message."""
    try:
        problem = _completed(db, session_id, phases)
        if problem is not None:
            return None, f"no identification stored: {problem}"
        stored = identify_session(
            db,
            session_id,
            IdentificationOptions(),
            db.get_one(User, clinician_id),
            store_redo=True,
            method=METHOD,
        )
    except (StateConflictError, ParameterError, NotFoundError) as error:
        return None, f"no identification stored: {error}"
    quality = stored.provenance["quality"]
    return stored, (
        f"identification v{stored.version} stored, inactive until a clinician activates it; "
        f"verdict {quality['verdict']}: {quality['reason']}"
    )


def _log_outcome(
    db: Session, session_id: int, stored: ModelIdentification | None, message: str
) -> None:
    data = {
        "version": None if stored is None else stored.version,
        "verdict": None if stored is None else stored.provenance["quality"]["verdict"],
    }
    repository.add_event(
        db,
        session_id=session_id,
        t_s=_last_t_s(db, session_id),
        kind=OUTCOME_EVENT,
        message=message,
        data=data,
    )


def store_phase_identification(
    session_factory: sessionmaker[Session], session_id: int, clinician_id: int
) -> int | None:
    """Identify and store the identification phase of ended session ``session_id`` (module
    docstring), in the name of the clinician who ran it; the version stored (None: none)."""
    try:
        with session_factory.begin() as db:
            row = db.get_one(StimulationSession, session_id)
            phases = identification_phases(row.parameter_snapshot)
            if not phases:
                return None
            stored, message = _identify(db, session_id, phases, clinician_id)
            _log_outcome(db, session_id, stored, message)
            version = None if stored is None else stored.version
    except Exception as error:  # the user waiting must learn that nothing comes; the log has why
        logger.exception("session %d: the identification failed", session_id)
        with session_factory.begin() as db:
            _log_outcome(db, session_id, None, f"no identification stored: it failed: {error}")
        return None
    (logger.warning if version is None else logger.info)("session %d: %s", session_id, message)
    return version


def phase_outcome(db: Session, session_id: int) -> PhaseOutcome | None:
    """What the identification phase of session ``session_id`` stored, once its fit has
    finished (None: not yet, or the session has no such phase; 404 for an unknown session)."""
    for event in reversed(list_events(db, session_id)):
        if event.kind == OUTCOME_EVENT:
            version = (event.data or {}).get("version")
            return PhaseOutcome(version if isinstance(version, int) else None, event.message)
    return None
