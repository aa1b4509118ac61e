"""A station's REST API in process: the real app (lifespan included) with a simulated station on
the virtual clock, its users logged in, its devices wrapped for fault injection; and the data a
session needs (a subject with the simulated subject's model and limits, a scripted protocol)."""

from __future__ import annotations

import time
import uuid
from collections.abc import Generator
from dataclasses import dataclass, field
from typing import Any, Protocol, TypeVar

import httpx2
import numpy as np
from fastapi import FastAPI
from fastapi.testclient import TestClient
from sqlalchemy.engine import URL

from control_core.parameters import parameter_set_to_mapping
from devices.simulated import load_subject_config
from server.api import create_app
from server.db import repository
from server.db.errors import NotFoundError
from server.db.recording import read_recording
from server.runtime.tick import StationDevices
from server.security import Role
from server.services import users as user_service
from server.services.live import FIELDS
from server.simulation import true_parameters
from server.station_service import Station
from tests.server.api_settings import PASSWORD, settings_for
from tests.server.device_wrappers import SpyStimulator
from tests.waiting import wait_until

USERS = {Role.CLINICIAN: "clin", Role.RESEARCHER: "res", Role.VIEWER: "view"}
DEADLINE_S = 20.0
"""Bound on waiting for a condition (a session's end, the last live message)."""

NOMINAL = parameter_set_to_mapping(true_parameters(load_subject_config("nominal")))
"""The true model of the station's simulated subject (the truth an identification is judged
against)."""


def limits(channel: int, muscle: str) -> dict[str, Any]:
    return {
        "channel": channel,
        "muscle": muscle,
        "max_current_mA": 25.0,
        "max_pulse_width_us": 500.0,
        "max_charge_nC": 10000.0,
        "max_current_slew_mA_per_pulse": 5.0,
        "max_pulse_width_slew_us_per_pulse": 50.0,
    }


SETUP = {"channel_limits": [limits(1, "anterior_deltoid"), limits(2, "posterior_deltoid")]}
PROTOCOL = {
    "phases": [
        {"kind": "lambda_range_calibration", "timeout_s": 30.0},
        {"kind": "lambda_gain_tuning", "timeout_s": 30.0},
        {"kind": "rest", "duration_s": 1.0},
        {
            "kind": "angle_control",
            "duration_s": 4.0,
            "reference": {"shape": "steps", "levels_rad": [0.0, 0.05, 0.0], "step_duration_s": 1.3},
        },
        {"kind": "rest", "duration_s": 0.5},
    ]
}

CALIBRATE = {"phases": PROTOCOL["phases"][:2]}
"""λ-range calibration and λ-gain tuning of both muscles: the subject's calibrations."""
HOLD = {"phases": [{"kind": "angle_control", "duration_s": 20.0, "reference": 0.0, "Tcc_d": 0.05}]}
"""Angle control at 0 rad for 20 s (556 ticks)."""


@dataclass
class Wiring:
    """The wrappers around the station's devices, for injecting faults."""

    stimulator: SpyStimulator | None = None

    def wrap(self, devices: StationDevices) -> StationDevices:
        self.stimulator = SpyStimulator(devices.stimulator)
        return StationDevices(self.stimulator, devices.emg, devices.angle, devices.channels)


#: The response type of the client: httpx2 for starlette's TestClient, httpx over real HTTP.
ResponseT = TypeVar("ResponseT")


class PostsAs(Protocol[ResponseT]):
    """A client of the API that posts as a role and checks the status."""

    def post(self, path: str, role: Role, body: Any = None) -> ResponseT: ...

    def ok(self, response: ResponseT, status: int = 200) -> Any: ...


def new_subject(api: PostsAs[Any], code: str | None = None) -> str:
    """A subject (``code``, or a new one) with the station subject's model and limits for both
    channels."""
    code = code or f"S-{uuid.uuid4().hex[:8]}"
    api.ok(api.post("/subjects", Role.CLINICIAN, {"code": code}), 201)
    identification = {"parameters": NOMINAL, "provenance": {"method": "simulation"}}
    api.ok(api.post(f"/subjects/{code}/identifications", Role.CLINICIAN, identification), 201)
    api.ok(api.post(f"/subjects/{code}/setups", Role.CLINICIAN, SETUP), 201)
    return code


@dataclass
class StationApi:
    app: FastAPI
    client: TestClient
    wiring: Wiring
    tokens: dict[Role, str] = field(default_factory=dict)

    @property
    def station(self) -> Station:
        return self.app.state.station

    def auth(self, role: Role) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.tokens[role]}"}

    def get(self, path: str, role: Role = Role.VIEWER, **kwargs: Any) -> httpx2.Response:
        return self.client.get(f"/api/v1{path}", headers=self.auth(role), **kwargs)

    def post(self, path: str, role: Role, body: Any = None) -> httpx2.Response:
        return self.client.post(f"/api/v1{path}", headers=self.auth(role), json=body)

    def put(self, path: str, role: Role, body: Any = None) -> httpx2.Response:
        return self.client.put(f"/api/v1{path}", headers=self.auth(role), json=body)

    def ok(self, response: httpx2.Response, status: int = 200) -> Any:
        assert response.status_code == status, response.text
        return response.json()

    def subject(self, code: str | None = None) -> str:
        return new_subject(self, code)

    def session(self, code: str, protocol: dict[str, Any] = PROTOCOL) -> int:
        body = {"subject_code": code, "protocol": protocol}
        return self.ok(self.post("/sessions", Role.RESEARCHER, body), 201)["id"]

    def armed_and_started(self, code: str, protocol: dict[str, Any] = PROTOCOL) -> int:
        session_id = self.session(code, protocol)
        assert self.ok(self.post(f"/sessions/{session_id}/arm", Role.CLINICIAN))["state"] == "armed"
        started = self.ok(self.post(f"/sessions/{session_id}/start", Role.RESEARCHER))
        assert started["state"] == "running"
        return session_id

    def calibrated_subject(self) -> str:
        """A new subject whose both muscles were calibrated and tuned by a session."""
        code = self.subject()
        session_id = self.armed_and_started(code, CALIBRATE)
        self.station.run_virtual()
        assert self.wait_for_end(session_id)["state"] == "finished"
        return code

    def wait_for_end(self, session_id: int) -> dict[str, Any]:
        deadline = time.monotonic() + DEADLINE_S
        while time.monotonic() < deadline:
            session = self.ok(self.get(f"/sessions/{session_id}"))
            if session["ended_at"] is not None:
                return session
            time.sleep(0.02)
        raise AssertionError(f"session {session_id} did not end within {DEADLINE_S} s")

    def end(self, session_id: int) -> dict[str, Any]:
        """Stop the session unless it has ended; returns it ended. A protocol that completes
        between the check and the stop is ended by the station's monitor, not by the stop (409
        "finished"), so a 409 waits for that end instead of failing."""
        if self.ok(self.get(f"/sessions/{session_id}"))["ended_at"] is None:
            response = self.post(f"/sessions/{session_id}/stop", Role.CLINICIAN)
            if response.status_code != 409:
                self.ok(response)
        return self.wait_for_end(session_id)

    def recording(self, session_id: int) -> np.ndarray:
        with self.app.state.session_factory() as db:
            recording = read_recording(db, session_id)
        assert recording.column_names == list(FIELDS[1:])
        assert recording.first_tick == 0
        return recording.values

    def audit(self, session_id: int) -> list[dict[str, Any]]:
        """The session's audit entries, once the outbox has written what was submitted."""
        outbox = self.app.state.sessions.audit
        wait_until(lambda: outbox.pending == 0, what="the audit outbox to be written")
        return self.ok(
            self.get("/audit", Role.RESEARCHER, params={"target": f"session:{session_id}"})
        )


def station_api(url: URL, tmp_path: Any, station_id: str) -> Generator[StationApi, None, None]:
    """An app with a simulated station on the virtual clock, its users logged in."""
    wiring = Wiring()
    settings = settings_for(tmp_path, url).model_copy(update={"station_id": station_id})
    station = Station.from_config(station_id, virtual=True, wrap_devices=wiring.wrap)
    yield from logged_in(create_app(settings, station=station), wiring)


def logged_in(app: FastAPI, wiring: Wiring) -> Generator[StationApi, None, None]:
    """``app`` running (lifespan included), its users made if need be and logged in."""
    with TestClient(app) as client:
        with app.state.session_factory.begin() as db:
            for role, username in USERS.items():
                try:
                    repository.get_user(db, username)  # made by the other station's app
                except NotFoundError:
                    user_service.create_user(
                        db, username=username, password=PASSWORD, role=role, actor=None
                    )
        api = StationApi(app, client, wiring)
        for role, username in USERS.items():
            response = client.post(
                "/api/v1/auth/token", data={"username": username, "password": PASSWORD}
            )
            api.tokens[role] = api.ok(response)["access_token"]
        yield api
