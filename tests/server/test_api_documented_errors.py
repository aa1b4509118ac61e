"""The OpenAPI document states every refusal and every input rule the server enforces.

The walk over the document checks each operation against what the document itself says of it
(security, parameters, body, method), independently of the rules that produced it; the rules
are then tested on a throw-away app with routes built like the real ones, as a route added
later would be. Building the document needs no database.
"""

from __future__ import annotations

import re
from typing import Annotated, Any

import pytest
from fastapi import APIRouter, FastAPI
from fastapi import Path as PathParam
from hypothesis import given
from hypothesis import strategies as st
from pydantic import BaseModel, ValidationError

from server.api import create_app
from server.api.deps import API_V1_PREFIX, ProtocolRunner, Reader, TokenUser, UserManager
from server.api.documented_errors import (
    OVERRIDES,
    document_errors,
    error_statuses,
    operations,
)
from server.api.errors import EndNotStoredBody, ErrorBody, ValidationErrorBody
from server.api.schemas import SubjectCreate, UserCreate
from server.db.repository import SUBJECT_CODE_PATTERN
from server.password_lengths import MAX_PASSWORD_LENGTH, MIN_PASSWORD_LENGTH
from server.services import users
from tests.server.api_settings import PASSWORD, settings_for

TOKEN_PATH = f"{API_V1_PREFIX}/auth/token"
NEVER_REFUSED = {
    f"{API_V1_PREFIX}/sessions/{{session_id}}/emergency-stop",
    f"{API_V1_PREFIX}/station/emergency-stop",
}
COMPONENTS = "#/components/schemas/"


@pytest.fixture(scope="module")
def document(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    data_dir = tmp_path_factory.mktemp("openapi")
    return create_app(settings_for(data_dir, f"sqlite:///{data_dir}/fes.sqlite3")).openapi()


def _operations(document: dict[str, Any]) -> list[tuple[str, str, dict[str, Any]]]:
    return [
        (method.upper(), path, operation)
        for path, item in document["paths"].items()
        for method, operation in item.items()
    ]


def _expected_errors(method: str, path: str, operation: dict[str, Any]) -> set[int]:
    """The refusals an operation can answer, from what the document says of it."""
    parameters = operation.get("parameters", [])
    expected = set()
    if "requestBody" in operation:
        expected |= {400, 413, 422}
    if parameters:
        expected.add(422)
    if operation.get("security") or path == TOKEN_PATH:
        expected.add(401)
    if any(parameter["in"] == "path" for parameter in parameters) and path not in NEVER_REFUSED:
        expected.add(404)
    if method in {"POST", "PUT", "PATCH", "DELETE"} and path != TOKEN_PATH:
        expected |= set() if path in NEVER_REFUSED else {409}
    if path == TOKEN_PATH:
        expected.add(429)
    return expected


def test_every_operation_documents_the_refusals_it_can_answer(document: dict[str, Any]) -> None:
    checked = 0
    for method, path, operation in _operations(document):
        documented = {int(code) for code in operation["responses"] if int(code) >= 400}
        missing = _expected_errors(method, path, operation) - documented
        assert not missing, f"{method} {path} does not document {sorted(missing)}"
        checked += 1
    assert checked >= 40


def test_role_checks_are_documented_where_some_role_is_refused(document: dict[str, Any]) -> None:
    paths = document["paths"]
    # Every role may read; only some may write, manage accounts or read the audit trail.
    assert "403" not in paths[f"{API_V1_PREFIX}/subjects"]["get"]["responses"]
    assert "403" in paths[f"{API_V1_PREFIX}/subjects"]["post"]["responses"]
    assert "403" in paths[f"{API_V1_PREFIX}/users"]["get"]["responses"]
    assert "403" in paths[f"{API_V1_PREFIX}/audit"]["get"]["responses"]
    # Any authenticated user may stop stimulation.
    assert "403" not in paths[f"{API_V1_PREFIX}/station/emergency-stop"]["post"]["responses"]
    assert "403" not in paths[f"{API_V1_PREFIX}/auth/me"]["get"]["responses"]


def test_the_refusals_schemathesis_found_are_documented(document: dict[str, Any]) -> None:
    paths = document["paths"]
    sessions = f"{API_V1_PREFIX}/sessions"
    # A body that is not UTF-8 is a 400 from FastAPI, before any validation.
    assert "400" in paths[f"{API_V1_PREFIX}/subjects"]["post"]["responses"]
    # ?subject_code= of an unknown subject.
    assert "404" in paths[sessions]["get"]["responses"]
    # The live statistics of a session that has no runtime on this station.
    assert "409" in paths[f"{sessions}/{{session_id}}/live-statistics"]["get"]["responses"]
    # The export answers files, never JSON.
    exported = paths[f"{sessions}/{{session_id}}/export"]["get"]["responses"]["200"]["content"]
    assert set(exported) == {"application/zip", "application/x-hdf5", "application/octet-stream"}


def _schema_name(response: dict[str, Any]) -> str:
    ref: str = response["content"]["application/json"]["schema"]["$ref"]
    assert ref.startswith(COMPONENTS)
    return ref.removeprefix(COMPONENTS)


def test_every_refusal_has_the_error_body(document: dict[str, Any]) -> None:
    bodies = {422: ValidationErrorBody, 503: EndNotStoredBody}
    for method, path, operation in _operations(document):
        for code, response in operation["responses"].items():
            if int(code) < 400 or path.endswith("/health"):
                continue
            name = bodies.get(int(code), ErrorBody).__name__
            assert _schema_name(response) == name, f"{method} {path} {code}"
    schemas = document["components"]["schemas"]
    assert schemas["ErrorBody"]["required"] == ["detail"]
    assert schemas["ErrorBody"]["properties"]["detail"]["type"] == "string"
    issue = schemas["ValidationErrorBody"]["properties"]["detail"]["items"]["$ref"]
    assert schemas[issue.removeprefix(COMPONENTS)]["required"] == ["type", "loc", "msg"]
    # FastAPI's own 422 schema is replaced everywhere.
    assert "HTTPValidationError" not in schemas
    # The health check answers its report while the database is down too.
    health = document["paths"][f"{API_V1_PREFIX}/health"]["get"]["responses"]["503"]
    assert _schema_name(health) == "HealthRead"


def test_refusals_document_their_headers(document: dict[str, Any]) -> None:
    login = document["paths"][TOKEN_PATH]["post"]["responses"]
    assert login["429"]["headers"]["Retry-After"]["schema"]["type"] == "integer"
    for method, path, operation in _operations(document):
        if "401" in operation["responses"]:
            headers = operation["responses"]["401"]["headers"]
            assert headers["WWW-Authenticate"]["required"], f"{method} {path}"


def test_every_override_names_an_operation(document: dict[str, Any]) -> None:
    named = {(method, path) for method, path, _ in _operations(document)}
    assert set(OVERRIDES) <= named


# --- the rules, on routes added later ------------------------------------------------------------


class _Setpoints(BaseModel):
    theta_ref_rad: float


def _later_app() -> FastAPI:
    """An app with routes built the way the station's are, none of them the station's."""
    router = APIRouter(prefix="/sessions")

    @router.put("/{session_id}/setpoints")
    def put_setpoints(
        session_id: Annotated[int, PathParam(ge=1)], body: _Setpoints, _user: ProtocolRunner
    ) -> None:
        """A state-changing route with a body and a role check."""

    @router.get("/{session_id}/summary")
    def read_summary(session_id: Annotated[int, PathParam(ge=1)], _user: Reader) -> None:
        """A read every role may do."""

    @router.post("/wake")
    async def wake(_user: TokenUser) -> None:
        """Authenticated, no role check, no input."""

    @router.post("/users/{username}/reactivate")
    def reactivate(username: str, _admin: UserManager) -> None:
        """A write only administrators may do."""

    @router.get("/status")
    def read_status() -> None:
        """No authentication, no input."""

    app = FastAPI()
    app.include_router(router, prefix=API_V1_PREFIX)
    document_errors(app)
    return app


def test_the_rules_document_routes_added_later() -> None:
    app = _later_app()
    statuses = {(op.method, op.path): error_statuses(op) for op in operations(app.routes)}
    sessions = f"{API_V1_PREFIX}/sessions"
    assert statuses == {
        ("PUT", f"{sessions}/{{session_id}}/setpoints"): {400, 401, 403, 404, 409, 413, 422},
        ("GET", f"{sessions}/{{session_id}}/summary"): {401, 404, 422},
        ("POST", f"{sessions}/wake"): {401, 409},
        ("POST", f"{sessions}/users/{{username}}/reactivate"): {401, 403, 404, 409, 422},
        ("GET", f"{sessions}/status"): set(),
    }
    responses = app.openapi()["paths"][f"{sessions}/{{session_id}}/setpoints"]["put"]["responses"]
    assert sorted(responses) == ["200", "400", "401", "403", "404", "409", "413", "422"]
    assert _schema_name(responses["422"]) == "ValidationErrorBody"
    assert _schema_name(responses["409"]) == "ErrorBody"


def test_a_response_a_route_declares_itself_is_kept() -> None:
    app = FastAPI()

    @app.post("/things", responses={409: {"model": EndNotStoredBody, "description": "own"}})
    def create_thing(body: _Setpoints) -> None:
        """Declares its own 409."""

    document_errors(app)
    conflict = app.openapi()["paths"]["/things"]["post"]["responses"]["409"]
    assert conflict["description"] == "own"
    assert _schema_name(conflict) == "EndNotStoredBody"


# --- input rules stated in the schema ------------------------------------------------------------

_NAMES = st.text(alphabet="aZ09._@- é\x00", max_size=70)


def _accepts(model: type[BaseModel], **fields: Any) -> bool:
    try:
        model.model_validate(fields)
    except ValidationError:
        return False
    return True


@given(username=_NAMES)
def test_the_username_schema_accepts_what_the_service_accepts(username: str) -> None:
    schema_accepts = _accepts(UserCreate, username=username, password=PASSWORD, role="viewer")
    service_accepts = users.USERNAME_PATTERN.fullmatch(username) is not None
    assert schema_accepts == service_accepts


@given(code=st.text(alphabet="aZ09_- .é", max_size=40))
def test_the_subject_code_schema_accepts_what_the_repository_accepts(code: str) -> None:
    assert _accepts(SubjectCreate, code=code) == (
        re.fullmatch(SUBJECT_CODE_PATTERN, code) is not None
    )


def test_the_password_policy_is_in_the_schema() -> None:
    password = UserCreate.model_json_schema()["properties"]["password"]
    assert (password["minLength"], password["maxLength"]) == (
        MIN_PASSWORD_LENGTH,
        MAX_PASSWORD_LENGTH,
    )
    assert str(users.MIN_DISTINCT_CHARACTERS) in password["description"]
    assert "username" in password["description"]
    short = "a1b2c3d4e"[: MIN_PASSWORD_LENGTH - 1]
    assert not _accepts(UserCreate, username="alice", password=short, role="viewer")


def test_the_schema_states_the_rules_in_the_services_own_words() -> None:
    properties = SubjectCreate.model_json_schema()["properties"]
    assert "never the subject's name" in properties["code"]["description"]
    assert properties["code"]["pattern"] == f"^{SUBJECT_CODE_PATTERN}$"
    username = UserCreate.model_json_schema()["properties"]["username"]
    assert users.USERNAME_RULE in username["description"]
