"""A client of a station's API over real HTTP (a served station), logged in per role."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import httpx
from sqlalchemy.orm import Session, sessionmaker

from server.security import Role
from server.services import users as user_service
from tests.server.api_settings import PASSWORD
from tests.server.station_api import PROTOCOL, USERS, new_subject
from tests.waiting import wait_until


def create_users(session_factory: sessionmaker[Session]) -> None:
    """One user per role (:data:`USERS`), all with :data:`PASSWORD`."""
    with session_factory.begin() as db:
        for role, username in USERS.items():
            user_service.create_user(
                db, username=username, password=PASSWORD, role=role, actor=None
            )


@dataclass
class HttpApi:
    """A client of a station's API over HTTP, logged in as one user per role."""

    http: httpx.Client
    tokens: dict[Role, str] = field(default_factory=dict)

    def headers(self, role: Role) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.tokens[role]}"}

    def post(self, path: str, role: Role, body: Any = None) -> httpx.Response:
        return self.http.post(f"/api/v1{path}", headers=self.headers(role), json=body)

    def put(self, path: str, role: Role, body: Any = None) -> httpx.Response:
        return self.http.put(f"/api/v1{path}", headers=self.headers(role), json=body)

    def get(self, path: str, role: Role = Role.VIEWER) -> httpx.Response:
        return self.http.get(f"/api/v1{path}", headers=self.headers(role))

    def ok(self, response: httpx.Response, status: int = 200) -> Any:
        assert response.status_code == status, response.text
        return response.json()

    def running_session(self, protocol: dict[str, Any] = PROTOCOL) -> int:
        """A new subject with the station's model and a session on it, armed and started."""
        body = {"subject_code": new_subject(self), "protocol": protocol}
        session_id = self.ok(self.post("/sessions", Role.RESEARCHER, body), 201)["id"]
        self.ok(self.post(f"/sessions/{session_id}/arm", Role.CLINICIAN))
        self.ok(self.post(f"/sessions/{session_id}/start", Role.RESEARCHER))
        return session_id

    def wait_for_end(self, session_id: int) -> dict[str, Any]:
        """The session once it has ended (its end stored)."""
        session: dict[str, Any] = {}

        def ended() -> bool:
            session.update(self.ok(self.get(f"/sessions/{session_id}")))
            return session["ended_at"] is not None

        wait_until(ended, what=f"session {session_id} to end")
        return session

    def log_in(self, users: dict[Role, str]) -> None:
        for role, username in users.items():
            login = self.http.post(
                "/api/v1/auth/token", data={"username": username, "password": PASSWORD}
            )
            self.tokens[role] = self.ok(login)["access_token"]
