"""Activating a stored identification version from the clinician UI: the REST route's rule.

``POST /subjects/{code}/identifications/{version}/activate`` needs
:data:`~server.security.Permission.ACTIVATE_MODEL` (a clinician) and activates through
:func:`server.services.identification.activate_identification`, which refuses a version whose
parameters are not plausible (any longer) with the field and the reason. The guided session's
identification step and the subject panel's history both activate with :func:`activate_version`.
"""

from __future__ import annotations

from sqlalchemy.orm import Session

from server.db import repository
from server.db.models import ModelIdentification, User
from server.security import Permission, Role, has_permission, require_permission
from server.services.identification import activate_identification
from web.panel_context import UiUser

ACTIVATE = Permission.ACTIVATE_MODEL
"""What activating a version needs, as over REST (a clinician's decision)."""

WAITS_FOR_A_CLINICIAN = "activating a model is a clinician's decision (it waits for one)"
"""Why an activate control is disabled for a role without :data:`ACTIVATE`."""


def may_activate(role: Role) -> bool:
    return has_permission(role, ACTIVATE)


def activate_version(db: Session, code: str, version: int, user: UiUser) -> ModelIdentification:
    """Make identification ``version`` of subject ``code`` the active one, as the REST route
    does (a PermissionDeniedError for a non-clinician, a StateConflictError naming the field
    of an implausible version): sessions created from now on use it."""
    require_permission(user.role, ACTIVATE)
    subject = repository.get_subject(db, code)
    row = repository.get_identification_version(db, subject, version)
    return activate_identification(db, subject, row, db.get_one(User, user.actor.id))
