"""Logging in with a password, and proving it to change it: throttled, audited, the user
directory told (the REST API and the clinician UI alike).

The order matters: the throttle is asked first, so that a throttled attempt costs no Argon2
hash; then the password is checked and the outcome audited in the same transaction (a failure
is committed too: the caller raises only after it). A throttled attempt is not audited one by
one (a flood of them would flood the log); the back-off that each failure beyond the free
ones imposes is.
"""

from __future__ import annotations

from sqlalchemy.orm import Session, sessionmaker

from control_core.errors import ParameterError
from server.db import repository
from server.db.models import USERNAME_LENGTH, User
from server.passwords import verify_password
from server.security import AuthenticationError
from server.services import users
from server.services.login_throttle import Attempt, LoginThrottle
from server.services.user_directory import UserDirectory

LOGIN_REFUSED = "incorrect username or password, or the account is deactivated"


def log_in(
    session_factory: sessionmaker[Session],
    throttle: LoginThrottle,
    directory: UserDirectory,
    *,
    username: str,
    password: str,
    address: str,
) -> User:
    """The active user whose password this is; raises
    :class:`~server.services.login_throttle.LoginThrottledError` before checking anything if
    the username or the address must wait, :class:`AuthenticationError` if the credentials
    are wrong. ``address``: the client's, as the audit log names it."""
    attempt = throttle.attempt(
        username, address, last_admin=directory.is_last_active_admin(username)
    )
    try:
        user = _check_and_audit(session_factory, attempt, password)
    except Exception:
        throttle.withdrawn(attempt)  # the database failed: no password was checked
        raise
    if user is None:
        raise AuthenticationError(LOGIN_REFUSED)
    throttle.succeeded(attempt)
    directory.remember(user)
    return user


def _check_and_audit(
    session_factory: sessionmaker[Session], attempt: Attempt, password: str
) -> User | None:
    """The user whose password this is, or None; the outcome audited and committed either way."""
    with session_factory.begin() as db:
        user = users.authenticate(db, attempt.username, password)
        if user is None:
            _audit_failure(db, attempt, "auth.login_failed")
        else:
            repository.append_audit(
                db,
                actor=user,
                action="auth.login",
                target=f"user:{user.username}",
                after={"address": attempt.address},
            )
    return user


def change_own_password(
    db: Session,
    session_factory: sessionmaker[Session],
    throttle: LoginThrottle,
    directory: UserDirectory,
    user: User,
    *,
    current_password: str,
    new_password: str,
    address: str,
) -> None:
    """``user`` sets a new password, proving the current one; their tokens are revoked.

    The current password is checked like a login (throttled first, a wrong one counts as a
    failed login and is audited, ``auth.password_change_failed``, in a transaction of its own
    from ``session_factory``: ``db``'s is rolled back), so that a stolen token cannot be used
    to guess it. Raises
    :class:`ParameterError` naming ``current_password`` if it is wrong, ``new_password`` if the
    new one does not meet the policy or equals the current one.
    """
    attempt = throttle.attempt(
        user.username, address, last_admin=directory.is_last_active_admin(user.username)
    )
    if not verify_password(current_password, user.hashed_password):
        with session_factory.begin() as audit_db:
            _audit_failure(audit_db, attempt, "auth.password_change_failed")
        raise ParameterError("current_password", "is not the password of this account")
    throttle.succeeded(attempt)
    if new_password == current_password:
        raise ParameterError("new_password", "must differ from the current password")
    users.set_password(db, user, new_password, "new_password", actor=user, action="password_change")
    directory.remember(user)


def _audit_failure(db: Session, attempt: Attempt, action: str) -> None:
    tried = audit_text(attempt.username)
    repository.append_audit(
        db,
        actor=None,
        action=action,
        target=f"user:{tried}",
        after={"username": tried, "address": attempt.address},  # never the password
    )
    for backoff in attempt.backoffs:
        repository.append_audit(
            db,
            actor=None,
            action="auth.login_backoff",
            target=backoff.key,
            after={
                "username": tried,
                "address": attempt.address,
                "failures": backoff.failures,
                "wait_s": backoff.wait_s,
            },
        )


def audit_text(username: str) -> str:
    """A username as typed, made storable (no NUL, no lone surrogate) and short enough for the
    audit log's target column (longer names cannot exist)."""
    printable = username.encode("utf-8", "backslashreplace").decode("utf-8")
    return printable.replace("\x00", "\\x00")[: USERNAME_LENGTH + 1]
