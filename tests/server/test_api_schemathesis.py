"""The REST API against its own OpenAPI document: schemathesis generates requests for every
operation from the document (valid and invalid ones) and checks each answer: never a 5xx, a
status code the operation documents, a body, content type and headers as documented.

The real app runs in process (lifespan included, ``station_api``; schemathesis sends over its
ASGI transport) with a simulated station on the virtual clock and a seeded database: users of
every role, a subject with a model and a set-up, a recorded session and a created one, which
most generated requests name. Requests are authenticated as an administrator where only one may act
(accounts, the audit trail) and as a clinician elsewhere, so that they get past the role
checks. Arming, starting and resuming are left out: they put stimulation on and their answers
depend on a running session's timing. The emergency stops latch the station off; they run
last, in their own test. Seeded and bounded: the same examples every run."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import closing
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import requests
import schemathesis
from schemathesis.checks import not_a_server_error
from schemathesis.python import asgi
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    response_headers_conformance,
    response_schema_conformance,
    status_code_conformance,
)
from sqlalchemy.engine import URL

from server.api import create_app
from server.api.deps import API_V1_PREFIX
from server.api.errors import ErrorBody
from server.security import Role
from server.services import users as user_service
from tests.server.api_settings import PASSWORD, STATION, settings_for
from tests.server.station_api import StationApi, station_api

# Only an administrator manages accounts; the audit trail is for administrators and researchers.
ADMIN_PATHS = (f"{API_V1_PREFIX}/users", f"{API_V1_PREFIX}/audit")
# Stimulation on: answers that depend on a running session's timing.
STIMULATING = r"/sessions/\{session_id\}/(arm|start|resume)$"
EMERGENCY_STOPS = r"emergency-stop$"
# The seeded subject and session: named by most generated requests, which so get past the
# lookup to the checks of what they ask.
SUBJECT = "S-fuzzed"
RECORDED_SESSION, CREATED_SESSION = 1, 2
CHECKS = [
    not_a_server_error,
    status_code_conformance,
    response_schema_conformance,
    content_type_conformance,
    response_headers_conformance,
]
CONFIG = schemathesis.Config.from_dict(
    {
        "seed": 20261217,
        "generation": {
            "mode": "all",
            "max-examples": 20,
            "deterministic": True,
            "database": "none",
        },
        "phases": {"coverage": {"enabled": False}, "stateful": {"enabled": False}},
        "dictionaries": {
            "subjects": {"values": [SUBJECT]},
            "sessions": {"values": [str(RECORDED_SESSION), str(CREATED_SESSION)]},
        },
        "parameters": {
            "path.code": {"dictionary": "subjects", "probability": 0.75},
            "body.subject_code": {"dictionary": "subjects", "probability": 0.75},
            "path.session_id": {"dictionary": "sessions", "probability": 0.5},
        },
    }
)


@dataclass
class FuzzedStation:
    """The app under test (its lifespan run by ``api``), the client schemathesis sends its
    requests with, and an administrator's token."""

    api: StationApi
    client: requests.Session
    admin_token: str

    def headers_for(self, path: str) -> dict[str, str]:
        token = (
            self.admin_token if path.startswith(ADMIN_PATHS) else self.api.tokens[Role.CLINICIAN]
        )
        return {"Authorization": f"Bearer {token}"}


@pytest.fixture(scope="module")
def station(tmp_path_factory: pytest.TempPathFactory) -> Iterator[FuzzedStation]:
    data_dir = tmp_path_factory.mktemp("fuzzed")
    url = URL.create("sqlite", database=str(data_dir / "fes.sqlite3"))
    for api in station_api(url, data_dir, STATION):
        with api.app.state.session_factory.begin() as db:
            user_service.create_user(
                db, username="admin", password=PASSWORD, role=Role.ADMIN, actor=None
            )
        login = api.client.post(
            f"{API_V1_PREFIX}/auth/token", data={"username": "admin", "password": PASSWORD}
        )
        api.subject(SUBJECT)
        assert api.armed_and_started(SUBJECT) == RECORDED_SESSION
        api.station.run_virtual(max_ticks=20)
        api.ok(api.post(f"/sessions/{RECORDED_SESSION}/stop", Role.RESEARCHER))
        assert api.session(SUBJECT) == CREATED_SESSION
        # schemathesis' own ASGI client, never entered (which would start a lifespan that its
        # pytest plugin ends after each test): the app's lifespan is api's.
        # (schemathesis types an ASGI app's scope as a dict, Starlette as a MutableMapping)
        with closing(asgi.get_client(api.app)) as client:  # type: ignore[arg-type]
            yield FuzzedStation(api, client, api.ok(login)["access_token"])


def _document() -> dict[str, Any]:
    """The app's OpenAPI document (building it needs no database)."""
    # Nothing is written there: without its lifespan the app opens no database.
    app = create_app(settings_for(Path("unused"), "sqlite:///unused.sqlite3"))
    return app.openapi()


schema = schemathesis.openapi.from_dict(_document(), config=CONFIG)


def _call(case: schemathesis.Case, station: FuzzedStation) -> None:
    case.call_and_validate(
        base_url=f"http://{asgi.HOST}",
        session=station.client,
        headers=station.headers_for(case.path),
        checks=CHECKS,
    )


@schema.exclude(path_regex=STIMULATING).exclude(path_regex=EMERGENCY_STOPS).parametrize()
def test_every_answer_is_documented(case: schemathesis.Case, station: FuzzedStation) -> None:
    _call(case, station)


@schema.include(path_regex=EMERGENCY_STOPS).parametrize()
def test_every_emergency_stop_answer_is_documented(
    case: schemathesis.Case, station: FuzzedStation
) -> None:
    _call(case, station)


# --- what schemathesis found, one request each ---------------------------------------------------


def _documented(method: str, path: str) -> dict[str, Any]:
    responses: dict[str, Any] = schema.raw_schema["paths"][path][method]["responses"]
    return responses


def test_an_unreadable_body_is_a_documented_400(station: FuzzedStation) -> None:
    path = f"{API_V1_PREFIX}/subjects"
    response = station.client.post(
        path,
        data=b"\xff\xfe{",
        headers={**station.headers_for(path), "Content-Type": "application/json"},
    )
    assert response.status_code == 400
    ErrorBody.model_validate(response.json())
    assert "400" in _documented("post", path)


def test_listing_the_sessions_of_an_unknown_subject_is_a_documented_404(
    station: FuzzedStation,
) -> None:
    path = f"{API_V1_PREFIX}/sessions"
    response = station.client.get(
        path, params={"subject_code": "S-nobody"}, headers=station.headers_for(path)
    )
    assert response.status_code == 404
    assert "S-nobody" in ErrorBody.model_validate(response.json()).detail
    assert "404" in _documented("get", path)


def test_live_statistics_without_a_runtime_are_a_documented_409(station: FuzzedStation) -> None:
    path = f"{API_V1_PREFIX}/sessions/{CREATED_SESSION}/live-statistics"
    response = station.client.get(path, headers=station.headers_for(path))
    assert response.status_code == 409
    assert "no runtime" in ErrorBody.model_validate(response.json()).detail
    assert "409" in _documented("get", f"{API_V1_PREFIX}/sessions/{{session_id}}/live-statistics")


@pytest.mark.parametrize(
    ("fmt", "media_type"), [("csv", "application/zip"), ("h5", "application/x-hdf5")]
)
def test_an_export_answers_a_documented_content_type(
    station: FuzzedStation, fmt: str, media_type: str
) -> None:
    path = f"{API_V1_PREFIX}/sessions/{RECORDED_SESSION}/export"
    response = station.client.get(path, params={"format": fmt}, headers=station.headers_for(path))
    assert response.status_code == 200
    assert response.headers["Content-Type"] == media_type
    documented = _documented("get", f"{API_V1_PREFIX}/sessions/{{session_id}}/export")["200"]
    assert media_type in documented["content"]
