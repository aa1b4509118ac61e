"""``/auth``: OAuth2 password login (throttled, audited) and the current user."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Request
from fastapi.security import OAuth2PasswordRequestForm

from server.api.deps import ClientAddress, CurrentUser, LoginThrottleDep, SettingsDep, UsersDep
from server.api.schemas import Token, UserRead
from server.db.models import User
from server.security import create_access_token
from server.services.login import log_in

router = APIRouter(prefix="/auth", tags=["auth"])


@router.post("/token")
def login(
    request: Request,
    settings: SettingsDep,
    form: Annotated[OAuth2PasswordRequestForm, Depends()],
    directory: UsersDep,
    throttle: LoginThrottleDep,
    address: ClientAddress,
) -> Token:
    """Exchange a username and password (form fields) for a bearer token.

    After a few failed logins in a row the username, and after more the client address, must
    wait before the next attempt, twice as long after each further failure: 429 with
    ``Retry-After`` (seconds) until then, before the password is even checked. A successful
    login clears its username's failures. Logins and failures are audited (``auth.login``,
    ``auth.login_failed``, ``auth.login_backoff``; never the password).
    """
    user = log_in(
        request.app.state.session_factory,
        throttle,
        directory,
        username=form.username,
        password=form.password,
        address=address,
    )
    token = create_access_token(
        user.username,
        user.role,
        secret_key=settings.secret_key.get_secret_value(),
        lifetime=settings.access_token_lifetime,
        generation=user.token_generation,
    )
    return Token(access_token=token)


@router.get("/me", response_model=UserRead)
def read_me(user: CurrentUser) -> User:
    """The user the token belongs to."""
    return user
