"""The REST API through the real app (lifespan included) on SQLite and on PostgreSQL.

One app per backend serves the whole module (``api``): logging in costs an Argon2 hash, so the
users and their tokens are made once. Each test works on subjects and profiles of its own.
"""

from __future__ import annotations

import json
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any, cast, get_args

import httpx2
import pytest
from fastapi import FastAPI
from fastapi.routing import APIRoute, iter_route_contexts
from fastapi.testclient import TestClient
from hypothesis import given
from hypothesis import settings as hypothesis_settings
from hypothesis import strategies as st
from pydantic import BaseModel
from sqlalchemy.engine import URL

from control_core.parameters import parameter_set_from_mapping
from server.api import create_app
from server.db import make_engine, make_session_factory, migrate
from server.db.models import SessionState, StimulationSession
from server.db.repository import create_session, create_subject, create_user
from server.passwords import hash_password
from server.safety.supervisor import SupervisorConfig
from server.security import Role, create_access_token
from server.services import users as user_service
from tests.server.api_settings import PASSWORD, SECRET_KEY, STATION, settings_for
from tests.server.json_values import JSON_VALUES
from tests.server.postgres import TemporaryPostgres

USERNAMES = {
    Role.ADMIN: "admin",
    Role.CLINICIAN: "clin",
    Role.RESEARCHER: "res",
    Role.VIEWER: "view",
}
TABLE_1B = {
    "Km_J": 4.42,
    "Rm_J": 2.82,
    "theta_max1": 1.047,
    "theta_max2": -2.61,
    "ks1_J": 1.188,
    "ks2_J": 0.846,
    "a": 0.678,
    "b1": 0.65,
    "b2": 0.65,
}
LIMITS = {
    "channel": 1,
    "muscle": "anterior_deltoid",
    "max_current_mA": 40.0,
    "max_pulse_width_us": 300.0,
    "max_charge_nC": 12000.0,
    "max_current_slew_mA_per_pulse": 2.0,
    "max_pulse_width_slew_us_per_pulse": 20.0,
}
CALIBRATION = {
    "muscle": "anterior_deltoid",
    "values": {"lambda_base": 0.02, "lambda_max": 0.9},
    "quality": 0.8,
}
IDENTIFICATION = {
    "parameters": TABLE_1B,
    "fit_metrics": {"rmse_rad": 0.03},
    "provenance": {"method": "least-squares", "source_session_ids": [1]},
}
STEPS = {"shape": "steps", "levels_rad": [0.0, 0.1, -0.1], "step_duration_s": 0.36}
SESSION_PROTOCOL = {"phases": [{"kind": "rest", "duration_s": 1.0}]}


@dataclass
class Api:
    """The running app, a client, and a token per role."""

    app: FastAPI
    client: TestClient
    tokens: dict[Role, str] = field(default_factory=dict)

    def auth(self, role: Role | None) -> dict[str, str]:
        return {} if role is None else {"Authorization": f"Bearer {self.tokens[role]}"}

    def get(self, path: str, role: Role | None = Role.VIEWER, **kwargs: Any) -> httpx2.Response:
        return self.client.get(path, headers=self.auth(role), **kwargs)

    def post(
        self, path: str, role: Role | None, body: Any = None, **kwargs: Any
    ) -> httpx2.Response:
        if body is not None:
            kwargs["json"] = body
        return self.client.post(path, headers=self.auth(role), **kwargs)

    def ok(self, response: httpx2.Response, status: int = 200) -> Any:
        assert response.status_code == status, response.text
        return response.json()

    def new_subject(self) -> str:
        code = f"S-{uuid.uuid4().hex[:8]}"
        self.ok(self.post("/api/v1/subjects", Role.CLINICIAN, {"code": code}), 201)
        return code

    def identified_subject(self) -> str:
        code = self.new_subject()
        path = f"/api/v1/subjects/{code}/identifications"
        self.ok(self.post(path, Role.CLINICIAN, IDENTIFICATION), 201)
        return code

    def audit(self, target: str | None = None) -> list[dict[str, Any]]:
        params = {} if target is None else {"target": target}
        return self.ok(self.get("/api/v1/audit", Role.ADMIN, params=params))


@pytest.fixture(
    scope="module", params=["sqlite", pytest.param("postgresql", marks=pytest.mark.postgres)]
)
def module_database_url(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
) -> URL:
    """An empty database for this module on each backend in turn."""
    if request.param == "sqlite":
        return URL.create("sqlite", database=str(tmp_path_factory.mktemp("api") / "fes.sqlite3"))
    server: TemporaryPostgres = request.getfixturevalue("postgres_server")
    return server.create_database(f"fes_api_{uuid.uuid4().hex[:12]}")


@pytest.fixture(scope="module")
def api(module_database_url: URL, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Api]:
    app = create_app(settings_for(tmp_path_factory.mktemp("data"), module_database_url))
    with TestClient(app) as client:
        with app.state.session_factory.begin() as db:
            for role, username in USERNAMES.items():
                user_service.create_user(
                    db, username=username, password=PASSWORD, role=role, actor=None
                )
        api = Api(app, client)
        for role, username in USERNAMES.items():
            response = client.post(
                "/api/v1/auth/token", data={"username": username, "password": PASSWORD}
            )
            api.tokens[role] = api.ok(response)["access_token"]
        yield api


# --- app, lifespan, health -----------------------------------------------------------------------


def test_health_needs_no_token_and_reports_the_station(api: Api) -> None:
    health = api.ok(api.get("/api/v1/health", role=None))
    assert health["status"] == "ok"
    assert health["database"]["reachable"] is True
    assert health["database"]["backend"] in ("sqlite", "postgresql")
    assert health["station_id"] == STATION
    assert health["version"]
    assert health["devices"] is None
    assert health["runtime_timing"] is None


class FakeRuntime:
    def device_status(self) -> dict[str, Any]:
        return {"stimulator": {"connected": True}}

    def timing_statistics(self) -> dict[str, float]:
        return {"period_s": 0.036, "overruns": 0.0}


def test_health_shows_an_attached_runtime_and_a_lost_database(tmp_path: Path) -> None:
    settings = settings_for(tmp_path, f"sqlite:///{tmp_path / 'fes.sqlite3'}")
    with TestClient(create_app(settings, runtime=FakeRuntime())) as client:
        health = client.get("/api/v1/health").json()
        assert health["devices"] == FakeRuntime().device_status()
        assert health["runtime_timing"] == FakeRuntime().timing_statistics()
        # A database that cannot be opened: degraded, and 503 so that monitoring notices.
        cast(FastAPI, client.app).state.engine = make_engine(
            f"sqlite:///{tmp_path / 'missing' / 'x.sqlite3'}"
        )
        response = client.get("/api/v1/health")
        assert response.status_code == 503
        assert response.json()["status"] == "degraded"
        assert response.json()["database"]["reachable"] is False


def test_lifespan_migrates_and_interrupts_this_stations_open_sessions(
    database_url: URL, tmp_path: Path
) -> None:
    migrate(database_url)
    engine = make_engine(database_url)
    with make_session_factory(engine).begin() as db:
        clinician = create_user(
            db,
            username="clin",
            hashed_password=hash_password(PASSWORD),
            role=Role.CLINICIAN,
            actor=None,
        )
        subject = create_subject(db, code="S-1", actor=clinician)
        mine, other = (
            create_session(
                db,
                subject=subject,
                clinician=clinician,
                station_id=station,
                protocol={},
                parameter_snapshot={},
            ).id
            for station in (STATION, "another-station")
        )
    with TestClient(create_app(settings_for(tmp_path, database_url))) as client:
        assert client.get("/api/v1/health").json()["status"] == "ok"
    with make_session_factory(engine)() as db:
        assert db.get_one(StimulationSession, mine).state is SessionState.INTERRUPTED
        assert db.get_one(StimulationSession, other).state is SessionState.CREATED
    engine.dispose()


def test_openapi_lists_the_v1_routes(api: Api) -> None:
    document = api.ok(api.get("/openapi.json", role=None))
    assert "/api/v1/subjects/{code}/setups" in document["paths"]
    assert all(path.startswith("/api/v1/") for path in document["paths"])


# --- authentication ------------------------------------------------------------------------------


def test_login_returns_a_bearer_token_for_me(api: Api) -> None:
    response = api.client.post(
        "/api/v1/auth/token", data={"username": "clin", "password": PASSWORD}
    )
    token = api.ok(response)
    assert token["token_type"] == "bearer"
    me = api.client.get(
        "/api/v1/auth/me", headers={"Authorization": f"Bearer {token['access_token']}"}
    )
    assert api.ok(me) == {**me.json(), "username": "clin", "role": "clinician", "is_active": True}


@pytest.mark.parametrize(
    ("username", "password"), [("clin", "wrong password!"), ("nobody", PASSWORD), ("x\x00", "y")]
)
def test_login_refuses_bad_credentials_alike(api: Api, username: str, password: str) -> None:
    response = api.client.post(
        "/api/v1/auth/token", data={"username": username, "password": password}
    )
    assert response.status_code == 401
    assert response.headers["WWW-Authenticate"] == "Bearer"
    assert response.json()["detail"].startswith("incorrect username or password")


def test_bad_and_expired_tokens_are_401(api: Api) -> None:
    assert api.get("/api/v1/auth/me", role=None).status_code == 401
    forged = create_access_token(
        "admin", Role.ADMIN, secret_key="z" * 48, lifetime=timedelta(hours=1)
    )
    expired = create_access_token(
        "admin",
        Role.ADMIN,
        secret_key=SECRET_KEY,
        lifetime=timedelta(minutes=1),
        now=datetime.now(UTC) - timedelta(hours=1),
    )
    for token in (forged, expired, "not-a-jwt"):
        headers = {"Authorization": f"Bearer {token}"}
        # The token-only routes check the signature and the expiry alike.
        for response in (
            api.client.get("/api/v1/auth/me", headers=headers),
            api.client.post("/api/v1/station/emergency-stop", headers=headers),
        ):
            assert response.status_code == 401
            assert "log in again" in response.json()["detail"]


def test_admin_manages_users_and_deactivation_revokes_access(api: Api) -> None:
    body = {"username": "temp-viewer", "password": PASSWORD, "role": "viewer"}
    created = api.ok(api.post("/api/v1/users", Role.ADMIN, body), 201)
    assert created["role"] == "viewer"
    assert "password" not in json.dumps(created)
    token = api.ok(
        api.client.post(
            "/api/v1/auth/token", data={"username": "temp-viewer", "password": PASSWORD}
        )
    )["access_token"]
    headers = {"Authorization": f"Bearer {token}"}
    assert api.client.get("/api/v1/subjects", headers=headers).status_code == 200
    stop = api.client.post("/api/v1/station/emergency-stop", headers=headers)
    assert api.ok(stop)["stopped"] is False  # this app has no station devices

    api.ok(api.post("/api/v1/users/temp-viewer/deactivate", Role.ADMIN))
    listed = {user["username"]: user for user in api.ok(api.get("/api/v1/users", Role.ADMIN))}
    assert listed["temp-viewer"]["is_active"] is False
    assert api.client.get("/api/v1/subjects", headers=headers).status_code == 401
    # The token-only routes know it at once too (the user directory learnt it).
    stop = api.client.post("/api/v1/station/emergency-stop", headers=headers)
    assert stop.status_code == 401
    assert "deactivated" in stop.json()["detail"]
    login = api.client.post(
        "/api/v1/auth/token", data={"username": "temp-viewer", "password": PASSWORD}
    )
    assert login.status_code == 401

    reactivated = api.ok(api.post("/api/v1/users/temp-viewer/reactivate", Role.ADMIN))
    assert reactivated["is_active"] is True
    # The tokens issued before the deactivation stay revoked; a new login works.
    for response in (
        api.client.get("/api/v1/subjects", headers=headers),
        api.client.post("/api/v1/station/emergency-stop", headers=headers),
    ):
        assert response.status_code == 401
        assert "revoked" in response.json()["detail"]
    login = api.client.post(
        "/api/v1/auth/token", data={"username": "temp-viewer", "password": PASSWORD}
    )
    fresh = {"Authorization": f"Bearer {api.ok(login)['access_token']}"}
    assert api.client.get("/api/v1/subjects", headers=fresh).status_code == 200
    actions = [(e["action"], e["actor"]) for e in api.audit("user:temp-viewer")]
    assert actions == [
        ("user.create", "admin"),
        ("auth.login", "temp-viewer"),
        ("user.deactivate", "admin"),
        ("auth.login_failed", "system"),
        ("user.reactivate", "admin"),
        ("auth.login", "temp-viewer"),
    ]


# --- roles ---------------------------------------------------------------------------------------

# Who may not do what (server/security.py's policy); each must get 403 and change nothing.
FORBIDDEN = [
    ("/api/v1/subjects", {"code": "NEW-1"}, [Role.VIEWER, Role.RESEARCHER]),
    ("/api/v1/subjects/{code}/setups", {"channel_limits": [LIMITS]}, [
        Role.VIEWER, Role.RESEARCHER, Role.ADMIN]),
    ("/api/v1/subjects/{code}/calibrations", CALIBRATION, [Role.VIEWER, Role.ADMIN]),
    ("/api/v1/subjects/{code}/identifications", IDENTIFICATION, [Role.VIEWER, Role.ADMIN]),
    ("/api/v1/reference-profiles", {"name": "p", "definition": STEPS}, [
        Role.VIEWER, Role.ADMIN]),
    ("/api/v1/users", {"username": "u", "password": PASSWORD, "role": "viewer"}, [
        Role.CLINICIAN, Role.RESEARCHER, Role.VIEWER]),
]  # fmt: skip


@pytest.mark.parametrize(("template", "body", "roles"), FORBIDDEN, ids=[f[0] for f in FORBIDDEN])
def test_roles_without_the_permission_get_403(
    api: Api, template: str, body: dict[str, Any], roles: list[Role]
) -> None:
    path = template.format(code=api.new_subject())
    before = len(api.audit())
    for role in roles:
        response = api.post(path, role, body)
        assert response.status_code == 403, (role, response.text)
        assert role.value in response.json()["detail"]
    assert len(api.audit()) == before


def test_audit_is_for_admins_and_researchers(api: Api) -> None:
    for role in (Role.ADMIN, Role.RESEARCHER):
        assert api.get("/api/v1/audit", role).status_code == 200
    for role in (Role.CLINICIAN, Role.VIEWER):
        assert api.get("/api/v1/audit", role).status_code == 403


# --- resources -----------------------------------------------------------------------------------


def test_subjects_create_list_get_and_audit(api: Api) -> None:
    code = f"S-{uuid.uuid4().hex[:8]}"
    created = api.ok(
        api.post("/api/v1/subjects", Role.CLINICIAN, {"code": code, "notes": "left arm"}), 201
    )
    assert created["code"] == code
    assert api.ok(api.get(f"/api/v1/subjects/{code}"))["notes"] == "left arm"
    assert code in [s["code"] for s in api.ok(api.get("/api/v1/subjects"))]
    [entry] = api.audit(f"subject:{code}")
    assert (entry["action"], entry["actor"]) == ("subject.create", "clin")


def test_setups_are_versioned_with_an_active_pointer(api: Api) -> None:
    code = api.new_subject()
    base = f"/api/v1/subjects/{code}/setups"
    assert api.get(f"{base}/active").status_code == 404
    first = api.ok(api.post(base, Role.CLINICIAN, {"channel_limits": [LIMITS]}), 201)
    wider = {**LIMITS, "max_current_mA": 60.0}
    second = api.ok(api.post(base, Role.CLINICIAN, {"channel_limits": [wider], "notes": "v2"}), 201)
    assert (first["version"], second["version"]) == (1, 2)
    line = api.ok(api.get(base))
    assert line["active_version"] == 2
    assert [v["channel_limits"][0]["max_current_mA"] for v in line["versions"]] == [40.0, 60.0]
    api.ok(api.post(f"{base}/1/activate", Role.CLINICIAN))
    assert api.ok(api.get(f"{base}/active"))["version"] == 1
    assert api.ok(api.get(f"{base}/2"))["notes"] == "v2"
    actions = [(e["action"], e["actor"]) for e in api.audit(f"subject:{code}/setup")]
    assert actions == [
        ("setup.create", "clin"),
        ("setup.create", "clin"),
        ("setup.activate", "clin"),
    ]


def test_calibrations_have_one_version_line_per_muscle(api: Api) -> None:
    code = api.new_subject()
    base = f"/api/v1/subjects/{code}/calibrations"
    curve = {"shape": "logistic", "threshold": 0.2, "saturation": 0.7}
    controller = {"gain": 0.4, "v_min": 0.1, "v_max": 1.0}
    for lambda_max in (0.9, 1.1):
        values = {"lambda_base": 0.02, "lambda_max": lambda_max, "curve": curve}
        api.ok(api.post(base, Role.RESEARCHER, {**CALIBRATION, "values": values}), 201)
    posterior = {
        "muscle": "posterior_deltoid",
        "values": {"lambda_base": 0.01, "lambda_max": 0.5, "controller": controller},
        "raw_data": {"v": [0.1, 0.2], "feature": [0.01, None]},
    }
    api.ok(api.post(base, Role.CLINICIAN, posterior), 201)

    active = {c["muscle"]: c["version"] for c in api.ok(api.get(base))}
    assert active == {"anterior_deltoid": 2, "posterior_deltoid": 1}
    line = api.ok(api.get(f"{base}/anterior_deltoid"))
    assert line["active_version"] == 2
    assert [v["values"]["lambda_max"] for v in line["versions"]] == [0.9, 1.1]
    api.ok(api.post(f"{base}/anterior_deltoid/1/activate", Role.RESEARCHER))
    assert api.ok(api.get(f"{base}/anterior_deltoid/active"))["version"] == 1
    assert api.ok(api.get(f"{base}/posterior_deltoid/1"))["raw_data"] == posterior["raw_data"]
    entries = api.audit(f"subject:{code}/calibration:anterior_deltoid")
    assert [e["action"] for e in entries] == ["calibration.create"] * 2 + ["calibration.activate"]
    assert {e["actor"] for e in entries} == {"res"}


def test_identifications_store_the_complete_validated_parameter_set(api: Api) -> None:
    code = api.new_subject()
    base = f"/api/v1/subjects/{code}/identifications"
    first = api.ok(api.post(base, Role.RESEARCHER, IDENTIFICATION), 201)
    # Defaults are filled in (Ta and the controller of Table I(b)), so the saved set is complete.
    assert first["parameters"] == {
        **TABLE_1B,
        "Ta": 0.036,
        "d": 0.5,
        "Tr": 0.3,
        "s1": -3.0,
        "s2": -4.0,
    }
    assert first["provenance"]["method"] == "least-squares"
    # A researcher's identification waits, inactive, for a clinician to activate it.
    assert api.ok(api.get(base))["active_version"] is None
    changed = {**IDENTIFICATION, "parameters": {**TABLE_1B, "Km_J": 5.0}}
    api.ok(api.post(base, Role.CLINICIAN, changed), 201)
    assert api.ok(api.get(base))["active_version"] == 2
    refused = api.post(f"{base}/1/activate", Role.RESEARCHER)
    assert refused.status_code == 403, refused.text
    assert "may not activate_model" in refused.json()["detail"]
    assert api.ok(api.get(base))["active_version"] == 2
    api.ok(api.post(f"{base}/1/activate", Role.CLINICIAN))
    assert api.ok(api.get(f"{base}/active"))["parameters"]["Km_J"] == 4.42
    assert api.ok(api.get(f"{base}/2"))["parameters"]["Km_J"] == 5.0
    actions = [e["action"] for e in api.audit(f"subject:{code}/identification")]
    assert actions == ["identification.create"] * 2 + ["identification.activate"]


PROFILE_SHAPES = [
    STEPS,
    {"shape": "ramp", "start_rad": 0.0, "end_rad": 0.2, "ramp_duration_s": 0.36, "start_s": 0.5},
    {"shape": "sine", "amplitude_rad": 0.1, "frequency_hz": 0.5},
    {"shape": "trapezoid", "low_rad": 0.0, "high_rad": 0.15, "rise_s": 0.36, "hold_s": 0.36,
     "fall_s": 0.36, "rest_s": 0.36, "repetitions": 2},
    {"shape": "constant", "value_rad": 0.1},
    {"shape": "samples", "t_s": [0.0, 0.5], "values_rad": [0.0, 0.1]},
]  # fmt: skip


@pytest.mark.parametrize("definition", PROFILE_SHAPES, ids=lambda d: d["shape"])
def test_reference_profiles_keep_their_shape_checked_against_the_safe_range(
    api: Api, definition: dict[str, Any]
) -> None:
    name = f"{definition['shape']}-{uuid.uuid4().hex[:6]}"
    created = api.ok(
        api.post(
            "/api/v1/reference-profiles",
            Role.RESEARCHER,
            {"name": name, "definition": definition, "subject_code": api.identified_subject()},
        ),
        201,
    )
    defaults = {"start_s": 0.0, "offset_rad": 0.0, "phase_rad": 0.0, "rest_s": 0.0}
    shape = created["signals"]["theta_ref"]
    assert shape == {**{k: v for k, v in defaults.items() if k in shape}, **definition}
    assert created["kind"] == definition["shape"]
    safe_range = SupervisorConfig.for_plant(parameter_set_from_mapping(TABLE_1B).plant)
    checked = created["parameters"]["angle_range"]
    assert checked["angle_range_rad"] == list(safe_range.angle_range_rad)
    assert api.ok(api.get(f"/api/v1/reference-profiles/{name}"))["signals"] == created["signals"]


def test_a_profile_is_refused_outside_the_safe_range_not_only_the_model_range(api: Api) -> None:
    """Between the safe range and θmax1 is inside the model but outside the supervisor's range:
    refused, as a session's phase would be."""
    safe = SupervisorConfig.for_plant(parameter_set_from_mapping(TABLE_1B).plant)
    between = (safe.angle_range_rad[1] + TABLE_1B["theta_max1"]) / 2.0
    body = {
        "name": "too-far",
        "definition": {"shape": "steps", "levels_rad": [0.0, between], "step_duration_s": 1.0},
        "subject_code": api.identified_subject(),
    }
    response = api.post("/api/v1/reference-profiles", Role.RESEARCHER, body)
    assert response.status_code == 422, response.text
    assert "safe range" in response.json()["detail"][0]["msg"]


def test_csv_profiles_become_samples_and_profiles_are_versioned(api: Api) -> None:
    name = f"torque-{uuid.uuid4().hex[:6]}"
    for rows in ("1,0,0\n1.05,0.3,0\n1.1,0.3,0.1", "0,0.1,0\n0.036,0.2,0.05"):
        body = {"name": name, "definition": {"shape": "csv", "csv": f"t,Td,Tcc_d\n{rows}"}}
        api.ok(api.post("/api/v1/reference-profiles", Role.CLINICIAN, body), 201)
    first = api.ok(api.get(f"/api/v1/reference-profiles/{name}/1"))
    # Shifted to start at 0; torques keep the plain names.
    times = first["signals"]["Td"]["t_s"]
    assert times == pytest.approx([0.0, 0.05, 0.1])
    assert first["signals"]["Td"]["values"] == [0.0, 0.3, 0.3]
    assert first["signals"]["Tcc_d"] == {"shape": "samples", "t_s": times, "values": [0, 0, 0.1]}
    assert api.ok(api.get(f"/api/v1/reference-profiles/{name}"))["version"] == 2
    versions = [
        p["version"] for p in api.ok(api.get("/api/v1/reference-profiles")) if p["name"] == name
    ]
    assert versions == [1, 2]
    [a, b] = api.audit(f"profile:{name}")
    assert (a["action"], a["actor"], b["after"]["version"]) == ("profile.create", "clin", 2)


def test_a_subject_without_identification_cannot_check_angles(api: Api) -> None:
    code = f"S-{uuid.uuid4().hex[:8]}"
    api.ok(api.post("/api/v1/subjects", Role.CLINICIAN, {"code": code}), 201)
    body = {"name": "unchecked", "definition": STEPS, "subject_code": code}
    response = api.post("/api/v1/reference-profiles", Role.RESEARCHER, body)
    assert response.status_code == 409
    assert "no model identification" in response.json()["detail"]


def _models_in(annotation: object) -> Iterator[type[BaseModel]]:
    """Every pydantic model ``annotation`` names, nested fields, unions and lists included."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        yield annotation
        for field_info in annotation.model_fields.values():
            yield from _models_in(field_info.annotation)
    for argument in get_args(annotation):
        yield from _models_in(argument)


def test_every_request_schema_forbids_unknown_fields_and_is_strict(api: Api) -> None:
    # Walked from the routes' bodies, so a schema module added later is covered too.
    models = {
        model
        for context in iter_route_contexts(api.app.routes)
        if isinstance(context.original_route, APIRoute)
        for body in context.original_route.dependant.body_params
        for model in _models_in(body.field_info.annotation)
    }
    assert len(models) >= 30
    for model in models:
        assert model.model_config.get("extra") == "forbid", model
        assert model.model_config.get("allow_inf_nan") is False, model
        assert model.model_config.get("strict") is True, model  # "25" is no number


# --- bad input -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class BadInput:
    """One refused request: where, who, what, the expected status and the word the answer
    must contain (the field in a 422's loc, else in the message), and a GET that must not
    change."""

    route: str
    body: Any
    status: int
    names: str
    role: Role = Role.CLINICIAN
    path: dict[str, str] = field(default_factory=dict)
    check: str = "/api/v1/subjects/{code}/setups"
    form: bool = False


def _bad_profile(**changes: Any) -> dict[str, Any]:
    return {"name": "bad-profile", "definition": STEPS, **changes}


BAD_INPUTS = [
    BadInput("/api/v1/auth/token", {"username": "clin"}, 422, "password", form=True),
    BadInput("/api/v1/users", {"username": "u1", "password": PASSWORD, "role": "viewer",
             "admin": True}, 422, "admin", Role.ADMIN, check="/api/v1/users"),
    BadInput("/api/v1/users", {"username": "u1", "password": "short", "role": "viewer"}, 422,
             "password", Role.ADMIN, check="/api/v1/users"),
    BadInput("/api/v1/users", {"username": "u1", "password": PASSWORD, "role": "boss"}, 422,
             "role", Role.ADMIN, check="/api/v1/users"),
    BadInput("/api/v1/users", {"username": "clin", "password": PASSWORD, "role": "viewer"}, 409,
             "clin", Role.ADMIN, check="/api/v1/users"),
    BadInput("/api/v1/users/{username}/deactivate", None, 404, "ghost", Role.ADMIN,
             {"username": "ghost"}, check="/api/v1/users"),
    BadInput("/api/v1/users/{username}/deactivate", None, 409, "own account", Role.ADMIN,
             {"username": "admin"}, check="/api/v1/users"),
    BadInput("/api/v1/users/{username}/reactivate", None, 404, "ghost", Role.ADMIN,
             {"username": "ghost"}, check="/api/v1/users"),
    BadInput("/api/v1/subjects", {"code": "X-1", "bogus": 1}, 422, "bogus",
             check="/api/v1/subjects"),
    BadInput("/api/v1/subjects", {"code": 7}, 422, "code", check="/api/v1/subjects"),
    BadInput("/api/v1/subjects", {"code": "Jane Doe"}, 422, "code", check="/api/v1/subjects"),
    BadInput("/api/v1/subjects", {"code": "{code}"}, 409, "already exists",
             check="/api/v1/subjects"),
    BadInput("/api/v1/subjects/{code}/setups", {"channel_limits": [LIMITS]}, 404, "NOPE",
             path={"code": "NOPE"}),
    BadInput("/api/v1/subjects/{code}/setups",
             {"channel_limits": [{**LIMITS, "max_current_mA": 500}]}, 422, "max_current_mA"),
    BadInput("/api/v1/subjects/{code}/setups",  # channels are numbered from 1, as on the devices
             {"channel_limits": [{**LIMITS, "channel": 0}]}, 422, "channel"),
    BadInput("/api/v1/subjects/{code}/setups",
             {"channel_limits": [{**LIMITS, "max_pulse_width_us": "wide"}]}, 422,
             "max_pulse_width_us"),
    BadInput("/api/v1/subjects/{code}/setups", {"channel_limits": [LIMITS, LIMITS]}, 422,
             "channel_limits"),
    BadInput("/api/v1/subjects/{code}/setups", {"channel_limits": [{**LIMITS, "gain": 2}]}, 422,
             "gain"),
    BadInput("/api/v1/subjects/{code}/setups/{version}/activate", None, 404, "v9",
             path={"version": "9"}),
    BadInput("/api/v1/subjects/{code}/setups/{version}/activate", None, 422, "version",
             path={"version": "0"}),
    BadInput("/api/v1/subjects/{code}/calibrations",
             {**CALIBRATION, "values": {"lambda_base": 1.0, "lambda_max": 0.5}}, 422,
             "lambda_max", check="/api/v1/subjects/{code}/calibrations/anterior_deltoid"),
    BadInput("/api/v1/subjects/{code}/calibrations", {**CALIBRATION, "quality": 2}, 422,
             "quality", check="/api/v1/subjects/{code}/calibrations/anterior_deltoid"),
    BadInput("/api/v1/subjects/{code}/calibrations",
             {**CALIBRATION, "values": {"lambda_base": 0, "lambda_max": 1, "curve": {
                 "shape": "logistic", "threshold": 0.5, "saturation": 0.1}}}, 422,
             "saturation", check="/api/v1/subjects/{code}/calibrations/anterior_deltoid"),
    BadInput("/api/v1/subjects/{code}/calibrations", CALIBRATION, 404, "NOPE",
             path={"code": "NOPE"}),
    BadInput("/api/v1/subjects/{code}/calibrations/{muscle}/{version}/activate", None, 404,
             "v3", path={"muscle": "anterior_deltoid", "version": "3"},
             check="/api/v1/subjects/{code}/calibrations/anterior_deltoid"),
    BadInput("/api/v1/subjects/{code}/identifications",
             {**IDENTIFICATION, "parameters": {**TABLE_1B, "Kx_J": 1.0}}, 422, "Kx_J",
             check="/api/v1/subjects/{code}/identifications"),
    BadInput("/api/v1/subjects/{code}/identifications",
             {**IDENTIFICATION, "parameters": {**TABLE_1B, "a": 1.5}}, 422, "a",
             check="/api/v1/subjects/{code}/identifications"),
    BadInput("/api/v1/subjects/{code}/identifications",
             {"parameters": TABLE_1B}, 422, "provenance",
             check="/api/v1/subjects/{code}/identifications"),
    BadInput("/api/v1/subjects/{code}/identifications", IDENTIFICATION, 404, "NOPE",
             path={"code": "NOPE"}),
    BadInput("/api/v1/subjects/{code}/identifications/{version}/activate", None, 404, "v5",
             path={"version": "5"}, check="/api/v1/subjects/{code}/identifications"),
    BadInput("/api/v1/reference-profiles", _bad_profile(definition={"shape": "spiral"}), 422,
             "definition", check="/api/v1/reference-profiles"),
    BadInput("/api/v1/reference-profiles",
             _bad_profile(definition={**STEPS, "step_duration_s": 0}), 422, "step_duration_s",
             check="/api/v1/reference-profiles"),
    BadInput("/api/v1/reference-profiles",
             _bad_profile(definition={"shape": "csv", "csv": "t,theta_ref\n0,0\n0,1"}), 422,
             "csv", check="/api/v1/reference-profiles"),
    BadInput("/api/v1/reference-profiles",
             _bad_profile(definition={**STEPS, "levels_rad": [0, 2.0]}, subject_code="{code}"),
             422, "definition", check="/api/v1/reference-profiles"),
    BadInput("/api/v1/reference-profiles", _bad_profile(subject_code="NOPE"), 404, "NOPE",
             check="/api/v1/reference-profiles"),
    BadInput("/api/v1/reference-profiles", _bad_profile(identification_version=1), 422,
             "identification_version", check="/api/v1/reference-profiles"),
    BadInput("/api/v1/sessions", {"subject_code": "{code}", "protocol": {"phases": [
             {"kind": "rest", "duration_s": 0}]}}, 422, "duration_s", check="/api/v1/sessions"),
    BadInput("/api/v1/sessions", {"subject_code": "{code}", "protocol": {"phases": [
             {"kind": "spin"}]}}, 422, "kind", check="/api/v1/sessions"),
    *(BadInput("/api/v1/sessions", {"subject_code": "{code}", "protocol": {"phases": [
              {"kind": "rest", "duration_s": duration}]}}, 422, "duration_s",
              check="/api/v1/sessions") for duration in (1e6, 1e308)),
    BadInput("/api/v1/sessions", {"subject_code": "{code}", "protocol": {"phases": [
             {"kind": "angle_control", "duration_s": 1, "reference": {"profile": "absent"}}]}},
             422, "reference", check="/api/v1/sessions"),
    BadInput("/api/v1/sessions", {"subject_code": "{code}", "protocol": SESSION_PROTOCOL,
             "station": "x"}, 422, "station", check="/api/v1/sessions"),
    *(BadInput("/api/v1/sessions", {"subject_code": "{code}", "protocol": SESSION_PROTOCOL,
               "heartbeat_timeout_s": timeout}, 422, "heartbeat_timeout_s",
               check="/api/v1/sessions") for timeout in (0.1, 61, 0, -1, True, "1")),
    BadInput("/api/v1/sessions", {"subject_code": "NOPE", "protocol": SESSION_PROTOCOL}, 404,
             "NOPE", check="/api/v1/sessions"),
    BadInput("/api/v1/sessions", {"subject_code": "{code}", "protocol": SESSION_PROTOCOL}, 409,
             "no devices", check="/api/v1/sessions"),
    *(BadInput(f"/api/v1/sessions/{{session_id}}/{action}", None, 404, "no session 999",
               role, {"session_id": "999"}, check="/api/v1/sessions")
      for action, role in (("arm", Role.CLINICIAN), ("start", Role.RESEARCHER),
                           ("pause", Role.RESEARCHER), ("resume", Role.CLINICIAN),
                           ("stop", Role.RESEARCHER),
                           ("heartbeat", Role.RESEARCHER), ("heartbeat", Role.CLINICIAN))),
    BadInput("/api/v1/sessions/{session_id}/heartbeat", None, 403, "viewer", Role.VIEWER,
             {"session_id": "999"}, check="/api/v1/sessions"),
    # An emergency stop is never refused for its session id, only for a malformed one.
    BadInput("/api/v1/sessions/{session_id}/emergency-stop", None, 422, "session_id",
             Role.VIEWER, {"session_id": "0"}, check="/api/v1/sessions"),
    BadInput("/api/v1/sessions/{session_id}/heartbeat", None, 422, "session_id",
             path={"session_id": "0"}, check="/api/v1/sessions"),
    BadInput("/api/v1/sessions/{session_id}/arm", None, 422, "session_id",
             path={"session_id": "0"}, check="/api/v1/sessions"),
    BadInput("/api/v1/sessions/{session_id}/annotations", {"note": ""}, 422, "note",
             path={"session_id": "999"}, check="/api/v1/sessions"),
    BadInput("/api/v1/sessions/{session_id}/annotations", {"note": "x"}, 404, "no session 999",
             path={"session_id": "999"}, check="/api/v1/sessions"),
    BadInput("/api/v1/sessions/{session_id}/identification", {"fit_fraction": 1.0}, 422,
             "fit_fraction", path={"session_id": "999"},
             check="/api/v1/subjects/{code}/identifications"),
    BadInput("/api/v1/sessions/{session_id}/identification", {}, 404, "no session 999",
             path={"session_id": "999"}, check="/api/v1/subjects/{code}/identifications"),
]  # fmt: skip


@pytest.fixture(scope="module")
def bad_input_subject(api: Api) -> str:
    """A subject with one version of everything, for the refused requests to leave alone."""
    code = api.new_subject()
    api.ok(
        api.post(f"/api/v1/subjects/{code}/setups", Role.CLINICIAN, {"channel_limits": [LIMITS]}),
        201,
    )
    api.ok(api.post(f"/api/v1/subjects/{code}/calibrations", Role.CLINICIAN, CALIBRATION), 201)
    api.ok(
        api.post(f"/api/v1/subjects/{code}/identifications", Role.CLINICIAN, IDENTIFICATION), 201
    )
    return code


def _fill(text: str, code: str) -> str:
    return text.replace("{code}", code)


def _filled(value: Any, code: str) -> Any:
    return json.loads(_fill(json.dumps(value), code))


@pytest.mark.parametrize("case", BAD_INPUTS, ids=lambda c: f"{c.route}-{c.status}-{c.names}")
def test_bad_input_is_a_4xx_naming_the_field_and_changes_nothing(
    api: Api, bad_input_subject: str, case: BadInput
) -> None:
    code = bad_input_subject
    path = case.route.format_map({"code": code, **case.path})
    check = _fill(case.check, code)
    before = (api.get(check, Role.ADMIN).json(), len(api.audit()))
    if case.form:
        response = api.client.post(path, data=case.body)
    else:
        response = api.post(path, case.role, _filled(case.body, code))
    assert response.status_code == case.status, response.text
    detail = response.json()["detail"]
    if case.status == 422:
        assert any(case.names in error["loc"] for error in detail), detail
    else:
        assert case.names in detail
    assert (api.get(check, Role.ADMIN).json(), len(api.audit())) == before


# --- meta-tests ----------------------------------------------------------------------------------

PATH_VALUES = {
    "code": "S-001", "version": "1", "muscle": "m", "name": "p", "username": "u", "session_id": "1"
}  # fmt: skip
PUBLIC_ROUTES = {"/api/v1/health", "/api/v1/auth/token"}


@dataclass(frozen=True)
class Endpoint:
    path: str
    methods: frozenset[str]


def _api_routes(app: FastAPI) -> list[Endpoint]:
    """Every API route of ``app`` with its full path (FastAPI resolves included routers
    lazily, so ``app.routes`` holds the routers, not their routes)."""
    return [
        # An APIRoute's context always has its path and methods.
        Endpoint(cast(str, context.path), frozenset(cast(set[str], context.methods)))
        for context in iter_route_contexts(app.routes)
        if isinstance(context.original_route, APIRoute)
    ]


def test_every_route_but_health_and_login_needs_a_token(api: Api) -> None:
    checked = 0
    for route in _api_routes(api.app):
        if route.path in PUBLIC_ROUTES:
            continue
        path = route.path.format_map(PATH_VALUES)
        for method in route.methods:
            response = api.client.request(method, path, json={})
            assert response.status_code == 401, (method, route.path, response.text)
            checked += 1
    assert checked >= 20


INPUTLESS_ROUTES = {"/api/v1/station/emergency-stop"}
"""POST routes without a body or a path parameter: only their token can be bad (see
test_bad_and_expired_tokens_are_401)."""


def test_every_post_route_has_a_bad_input_test(api: Api) -> None:
    posts = {route.path for route in _api_routes(api.app) if "POST" in route.methods}
    assert posts - {case.route for case in BAD_INPUTS} == INPUTLESS_ROUTES


# --- fuzzing -------------------------------------------------------------------------------------

VALID_BODIES: dict[str, dict[str, Any]] = {
    "/api/v1/users": {"username": "fuzzed", "password": PASSWORD, "role": "viewer"},
    "/api/v1/subjects": {"code": "FUZZED"},
    "/api/v1/subjects/{code}/setups": {"channel_limits": [LIMITS]},
    "/api/v1/subjects/{code}/calibrations": CALIBRATION,
    "/api/v1/subjects/{code}/identifications": IDENTIFICATION,
    "/api/v1/reference-profiles": {"name": "fuzzed", "definition": STEPS},
    "/api/v1/sessions": {"subject_code": "S-001", "protocol": SESSION_PROTOCOL},
    "/api/v1/sessions/{session_id}/annotations": {"note": "fuzzed"},
}


def _mutations(valid: dict[str, Any]) -> st.SearchStrategy[Any]:
    """Valid bodies with one field replaced by, or one field added with, any JSON value."""
    return st.tuples(st.sampled_from([*valid, "extra"]), JSON_VALUES).map(
        lambda change: {**valid, change[0]: change[1]}
    )


@pytest.fixture(scope="module")
def fuzz_paths(api: Api) -> dict[str, str]:
    """A concrete path for every POST route, on a subject and user kept for fuzzing."""
    code = api.new_subject()
    api.ok(
        api.post(f"/api/v1/subjects/{code}/setups", Role.CLINICIAN, {"channel_limits": [LIMITS]}),
        201,
    )
    api.ok(
        api.post(
            "/api/v1/users",
            Role.ADMIN,
            {"username": "fuzz-target", "password": PASSWORD, "role": "viewer"},
        ),
        201,
    )
    values = {**PATH_VALUES, "code": code, "username": "fuzz-target", "muscle": "anterior_deltoid"}
    return {
        route.path: route.path.format_map(values)
        for route in _api_routes(api.app)
        if "POST" in route.methods
    }


@pytest.mark.parametrize("route", sorted({case.route for case in BAD_INPUTS}))
@hypothesis_settings(max_examples=30)
@given(data=st.data())
def test_random_json_bodies_never_give_a_5xx(
    api: Api, fuzz_paths: dict[str, str], route: str, data: st.DataObject
) -> None:
    strategy = JSON_VALUES
    if route in VALID_BODIES:
        strategy = JSON_VALUES | _mutations(VALID_BODIES[route])
    body = data.draw(strategy)
    # json.dumps writes NaN and Infinity literals, which Python's json.loads accepts.
    content = json.dumps(body)
    role = Role.ADMIN if route.startswith("/api/v1/users") else Role.CLINICIAN
    response = api.client.post(
        fuzz_paths[route],
        content=content,
        headers={**api.auth(role), "Content-Type": "application/json"},
    )
    assert response.status_code < 500, (route, content, response.text)
