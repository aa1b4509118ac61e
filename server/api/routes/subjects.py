"""``/subjects``: subjects under pseudonymous codes."""

from __future__ import annotations

from fastapi import APIRouter, status

from server.api.deps import Reader, SessionDep, SubjectDep, SubjectEditor
from server.api.schemas import SubjectCreate, SubjectRead
from server.db import repository
from server.db.models import Subject

router = APIRouter(prefix="/subjects", tags=["subjects"])


@router.post("", response_model=SubjectRead, status_code=status.HTTP_201_CREATED)
def create_subject(body: SubjectCreate, editor: SubjectEditor, db: SessionDep) -> Subject:
    """Register a subject (the code must be a pseudonym, never a name)."""
    return repository.create_subject(db, code=body.code, notes=body.notes, actor=editor)


@router.get("", response_model=list[SubjectRead])
def list_subjects(_reader: Reader, db: SessionDep) -> list[Subject]:
    """Every subject, by code."""
    return repository.list_subjects(db)


@router.get("/{code}", response_model=SubjectRead)
def read_subject(subject: SubjectDep) -> Subject:
    """One subject."""
    return subject
