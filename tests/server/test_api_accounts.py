"""Accounts through the real app: the throttled login (429 + Retry-After before any hash, per
user and per address, the last administrator's cap), the audit of logins and failures, and
reactivation and new passwords revoking the tokens issued before."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx2
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select
from sqlalchemy.exc import OperationalError

from server.api import create_app
from server.db.models import AuditEntry
from server.passwords import verify_password
from server.security import Role
from server.services import login as login_service
from server.services import users as user_service
from server.services.login_throttle import LoginThrottle, address_key, user_key
from tests.server.api_settings import PASSWORD, settings_for
from tests.server.stepped_clock import SteppedClock

NEW_PASSWORD = "purple tractor lamp"
WRONG = "not the password at all"
USERS = {"admin": Role.ADMIN, "clin": Role.CLINICIAN, "res": Role.RESEARCHER}
LOGIN = "/api/v1/auth/token"


class Accounts:
    """The app on a stepped clock, its hasher counted, and a client per address."""

    def __init__(self, client: TestClient, clock: SteppedClock) -> None:
        self.client = client
        self.clock = clock
        self.app: Any = client.app
        self.hashes = 0

    @property
    def throttle(self) -> LoginThrottle:
        return self.app.state.login_throttle

    def login(
        self, username: str, password: str = PASSWORD, address: str = "10.0.0.1"
    ) -> httpx2.Response:
        # Not entered: the app's lifespan runs once, in the fixture's client.
        from_address = TestClient(self.app, client=(address, 40000))
        return from_address.post(LOGIN, data={"username": username, "password": password})

    def token(self, username: str, password: str = PASSWORD) -> dict[str, str]:
        response = self.login(username, password)
        assert response.status_code == 200, response.text
        return {"Authorization": f"Bearer {response.json()['access_token']}"}

    def audit(self, target: str) -> list[dict[str, Any]]:
        response = self.client.get(
            "/api/v1/audit", params={"target": target}, headers=self.token("admin")
        )
        assert response.status_code == 200, response.text
        return [entry for entry in response.json() if entry["action"] != "auth.login"]

    def audit_count(self) -> int:
        with self.app.state.session_factory() as db:
            return int(db.scalar(select(func.count()).select_from(AuditEntry)))


@pytest.fixture
def accounts(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Accounts]:
    settings = settings_for(tmp_path, f"sqlite:///{tmp_path / 'fes.sqlite3'}").model_copy(
        update={
            "login_free_failures_per_user": 3,
            "login_free_failures_per_address": 6,
            "login_first_backoff_s": 2.0,
            "login_max_backoff_s": 16.0,
            "login_max_backoff_last_admin_s": 4.0,
        }
    )
    app = create_app(settings)
    clock = SteppedClock()
    app.state.login_throttle = LoginThrottle(app.state.login_throttle.policy, clock)
    with TestClient(app) as client:
        with app.state.session_factory.begin() as db:
            for username, role in USERS.items():
                user_service.create_user(
                    db, username=username, password=PASSWORD, role=role, actor=None
                )
        app.state.users.reload()  # as its next periodic reload would: "admin" is the last
        accounts = Accounts(client, clock)

        def counted(password: str, hashed: str) -> bool:
            accounts.hashes += 1
            return verify_password(password, hashed)

        monkeypatch.setattr(user_service, "verify_password", counted)
        monkeypatch.setattr(login_service, "verify_password", counted)
        yield accounts


def test_a_throttled_login_is_429_with_retry_after_and_costs_no_hash(accounts: Accounts) -> None:
    for _ in range(4):  # 3 free failures, the 4th imposes 2 s
        assert accounts.login("clin", WRONG).status_code == 401
    assert accounts.hashes == 4
    accounts.clock.advance(0.5)
    refused = accounts.login("clin", PASSWORD)  # even the right password waits
    assert refused.status_code == 429
    assert refused.headers["Retry-After"] == "2"
    assert refused.json() == {"detail": "too many failed logins for this user; try again in 2 s"}
    assert accounts.hashes == 4  # refused before the hash
    accounts.clock.advance(1.5)
    assert accounts.login("clin", WRONG).status_code == 401  # the 5th: 4 s now
    accounts.clock.advance(3.0)
    assert accounts.login("clin", PASSWORD).headers["Retry-After"] == "1"
    accounts.clock.advance(1.0)
    assert accounts.login("clin", PASSWORD).status_code == 200
    assert accounts.hashes == 6
    # A success starts the user afresh.
    assert accounts.throttle.failures(user_key("clin")) == 0
    assert accounts.login("clin", WRONG).status_code == 401


def test_users_and_addresses_wait_independently(accounts: Accounts) -> None:
    for _ in range(4):
        accounts.login("clin", WRONG, address="10.0.0.1")
    # clin waits from every address; res from the same address does not.
    assert accounts.login("clin", PASSWORD, address="10.0.0.2").status_code == 429
    assert accounts.login("res", PASSWORD, address="10.0.0.1").status_code == 200
    # Guessing at many usernames from one address: that address waits, for everyone.
    for name in ("ghost1", "ghost2", "ghost3"):
        assert accounts.login(name, WRONG, address="10.0.0.1").status_code == 401
    assert accounts.throttle.failures(address_key("10.0.0.1")) == 7  # 6 free
    response = accounts.login("res", PASSWORD, address="10.0.0.1")
    assert response.status_code == 429
    assert "from this address" in response.json()["detail"]
    assert accounts.login("res", PASSWORD, address="10.0.0.3").status_code == 200


def test_the_last_admin_is_never_kept_out_beyond_the_cap(accounts: Accounts) -> None:
    guesser = "10.0.0.66"
    for _ in range(3):
        assert accounts.login("admin", WRONG, guesser).status_code == 401
    waits = []
    for _ in range(6):
        assert accounts.login("admin", WRONG, guesser).status_code == 401
        refused = accounts.login("admin", PASSWORD, guesser)
        assert refused.status_code == 429
        waits.append(int(refused.headers["Retry-After"]))
        accounts.clock.advance(waits[-1])
    # Capped at 4 s on the user and the address alike (anyone else: 16 s).
    assert waits == [2, 4, 4, 4, 4, 4]
    assert accounts.login("admin", WRONG, guesser).status_code == 401  # the 10th failure
    # With a second active administrator, the first is not the last one: the full cap.
    with accounts.app.state.session_factory.begin() as db:
        user_service.create_user(
            db, username="admin2", password=PASSWORD, role=Role.ADMIN, actor=None
        )
    accounts.app.state.users.reload()
    accounts.clock.advance(4.0)
    assert accounts.login("admin", PASSWORD, guesser).headers["Retry-After"] == "12"
    accounts.clock.advance(12.0)
    assert accounts.login("admin", PASSWORD, guesser).status_code == 200


def test_logins_failures_and_backoffs_are_audited_without_the_password(
    accounts: Accounts,
) -> None:
    for _ in range(4):
        accounts.login("clin", WRONG, address="10.0.0.7")
    before = accounts.audit_count()
    assert accounts.login("clin", PASSWORD, address="10.0.0.7").status_code == 429
    assert accounts.audit_count() == before  # a refused attempt is not audited one by one
    entries = accounts.audit("user:clin")
    assert [(e["action"], e["actor"]) for e in entries] == [
        ("user.create", "system"),
        *[("auth.login_failed", "system")] * 4,
        ("auth.login_backoff", "system"),
    ]
    assert entries[1]["after"] == {"username": "clin", "address": "10.0.0.7"}
    assert entries[-1]["after"] == {
        "username": "clin",
        "address": "10.0.0.7",
        "failures": 4,
        "wait_s": 2.0,
    }
    accounts.clock.advance(2.0)
    accounts.login("clin", PASSWORD, address="10.0.0.8")
    response = accounts.client.get(
        "/api/v1/audit", params={"target": "user:clin"}, headers=accounts.token("admin")
    )
    [login] = [e for e in response.json() if e["action"] == "auth.login"]
    assert (login["actor"], login["after"]) == ("clin", {"address": "10.0.0.8"})
    assert WRONG not in json.dumps(response.json())
    assert PASSWORD not in json.dumps(response.json())
    # A username that cannot exist is audited as typed, made storable.
    accounts.login("bad\x00name", WRONG)
    [failed] = accounts.audit("user:bad\\x00name")
    assert failed["after"]["username"] == "bad\\x00name"


def test_a_changed_password_revokes_the_tokens_and_the_old_password(accounts: Accounts) -> None:
    headers = accounts.token("clin")
    path = "/api/v1/users/me/password"
    wrong = {"current_password": WRONG, "new_password": NEW_PASSWORD}
    response = accounts.client.put(path, json=wrong, headers=headers)
    assert response.status_code == 422
    assert response.json()["detail"][0]["loc"] == ["body", "current_password"]
    weak = {"current_password": PASSWORD, "new_password": "clin-12345678"}
    response = accounts.client.put(path, json=weak, headers=headers)
    assert response.json()["detail"][0]["loc"] == ["body", "new_password"]
    good = {"current_password": PASSWORD, "new_password": NEW_PASSWORD}
    assert accounts.client.put(path, json=good, headers=headers).status_code == 204
    [failed] = [
        e for e in accounts.audit("user:clin") if e["action"] == "auth.password_change_failed"
    ]
    assert failed["after"] == {"username": "clin", "address": "testclient"}
    # The token used, on the database-backed and the token-only routes alike, is revoked.
    for response in (
        accounts.client.get("/api/v1/auth/me", headers=headers),
        accounts.client.post("/api/v1/station/emergency-stop", headers=headers),
    ):
        assert response.status_code == 401
        assert "revoked" in response.json()["detail"]
    assert accounts.login("clin", PASSWORD).status_code == 401
    fresh = accounts.token("clin", NEW_PASSWORD)
    assert accounts.client.get("/api/v1/auth/me", headers=fresh).status_code == 200
    assert [e["action"] for e in accounts.audit("user:clin")][-2:] == [
        "user.password_change",
        "auth.login_failed",
    ]


def test_wrong_current_passwords_are_throttled_like_logins(accounts: Accounts) -> None:
    headers = accounts.token("clin")
    wrong = {"current_password": WRONG, "new_password": NEW_PASSWORD}
    for _ in range(4):
        response = accounts.client.put("/api/v1/users/me/password", json=wrong, headers=headers)
        assert response.status_code == 422
    hashes = accounts.hashes
    response = accounts.client.put("/api/v1/users/me/password", json=wrong, headers=headers)
    assert (response.status_code, response.headers["Retry-After"]) == (429, "2")
    assert accounts.hashes == hashes


def test_an_admin_resets_a_password_and_reactivates_a_user(accounts: Accounts) -> None:
    admin = accounts.token("admin")
    clin = accounts.token("clin")
    reset = {"new_password": NEW_PASSWORD}
    own = accounts.client.put("/api/v1/users/admin/password", json=reset, headers=admin)
    assert own.status_code == 409
    assert "users/me/password" in own.json()["detail"]
    weak = accounts.client.put(
        "/api/v1/users/clin/password", json={"new_password": "short"}, headers=admin
    )
    assert weak.json()["detail"][0]["loc"] == ["body", "new_password"]
    forbidden = accounts.client.put("/api/v1/users/res/password", json=reset, headers=clin)
    assert forbidden.status_code == 403
    assert (
        accounts.client.put("/api/v1/users/clin/password", json=reset, headers=admin).status_code
        == 204
    )
    assert accounts.client.get("/api/v1/auth/me", headers=clin).status_code == 401
    assert accounts.login("clin", PASSWORD).status_code == 401
    clin = accounts.token("clin", NEW_PASSWORD)

    assert accounts.client.post("/api/v1/users/clin/deactivate", headers=admin).status_code == 200
    assert accounts.login("clin", NEW_PASSWORD).status_code == 401
    again = accounts.client.post("/api/v1/users/clin/reactivate", headers=admin)
    assert again.json()["is_active"] is True
    assert accounts.client.get("/api/v1/auth/me", headers=clin).status_code == 401  # stays revoked
    fresh = accounts.token("clin", NEW_PASSWORD)
    assert accounts.client.get("/api/v1/auth/me", headers=fresh).status_code == 200
    actions = [(e["action"], e["actor"]) for e in accounts.audit("user:clin")]
    assert [a for a in actions if a[0].startswith("user.")] == [
        ("user.create", "system"),
        ("user.password_reset", "admin"),
        ("user.deactivate", "admin"),
        ("user.reactivate", "admin"),
    ]


def test_a_login_the_database_failed_is_not_counted(
    accounts: Accounts, monkeypatch: pytest.MonkeyPatch
) -> None:
    assert accounts.login("clin", WRONG).status_code == 401

    def database_down(*_args: object) -> None:
        raise OperationalError("SELECT", {}, Exception("database is locked"))

    monkeypatch.setattr(user_service, "authenticate", database_down)
    with pytest.raises(OperationalError):
        login_service.log_in(
            accounts.app.state.session_factory,
            accounts.throttle,
            accounts.app.state.users,
            username="clin",
            password=PASSWORD,
            address="10.0.0.1",
        )
    assert accounts.throttle.failures(user_key("clin")) == 1
    assert accounts.throttle.failures(address_key("10.0.0.1")) == 1
