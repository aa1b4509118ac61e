"""The persistent entities of docs/architecture.md as SQLAlchemy 2 typed declarative models.

Saved calibrations, identifications, set-ups, profiles, recordings, events and audit entries are
immutable (:class:`ImmutableRow`): a change is a new row with the next ``version``, and "active"
is a pointer row (``active_*`` tables) that is updated in the same transaction. Each pointer has
a composite foreign key to ``(subject_id, …, id)`` of the versioned table, so the database itself
refuses a pointer to another subject's (or another muscle's) version. The migration adds
triggers that reject UPDATE on immutable tables and UPDATE/DELETE on the audit log, so the rule
also holds for raw SQL.
"""

from __future__ import annotations

import enum
from datetime import datetime
from typing import Any

from sqlalchemy import (
    BigInteger,
    CheckConstraint,
    Enum,
    ForeignKey,
    ForeignKeyConstraint,
    Index,
    LargeBinary,
    String,
    Text,
    UniqueConstraint,
    event,
)
from sqlalchemy.engine import Connection
from sqlalchemy.orm import Mapped, Mapper, composite, mapped_column, object_session, relationship

from server.db.base import Base, BigIntegerKey, utcnow
from server.db.errors import ImmutableRecordError
from server.roles import Role
from server.safety.limits import CHANNEL_LIMIT_NAMES, ChannelLimits

USERNAME_LENGTH = 64
SUBJECT_CODE_LENGTH = 32
MUSCLE_LENGTH = 64
STATION_ID_LENGTH = 64


def _enum_values(enum_type: type[enum.Enum]) -> list[str]:
    # Store the lower-case values ("clinician"), not the Python member names ("CLINICIAN").
    return [member.value for member in enum_type]


def _string_enum(enum_type: type[enum.Enum], name: str) -> Enum:
    """A VARCHAR column with a named CHECK constraint (no native PostgreSQL ENUM type, so a new
    value is an ordinary batch-compatible constraint change in a migration)."""
    return Enum(
        enum_type,
        name=name,
        native_enum=False,
        create_constraint=True,
        length=16,
        values_callable=_enum_values,
        validate_strings=True,
    )


class SessionState(enum.StrEnum):
    """Life cycle of a stimulation session (docs/safety.md: arming is explicit)."""

    CREATED = "created"
    ARMED = "armed"
    RUNNING = "running"
    PAUSED = "paused"
    FINISHED = "finished"
    ABORTED = "aborted"
    # The station stopped (crash, power loss) while the session was open; set on restart.
    INTERRUPTED = "interrupted"


TERMINAL_SESSION_STATES = frozenset(
    {SessionState.FINISHED, SessionState.ABORTED, SessionState.INTERRUPTED}
)


class ImmutableRow:
    """Mixin: a saved row is never updated; the ORM refuses to flush a change to it."""


class AppendOnlyRow(ImmutableRow):
    """Mixin: a saved row is neither updated nor deleted."""


class VersionedRecord(ImmutableRow):
    """Mixin: the columns of every versioned record (its line's key columns aside)."""

    id: Mapped[int] = mapped_column(primary_key=True)
    version: Mapped[int]
    created_by_id: Mapped[int] = mapped_column(ForeignKey("users.id"))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class SubjectRecord(VersionedRecord):
    """Mixin: a versioned record of one subject."""

    subject_id: Mapped[int] = mapped_column(ForeignKey("subjects.id"))


class ActivePointer:
    """Mixin: the columns of every pointer to the active version of a subject's record line."""

    # First in the table and in the primary key, before any further key column (a muscle).
    subject_id: Mapped[int] = mapped_column(primary_key=True, sort_order=-1)
    updated_by_id: Mapped[int] = mapped_column(ForeignKey("users.id"))
    updated_at: Mapped[datetime] = mapped_column(default=utcnow)


@event.listens_for(ImmutableRow, "before_update", propagate=True)
def _reject_update(_mapper: Mapper[Any], _connection: Connection, target: ImmutableRow) -> None:
    # "before_update" also fires for rows that are merely marked dirty (e.g. a child appended
    # to a relationship); only a changed column is a mutation.
    session = object_session(target)
    if session is not None and session.is_modified(target, include_collections=False):
        raise ImmutableRecordError(
            f"{type(target).__name__} rows are immutable; save a new version instead"
        )


@event.listens_for(AppendOnlyRow, "before_delete", propagate=True)
def _reject_delete(_mapper: Mapper[Any], _connection: Connection, target: AppendOnlyRow) -> None:
    raise ImmutableRecordError(
        f"{type(target).__name__} rows are append-only; they cannot be deleted"
    )


class User(Base):
    """A person who logs in to the station."""

    __tablename__ = "users"

    id: Mapped[int] = mapped_column(primary_key=True)
    username: Mapped[str] = mapped_column(String(USERNAME_LENGTH), unique=True)
    hashed_password: Mapped[str] = mapped_column(String(255))
    role: Mapped[Role] = mapped_column(_string_enum(Role, "role"))
    is_active: Mapped[bool] = mapped_column(default=True)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    # Carried in every access token; counted up when the user's tokens must stop working
    # (a new password, a deactivation), which makes every token issued before invalid.
    token_generation: Mapped[int] = mapped_column(default=0, server_default="0")

    __table_args__ = (CheckConstraint("username <> ''", name="username_not_empty"),)


class Subject(Base):
    """A subject, known only by a pseudonymous code (no names or birth dates are stored)."""

    __tablename__ = "subjects"

    id: Mapped[int] = mapped_column(primary_key=True)
    code: Mapped[str] = mapped_column(String(SUBJECT_CODE_LENGTH), unique=True)
    notes: Mapped[str] = mapped_column(Text, default="")
    created_at: Mapped[datetime] = mapped_column(default=utcnow)

    __table_args__ = (CheckConstraint("code <> ''", name="code_not_empty"),)


RANGE_OF_MOTION_RULE = (
    "(angle_min_rad IS NULL AND angle_max_rad IS NULL) OR (angle_min_rad < 0 AND angle_max_rad > 0)"
)
"""A set-up's range of motion is absent, or contains the rest angle 0 rad."""


class StimulationSetup(SubjectRecord, Base):
    """A versioned electrode/channel set-up of one subject with the clinician's limits."""

    __tablename__ = "stimulation_setups"

    notes: Mapped[str] = mapped_column(Text, default="")
    # The clinician's range of motion [rad], both or neither: the safe range never exceeds it.
    angle_min_rad: Mapped[float | None]
    angle_max_rad: Mapped[float | None]

    channel_limits: Mapped[list[StimulationChannelLimit]] = relationship(
        order_by="StimulationChannelLimit.channel", lazy="selectin"
    )

    __table_args__ = (
        UniqueConstraint("subject_id", "version"),
        UniqueConstraint("subject_id", "id"),  # target of the active-pointer foreign key
        CheckConstraint("version >= 1", name="version_positive"),
        CheckConstraint(RANGE_OF_MOTION_RULE, name="range_of_motion_contains_rest"),
    )

    @property
    def range_of_motion_rad(self) -> tuple[float, float] | None:
        """The clinician's (angle_min_rad, angle_max_rad), or None when not set."""
        if self.angle_min_rad is None or self.angle_max_rad is None:
            return None
        return (self.angle_min_rad, self.angle_max_rad)


class StimulationChannelLimit(ImmutableRow, Base):
    """Which muscle a channel of a set-up stimulates, and the clinician's limits for it: one
    column per :class:`~server.safety.limits.ChannelLimits` field, under the field's name."""

    __tablename__ = "stimulation_channel_limits"

    id: Mapped[int] = mapped_column(primary_key=True)
    setup_id: Mapped[int] = mapped_column(ForeignKey("stimulation_setups.id"))
    channel: Mapped[int]
    muscle: Mapped[str] = mapped_column(String(MUSCLE_LENGTH))
    # Database column names are lower case: PostgreSQL would otherwise need them quoted.
    max_current_mA: Mapped[float] = mapped_column("max_current_ma")
    max_pulse_width_us: Mapped[float]
    max_charge_nC: Mapped[float] = mapped_column("max_charge_nc")
    max_current_slew_mA_per_pulse: Mapped[float] = mapped_column("max_current_slew_ma_per_pulse")
    max_pulse_width_slew_us_per_pulse: Mapped[float]
    limits: Mapped[ChannelLimits] = composite(*CHANNEL_LIMIT_NAMES)

    __table_args__ = (
        UniqueConstraint("setup_id", "channel"),
        CheckConstraint("channel >= 0", name="channel_not_negative"),
        CheckConstraint("muscle <> ''", name="muscle_not_empty"),
        CheckConstraint("max_current_ma > 0", name="max_current_positive"),
        CheckConstraint("max_pulse_width_us > 0", name="max_pulse_width_positive"),
        CheckConstraint("max_charge_nc > 0", name="max_charge_positive"),
        CheckConstraint("max_current_slew_ma_per_pulse > 0", name="max_current_slew_positive"),
        CheckConstraint(
            "max_pulse_width_slew_us_per_pulse > 0", name="max_pulse_width_slew_positive"
        ),
    )


class ActiveStimulationSetup(ActivePointer, Base):
    """Pointer to the set-up version in use for a subject."""

    __tablename__ = "active_stimulation_setups"

    setup_id: Mapped[int]

    __table_args__ = (
        ForeignKeyConstraint(
            ["subject_id", "setup_id"], ["stimulation_setups.subject_id", "stimulation_setups.id"]
        ),
    )


class LambdaCalibration(SubjectRecord, Base):
    """One version of a muscle's λ-calibration (λ_base..λ_max, recruitment curve)."""

    __tablename__ = "lambda_calibrations"

    muscle: Mapped[str] = mapped_column(String(MUSCLE_LENGTH))
    values: Mapped[dict[str, Any]]
    # Fit quality score in [0, 1] (1 = perfect), None when the method gives none.
    quality: Mapped[float | None]
    raw_data: Mapped[dict[str, Any] | None]

    __table_args__ = (
        UniqueConstraint("subject_id", "muscle", "version"),
        UniqueConstraint("subject_id", "muscle", "id"),  # target of the active-pointer key
        CheckConstraint("version >= 1", name="version_positive"),
        CheckConstraint("muscle <> ''", name="muscle_not_empty"),
        CheckConstraint("quality IS NULL OR (quality >= 0 AND quality <= 1)", name="quality_range"),
    )


class ActiveCalibration(ActivePointer, Base):
    """Pointer to the calibration version in use for a subject's muscle."""

    __tablename__ = "active_calibrations"

    muscle: Mapped[str] = mapped_column(String(MUSCLE_LENGTH), primary_key=True)
    calibration_id: Mapped[int]

    __table_args__ = (
        ForeignKeyConstraint(
            ["subject_id", "muscle", "calibration_id"],
            [
                "lambda_calibrations.subject_id",
                "lambda_calibrations.muscle",
                "lambda_calibrations.id",
            ],
        ),
    )


class ModelIdentification(SubjectRecord, Base):
    """One identified Table-I parameter set of a subject, with fit metrics and provenance."""

    __tablename__ = "model_identifications"

    parameters: Mapped[dict[str, Any]]
    fit_metrics: Mapped[dict[str, Any]]
    # Where the fit came from: method, source sessions, software version.
    provenance: Mapped[dict[str, Any]]

    __table_args__ = (
        UniqueConstraint("subject_id", "version"),
        UniqueConstraint("subject_id", "id"),  # target of the active-pointer foreign key
        CheckConstraint("version >= 1", name="version_positive"),
    )


class ActiveIdentification(ActivePointer, Base):
    """Pointer to the model identification in use for a subject."""

    __tablename__ = "active_identifications"

    identification_id: Mapped[int]

    __table_args__ = (
        ForeignKeyConstraint(
            ["subject_id", "identification_id"],
            ["model_identifications.subject_id", "model_identifications.id"],
        ),
    )


class ReferenceProfile(VersionedRecord, Base):
    """A reference profile: ``kind`` is its shape (or ``csv``), ``parameters["signals"]`` the
    shape of each signal it gives (``server.services.profiles``)."""

    __tablename__ = "reference_profiles"

    name: Mapped[str] = mapped_column(String(128))
    kind: Mapped[str] = mapped_column(String(32))
    parameters: Mapped[dict[str, Any]]
    # Unused since profiles are shapes (a CSV's samples are a "samples" shape); rows saved
    # before keep θ_ref here, one value per control tick.
    samples: Mapped[list[float] | None]

    __table_args__ = (
        UniqueConstraint("name", "version"),
        CheckConstraint("version >= 1", name="version_positive"),
        CheckConstraint("name <> ''", name="name_not_empty"),
        CheckConstraint("kind <> ''", name="kind_not_empty"),
    )


class StimulationSession(Base):
    """One session of a subject at a station: its protocol, state and full parameter snapshot.

    The row's state and timestamps change during the session; ``protocol`` and
    ``parameter_snapshot`` are written once when it is created.
    """

    __tablename__ = "sessions"

    id: Mapped[int] = mapped_column(primary_key=True)
    subject_id: Mapped[int] = mapped_column(ForeignKey("subjects.id"), index=True)
    clinician_id: Mapped[int] = mapped_column(ForeignKey("users.id"))
    station_id: Mapped[str] = mapped_column(String(STATION_ID_LENGTH))
    protocol: Mapped[dict[str, Any]]
    state: Mapped[SessionState] = mapped_column(
        _string_enum(SessionState, "state"), default=SessionState.CREATED
    )
    end_reason: Mapped[str | None] = mapped_column(Text)
    parameter_snapshot: Mapped[dict[str, Any]]
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    armed_at: Mapped[datetime | None]
    started_at: Mapped[datetime | None]
    ended_at: Mapped[datetime | None]

    __table_args__ = (
        # Finding the sessions a crashed station left open is a query on these two.
        Index(None, "station_id", "state"),
        CheckConstraint(
            "(ended_at IS NULL) = (state NOT IN ('finished', 'aborted', 'interrupted'))",
            name="ended_at_iff_terminal",
        ),
    )


class RecordingChunk(ImmutableRow, Base):
    """A block of consecutive tick records of a session (docs/architecture.md).

    ``payload`` is zlib-compressed little-endian float64, ``tick_count`` rows by
    ``len(column_names)`` columns, row-major. Each chunk is committed on its own, so a crash
    loses at most the chunk being written; ``sequence`` numbers show any gap.
    """

    __tablename__ = "recording_chunks"

    id: Mapped[int] = mapped_column(BigIntegerKey, primary_key=True)
    session_id: Mapped[int] = mapped_column(ForeignKey("sessions.id"))
    sequence: Mapped[int]
    first_tick: Mapped[int] = mapped_column(BigInteger)
    tick_count: Mapped[int]
    column_names: Mapped[list[str]]
    payload: Mapped[bytes] = mapped_column(LargeBinary)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)

    __table_args__ = (
        UniqueConstraint("session_id", "sequence"),
        CheckConstraint("sequence >= 0", name="sequence_not_negative"),
        CheckConstraint("first_tick >= 0", name="first_tick_not_negative"),
        CheckConstraint("tick_count > 0", name="tick_count_positive"),
    )


class EmgChunk(ImmutableRow, Base):
    """A block of consecutive raw eEMG frames of a session (one frame per muscle per tick).

    ``payload`` is zlib-compressed little-endian float32, ``tick_count`` × ``channel_count`` ×
    ``samples_per_frame``, row-major; sample 0 of a frame is its stimulus, NaN is a missing
    frame. Committed like :class:`RecordingChunk`: ``sequence`` and ``first_tick`` continue the
    previous chunk exactly (migration 0002).
    """

    __tablename__ = "emg_chunks"

    id: Mapped[int] = mapped_column(BigIntegerKey, primary_key=True)
    session_id: Mapped[int] = mapped_column(ForeignKey("sessions.id"))
    sequence: Mapped[int]
    first_tick: Mapped[int] = mapped_column(BigInteger)
    tick_count: Mapped[int]
    channel_count: Mapped[int]
    samples_per_frame: Mapped[int]
    sample_rate_hz: Mapped[float]
    payload: Mapped[bytes] = mapped_column(LargeBinary)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)

    __table_args__ = (
        UniqueConstraint("session_id", "sequence"),
        CheckConstraint("sequence >= 0", name="sequence_not_negative"),
        CheckConstraint("first_tick >= 0", name="first_tick_not_negative"),
        CheckConstraint("tick_count > 0", name="tick_count_positive"),
        CheckConstraint("channel_count > 0", name="channel_count_positive"),
        CheckConstraint("samples_per_frame > 0", name="samples_per_frame_positive"),
        CheckConstraint("sample_rate_hz > 0", name="sample_rate_hz_positive"),
    )


class Event(ImmutableRow, Base):
    """Something that happened during a session (fault, mark, stop): at session time ``t_s``
    (seconds since the session's runtime started, :mod:`server.session_clock`) and UTC wall
    time ``occurred_at`` (None for events saved before it was recorded)."""

    __tablename__ = "events"

    id: Mapped[int] = mapped_column(BigIntegerKey, primary_key=True)
    session_id: Mapped[int] = mapped_column(ForeignKey("sessions.id"))
    t_s: Mapped[float]
    kind: Mapped[str] = mapped_column(String(32))
    message: Mapped[str] = mapped_column(Text, default="")
    data: Mapped[dict[str, Any] | None]
    occurred_at: Mapped[datetime | None]
    created_at: Mapped[datetime] = mapped_column(default=utcnow)

    __table_args__ = (
        Index(None, "session_id", "t_s"),
        CheckConstraint("kind <> ''", name="kind_not_empty"),
    )


class AuditEntry(AppendOnlyRow, Base):
    """Who changed what, when, with the state before and after (docs/safety.md). Append-only."""

    __tablename__ = "audit_log"

    id: Mapped[int] = mapped_column(BigIntegerKey, primary_key=True)
    at: Mapped[datetime] = mapped_column(default=utcnow, index=True)
    # None for the station itself (a latched fault, an interrupted session found on restart).
    user_id: Mapped[int | None] = mapped_column(ForeignKey("users.id"))
    # The username at the time (or "system"), kept even if the user is renamed later.
    actor: Mapped[str] = mapped_column(String(USERNAME_LENGTH))
    station_id: Mapped[str | None] = mapped_column(String(STATION_ID_LENGTH))
    action: Mapped[str] = mapped_column(String(64))
    target: Mapped[str] = mapped_column(String(128), index=True)
    before: Mapped[dict[str, Any] | None]
    after: Mapped[dict[str, Any] | None]

    __table_args__ = (CheckConstraint("action <> ''", name="action_not_empty"),)
