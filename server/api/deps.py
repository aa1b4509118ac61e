"""Dependencies of the routes, as ``Annotated`` aliases (full-stack-fastapi-template style).

``SessionDep`` is one transaction per request: committed when the endpoint returns, rolled back
when it raises, and in both cases before the response is sent (``scope="function"``), so a
client never sees a success that was not saved.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from typing import Annotated, Any, TypeVar

from fastapi import Depends, Path, Request
from fastapi.security import OAuth2PasswordBearer
from sqlalchemy import Engine
from sqlalchemy.orm import Session
from starlette.datastructures import State

from server import security
from server.api.schemas import SubjectCode
from server.db import repository
from server.db.errors import NotFoundError
from server.db.models import Subject, User
from server.security import AuthenticationError, Permission, Role
from server.services.health import RuntimeStatus
from server.services.login_throttle import LoginThrottle
from server.services.user_directory import KnownUser, UserDirectory
from server.settings import Settings

API_V1_PREFIX = "/api/v1"
TOKEN_URL = f"{API_V1_PREFIX}/auth/token"

CheckT = TypeVar("CheckT", bound=Callable[..., Any])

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


def get_users(request: Request) -> UserDirectory:
    """The in-memory directory of users the lifespan loaded."""
    return request.app.state.users


UsersDep = Annotated[UserDirectory, Depends(get_users)]


def get_login_throttle(request: Request) -> LoginThrottle:
    """The failed-login counts of this app (``server.services.login_throttle``)."""
    return request.app.state.login_throttle


LoginThrottleDep = Annotated[LoginThrottle, Depends(get_login_throttle)]

UNKNOWN_ADDRESS = "unknown"
"""The client address when the server was not told it (no peer address: a test transport)."""


def get_client_address(request: Request) -> str:
    """The address the request came from, as the login throttle and the audit log know it."""
    return UNKNOWN_ADDRESS if request.client is None else request.client.host


ClientAddress = Annotated[str, Depends(get_client_address)]


_NO_SUCH_USER = "the user of this token no longer exists; log in again"


def _checked(user: KnownUser | None, claims: security.TokenClaims) -> KnownUser:
    """``user`` if it exists, is active and ``claims`` are of its current token generation
    (AuthenticationError saying what to do if not)."""
    if user is None:
        raise AuthenticationError(_NO_SUCH_USER)
    if not user.is_active:
        raise AuthenticationError("this account is deactivated; ask an administrator")
    security.require_current_generation(claims, user.token_generation)
    return user


def get_current_user(
    db: SessionDep,
    settings: SettingsDep,
    users: UsersDep,
    token: Annotated[str, Depends(_bearer_token)],
) -> User:
    """The active user of the bearer token; the role is read from the database, so a role
    change or a deactivation takes effect on the next request, not at token expiry. What it
    reads also refreshes the user directory (token-only authentication)."""
    claims = security.decode_access_token(token, secret_key=settings.secret_key.get_secret_value())
    try:
        user = repository.get_user(db, claims.username)
    except NotFoundError:
        users.forget(claims.username)
        raise AuthenticationError(_NO_SUCH_USER) from None
    users.remember(user)
    _checked(KnownUser.of(user), claims)
    return user


CurrentUser = Annotated[User, Depends(get_current_user)]


def authenticate_token(state: State, token: str) -> KnownUser:
    """The active user of ``token`` from its signature and expiry and the user directory
    alone: no database, no worker thread (emergency stop, heartbeat, live view)."""
    settings: Settings = state.settings
    claims = security.decode_access_token(token, secret_key=settings.secret_key.get_secret_value())
    directory: UserDirectory = state.users
    return _checked(directory.get(claims.username), claims)


async def get_token_user(
    request: Request, token: Annotated[str, Depends(_bearer_token)]
) -> KnownUser:
    """:func:`authenticate_token` of the bearer token, on the event loop (async on purpose:
    a sync dependency would wait for a free worker thread)."""
    return authenticate_token(request.app.state, token)


TokenUser = Annotated[KnownUser, Depends(get_token_user)]


ROLE_CHECKS: set[Callable[..., Any]] = set()
"""The dependencies that refuse some role (403): the OpenAPI document lists it for every
operation that depends on one (``server.api.documented_errors``)."""


def _role_check(check: CheckT, allowed: Iterable[Role]) -> CheckT:
    """``check``, recorded in :data:`ROLE_CHECKS` unless it lets every role through."""
    if set(Role) - set(allowed):
        ROLE_CHECKS.add(check)
    return check


def require_token_permission(permission: Permission) -> Any:
    """Like :func:`require_permission`, from the token and the user directory alone."""

    async def check(user: TokenUser) -> KnownUser:
        security.require_permission(user.role, permission)
        return user

    return Depends(_role_check(check, security.roles_with(permission)))


def require_permission(permission: Permission) -> Any:
    """A dependency that yields the current user if their role has ``permission`` (403 if not)."""

    def check(user: CurrentUser) -> User:
        security.require_permission(user.role, permission)
        return user

    return Depends(_role_check(check, security.roles_with(permission)))


def require_role(*roles: Role) -> Any:
    """A dependency that yields the current user if their role is one of ``roles``."""

    def check(user: CurrentUser) -> User:
        security.require_role(user.role, roles)
        return user

    return Depends(_role_check(check, roles))


# The acting user of each kind of request (server/security.py's role policy).
Reader = Annotated[User, require_permission(Permission.VIEW_DATA)]
SubjectEditor = Annotated[User, require_permission(Permission.EDIT_SUBJECTS)]
LimitsEditor = Annotated[User, require_permission(Permission.EDIT_LIMITS)]
Calibrator = Annotated[User, require_permission(Permission.CALIBRATE)]
ModelIdentifier = Annotated[User, require_permission(Permission.IDENTIFY_MODEL)]
ModelActivator = Annotated[User, require_permission(Permission.ACTIVATE_MODEL)]
ProtocolRunner = Annotated[User, require_permission(Permission.RUN_PROTOCOL)]
UserManager = Annotated[User, require_permission(Permission.MANAGE_USERS)]
TokenProtocolRunner = Annotated[KnownUser, require_token_permission(Permission.RUN_PROTOCOL)]
# The audit trail names people and what they did: administrators and researchers only.
AuditReader = Annotated[User, require_role(Role.ADMIN, Role.RESEARCHER)]


def get_subject(code: Annotated[SubjectCode, Path()], db: SessionDep, _reader: Reader) -> Subject:
    """The subject named by the ``{code}`` path parameter (404 if unknown).

    Depends on the reader so that the caller is authenticated before a lookup can tell them
    whether a code exists.
    """
    return repository.get_subject(db, code)


SubjectDep = Annotated[Subject, Depends(get_subject)]
