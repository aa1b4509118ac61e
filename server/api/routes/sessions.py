"""``/sessions``: create and run stimulation sessions (``server.services.sessions``).

Roles: creating, starting, pausing, stopping, annotating and the heartbeat need
``run_protocol`` (so does the creator of a session: the role is read at each request); arming
and resuming (which re-arms) need ``arm_stimulation`` (clinicians only, docs/safety.md); the
emergency stop is open to every authenticated user; reading needs ``view_data``. A request in
the wrong state is a 409 that names the state.
"""

from __future__ import annotations

from pathlib import Path as FilePath
from typing import Annotated, Any

from fastapi import APIRouter, Depends, Path, Query, Request, status
from fastapi.responses import FileResponse
from starlette.background import BackgroundTask
from starlette.concurrency import run_in_threadpool

from server.api.deps import (
    ProtocolRunner,
    Reader,
    SessionDep,
    TokenProtocolRunner,
    TokenUser,
    require_permission,
)
from server.api.schemas import (
    MAX_INT32,
    AnnotationCreate,
    DecimalInteger,
    EmergencyStopRead,
    EventRead,
    HeartbeatRead,
    LiveStatisticsRead,
    SessionCreate,
    SessionRead,
    SubjectCode,
)
from server.db.models import Event, SessionState, User
from server.export import ExportFormat
from server.export.archive import export_directory, export_download
from server.security import Permission
from server.services import session_queries
from server.services.actor import Actor
from server.services.session_queries import SessionView
from server.services.sessions import EmergencyStopView, HeartbeatView, SessionService

router = APIRouter(prefix="/sessions", tags=["sessions"])

Armer = Annotated[User, require_permission(Permission.ARM_STIMULATION)]
SessionId = Annotated[DecimalInteger, Path(ge=1, le=MAX_INT32)]

_MEDIA_TYPES = {
    ExportFormat.CSV: "application/zip",  # the CSV and its JSON sidecar
    ExportFormat.HDF5: "application/x-hdf5",
    ExportFormat.EDF: "application/octet-stream",
    ExportFormat.BDF: "application/octet-stream",
    ExportFormat.EMG_EDF: "application/octet-stream",  # the raw eEMG at 4 kHz
    ExportFormat.EMG_BDF: "application/octet-stream",
}


async def get_session_service(request: Request) -> SessionService:
    """The session service the lifespan created (async: no worker thread needed for it)."""
    return request.app.state.sessions


Sessions = Annotated[SessionService, Depends(get_session_service)]


@router.post("", response_model=SessionRead, status_code=status.HTTP_201_CREATED)
def create_session(body: SessionCreate, user: ProtocolRunner, service: Sessions) -> SessionView:
    """Create a session with its protocol and parameter snapshot (one open per station)."""
    return service.create(
        subject_code=body.subject_code,
        protocol=body.protocol.model_dump(mode="json"),
        user=Actor.of(user),
        heartbeat_timeout_s=body.heartbeat_timeout_s,
    )


@router.get("", response_model=list[SessionRead])
def list_sessions(
    _reader: Reader,
    db: SessionDep,
    subject_code: Annotated[SubjectCode | None, Query()] = None,
    state: Annotated[SessionState | None, Query()] = None,
) -> list[SessionView]:
    """Sessions, newest first; optionally of one subject or in one state."""
    return session_queries.list_sessions(db, subject_code=subject_code, state=state)


@router.get("/{session_id}", response_model=SessionRead)
def read_session(session_id: SessionId, _reader: Reader, db: SessionDep) -> SessionView:
    """One session with its state, end reason and parameter snapshot."""
    return session_queries.session_view(db, session_queries.get_session(db, session_id))


@router.post("/{session_id}/arm", response_model=SessionRead)
def arm_session(session_id: SessionId, user: Armer, service: Sessions) -> SessionView:
    """Arm stimulation (clinician): from zero, under the set-up's channel limits."""
    return service.arm(session_id, Actor.of(user))


@router.post("/{session_id}/start", response_model=SessionRead)
def start_session(session_id: SessionId, user: ProtocolRunner, service: Sessions) -> SessionView:
    """Start the protocol of an armed session."""
    return service.start(session_id, Actor.of(user))


@router.post("/{session_id}/pause", response_model=SessionRead)
def pause_session(session_id: SessionId, user: ProtocolRunner, service: Sessions) -> SessionView:
    """Hold the protocol and disarm."""
    return service.pause(session_id, Actor.of(user))


@router.post("/{session_id}/resume", response_model=SessionRead)
def resume_session(session_id: SessionId, user: Armer, service: Sessions) -> SessionView:
    """Re-arm (clinician) and continue the protocol."""
    return service.resume(session_id, Actor.of(user))


@router.post("/{session_id}/stop", response_model=SessionRead)
def stop_session(session_id: SessionId, user: ProtocolRunner, service: Sessions) -> SessionView:
    """End the session normally; the recording is flushed before the answer."""
    return service.stop(session_id, Actor.of(user))


@router.post("/{session_id}/heartbeat", response_model=HeartbeatRead)
async def heartbeat(
    session_id: SessionId, _runner: TokenProtocolRunner, service: Sessions
) -> HeartbeatView:
    """A remote script is alive: restarts the session's ``heartbeat_timeout_s`` (memory only,
    authorised from the token; 409 naming the state unless the session is armed or running
    with stimulation armed, found out on a worker thread from the database)."""
    accepted = service.accept_heartbeat(session_id)
    if accepted is not None:
        return accepted
    return await run_in_threadpool(service.heartbeat, session_id)


@router.post("/{session_id}/emergency-stop", response_model=EmergencyStopRead)
async def emergency_stop(
    session_id: SessionId, user: TokenUser, service: Sessions
) -> EmergencyStopView:
    """Stimulation off at once (any user; never refused, from the token alone, before any
    database work), then the session that ran ends aborted. It always stops the station: on
    an ended session or another id too (the reply says that no running session had it)."""
    return service.emergency_stop(
        Actor(user.id, user.username),
        source=f"POST /sessions/{session_id}/emergency-stop",
        session_id=session_id,
    )


@router.post(
    "/{session_id}/annotations", response_model=EventRead, status_code=status.HTTP_201_CREATED
)
def annotate_session(
    session_id: SessionId,
    body: AnnotationCreate,
    user: ProtocolRunner,
    db: SessionDep,
    service: Sessions,
) -> Event:
    """Add a note to the session's event log at the session's current time."""
    return service.annotate(db, session_id, body.note, body.data, Actor.of(user))


@router.get("/{session_id}/events", response_model=list[EventRead])
def list_session_events(session_id: SessionId, _reader: Reader, db: SessionDep) -> list[Event]:
    """The session's event log: supervisor events, recorder events and notes."""
    return session_queries.list_events(db, session_id)


@router.get(
    "/{session_id}/export",
    response_class=FileResponse,
    responses={
        status.HTTP_200_OK: {
            "description": "The recording as a file in the format asked for.",
            "content": {
                media_type: {"schema": {"type": "string", "format": "binary"}}
                for media_type in sorted(set(_MEDIA_TYPES.values()))
            },
        }
    },
)
def export_session(
    session_id: SessionId,
    _reader: Reader,
    db: SessionDep,
    fmt: Annotated[ExportFormat, Query(alias="format")] = ExportFormat.CSV,
) -> FileResponse:
    """Download the recording: ``csv`` (zip with the JSON sidecar), ``h5``, ``edf``, ``bdf``."""
    directory = export_directory()
    try:
        path = export_download(db, session_id, fmt, FilePath(directory.name))
    except BaseException:
        directory.cleanup()
        raise
    return FileResponse(
        path,
        media_type=_MEDIA_TYPES[fmt],
        filename=path.name,
        background=BackgroundTask(directory.cleanup),
    )


@router.get("/{session_id}/live-statistics", response_model=LiveStatisticsRead)
def live_statistics(session_id: SessionId, _reader: Reader, service: Sessions) -> dict[str, Any]:
    """Ticks, loop timing, recorder and supervisor state of the session's runtime."""
    return service.live_statistics(session_id)
