"""Dependencies of the routes, as ``Annotated`` aliases (full-stack-fastapi-template style).

``SessionDep`` is one transaction per request: committed when the endpoint returns, rolled back
when it raises, and in both cases before the response is sent (``scope="function"``), so a
client never sees a success that was not saved.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Annotated, Any

from fastapi import Depends, Path, Request
from fastapi.security import OAuth2PasswordBearer
from sqlalchemy import Engine
from sqlalchemy.orm import Session

from server import security
from server.api.schemas import SubjectCode
from server.db import repository
from server.db.errors import NotFoundError
from server.db.models import Subject, User
from server.security import AuthenticationError, Permission, Role
from server.services.health import RuntimeStatus
from server.settings import Settings

API_V1_PREFIX = "/api/v1"
TOKEN_URL = f"{API_V1_PREFIX}/auth/token"

# Missing or non-Bearer Authorization header: 401 with WWW-Authenticate before anything else.
_bearer_token = OAuth2PasswordBearer(tokenUrl=TOKEN_URL)


def get_settings(request: Request) -> Settings:
    """The settings the app was created with."""
    return request.app.state.settings


def get_engine(request: Request) -> Engine:
    """The engine the lifespan opened."""
    return request.app.state.engine


def get_runtime(request: Request) -> RuntimeStatus | None:
    """The control runtime attached to the app, if any."""
    return request.app.state.runtime


def get_db(request: Request) -> Iterator[Session]:
    """A session inside one transaction for this request."""
    with request.app.state.session_factory.begin() as db:
        yield db


SettingsDep = Annotated[Settings, Depends(get_settings)]
EngineDep = Annotated[Engine, Depends(get_engine)]
RuntimeDep = Annotated[RuntimeStatus | None, Depends(get_runtime)]
SessionDep = Annotated[Session, Depends(get_db, scope="function")]


def get_current_user(
    db: SessionDep, settings: SettingsDep, token: Annotated[str, Depends(_bearer_token)]
) -> User:
    """The active user of the bearer token; the role is read from the database, so a role
    change or a deactivation takes effect on the next request, not at token expiry."""
    claims = security.decode_access_token(token, secret_key=settings.secret_key.get_secret_value())
    try:
        user = repository.get_user(db, claims.username)
    except NotFoundError:
        raise AuthenticationError("the user of this token no longer exists; log in again") from None
    if not user.is_active:
        raise AuthenticationError("this account is deactivated; ask an administrator")
    return user


CurrentUser = Annotated[User, Depends(get_current_user)]


def require_permission(permission: Permission) -> Any:
    """A dependency that yields the current user if their role has ``permission`` (403 if not)."""

    def check(user: CurrentUser) -> User:
        security.require_permission(user.role, permission)
        return user

    return Depends(check)


def require_role(*roles: Role) -> Any:
    """A dependency that yields the current user if their role is one of ``roles``."""

    def check(user: CurrentUser) -> User:
        security.require_role(user.role, roles)
        return user

    return Depends(check)


# The acting user of each kind of request (server/security.py's role policy).
Reader = Annotated[User, require_permission(Permission.VIEW_DATA)]
SubjectEditor = Annotated[User, require_permission(Permission.EDIT_SUBJECTS)]
LimitsEditor = Annotated[User, require_permission(Permission.EDIT_LIMITS)]
Calibrator = Annotated[User, require_permission(Permission.CALIBRATE)]
ModelIdentifier = Annotated[User, require_permission(Permission.IDENTIFY_MODEL)]
ProtocolRunner = Annotated[User, require_permission(Permission.RUN_PROTOCOL)]
UserManager = Annotated[User, require_permission(Permission.MANAGE_USERS)]
# The audit trail names people and what they did: administrators and researchers only.
AuditReader = Annotated[User, require_role(Role.ADMIN, Role.RESEARCHER)]


def get_subject(code: Annotated[SubjectCode, Path()], db: SessionDep, _reader: Reader) -> Subject:
    """The subject named by the ``{code}`` path parameter (404 if unknown).

    Depends on the reader so that the caller is authenticated before a lookup can tell them
    whether a code exists.
    """
    return repository.get_subject(db, code)


SubjectDep = Annotated[Subject, Depends(get_subject)]
