"""``fes-station users create`` end to end: the account it makes can log in to the API."""

from __future__ import annotations

import getpass
import io
import subprocess
import sys
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from sqlalchemy.engine import URL

from fes_station.cli import EXIT_BAD_INPUT, main
from server.api import create_app
from server.db import make_engine, make_session_factory
from server.db.repository import create_user, deactivate_user, get_user, list_users
from tests.server.api_settings import PASSWORD, settings_for


def _usernames(url: URL | str) -> list[str]:
    engine = make_engine(url)
    try:
        with make_session_factory(engine)() as db:
            return [user.username for user in list_users(db)]
    finally:
        engine.dispose()


def _create(url: URL, *options: str) -> list[str]:
    return [
        "users",
        "create",
        "--database-url",
        url.render_as_string(hide_password=False),
        *options,
    ]


def test_created_user_logs_in_to_the_api(database_url: URL, tmp_path: Path, capsys) -> None:
    args = _create(database_url, "--username", "alice", "--password", PASSWORD, "--role", "admin")
    assert main([*args, "--data-dir", str(tmp_path)]) == 0
    assert "created user 'alice' with role admin" in capsys.readouterr().out
    with TestClient(create_app(settings_for(tmp_path, database_url))) as client:
        response = client.post(
            "/api/v1/auth/token", data={"username": "alice", "password": PASSWORD}
        )
        assert response.status_code == 200
        token = response.json()["access_token"]
        me = client.get("/api/v1/auth/me", headers={"Authorization": f"Bearer {token}"})
        assert me.json()["role"] == "admin"


@pytest.mark.parametrize(
    ("options", "message"),
    [
        (["--username", "alice", "--password", "short", "--role", "viewer"], "--password"),
        (["--username", "alice", "--password", "", "--role", "viewer"], "must not be empty"),
        (["--username", "al ice", "--password", PASSWORD, "--role", "viewer"], "--username"),
    ],
)
def test_bad_credentials_exit_2_and_create_nothing(
    database_url: URL, tmp_path: Path, capsys, options: list[str], message: str
) -> None:
    assert main([*_create(database_url, *options), "--data-dir", str(tmp_path)]) == EXIT_BAD_INPUT
    error = capsys.readouterr().err.strip()
    assert error.startswith("fes-station: error: ")
    assert message in error
    assert _usernames(database_url) == []


def test_existing_user_and_unknown_role_exit_2(database_url: URL, tmp_path: Path, capsys) -> None:
    args = [*_create(database_url, "--username", "bob", "--password", PASSWORD), "--data-dir"]
    assert main([*args, str(tmp_path), "--role", "viewer"]) == 0
    capsys.readouterr()
    assert main([*args, str(tmp_path), "--role", "clinician"]) == EXIT_BAD_INPUT
    assert "a user named 'bob' already exists" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_info:
        main([*args, str(tmp_path), "--role", "boss"])
    assert exit_info.value.code == EXIT_BAD_INPUT
    assert "invalid choice: 'boss'" in capsys.readouterr().err
    assert _usernames(database_url) == ["bob"]


def test_console_script_reads_the_password_from_stdin(tmp_path: Path) -> None:
    script = Path(sys.executable).with_name("fes-station")
    result = subprocess.run(
        [str(script), "users", "create", "--username", "carol", "--password-stdin",
         "--role", "researcher", "--data-dir", str(tmp_path)],
        input=PASSWORD + "\n", capture_output=True, text=True, check=False,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert _usernames(f"sqlite:///{tmp_path / 'fes-station.sqlite3'}") == ["carol"]


class ScriptedPrompt:
    """``getpass.getpass`` answering with the given passwords in turn."""

    def __init__(self, answers: list[str]) -> None:
        self.answers = iter(answers)
        self.asked: list[str] = []

    def __call__(self, prompt: str) -> str:
        self.asked.append(prompt)
        return next(self.answers)


def _login(client: TestClient, username: str, password: str) -> int:
    response = client.post("/api/v1/auth/token", data={"username": username, "password": password})
    return response.status_code


def test_set_password_from_stdin_replaces_the_old_one_and_revokes_tokens(
    sqlite_url: URL, tmp_path: Path, capsys, monkeypatch: pytest.MonkeyPatch
) -> None:
    database = ["--database-url", sqlite_url.render_as_string(), "--data-dir", str(tmp_path)]
    create = ["users", "create", "--username", "dora", "--password", PASSWORD, "--role", "viewer"]
    assert main([*create, *database]) == 0
    with TestClient(create_app(settings_for(tmp_path, sqlite_url))) as client:
        token = client.post(
            "/api/v1/auth/token", data={"username": "dora", "password": PASSWORD}
        ).json()["access_token"]
        monkeypatch.setattr(sys, "stdin", io.StringIO("new shiny passphrase\n"))
        assert (
            main(["users", "set-password", "--username", "dora", "--password-stdin", *database])
            == 0
        )
        assert "new password set for 'dora'" in capsys.readouterr().out
        assert _login(client, "dora", PASSWORD) == 401
        assert _login(client, "dora", "new shiny passphrase") == 200
        me = client.get("/api/v1/auth/me", headers={"Authorization": f"Bearer {token}"})
        assert me.status_code == 401
        assert "revoked" in me.json()["detail"]


def test_set_password_prompts_twice_and_refuses_a_mismatch_or_a_weak_one(
    sqlite_url: URL, tmp_path: Path, capsys, monkeypatch: pytest.MonkeyPatch
) -> None:
    database = ["--database-url", sqlite_url.render_as_string(), "--data-dir", str(tmp_path)]
    create = ["users", "create", "--username", "eve", "--password", PASSWORD, "--role", "viewer"]
    assert main([*create, *database]) == 0
    set_password = ["users", "set-password", "--username", "eve", *database]
    for typed, message in [
        (
            ["one passphrase here", "another passphrase"],
            "--password: the two passwords typed differ",
        ),
        (["short", "short"], "--password: too weak"),
    ]:
        prompt = ScriptedPrompt(typed)
        monkeypatch.setattr(getpass, "getpass", prompt)
        assert main(set_password) == EXIT_BAD_INPUT
        assert message in capsys.readouterr().err
        assert prompt.asked == ["New password: ", "Repeat it: "]
    unknown = ["users", "set-password", "--username", "ghost", "--password-stdin", *database]
    monkeypatch.setattr(sys, "stdin", io.StringIO("new shiny passphrase\n"))
    assert main(unknown) == EXIT_BAD_INPUT
    assert "--username: no user named 'ghost'" in capsys.readouterr().err
    with TestClient(create_app(settings_for(tmp_path, sqlite_url))) as client:
        assert _login(client, "eve", PASSWORD) == 200  # nothing changed


def test_reactivate_lets_a_deactivated_user_log_in_again(
    sqlite_url: URL, tmp_path: Path, capsys
) -> None:
    database = ["--database-url", sqlite_url.render_as_string(), "--data-dir", str(tmp_path)]
    create = ["users", "create", "--username", "finn", "--password", PASSWORD, "--role", "viewer"]
    assert main([*create, *database]) == 0
    engine = make_engine(sqlite_url)
    with make_session_factory(engine).begin() as db:
        admin = create_user(db, username="root", hashed_password="x", role="admin", actor=None)
        deactivate_user(db, get_user(db, "finn"), admin)
    engine.dispose()
    with TestClient(create_app(settings_for(tmp_path, sqlite_url))) as client:
        assert _login(client, "finn", PASSWORD) == 401
        assert main(["users", "reactivate", "--username", "finn", *database]) == 0
        assert "user 'finn' may log in again" in capsys.readouterr().out
        assert _login(client, "finn", PASSWORD) == 200
    assert main(["users", "reactivate", "--username", "ghost", *database]) == EXIT_BAD_INPUT
    assert "no user named 'ghost'" in capsys.readouterr().err
