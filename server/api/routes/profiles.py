"""``/reference-profiles``: θ_ref (or Td, Tcc_d) profiles, versioned by name."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path, status

from server.api.deps import ProtocolRunner, Reader, SessionDep
from server.api.schemas import (
    ProfileName,
    ReferenceProfileCreate,
    ReferenceProfileRead,
    ReferenceProfileSummary,
    Version,
)
from server.db import repository
from server.db.models import ReferenceProfile
from server.services import profiles

router = APIRouter(prefix="/reference-profiles", tags=["reference profiles"])

NamePath = Annotated[ProfileName, Path()]


@router.post("", status_code=status.HTTP_201_CREATED)
def create_profile(
    body: ReferenceProfileCreate, user: ProtocolRunner, db: SessionDep
) -> ReferenceProfileRead:
    """Sample, check and save a profile as the next version of its name."""
    profile = profiles.create_profile(
        db,
        name=body.name,
        definition=body.definition,
        subject_code=body.subject_code,
        identification_version=body.identification_version,
        actor=user,
    )
    return ReferenceProfileRead.of(profile)


@router.get("", response_model=list[ReferenceProfileSummary])
def list_profiles(_reader: Reader, db: SessionDep) -> list[ReferenceProfile]:
    """Every version of every profile (without samples)."""
    return repository.list_reference_profiles(db)


@router.get("/{name}")
def read_newest_profile(name: NamePath, _reader: Reader, db: SessionDep) -> ReferenceProfileRead:
    """The newest version of a profile, with its samples."""
    return ReferenceProfileRead.of(repository.get_reference_profile(db, name))


@router.get("/{name}/{version}")
def read_profile(
    name: NamePath, version: Version, _reader: Reader, db: SessionDep
) -> ReferenceProfileRead:
    """One version of a profile, with its samples."""
    return ReferenceProfileRead.of(repository.get_reference_profile(db, name, version))
