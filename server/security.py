"""Access tokens and what each role may do: pure helpers, no I/O and no FastAPI.

Passwords are hashed in :mod:`server.passwords`. Access tokens are HS256 JWTs (PyJWT) carrying the
username (``sub``), the role, the user's token generation (``gen``: a new password or a
deactivation counts it up, which revokes every token issued before) and their issue/expiry
times. Every function that depends on the
time takes an explicit ``now`` so that callers and tests decide the clock.
"""

from __future__ import annotations

import enum
from collections.abc import Iterable
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta

import jwt

from server.roles import Role, UnknownRoleError

JWT_ALGORITHM = "HS256"
_REQUIRED_CLAIMS = ("sub", "role", "gen", "iat", "exp")


class AuthenticationError(Exception):
    """The caller could not be authenticated; the message says what to do next."""


class InvalidTokenError(AuthenticationError):
    """The token is malformed, forged, signed with another key or carries unknown claims."""


class TokenExpiredError(AuthenticationError):
    """The token was valid but has expired: log in again."""


class RevokedTokenError(AuthenticationError):
    """The token is of an older generation of its user's credentials: log in again."""


class PermissionDeniedError(Exception):
    """The user is authenticated but their role does not allow the action."""


class Permission(enum.StrEnum):
    """Actions guarded by a role check."""

    VIEW_DATA = "view_data"
    EDIT_SUBJECTS = "edit_subjects"
    CALIBRATE = "calibrate"
    IDENTIFY_MODEL = "identify_model"
    # The active model designs the linearizer and angle controller of every later session: a
    # researcher may identify and store one, a clinician decides which one is used.
    ACTIVATE_MODEL = "activate_model"
    RUN_PROTOCOL = "run_protocol"
    # Safety invariants 1 and 2 (docs/safety.md): only a clinician arms stimulation and sets the
    # per-channel limits; a researcher's protocol runs inside a session a clinician armed.
    EDIT_LIMITS = "edit_limits"
    ARM_STIMULATION = "arm_stimulation"
    MANAGE_USERS = "manage_users"


ROLE_PERMISSIONS: dict[Role, frozenset[Permission]] = {
    Role.ADMIN: frozenset(
        {Permission.VIEW_DATA, Permission.EDIT_SUBJECTS, Permission.MANAGE_USERS}
    ),
    Role.CLINICIAN: frozenset(
        {
            Permission.VIEW_DATA,
            Permission.EDIT_SUBJECTS,
            Permission.CALIBRATE,
            Permission.IDENTIFY_MODEL,
            Permission.ACTIVATE_MODEL,
            Permission.RUN_PROTOCOL,
            Permission.EDIT_LIMITS,
            Permission.ARM_STIMULATION,
        }
    ),
    Role.RESEARCHER: frozenset(
        {
            Permission.VIEW_DATA,
            Permission.CALIBRATE,
            Permission.IDENTIFY_MODEL,
            Permission.RUN_PROTOCOL,
        }
    ),
    Role.VIEWER: frozenset({Permission.VIEW_DATA}),
}


def has_permission(role: Role | str, permission: Permission) -> bool:
    """Whether ``role`` may perform ``permission`` (an unknown role raises)."""
    return permission in ROLE_PERMISSIONS[Role.parse(role)]


def roles_with(permission: Permission) -> frozenset[Role]:
    """The roles that may perform ``permission``."""
    return frozenset(role for role, granted in ROLE_PERMISSIONS.items() if permission in granted)


def require_permission(role: Role | str, permission: Permission) -> None:
    """Raise :class:`PermissionDeniedError` unless ``role`` may perform ``permission``."""
    if not has_permission(role, permission):
        allowed = sorted(r.value for r in roles_with(permission))
        raise PermissionDeniedError(
            f"role {Role.parse(role).value!r} may not {permission.value}; "
            f"ask a user with role {' or '.join(allowed)}"
        )


def require_role(role: Role | str, allowed: Iterable[Role]) -> None:
    """Raise :class:`PermissionDeniedError` unless ``role`` is one of ``allowed``."""
    allowed = frozenset(allowed)
    parsed = Role.parse(role)
    if parsed not in allowed:
        names = " or ".join(sorted(r.value for r in allowed))
        raise PermissionDeniedError(f"role {parsed.value!r} may not do this; requires {names}")


@dataclass(frozen=True, slots=True)
class TokenClaims:
    """The verified content of an access token."""

    username: str
    role: Role
    generation: int
    issued_at: datetime
    expires_at: datetime


def create_access_token(
    username: str,
    role: Role | str,
    *,
    secret_key: str,
    lifetime: timedelta,
    generation: int = 0,
    now: datetime | None = None,
) -> str:
    """An HS256 access token for ``username`` valid from ``now`` for ``lifetime``, of the
    user's ``generation`` (``User.token_generation``; a new user's is 0)."""
    if lifetime <= timedelta(0):
        raise ValueError(f"token lifetime must be positive, got {lifetime}")
    issued_at = _utc(now)
    claims = {
        "sub": username,
        "role": Role.parse(role).value,
        "gen": generation,
        "iat": int(issued_at.timestamp()),
        "exp": int((issued_at + lifetime).timestamp()),
    }
    return jwt.encode(claims, secret_key, algorithm=JWT_ALGORITHM)


def decode_access_token(token: str, *, secret_key: str, now: datetime | None = None) -> TokenClaims:
    """Verify ``token``'s signature, claims and expiry at ``now`` and return its claims.

    Expiry is checked here against ``now`` rather than by PyJWT against the wall clock, so that
    one code path serves the server and deterministic tests.
    """
    try:
        claims = jwt.decode(
            token,
            secret_key,
            algorithms=[JWT_ALGORITHM],  # never trust the token's own "alg" header
            options={"require": list(_REQUIRED_CLAIMS), "verify_exp": False, "verify_iat": False},
        )
    except jwt.PyJWTError as error:
        raise InvalidTokenError(f"invalid access token ({error}); log in again") from None
    try:
        role = Role.parse(claims["role"])
        generation = claims["gen"]
        if not isinstance(generation, int) or isinstance(generation, bool):
            raise TypeError("gen must be an integer")
        issued_at = datetime.fromtimestamp(int(claims["iat"]), UTC)
        expires_at = datetime.fromtimestamp(int(claims["exp"]), UTC)
    except (UnknownRoleError, TypeError, ValueError) as error:
        raise InvalidTokenError(f"invalid access token claims ({error}); log in again") from None
    if not isinstance(claims["sub"], str) or not claims["sub"]:
        raise InvalidTokenError("invalid access token: no username; log in again")
    if _utc(now) >= expires_at:
        raise TokenExpiredError(f"access token expired at {expires_at.isoformat()}; log in again")
    return TokenClaims(
        username=claims["sub"],
        role=role,
        generation=generation,
        issued_at=issued_at,
        expires_at=expires_at,
    )


def require_current_generation(claims: TokenClaims, generation: int) -> None:
    """Raise :class:`RevokedTokenError` unless the token is of the user's current
    ``generation`` (tokens issued before a new password or a deactivation are not)."""
    if claims.generation != generation:
        raise RevokedTokenError(
            "access token revoked (the password changed or the account was deactivated since "
            "it was issued); log in again"
        )


def _utc(now: datetime | None) -> datetime:
    if now is None:
        return datetime.now(UTC)
    if now.tzinfo is None:
        raise ValueError("now must be timezone-aware (use datetime.now(UTC))")
    return now.astimezone(UTC)
