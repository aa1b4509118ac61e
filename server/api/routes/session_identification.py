"""``POST /sessions/{id}/identification``: the subject's model identified from a recorded
session, saved as a new inactive identification version (a clinician activates it with
``POST /subjects/{code}/identifications/{version}/activate``).

A sync endpoint: the fit (about a second) runs on a worker thread, holding neither the session
service's lock nor anything the emergency stop waits for.
"""

from __future__ import annotations

from fastapi import APIRouter, status

from server.api.deps import ModelIdentifier, SessionDep
from server.api.identification_schemas import STORED_EXAMPLE, SessionIdentificationCreate
from server.api.routes.sessions import SessionId
from server.api.schemas import IdentificationRead
from server.db.models import ModelIdentification
from server.services.session_identification import identify_session

router = APIRouter(prefix="/sessions", tags=["identifications"])


@router.post(
    "/{session_id}/identification",
    response_model=IdentificationRead,
    status_code=status.HTTP_201_CREATED,
    responses={
        status.HTTP_201_CREATED: {"content": {"application/json": {"example": STORED_EXAMPLE}}}
    },
)
def identify_recorded_session(
    session_id: SessionId,
    user: ModelIdentifier,
    db: SessionDep,
    body: SessionIdentificationCreate | None = None,
) -> ModelIdentification:
    """Identify the model of an ended session's subject from its recorded ticks; the new
    version (provenance: session, ticks, excitation, fit quality, software version) stays
    inactive until activated. 409 while the session is open, without recorded ticks or
    closed-loop rows; 422 for bad options or a ``redo`` verdict without ``store_redo``."""
    options = body or SessionIdentificationCreate()
    return identify_session(db, session_id, options.options(), user, store_redo=options.store_redo)
