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

It runs on its own thread (seconds of fitting), never the control thread or a request's.
"""

from __future__ import annotations

import logging
from typing import Any

from sqlalchemy.orm import Session, sessionmaker

from control_core.errors import ParameterError
from control_core.pipeline import PHASE_CODES, PipelinePhase
from control_core.signals import SAMPLE_PERIOD_S
from server.db.models import ModelIdentification, StimulationSession, User
from server.db.recording import read_recording
from server.services.errors import StateConflictError
from server.services.session_identification import IdentificationOptions, identify_session

logger = logging.getLogger(__name__)

METHOD = "identification phase of the session"
"""The provenance ``method`` of an identification stored here."""

COMPLETE_FRACTION = 0.9
"""The phase counts as completed when at least this share of its ticks ran closed-loop (the
λ-loops close a few ticks into it, after the ramp to v_min)."""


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


def store_phase_identification(
    session_factory: sessionmaker[Session], session_id: int, clinician_id: int
) -> ModelIdentification | None:
    """Identify and store the identification phase of ended session ``session_id`` (module
    docstring), in the name of the clinician who ran it; None if nothing was stored."""
    with session_factory.begin() as db:
        row = db.get_one(StimulationSession, session_id)
        phases = identification_phases(row.parameter_snapshot)
        if not phases:
            return None
        try:
            problem = _completed(db, session_id, phases)
            if problem is not None:
                logger.warning("session %d: no identification stored: %s", session_id, problem)
                return None
            stored = identify_session(
                db,
                session_id,
                IdentificationOptions(),
                db.get_one(User, clinician_id),
                store_redo=True,
                method=METHOD,
            )
        except (StateConflictError, ParameterError) as error:
            logger.warning("session %d: no identification stored: %s", session_id, error)
            return None
        logger.info(
            "session %d: identification v%d stored (inactive), verdict %s",
            session_id,
            stored.version,
            stored.provenance["quality"]["verdict"],
        )
        return stored
