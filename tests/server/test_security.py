"""Password hashing, access tokens (expiry with an explicit clock), role checks, and the JWT
secret that the settings create once in the data directory."""

from __future__ import annotations

import stat
from datetime import UTC, datetime, timedelta
from pathlib import Path

import jwt
import pytest
from pydantic import SecretStr, ValidationError

from server.passwords import hash_password, password_needs_rehash, verify_password
from server.security import (
    InvalidTokenError,
    Permission,
    PermissionDeniedError,
    RevokedTokenError,
    Role,
    TokenClaims,
    TokenExpiredError,
    UnknownRoleError,
    create_access_token,
    decode_access_token,
    has_permission,
    require_current_generation,
    require_permission,
    require_role,
)
from server.settings import SECRET_KEY_FILENAME, Settings

SECRET = "k" * 32
ISSUED = datetime(2026, 3, 1, 8, 0, tzinfo=UTC)
LIFETIME = timedelta(hours=8)


@pytest.fixture(scope="module")
def password_hash() -> str:
    return hash_password("correct horse battery staple")


def test_password_verifies(password_hash: str) -> None:
    assert password_hash.startswith("$argon2id$")
    assert verify_password("correct horse battery staple", password_hash)
    assert not password_needs_rehash(password_hash)


@pytest.mark.parametrize(
    "attempt", ["correct horse battery stapl", "", "CORRECT HORSE BATTERY STAPLE"]
)
def test_wrong_password_is_rejected(password_hash: str, attempt: str) -> None:
    assert not verify_password(attempt, password_hash)


def test_hashes_are_salted(password_hash: str) -> None:
    assert hash_password("correct horse battery staple") != password_hash


def test_malformed_hash_never_matches() -> None:
    assert not verify_password("anything", "not-a-hash")


def test_empty_password_is_refused() -> None:
    with pytest.raises(ValueError, match="empty"):
        hash_password("")


def test_token_round_trip() -> None:
    token = create_access_token(
        "therapist", Role.CLINICIAN, secret_key=SECRET, lifetime=LIFETIME, now=ISSUED
    )
    claims = decode_access_token(
        token, secret_key=SECRET, now=ISSUED + LIFETIME - timedelta(seconds=1)
    )
    assert claims == TokenClaims(
        username="therapist",
        role=Role.CLINICIAN,
        generation=0,
        issued_at=ISSUED,
        expires_at=ISSUED + LIFETIME,
    )


@pytest.mark.parametrize("after", [timedelta(0), timedelta(days=1)])
def test_expired_token_is_rejected(after: timedelta) -> None:
    token = create_access_token(
        "therapist", "viewer", secret_key=SECRET, lifetime=LIFETIME, now=ISSUED
    )
    with pytest.raises(TokenExpiredError, match="2026-03-01T16:00:00"):
        decode_access_token(token, secret_key=SECRET, now=ISSUED + LIFETIME + after)


def test_token_signed_with_another_key_is_rejected() -> None:
    token = create_access_token(
        "therapist", "viewer", secret_key="o" * 32, lifetime=LIFETIME, now=ISSUED
    )
    with pytest.raises(InvalidTokenError, match="log in again"):
        decode_access_token(token, secret_key=SECRET, now=ISSUED)


def test_tampered_token_is_rejected() -> None:
    token = create_access_token(
        "viewer1", "viewer", secret_key=SECRET, lifetime=LIFETIME, now=ISSUED
    )
    header, _, signature = token.split(".")
    forged_payload = jwt.encode(
        {"sub": "viewer1", "role": "admin", "iat": 0, "exp": 2**40}, "x" * 32, algorithm="HS256"
    ).split(".")[1]
    with pytest.raises(InvalidTokenError):
        decode_access_token(f"{header}.{forged_payload}.{signature}", secret_key=SECRET, now=ISSUED)


def test_unsigned_token_is_rejected() -> None:
    unsigned = jwt.encode(
        {"sub": "eve", "role": "admin", "iat": 0, "exp": 2**40}, key=None, algorithm="none"
    )
    with pytest.raises(InvalidTokenError):
        decode_access_token(unsigned, secret_key=SECRET, now=ISSUED)


@pytest.mark.parametrize(
    "claims",
    [
        {"sub": "eve", "role": "superuser", "iat": 0, "exp": 2**40},  # unknown role
        {"sub": "eve", "iat": 0, "exp": 2**40},  # no role
        {"sub": "", "role": "viewer", "gen": 0, "iat": 0, "exp": 2**40},  # no username
        {"sub": "eve", "role": "viewer", "iat": 0, "exp": 2**40},  # no token generation
        {"sub": "eve", "role": "viewer", "gen": "0", "iat": 0, "exp": 2**40},
        {"sub": "eve", "role": "viewer", "gen": True, "iat": 0, "exp": 2**40},
    ],
)
def test_token_with_bad_claims_is_rejected(claims: dict[str, object]) -> None:
    token = jwt.encode(claims, SECRET, algorithm="HS256")
    with pytest.raises(InvalidTokenError):
        decode_access_token(token, secret_key=SECRET, now=ISSUED)


def test_a_token_of_an_older_generation_is_revoked() -> None:
    token = create_access_token(
        "therapist", Role.CLINICIAN, secret_key=SECRET, lifetime=LIFETIME, generation=3, now=ISSUED
    )
    claims = decode_access_token(token, secret_key=SECRET, now=ISSUED)
    assert claims.generation == 3
    require_current_generation(claims, 3)
    with pytest.raises(RevokedTokenError, match="password changed"):
        require_current_generation(claims, 4)


def test_naive_now_is_refused() -> None:
    with pytest.raises(ValueError, match="timezone-aware"):
        create_access_token(
            "a", "viewer", secret_key=SECRET, lifetime=LIFETIME, now=datetime(2026, 3, 1)
        )


def test_unknown_role_is_rejected() -> None:
    with pytest.raises(UnknownRoleError, match="allowed: admin, clinician, researcher, viewer"):
        Role.parse("superuser")
    with pytest.raises(UnknownRoleError):
        create_access_token("a", "root", secret_key=SECRET, lifetime=LIFETIME, now=ISSUED)
    with pytest.raises(UnknownRoleError):
        has_permission("root", Permission.VIEW_DATA)


@pytest.mark.parametrize(
    ("role", "allowed"),
    [
        (Role.CLINICIAN, True),
        (Role.RESEARCHER, False),
        (Role.ADMIN, False),
        (Role.VIEWER, False),
    ],
)
def test_only_clinicians_arm_stimulation(role: Role, allowed: bool) -> None:
    assert has_permission(role, Permission.ARM_STIMULATION) is allowed


def test_every_role_may_view_and_only_admins_manage_users() -> None:
    assert all(has_permission(role, Permission.VIEW_DATA) for role in Role)
    assert [role for role in Role if has_permission(role, Permission.MANAGE_USERS)] == [Role.ADMIN]


def test_require_helpers_say_who_may() -> None:
    require_permission("clinician", Permission.EDIT_LIMITS)
    require_role("researcher", {Role.RESEARCHER, Role.CLINICIAN})
    with pytest.raises(
        PermissionDeniedError,
        match="role 'viewer' may not edit_limits; ask a user with role clinician",
    ):
        require_permission(Role.VIEWER, Permission.EDIT_LIMITS)
    with pytest.raises(PermissionDeniedError, match="requires admin"):
        require_role(Role.CLINICIAN, {Role.ADMIN})


def test_secret_key_is_created_once_and_kept(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("FES_SECRET_KEY", raising=False)
    first = Settings(data_dir=tmp_path).secret_key.get_secret_value()
    second = Settings(data_dir=tmp_path).secret_key.get_secret_value()
    key_file = tmp_path / SECRET_KEY_FILENAME
    assert first == second == key_file.read_text().strip()
    assert len(first) >= 32
    assert stat.S_IMODE(key_file.stat().st_mode) == 0o600
    assert Settings(data_dir=tmp_path / "other").secret_key.get_secret_value() != first


def test_given_secret_key_is_used_and_not_written(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("FES_SECRET_KEY", SECRET)
    settings = Settings(data_dir=tmp_path)
    assert settings.secret_key.get_secret_value() == SECRET
    assert SECRET not in repr(settings)
    assert not (tmp_path / SECRET_KEY_FILENAME).exists()


def test_truncated_key_file_is_refused(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("FES_SECRET_KEY", raising=False)
    (tmp_path / SECRET_KEY_FILENAME).write_text("short\n")
    with pytest.raises(ValueError, match="delete it"):
        Settings(data_dir=tmp_path)


def test_settings_lifetime_feeds_the_token(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("FES_SECRET_KEY", raising=False)
    settings = Settings(data_dir=tmp_path, access_token_lifetime_s=3600)
    key = settings.secret_key.get_secret_value()
    token = create_access_token(
        "a", "viewer", secret_key=key, lifetime=settings.access_token_lifetime, now=ISSUED
    )
    assert decode_access_token(token, secret_key=key, now=ISSUED).expires_at == ISSUED + timedelta(
        hours=1
    )


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"login_first_backoff_s": 30.0, "login_max_backoff_s": 10.0}, "login_first_backoff_s"),
        ({"login_max_backoff_last_admin_s": 1000.0}, "login_max_backoff_last_admin_s"),
        ({"login_free_failures_per_user": 0}, "login_free_failures_per_user"),
    ],
)
def test_inconsistent_login_backoffs_are_refused(
    tmp_path: Path, overrides: dict[str, float], message: str
) -> None:
    with pytest.raises(ValidationError, match=message):
        Settings(data_dir=tmp_path, secret_key=SecretStr("s" * 32), **overrides)  # type: ignore[arg-type]
