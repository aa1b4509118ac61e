"""``/audit``: the append-only audit trail (administrators and researchers)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query

from server.api.deps import AuditReader, SessionDep
from server.api.schemas import AuditEntryRead, Text
from server.db import repository
from server.db.models import AuditEntry

router = APIRouter(prefix="/audit", tags=["audit"])


@router.get("", response_model=list[AuditEntryRead])
def list_audit(
    _reader: AuditReader,
    db: SessionDep,
    target: Annotated[Text | None, Query(max_length=128)] = None,
) -> list[AuditEntry]:
    """Audit entries in the order they were written, optionally for one target
    (``subject:S-001/setup``, ``user:alice``, ``profile:steps``)."""
    return repository.list_audit(db, target=target)
