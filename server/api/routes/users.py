"""``/users``: accounts, managed by administrators."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path, status

from server.api.deps import SessionDep, UserManager, UsersDep
from server.api.schemas import UserCreate, Username, UserRead
from server.db import repository
from server.db.models import User
from server.services import users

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
