"""The error responses of every operation in the OpenAPI document, derived from what its route is.

One table of rules (:data:`RULES`) says which refusals an operation can answer from how its
route is built: one that takes a body answers 400 (unreadable), 413 (too large) and 422, one
with parameters 422, one that authenticates (the bearer scheme) 401, one that checks a role
403, one with path parameters 404, one that writes 409, the login 401 and 429 (throttled).
:data:`OVERRIDES` adds or removes a code where an operation is an exception (the emergency
stops are never refused). :func:`document_errors` makes the app's ``openapi()`` add them, so
every route, also one added later, is documented the same way; the bodies are the models of
``server.api.errors``."""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, cast

from fastapi import FastAPI, status
from fastapi.dependencies.models import Dependant
from fastapi.routing import APIRoute, iter_route_contexts
from fastapi.security import OAuth2PasswordRequestForm
from fastapi.security.base import SecurityBase
from pydantic import BaseModel
from pydantic.json_schema import models_json_schema
from starlette.routing import BaseRoute

from server.api.deps import API_V1_PREFIX, ROLE_CHECKS
from server.api.errors import EndNotStoredBody, ErrorBody, ValidationErrorBody

_WRITES = frozenset({"POST", "PUT", "PATCH", "DELETE"})


@dataclass(frozen=True)
class Operation:
    """One method of one route, as the OpenAPI document lists it."""

    method: str
    path: str
    dependant: Dependant
    has_body: bool


def operations(routes: Sequence[BaseRoute]) -> Iterator[Operation]:
    """Every documented operation of ``routes`` (those of included routers too)."""
    for context in iter_route_contexts(routes):
        if isinstance(context.original_route, APIRoute) and context.include_in_schema:
            for method in sorted(context.methods or ()):
                path = cast(str, context.path_format)  # an APIRoute's always has one
                yield Operation(method, path, context.dependant, context.body_field is not None)


def _dependants(dependant: Dependant) -> Iterator[Dependant]:
    """``dependant`` and everything it depends on, at any depth."""
    yield dependant
    for sub_dependant in dependant.dependencies:
        yield from _dependants(sub_dependant)


def _depends_on(operation: Operation, matches: Callable[[object], bool]) -> bool:
    return any(matches(dependant.call) for dependant in _dependants(operation.dependant))


def logs_in(operation: Operation) -> bool:
    """The operation takes the OAuth2 password form: the login."""
    return _depends_on(operation, lambda call: call is OAuth2PasswordRequestForm)


def authenticates(operation: Operation) -> bool:
    """The operation needs a bearer token (or is the login, which checks a password)."""
    return logs_in(operation) or _depends_on(operation, lambda call: isinstance(call, SecurityBase))


def checks_role(operation: Operation) -> bool:
    """The operation depends on a role check (``deps.ROLE_CHECKS``)."""
    return _depends_on(operation, lambda call: call in ROLE_CHECKS)


def has_path_parameters(operation: Operation) -> bool:
    """The operation names a resource in its path, which may not exist."""
    return any(dependant.path_params for dependant in _dependants(operation.dependant))


def takes_body(operation: Operation) -> bool:
    """The operation reads a request body (JSON or form), which may be too large."""
    return operation.has_body


def takes_input(operation: Operation) -> bool:
    """The operation reads a body or parameters, which may be invalid."""
    return operation.has_body or any(
        dependant.path_params
        or dependant.query_params
        or dependant.header_params
        or dependant.cookie_params
        for dependant in _dependants(operation.dependant)
    )


def writes(operation: Operation) -> bool:
    """The operation changes stored state, which may conflict with it (the login does not)."""
    return operation.method in _WRITES and not logs_in(operation)


@dataclass(frozen=True)
class ErrorRule:
    """Routes for which ``applies`` holds may answer ``status``."""

    status: int
    applies: Callable[[Operation], bool]


RULES: tuple[ErrorRule, ...] = (
    ErrorRule(status.HTTP_400_BAD_REQUEST, takes_body),
    ErrorRule(status.HTTP_401_UNAUTHORIZED, authenticates),
    ErrorRule(status.HTTP_403_FORBIDDEN, checks_role),
    ErrorRule(status.HTTP_404_NOT_FOUND, has_path_parameters),
    ErrorRule(status.HTTP_409_CONFLICT, writes),
    ErrorRule(status.HTTP_413_CONTENT_TOO_LARGE, takes_body),
    ErrorRule(status.HTTP_422_UNPROCESSABLE_CONTENT, takes_input),
    ErrorRule(status.HTTP_429_TOO_MANY_REQUESTS, logs_in),
)


@dataclass(frozen=True)
class Override:
    """Codes a route answers beyond the rules (``add``) or never, although a rule says so
    (``remove``)."""

    add: frozenset[int] = frozenset()
    remove: frozenset[int] = frozenset()


OVERRIDES: Mapping[tuple[str, str], Override] = {
    # Never refused: any id stops the station (the reply says whether a session had it).
    ("POST", f"{API_V1_PREFIX}/sessions/{{session_id}}/emergency-stop"): Override(
        remove=frozenset({status.HTTP_404_NOT_FOUND, status.HTTP_409_CONFLICT})
    ),
    ("POST", f"{API_V1_PREFIX}/station/emergency-stop"): Override(
        remove=frozenset({status.HTTP_409_CONFLICT})
    ),
    # The session's run ended but its end is not stored yet (EndNotStoredBody).
    ("POST", f"{API_V1_PREFIX}/sessions/{{session_id}}/stop"): Override(
        add=frozenset({status.HTTP_503_SERVICE_UNAVAILABLE})
    ),
    # The body names the subject (and its identification), which may not exist.
    ("POST", f"{API_V1_PREFIX}/sessions"): Override(add=frozenset({status.HTTP_404_NOT_FOUND})),
    ("POST", f"{API_V1_PREFIX}/reference-profiles"): Override(
        add=frozenset({status.HTTP_404_NOT_FOUND})
    ),
    # The query names the subject, which may not exist.
    ("GET", f"{API_V1_PREFIX}/sessions"): Override(add=frozenset({status.HTTP_404_NOT_FOUND})),
    # A wrong current password counts as a failed login: the same throttle answers 429.
    ("PUT", f"{API_V1_PREFIX}/users/me/password"): Override(
        add=frozenset({status.HTTP_429_TOO_MANY_REQUESTS})
    ),
    # Only a session that runs (or ran) on this station since it started has a runtime.
    ("GET", f"{API_V1_PREFIX}/sessions/{{session_id}}/live-statistics"): Override(
        add=frozenset({status.HTTP_409_CONFLICT})
    ),
}


def error_statuses(operation: Operation) -> frozenset[int]:
    """Every error status ``operation`` may answer: the rules' and its override's."""
    override = OVERRIDES.get((operation.method, operation.path), Override())
    statuses = {rule.status for rule in RULES if rule.applies(operation)}
    return frozenset((statuses | override.add) - override.remove)


_DESCRIPTIONS = {
    status.HTTP_400_BAD_REQUEST: (
        "The body cannot be read at all (not UTF-8 text, or a malformed form); a readable "
        "body with bad content is a 422."
    ),
    status.HTTP_401_UNAUTHORIZED: (
        "Not authenticated: the bearer token is missing, malformed, expired or its user is "
        "deactivated (at the login: wrong username or password)."
    ),
    status.HTTP_403_FORBIDDEN: "Authenticated, but the user's role may not do this.",
    status.HTTP_404_NOT_FOUND: "A resource the request names does not exist.",
    status.HTTP_409_CONFLICT: (
        "The current state does not allow this (the message names the state and what to do "
        "first), the record already exists, or another request saved the same version first."
    ),
    status.HTTP_413_CONTENT_TOO_LARGE: "The request body is larger than the station accepts.",
    status.HTTP_422_UNPROCESSABLE_CONTENT: (
        "Bad input: each issue names the field (``loc``) and what is wrong with it; nothing "
        "was changed."
    ),
    status.HTTP_429_TOO_MANY_REQUESTS: (
        "Too many failed logins for this user or client address: wait ``Retry-After`` seconds."
    ),
    status.HTTP_503_SERVICE_UNAVAILABLE: (
        "The session ended as the body says, but its end is not stored yet; the station "
        "retries until the database accepts it."
    ),
}
_HEADERS: dict[int, dict[str, Any]] = {
    status.HTTP_401_UNAUTHORIZED: {
        "WWW-Authenticate": {
            "description": "``Bearer`` (RFC 6750): the scheme to authenticate with.",
            "required": True,
            "schema": {"type": "string"},
        }
    },
    status.HTTP_429_TOO_MANY_REQUESTS: {
        "Retry-After": {
            "description": "Seconds until the next login attempt is considered.",
            "required": True,
            "schema": {"type": "integer", "minimum": 0},
        }
    },
}
_BODIES: dict[int, type[BaseModel]] = {
    status.HTTP_422_UNPROCESSABLE_CONTENT: ValidationErrorBody,
    status.HTTP_503_SERVICE_UNAVAILABLE: EndNotStoredBody,
}
_COMPONENTS = "#/components/schemas/"
# What FastAPI documents a 422 with (an item schema "ValidationError"), replaced by ours.
_FASTAPI_VALIDATION_ERROR = "HTTPValidationError"


def _body_model(status_code: int) -> type[BaseModel]:
    """The model of the body of an error response with ``status_code``."""
    return _BODIES.get(status_code, ErrorBody)


def _error_response(status_code: int) -> dict[str, Any]:
    schema = {"$ref": f"{_COMPONENTS}{_body_model(status_code).__name__}"}
    response: dict[str, Any] = {
        "description": _DESCRIPTIONS[status_code],
        "content": {"application/json": {"schema": schema}},
    }
    if status_code in _HEADERS:
        response["headers"] = _HEADERS[status_code]
    return response


def _add_body_schemas(document: dict[str, Any]) -> None:
    models: list[type[BaseModel]] = [ErrorBody, *_BODIES.values()]
    _, schemas = models_json_schema(
        [(model, "serialization") for model in models], ref_template=f"{_COMPONENTS}{{model}}"
    )
    components = document.setdefault("components", {}).setdefault("schemas", {})
    for name, schema in schemas["$defs"].items():
        components.setdefault(name, schema)


def _without_fastapi_422(responses: dict[str, Any]) -> None:
    """Drop the 422 that FastAPI documents for every route with input (its own schema)."""
    unprocessable = str(status.HTTP_422_UNPROCESSABLE_CONTENT)
    schema = responses.get(unprocessable, {}).get("content", {}).get("application/json", {})
    if schema.get("schema") == {"$ref": f"{_COMPONENTS}{_FASTAPI_VALIDATION_ERROR}"}:
        del responses[unprocessable]


def add_error_responses(document: dict[str, Any], routes: Sequence[BaseRoute]) -> None:
    """Document each operation's :func:`error_statuses` in ``document`` (FastAPI's OpenAPI
    of ``routes``); a response the route itself declares stays as it is."""
    for operation in operations(routes):
        responses = document["paths"][operation.path][operation.method.lower()]["responses"]
        _without_fastapi_422(responses)
        for status_code in sorted(error_statuses(operation)):
            responses.setdefault(str(status_code), _error_response(status_code))
    _add_body_schemas(document)
    components = document["components"]["schemas"]
    for name in (_FASTAPI_VALIDATION_ERROR, "ValidationError"):  # no longer referred to
        components.pop(name, None)


def document_errors(app: FastAPI) -> None:
    """Make ``app.openapi()`` document the error responses of every operation (built once, on
    the first request for the document, when every route is there)."""
    build = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is not None:
            return app.openapi_schema
        document = build()  # FastAPI keeps it as app.openapi_schema
        add_error_responses(document, app.routes)
        return document

    app.openapi = openapi  # type: ignore[method-assign]  # FastAPI's documented way to extend it
