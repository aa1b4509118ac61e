"""``/subjects/{code}/setups``: stimulation set-ups with the clinician's per-channel limits."""

from __future__ import annotations

from fastapi import APIRouter, status

from server.api.deps import LimitsEditor, Reader, SessionDep, SubjectDep
from server.api.schemas import SetupCreate, SetupRead, SetupVersions, Version
from server.db import repository
from server.db.models import StimulationSetup
from server.services.versions import VersionLine, require_active, version_line

router = APIRouter(prefix="/subjects/{code}/setups", tags=["setups"])


@router.post("", response_model=SetupRead, status_code=status.HTTP_201_CREATED)
def create_setup(
    body: SetupCreate, subject: SubjectDep, clinician: LimitsEditor, db: SessionDep
) -> StimulationSetup:
    """Save a new set-up version and make it active (a limit change: clinicians only)."""
    return repository.create_setup_version(
        db,
        subject=subject,
        channel_limits=[limits.channel_setup() for limits in body.channel_limits],
        actor=clinician,
        notes=body.notes,
        range_of_motion_rad=body.range_of_motion_rad(),
    )


@router.get("", response_model=SetupVersions)
def list_setups(
    subject: SubjectDep, _reader: Reader, db: SessionDep
) -> VersionLine[StimulationSetup]:
    """Every set-up version of the subject and the active one."""
    return version_line(
        repository.list_setup_versions(db, subject), repository.get_active_setup(db, subject)
    )


@router.get("/active", response_model=SetupRead)
def read_active_setup(subject: SubjectDep, _reader: Reader, db: SessionDep) -> StimulationSetup:
    """The set-up (and limits) in use."""
    return require_active(
        repository.get_active_setup(db, subject), f"the set-up of subject {subject.code!r}"
    )


@router.get("/{version}", response_model=SetupRead)
def read_setup(
    version: Version, subject: SubjectDep, _reader: Reader, db: SessionDep
) -> StimulationSetup:
    """One set-up version."""
    return repository.get_setup_version(db, subject, version)


@router.post("/{version}/activate", response_model=SetupRead)
def activate_setup(
    version: Version, subject: SubjectDep, clinician: LimitsEditor, db: SessionDep
) -> StimulationSetup:
    """Make an older set-up version (and its limits) the active one again."""
    setup = repository.get_setup_version(db, subject, version)
    repository.set_active_setup(db, setup, clinician)
    return setup
