"""``/users``: accounts, managed by administrators."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path, Request, status

from server.api.account_schemas import OwnPasswordChange, PasswordReset
from server.api.deps import (
    ClientAddress,
    CurrentUser,
    LoginThrottleDep,
    SessionDep,
    UserManager,
    UsersDep,
)
from server.api.schemas import UserCreate, Username, UserRead
from server.db import repository
from server.db.models import User
from server.services import login, users

router = APIRouter(prefix="/users", tags=["users"])

UsernamePath = Annotated[Username, Path()]


@router.post("", response_model=UserRead, status_code=status.HTTP_201_CREATED)
def create_user(body: UserCreate, admin: UserManager, db: SessionDep) -> User:
    """Create an account (the password policy: ``server.services.users``)."""
    return users.create_user(
        db,
        username=body.username,
        password=body.password.get_secret_value(),
        role=body.role,
        actor=admin,
    )


@router.get("", response_model=list[UserRead])
def list_users(_admin: UserManager, db: SessionDep) -> list[User]:
    """Every account, active or not."""
    return repository.list_users(db)


@router.post("/{username}/deactivate", response_model=UserRead)
def deactivate_user(
    username: UsernamePath, admin: UserManager, db: SessionDep, directory: UsersDep
) -> User:
    """Stop a user from logging in; their tokens stop working at once (the token-only
    routes too: the user directory learns it now)."""
    user = users.deactivate_user(db, username, admin)
    directory.remember(user)
    return user


@router.post("/{username}/reactivate", response_model=UserRead)
def reactivate_user(
    username: UsernamePath, admin: UserManager, db: SessionDep, directory: UsersDep
) -> User:
    """Let a deactivated user log in again (tokens issued before the deactivation stay
    revoked: they log in anew)."""
    user = users.reactivate_user(db, username, admin)
    directory.remember(user)
    return user


# Before "/{username}/password", which "me" would match too.
@router.put("/me/password", status_code=status.HTTP_204_NO_CONTENT)
def change_own_password(
    body: OwnPasswordChange,
    request: Request,
    user: CurrentUser,
    db: SessionDep,
    directory: UsersDep,
    throttle: LoginThrottleDep,
    address: ClientAddress,
) -> None:
    """Change your own password, giving the current one (checked and throttled like a login:
    429 with ``Retry-After`` after too many wrong ones; each wrong one audited). Every token
    of yours, this one too, stops working: log in again with the new password."""
    login.change_own_password(
        db,
        request.app.state.session_factory,
        throttle,
        directory,
        user,
        current_password=body.current_password.get_secret_value(),
        new_password=body.new_password.get_secret_value(),
        address=address,
    )


@router.put("/{username}/password", status_code=status.HTTP_204_NO_CONTENT)
def reset_password(
    username: UsernamePath,
    body: PasswordReset,
    admin: UserManager,
    db: SessionDep,
    directory: UsersDep,
) -> None:
    """Give another user a new password (the same policy as a new account's); their tokens
    stop working. Your own password you change with ``PUT /users/me/password``."""
    user = users.reset_password(db, username, body.new_password.get_secret_value(), admin)
    directory.remember(user)
