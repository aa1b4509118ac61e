"""Server settings: one pydantic-settings class, read from ``FES_*`` environment variables.

Precedence, highest first: explicit overrides (CLI options, tests) > environment > defaults.
Alembic's ``migrations/env.py`` reads the database URL from this same class.
"""

from __future__ import annotations

import os
import secrets
import socket
from collections.abc import Mapping
from datetime import timedelta
from pathlib import Path
from typing import Any

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict
from sqlalchemy.engine import make_url
from sqlalchemy.exc import ArgumentError

from server.private_files import private_directory

DATABASE_FILENAME = "fes-station.sqlite3"
SECRET_KEY_FILENAME = "secret_key"
# RFC 7518 §3.2: an HS256 key must be at least as long as the hash output (32 bytes);
# PyJWT warns about shorter keys.
MIN_SECRET_KEY_LENGTH = 32
# Armed stimulation may go on this long without a recording commit before it is paused: long
# enough to ride out a commit slowed by a busy disk, short for stimulation nobody records.
DEFAULT_RECORDING_GRACE_S = 5.0
# One clinic shift; the clinician logs in again for the next one.
DEFAULT_ACCESS_TOKEN_LIFETIME_S = 8 * 3600
# A request body: far above any set-up, calibration or protocol a clinic writes (a few KiB).
DEFAULT_MAX_BODY_BYTES = 1024 * 1024
# An upload (a reference profile's CSV table, at most 2 000 000 characters): room for the
# table and the JSON escapes of its line breaks.
DEFAULT_MAX_UPLOAD_BYTES = 4 * 1024 * 1024
# No setting may let one request hold more than this in memory.
MAX_BODY_LIMIT_BYTES = 64 * 1024 * 1024

# The drivers that ship with the project (see pyproject.toml); a bare "postgresql://" URL
# means psycopg 3, because psycopg2 (SQLAlchemy's default for that scheme) is not installed.
_SUPPORTED_DRIVERS = {
    "sqlite": "sqlite",
    "sqlite+pysqlite": "sqlite+pysqlite",
    "postgresql": "postgresql+psycopg",
    "postgresql+psycopg": "postgresql+psycopg",
}


def default_database_url(data_dir: Path) -> str:
    """The SQLite file inside ``data_dir`` (absolute, so a later ``chdir`` cannot move it)."""
    return f"sqlite:///{(data_dir / DATABASE_FILENAME).resolve()}"


def load_or_create_secret_key(data_dir: Path) -> str:
    """Read the JWT secret from ``data_dir`` (created 0700 if missing); on first start, create
    it (mode 0600).

    The file is created with ``O_EXCL``, so when two processes start at once the loser reads
    the winner's key instead of overwriting it (which would invalidate issued tokens).
    """
    path = data_dir / SECRET_KEY_FILENAME
    private_directory(data_dir)
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        key = path.read_text(encoding="ascii").strip()
        if len(key) < MIN_SECRET_KEY_LENGTH:
            raise ValueError(
                f"{path} holds a key shorter than {MIN_SECRET_KEY_LENGTH} characters; "
                "delete it to generate a new one (all users must log in again)"
            ) from None
        return key
    key = secrets.token_urlsafe(48)
    with os.fdopen(fd, "w", encoding="ascii") as file:
        file.write(key + "\n")
        file.flush()
        os.fsync(file.fileno())
    return key


def _port_field(default: int, description: str) -> Any:
    return Field(default, ge=1, le=65535, description=description)


class Settings(BaseSettings):
    """Everything the server reads from its environment, validated on construction."""

    model_config = SettingsConfigDict(env_prefix="FES_", extra="forbid", frozen=True)

    data_dir: Path = Field(
        Path("./var"), description="Directory for the SQLite database, the secret key and exports."
    )
    database_url: str = Field(
        default_factory=lambda data: default_database_url(Path(data["data_dir"])),
        repr=False,  # may hold a PostgreSQL password
        description="SQLAlchemy URL: sqlite:///path or postgresql+psycopg://user:pw@host/db.",
    )
    secret_key: SecretStr = Field(
        default_factory=lambda data: SecretStr(load_or_create_secret_key(Path(data["data_dir"]))),
        description="HS256 key for access tokens; created in data_dir on first start if unset.",
    )
    access_token_lifetime_s: int = Field(
        DEFAULT_ACCESS_TOKEN_LIFETIME_S, ge=60, le=7 * 24 * 3600, description="Token lifetime."
    )
    station_id: str = Field(
        default_factory=socket.gethostname,
        min_length=1,
        max_length=64,
        description="Names this station in sessions and the audit log (one clinic DB, many).",
    )
    host: str = Field("127.0.0.1", min_length=1, description="Interface the servers bind to.")
    http_port: int = _port_field(8000, "Port of the REST/WebSocket API.")
    viser_port: int = _port_field(8080, "Port of the viser clinician UI.")
    ui_host: str = Field(
        "127.0.0.1",
        min_length=1,
        description="Interface the clinician UI binds to (apart from the API's host: viser has "
        "no authentication of its own, so it stays on loopback unless a proxy fronts it).",
    )
    ui_allowed_origins: tuple[str, ...] = Field(
        (),
        description="Further browser origins (scheme://host:port) whose pages may open the "
        "UI's socket, e.g. a reverse proxy's; its own loopback and ui_host origins always may.",
    )
    ui_idle_logout_s: float = Field(
        900.0,
        ge=10.0,
        le=24 * 3600.0,
        description="A logged-in UI tab with no interaction for this long is logged out.",
    )
    recording_grace_s: float = Field(
        DEFAULT_RECORDING_GRACE_S,
        gt=0.0,
        le=60.0,
        description="Armed stimulation pauses once nothing was recorded for this long.",
    )
    # Login throttling (server.services.login_throttle): every password check costs an Argon2
    # hash, so failures beyond the free ones make the username and the client address wait,
    # twice as long after each further failure, up to a cap.
    login_free_failures_per_user: int = Field(
        5, ge=1, le=100, description="Failed logins in a row a username may have before it waits."
    )
    login_free_failures_per_address: int = Field(
        20,
        ge=1,
        le=1000,
        description="Failed logins in a row a client address may have before it waits "
        "(higher than per user: several people may log in from one workstation).",
    )
    login_first_backoff_s: float = Field(
        1.0, gt=0.0, le=60.0, description="The wait after the first failure beyond the free ones."
    )
    login_max_backoff_s: float = Field(
        900.0, gt=0.0, le=86400.0, description="The longest wait after failed logins."
    )
    login_max_backoff_last_admin_s: float = Field(
        60.0,
        gt=0.0,
        le=86400.0,
        description="The longest wait for the station's last active administrator, so that "
        "nobody can keep the one account that manages the others out for long.",
    )

    max_body_bytes: int = Field(
        DEFAULT_MAX_BODY_BYTES,
        ge=1024,
        le=MAX_BODY_LIMIT_BYTES,
        description="Largest request body in bytes; a larger one is refused with 413.",
    )
    max_upload_bytes: int = Field(
        DEFAULT_MAX_UPLOAD_BYTES,
        ge=1024,
        le=MAX_BODY_LIMIT_BYTES,
        description="Largest body of an upload (POST /reference-profiles with a CSV table).",
    )

    @field_validator("data_dir", mode="after")
    @classmethod
    def _absolute_data_dir(cls, data_dir: Path) -> Path:
        # Resolved once, so the database and key file do not move if the process changes cwd.
        return data_dir.expanduser().resolve()

    @field_validator("database_url", mode="after")
    @classmethod
    def _supported_database_url(cls, url: str) -> str:
        try:
            parsed = make_url(url)
        except ArgumentError as error:
            raise ValueError(f"not a database URL: {error}") from None
        driver = _SUPPORTED_DRIVERS.get(parsed.drivername)
        if driver is None:
            raise ValueError(
                f"unsupported database driver {parsed.drivername!r}; "
                "use sqlite:///path or postgresql+psycopg://user:password@host/database"
            )
        if driver.startswith("sqlite") and parsed.database in (None, "", ":memory:"):
            raise ValueError("an in-memory SQLite database would lose every record on exit")
        return parsed.set(drivername=driver).render_as_string(hide_password=False)

    @field_validator("secret_key", mode="after")
    @classmethod
    def _long_secret_key(cls, key: SecretStr) -> SecretStr:
        if len(key.get_secret_value()) < MIN_SECRET_KEY_LENGTH:
            raise ValueError(f"must be at least {MIN_SECRET_KEY_LENGTH} characters long")
        return key

    @model_validator(mode="after")
    def _distinct_ports(self) -> Settings:
        if self.http_port == self.viser_port:
            raise ValueError(f"http_port and viser_port must differ (both {self.http_port})")
        return self

    @model_validator(mode="after")
    def _uploads_at_least_bodies(self) -> Settings:
        if self.max_upload_bytes < self.max_body_bytes:
            raise ValueError(
                f"max_upload_bytes ({self.max_upload_bytes}) must be at least max_body_bytes "
                f"({self.max_body_bytes}): an upload route takes every body another one does"
            )
        return self

    @model_validator(mode="after")
    def _ordered_login_backoffs(self) -> Settings:
        if not self.login_first_backoff_s <= self.login_max_backoff_s:
            raise ValueError("login_first_backoff_s must not exceed login_max_backoff_s")
        if not self.login_max_backoff_last_admin_s <= self.login_max_backoff_s:
            raise ValueError("login_max_backoff_last_admin_s must not exceed login_max_backoff_s")
        return self

    @property
    def access_token_lifetime(self) -> timedelta:
        """The token lifetime as a ``timedelta``."""
        return timedelta(seconds=self.access_token_lifetime_s)


def settings_from_cli(overrides: Mapping[str, Any]) -> Settings:
    """Build the settings with CLI options on top of the environment.

    ``None`` means "option not given" and falls through to the environment or default;
    an unknown key is an error (``extra="forbid"``), never ignored.
    """
    return Settings(**{name: value for name, value in overrides.items() if value is not None})
