"""User accounts: the credential policy, login, deactivation and reactivation, new passwords
(shared by the API and CLI)."""

from __future__ import annotations

import functools
import re
import secrets

from sqlalchemy.orm import Session

from control_core.errors import ParameterError
from server.db import repository
from server.db.errors import NotFoundError
from server.db.models import USERNAME_LENGTH, User
from server.password_lengths import MAX_PASSWORD_LENGTH, MIN_PASSWORD_LENGTH
from server.passwords import hash_password, password_needs_rehash, verify_password
from server.roles import Role
from server.services.errors import StateConflictError
from server.services.validation import is_storable_text

# Login names, not display names: no spaces, so that they read unambiguously in the audit log.
USERNAME_PATTERN = re.compile(rf"[A-Za-z0-9][A-Za-z0-9._@-]{{0,{USERNAME_LENGTH - 1}}}")
USERNAME_RULE = (
    f"1-{USERNAME_LENGTH} letters, digits, '.', '_', '@' or '-', starting with a letter or digit"
)
# Rejects "aaaaaaaaaa" and "1212121212" without a dictionary.
MIN_DISTINCT_CHARACTERS = 5
PASSWORD_POLICY = (
    f"{MIN_PASSWORD_LENGTH}-{MAX_PASSWORD_LENGTH} characters, at least "
    f"{MIN_DISTINCT_CHARACTERS} of them different, not containing the username, no NUL "
    "characters (a few unrelated words make a good one)"
)


def check_new_credentials(username: str, password: str) -> None:
    """Raise :class:`ParameterError` naming ``username`` or ``password`` if either is unfit."""
    if USERNAME_PATTERN.fullmatch(username) is None:
        raise ParameterError("username", USERNAME_RULE)
    if not password:
        raise ParameterError("password", "must not be empty")
    if not is_storable_text(password):
        raise ParameterError("password", "must be valid text without NUL characters")
    if not MIN_PASSWORD_LENGTH <= len(password) <= MAX_PASSWORD_LENGTH:
        raise ParameterError(
            "password",
            f"too weak: use {MIN_PASSWORD_LENGTH}-{MAX_PASSWORD_LENGTH} characters "
            "(a few unrelated words make a good one)",
        )
    if len(set(password)) < MIN_DISTINCT_CHARACTERS:
        raise ParameterError(
            "password", f"too weak: use at least {MIN_DISTINCT_CHARACTERS} different characters"
        )
    if username.casefold() in password.casefold():
        raise ParameterError("password", "too weak: must not contain the username")


def create_user(
    db: Session, *, username: str, password: str, role: Role | str, actor: User | None
) -> User:
    """Create a user after checking the credential policy (``actor=None``: from the shell)."""
    check_new_credentials(username, password)
    return repository.create_user(
        db, username=username, hashed_password=hash_password(password), role=role, actor=actor
    )


@functools.cache
def _dummy_hash() -> str:
    """A hash no password matches, verified for unknown users so that a login takes as long
    whether or not the username exists (computed once, on the first unknown-user login)."""
    return hash_password(secrets.token_urlsafe(32))


def authenticate(db: Session, username: str, password: str) -> User | None:
    """The active user whose credentials these are, or None (never says which part was wrong).

    A hash made with older Argon2 parameters is replaced while the password is at hand.
    """
    user = None
    # A name that cannot be stored cannot exist; it must not reach the database either.
    if len(username) <= USERNAME_LENGTH and is_storable_text(username):
        try:
            user = repository.get_user(db, username)
        except NotFoundError:
            user = None
    if not is_storable_text(password):
        password = ""  # verified all the same, so that the time taken gives nothing away
    if user is None:
        verify_password(password, _dummy_hash())
        return None
    if not verify_password(password, user.hashed_password) or not user.is_active:
        return None
    if password_needs_rehash(user.hashed_password):
        user.hashed_password = hash_password(password)
    return user


def reactivate_user(db: Session, username: str, actor: User | None) -> User:
    """Let ``username`` log in again (``actor=None``: from the shell); a no-op if active."""
    user = repository.get_user(db, username)
    if not user.is_active:
        repository.reactivate_user(db, user, actor)
    return user


def reset_password(db: Session, username: str, new_password: str, actor: User | None) -> User:
    """An administrator (``actor``; None: from the shell) gives ``username`` a new password;
    their tokens are revoked. Administrators change their own with the current one
    (``server.services.login.change_own_password``), so that a stolen token cannot take over
    the account."""
    user = repository.get_user(db, username)
    if actor is not None and user.id == actor.id:
        raise StateConflictError(
            "change your own password with PUT /api/v1/users/me/password and the current one"
        )
    set_password(db, user, new_password, "new_password", actor=actor, action="password_reset")
    return user


def set_password(
    db: Session, user: User, password: str, field: str, *, actor: User | None, action: str
) -> None:
    """Give ``user`` the new ``password`` (the policy checked; a bad one is a
    :class:`ParameterError` naming ``field``) and revoke their tokens; audited as
    ``user.<action>``. Who may do it is the caller's to check."""
    try:
        check_new_credentials(user.username, password)
    except ParameterError as error:
        raise ParameterError(field, error.reason) from None
    repository.set_password_hash(db, user, hash_password(password), actor, action=f"user.{action}")


def deactivate_user(db: Session, username: str, actor: User) -> User:
    """Stop ``username`` from logging in; an administrator cannot lock themself out."""
    user = repository.get_user(db, username)
    if user.id == actor.id:
        raise StateConflictError(
            "you cannot deactivate your own account; ask another administrator"
        )
    if user.is_active:
        repository.deactivate_user(db, user, actor)
    return user
