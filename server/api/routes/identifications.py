"""``/subjects/{code}/identifications``: identified Table-I parameter sets with their fit."""

from __future__ import annotations

from fastapi import APIRouter, status

from server.api.deps import ModelActivator, ModelIdentifier, Reader, SessionDep, SubjectDep
from server.api.schemas import (
    IdentificationCreate,
    IdentificationRead,
    IdentificationVersions,
    Version,
)
from server.db import repository
from server.db.models import ModelIdentification
from server.security import Permission, has_permission
from server.services import identification
from server.services.versions import VersionLine, require_active, version_line

router = APIRouter(prefix="/subjects/{code}/identifications", tags=["identifications"])


@router.post("", response_model=IdentificationRead, status_code=status.HTTP_201_CREATED)
def create_identification(
    body: IdentificationCreate, subject: SubjectDep, user: ModelIdentifier, db: SessionDep
) -> ModelIdentification:
    """Save a new identification version: active if a clinician saved it; a researcher's waits,
    inactive, for a clinician to activate it."""
    return identification.create_identification(
        db,
        subject=subject,
        parameters=body.parameters,
        fit_metrics=body.fit_metrics,
        provenance=body.provenance.model_dump(),
        actor=user,
        active=has_permission(user.role, Permission.ACTIVATE_MODEL),
    )


@router.get("", response_model=IdentificationVersions)
def list_identifications(
    subject: SubjectDep, _reader: Reader, db: SessionDep
) -> VersionLine[ModelIdentification]:
    """Every identification version of the subject and the active one."""
    return version_line(
        repository.list_identification_versions(db, subject),
        repository.get_active_identification(db, subject),
    )


@router.get("/active", response_model=IdentificationRead)
def read_active_identification(
    subject: SubjectDep, _reader: Reader, db: SessionDep
) -> ModelIdentification:
    """The parameter set in use."""
    return require_active(
        repository.get_active_identification(db, subject),
        f"the identification of subject {subject.code!r}",
    )


@router.get("/{version}", response_model=IdentificationRead)
def read_identification(
    version: Version, subject: SubjectDep, _reader: Reader, db: SessionDep
) -> ModelIdentification:
    """One identification version."""
    return repository.get_identification_version(db, subject, version)


@router.post("/{version}/activate", response_model=IdentificationRead)
def activate_identification(
    version: Version, subject: SubjectDep, user: ModelActivator, db: SessionDep
) -> ModelIdentification:
    """Make an identification version the active one (a clinician's decision)."""
    row = repository.get_identification_version(db, subject, version)
    return identification.activate_identification(db, subject, row, user)
