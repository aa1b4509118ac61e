"""Every error the API reports, mapped to one status code in one place.

Bad input is a 4xx whose JSON names the field or the state; the transaction of the request is
rolled back before the response is sent (``deps.get_db``), so a refused request changes
nothing. Every refusal is an :class:`ErrorBody` ``{"detail": "<message>"}``; validation errors
are a :class:`ValidationErrorBody`, FastAPI's shape ``{"detail": [{"type", "loc", "msg"}]}``,
for every source (pydantic, control core, repository) but never echo the input, which may be a
password. The OpenAPI document refers to these models (``server.api.documented_errors``).
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from typing import Any, Literal

from fastapi import FastAPI, Request, status
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel

from control_core.errors import ParameterError
from server.db.errors import (
    AlreadyExistsError,
    ImmutableRecordError,
    InvalidSessionTransitionError,
    NotFoundError,
    VersionConflictError,
)
from server.db.models import SessionState
from server.security import AuthenticationError, PermissionDeniedError
from server.services.errors import EndNotStored, StateConflictError
from server.services.login_throttle import LoginThrottledError
from server.services.validation import error_location


class ErrorBody(BaseModel):
    """A refused request: what was wrong, or what to do first."""

    detail: str


class ValidationIssue(BaseModel):
    """One thing wrong with the request: ``loc`` names the part (``body``, ``path``,
    ``query``, ``header``) and the field in it, ``msg`` says what is wrong. The input is never
    echoed."""

    type: str
    loc: list[str | int]
    msg: str


class ValidationErrorBody(BaseModel):
    """A request with bad input: every issue found."""

    detail: list[ValidationIssue]


class EndNotStoredBody(ErrorBody):
    """A session's run ended as ``state`` and ``end_reason`` say, but the database does not
    hold its end yet (the station retries until it does)."""

    session_id: int
    state: SessionState
    end_reason: str
    stored: Literal[False] = False


# Errors whose message is the whole answer: {"detail": "<message>"}.
_STATUS_OF: dict[type[Exception], int] = {
    NotFoundError: status.HTTP_404_NOT_FOUND,
    AlreadyExistsError: status.HTTP_409_CONFLICT,
    VersionConflictError: status.HTTP_409_CONFLICT,
    ImmutableRecordError: status.HTTP_409_CONFLICT,
    InvalidSessionTransitionError: status.HTTP_409_CONFLICT,
    StateConflictError: status.HTTP_409_CONFLICT,
    PermissionDeniedError: status.HTTP_403_FORBIDDEN,
}


def _text(value: object) -> str:
    """``value`` as text that JSON can encode (a lone surrogate from the request would
    otherwise make the error response itself fail)."""
    return str(value).encode("utf-8", "backslashreplace").decode("utf-8")


def _location_part(part: object) -> str | int:
    return part if isinstance(part, int) else _text(part)


def validation_response(errors: Sequence[dict[str, Any]]) -> JSONResponse:
    """A 422 in FastAPI's shape, for ``errors`` of pydantic's (``type``, ``loc``, ``msg``)."""
    body = ValidationErrorBody(
        detail=[
            ValidationIssue(
                type=_text(error["type"]),
                loc=[_location_part(part) for part in error_location(error)],
                msg=_text(error["msg"]),
            )
            for error in errors
        ]
    )
    return JSONResponse(body.model_dump(), status_code=status.HTTP_422_UNPROCESSABLE_CONTENT)


async def _request_validation_error(
    _request: Request, error: RequestValidationError
) -> JSONResponse:
    return validation_response(error.errors())


async def _parameter_error(_request: Request, error: ParameterError) -> JSONResponse:
    # The services name nested fields with dots ("parameters.Km_J", "channel_limits.0") or
    # indices ("protocol.phases[2].reference"); every ParameterError they let through
    # concerns the request body.
    names = re.split(r"\.|\[(\d+)\]\.?", error.field)
    parts = [int(part) if part.isdigit() else part for part in names if part]
    return validation_response(
        [{"type": "value_error", "loc": ["body", *parts], "msg": error.reason}]
    )


async def _authentication_error(_request: Request, error: AuthenticationError) -> JSONResponse:
    return JSONResponse(
        ErrorBody(detail=_text(error)).model_dump(),
        status_code=status.HTTP_401_UNAUTHORIZED,
        headers={"WWW-Authenticate": "Bearer"},  # RFC 6750 §3
    )


async def _login_throttled(_request: Request, error: LoginThrottledError) -> JSONResponse:
    """429: too many failed logins; ``Retry-After`` (RFC 9110 §10.2.3) says when to try again."""
    return JSONResponse(
        ErrorBody(detail=_text(error)).model_dump(),
        status_code=status.HTTP_429_TOO_MANY_REQUESTS,
        headers={"Retry-After": str(error.retry_after_s)},
    )


async def _end_not_stored(_request: Request, error: EndNotStored) -> JSONResponse:
    """503: the run ended as ``state`` says, but the database does not hold it yet."""
    body = EndNotStoredBody(
        detail=_text(error),
        session_id=error.session_id,
        state=error.state,
        end_reason=_text(error.reason),
    )
    return JSONResponse(
        body.model_dump(mode="json"), status_code=status.HTTP_503_SERVICE_UNAVAILABLE
    )


async def _message_error(_request: Request, error: Exception) -> JSONResponse:
    status_code = next(code for kind, code in _STATUS_OF.items() if isinstance(error, kind))
    return JSONResponse(ErrorBody(detail=_text(error)).model_dump(), status_code=status_code)


def register_exception_handlers(app: FastAPI) -> None:
    """Install the handlers on ``app`` (async: Starlette would run a sync handler on a worker
    thread, so a refused emergency stop would wait for one)."""
    app.add_exception_handler(RequestValidationError, _request_validation_error)  # type: ignore[arg-type]  # Starlette types a handler as taking any Exception
    app.add_exception_handler(ParameterError, _parameter_error)  # type: ignore[arg-type]  # Starlette types a handler as taking any Exception
    app.add_exception_handler(AuthenticationError, _authentication_error)  # type: ignore[arg-type]  # Starlette types a handler as taking any Exception
    app.add_exception_handler(LoginThrottledError, _login_throttled)  # type: ignore[arg-type]  # Starlette types a handler as taking any Exception
    app.add_exception_handler(EndNotStored, _end_not_stored)  # type: ignore[arg-type]  # Starlette types a handler as taking any Exception
    for kind in _STATUS_OF:
        app.add_exception_handler(kind, _message_error)
