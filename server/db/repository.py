"""The persistence rules, in one place: versioning, active pointers, the audit trail, sessions.

Every function works inside the caller's transaction: it adds and flushes rows but never commits,
so that a change and its audit entry are committed together or not at all::

    with session_factory.begin() as db:
        calibration = create_calibration_version(db, subject=s, muscle="anterior_deltoid", ...)

On :class:`VersionConflictError` (another writer saved the same version first) roll back and
retry; on any other error the transaction must be rolled back as well.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from datetime import datetime
from typing import Any, Generic, TypeVar

from sqlalchemy import ColumnElement, Select, func, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from control_core.errors import ParameterError
from control_core.plausible_ranges import check_range_of_motion
from server.audit_documents import audited_document
from server.db.base import utcnow
from server.db.errors import (
    AlreadyExistsError,
    InvalidSessionTransitionError,
    NotFoundError,
    VersionConflictError,
)
from server.db.models import (
    MUSCLE_LENGTH,
    SUBJECT_CODE_LENGTH,
    TERMINAL_SESSION_STATES,
    ActiveCalibration,
    ActiveIdentification,
    ActivePointer,
    ActiveStimulationSetup,
    AuditEntry,
    Event,
    LambdaCalibration,
    ModelIdentification,
    ReferenceProfile,
    SessionState,
    StimulationChannelLimit,
    StimulationSession,
    StimulationSetup,
    Subject,
    User,
)
from server.db.recording import decode_payload, last_recording_chunk
from server.roles import Role
from server.safety.limits import ChannelLimits

SYSTEM_ACTOR = "system"  # audit actor for what the station does by itself

SESSION_INTERRUPTED = "session_interrupted"
"""The event kind that tells, in a session's own event log, that the station stopped under it."""

# Pseudonymous codes only: letters, digits, "-" and "_", no spaces (so no "Jane Doe").
SUBJECT_CODE_PATTERN = rf"[A-Za-z0-9][A-Za-z0-9_-]{{0,{SUBJECT_CODE_LENGTH - 1}}}"
SUBJECT_CODE_RULE = (
    f"a pseudonymous code of 1-{SUBJECT_CODE_LENGTH} letters, digits, '-' or '_' "
    "(never the subject's name)"
)
_SUBJECT_CODE = re.compile(SUBJECT_CODE_PATTERN)

# Which state a session may move to from each open state. The runtime decides *when*; this table
# only refuses transitions that make no sense (running without arming, leaving a terminal state).
# Any open session may also be found interrupted after a crash.
SESSION_TRANSITIONS: dict[SessionState, frozenset[SessionState]] = {
    state: frozenset(targets) | {SessionState.INTERRUPTED}
    for state, targets in {
        SessionState.CREATED: {SessionState.ARMED, SessionState.ABORTED},
        # Paused while armed: the runtime paused for a stalled recording before the protocol ran.
        SessionState.ARMED: {
            SessionState.RUNNING,
            SessionState.PAUSED,
            SessionState.FINISHED,
            SessionState.ABORTED,
        },
        SessionState.RUNNING: {SessionState.PAUSED, SessionState.FINISHED, SessionState.ABORTED},
        # A pause is a latched stop; going on needs an explicit re-arm (docs/safety.md).
        SessionState.PAUSED: {SessionState.ARMED, SessionState.FINISHED, SessionState.ABORTED},
    }.items()
}


# --- audit ---------------------------------------------------------------------------------------


def append_audit(
    db: Session,
    *,
    actor: User | None,
    action: str,
    target: str,
    before: dict[str, Any] | None = None,
    after: dict[str, Any] | None = None,
    station_id: str | None = None,
    at: datetime | None = None,
) -> AuditEntry:
    """Append an audit entry; ``actor=None`` is the station itself (:data:`SYSTEM_ACTOR`)."""
    entry = AuditEntry(
        at=at or utcnow(),
        user_id=None if actor is None else actor.id,
        actor=SYSTEM_ACTOR if actor is None else actor.username,
        station_id=station_id,
        action=action,
        target=target,
        before=before,
        after=after,
    )
    db.add(entry)
    db.flush()
    return entry


def list_audit(db: Session, *, target: str | None = None) -> list[AuditEntry]:
    """Audit entries in the order they were written, optionally for one ``target``."""
    query = select(AuditEntry).order_by(AuditEntry.id)
    if target is not None:
        query = query.where(AuditEntry.target == target)
    return list(db.scalars(query))


# --- users and subjects --------------------------------------------------------------------------


def create_user(
    db: Session, *, username: str, hashed_password: str, role: Role | str, actor: User | None
) -> User:
    """Create an active user with the hash of their password; an unknown role raises
    :class:`server.roles.UnknownRoleError`."""
    parsed_role = Role.parse(role)
    if not username or username != username.strip():
        raise ParameterError("username", "must be non-empty without surrounding spaces")
    user = User(username=username, hashed_password=hashed_password, role=parsed_role)
    db.add(user)
    _flush_unique(db, f"a user named {username!r} already exists")
    append_audit(
        db,
        actor=actor,
        action="user.create",
        target=f"user:{username}",
        after={"username": username, "role": parsed_role.value},
    )
    return user


def get_user(db: Session, username: str) -> User:
    """The user called ``username``."""
    user = db.scalar(select(User).where(User.username == username))
    if user is None:
        raise NotFoundError(f"no user named {username!r}")
    return user


def list_users(db: Session) -> list[User]:
    """Every user, in the order they were created."""
    return list(db.scalars(select(User).order_by(User.id)))


def deactivate_user(db: Session, user: User, actor: User) -> None:
    """Stop ``user`` from logging in (the row stays: audit entries and sessions refer to it);
    the tokens issued so far stay revoked should the user be reactivated."""
    user.token_generation += 1
    _set_active(db, user, actor, active=False)


def reactivate_user(db: Session, user: User, actor: User | None) -> None:
    """Let a deactivated ``user`` log in again (``actor=None``: from the shell)."""
    _set_active(db, user, actor, active=True)


def _set_active(db: Session, user: User, actor: User | None, *, active: bool) -> None:
    before = {"is_active": user.is_active}
    user.is_active = active
    db.flush()
    append_audit(
        db,
        actor=actor,
        action="user.reactivate" if active else "user.deactivate",
        target=f"user:{user.username}",
        before=before,
        after={"is_active": active},
    )


def set_password_hash(
    db: Session, user: User, hashed_password: str, actor: User | None, *, action: str
) -> None:
    """Give ``user`` a new password hash and revoke their tokens; audited as ``action``
    (``user.password_change`` by the user, ``user.password_reset`` by someone else) without
    the hash."""
    user.hashed_password = hashed_password
    user.token_generation += 1
    db.flush()
    append_audit(
        db,
        actor=actor,
        action=action,
        target=f"user:{user.username}",
        after={"tokens_revoked": True},
    )


def create_subject(db: Session, *, code: str, actor: User, notes: str = "") -> Subject:
    """Register a subject under a pseudonymous ``code``."""
    if _SUBJECT_CODE.fullmatch(code) is None:
        raise ParameterError("code", SUBJECT_CODE_RULE)
    subject = Subject(code=code, notes=notes)
    db.add(subject)
    _flush_unique(db, f"a subject with code {code!r} already exists")
    append_audit(
        db, actor=actor, action="subject.create", target=f"subject:{code}", after={"code": code}
    )
    return subject


def get_subject(db: Session, code: str) -> Subject:
    """The subject with pseudonymous ``code``."""
    subject = db.scalar(select(Subject).where(Subject.code == code))
    if subject is None:
        raise NotFoundError(f"no subject with code {code!r}")
    return subject


def list_subjects(db: Session) -> list[Subject]:
    """Every subject, ordered by code."""
    return list(db.scalars(select(Subject).order_by(Subject.code)))


# --- versioned records of a subject: one version line per subject (and muscle) -----------------


VersionedRowT = TypeVar("VersionedRowT", LambdaCalibration, ModelIdentification, StimulationSetup)


@dataclass(frozen=True, slots=True)
class RecordLine(Generic[VersionedRowT]):
    """One kind of a subject's versioned records and the pointer to the active version.

    Each line is keyed by ``key_columns`` (``subject_id`` first), which the record table and its
    pointer table both have; ``noun`` names a record in messages, ``action`` in the audit log.
    """

    model: type[VersionedRowT]
    pointer: type[ActivePointer]
    pointer_column: str  # the pointer's column holding the active record's id
    key_columns: tuple[str, ...]
    noun: str
    action: str

    def key(self, subject: Subject, *rest: str) -> dict[str, Any]:
        """The line of ``subject`` (and of the further key values, e.g. a muscle)."""
        return dict(zip(self.key_columns, (subject.id, *rest), strict=True))

    def where(self, key: Mapping[str, Any]) -> list[ColumnElement[bool]]:
        """The records of the line ``key``."""
        return [getattr(self.model, column) == value for column, value in key.items()]

    def label(self, subject: Subject, key: Mapping[str, Any]) -> str:
        """``S-001`` or ``S-001/muscle``: the line in messages."""
        return "/".join([subject.code, *(str(key[column]) for column in self.key_columns[1:])])

    def audit_target(self, subject: Subject, key: Mapping[str, Any]) -> str:
        """``subject:S-001/setup`` or ``subject:S-001/calibration:muscle``."""
        rest = "".join(f":{key[column]}" for column in self.key_columns[1:])
        return f"subject:{subject.code}/{self.action}{rest}"


CALIBRATIONS = RecordLine(
    LambdaCalibration,
    ActiveCalibration,
    "calibration_id",
    ("subject_id", "muscle"),
    noun="calibration",
    action="calibration",
)
IDENTIFICATIONS = RecordLine(
    ModelIdentification,
    ActiveIdentification,
    "identification_id",
    ("subject_id",),
    noun="identification",
    action="identification",
)
SETUPS = RecordLine(
    StimulationSetup,
    ActiveStimulationSetup,
    "setup_id",
    ("subject_id",),
    noun="set-up",
    action="setup",
)


def create_version(
    db: Session,
    line: RecordLine[VersionedRowT],
    key: Mapping[str, Any],
    subject: Subject,
    actor: User,
    content: Mapping[str, Any],
    audited: Mapping[str, Any] | None = None,
    *,
    active: bool = True,
) -> VersionedRowT:
    """Save ``content`` as the next version of ``subject``'s line ``key`` and make it the active
    one (``active=False``: saved only, the active version stays); ``audited`` adds to the audit
    entry's ``after``."""
    version = _next_version(db, line.model.version, *line.where(key))
    row = line.model(**key, version=version, created_by_id=actor.id, **content)
    db.add(row)
    _flush_version(db, f"{line.noun} v{version} of {line.label(subject, key)}")
    _activate(db, line, subject, row, actor, action="create", audited=audited, pointer=active)
    return row


def set_active_version(
    db: Session, line: RecordLine[VersionedRowT], row: VersionedRowT, actor: User
) -> None:
    """Make an existing version of ``line`` the active one again."""
    _activate(db, line, db.get_one(Subject, row.subject_id), row, actor, action="activate")


def get_active_version(
    db: Session, line: RecordLine[VersionedRowT], key: Mapping[str, Any]
) -> VersionedRowT | None:
    """The active version of the line ``key``, or None if it has none."""
    return db.scalar(_active(line, key))


def list_active_versions(
    db: Session, line: RecordLine[VersionedRowT], subject: Subject, *order_by: Any
) -> list[VersionedRowT]:
    """The active version of each of ``subject``'s lines of ``line`` (e.g. one per muscle)."""
    return list(db.scalars(_active(line, {"subject_id": subject.id}).order_by(*order_by)))


def list_versions(
    db: Session, line: RecordLine[VersionedRowT], key: Mapping[str, Any]
) -> list[VersionedRowT]:
    """Every version of the line ``key``, oldest first."""
    return list(db.scalars(select(line.model).where(*line.where(key)).order_by(line.model.version)))


def get_version(
    db: Session,
    line: RecordLine[VersionedRowT],
    key: Mapping[str, Any],
    subject: Subject,
    version: int,
) -> VersionedRowT:
    """Version ``version`` of ``subject``'s line ``key``."""
    row = db.scalar(select(line.model).where(*line.where(key), line.model.version == version))
    if row is None:
        raise NotFoundError(f"no {line.noun} v{version} of {line.label(subject, key)}")
    return row


def _active(line: RecordLine[VersionedRowT], key: Mapping[str, Any]) -> Select[VersionedRowT]:
    pointer = line.pointer
    return (
        select(line.model)
        .join(pointer, getattr(pointer, line.pointer_column) == line.model.id)
        .where(*(getattr(pointer, column) == value for column, value in key.items()))
    )


def _activate(
    db: Session,
    line: RecordLine[VersionedRowT],
    subject: Subject,
    row: VersionedRowT,
    actor: User,
    *,
    action: str,
    audited: Mapping[str, Any] | None = None,
    pointer: bool = True,
) -> None:
    """Point the line's active pointer at ``row`` (not with ``pointer=False``: the audit entry
    then says ``"active": false``) and audit ``<line>.<action>``."""
    key = {column: getattr(row, column) for column in line.key_columns}
    before = None
    if pointer:
        before = _move_pointer(
            db,
            line.pointer,
            key,
            line.pointer_column,
            row,
            actor,
            f"the active {line.noun} of {line.label(subject, key)}",
        )
    append_audit(
        db,
        actor=actor,
        action=f"{line.action}.{action}",
        target=line.audit_target(subject, key),
        before=before,
        after={**_version_ref(row), **({} if pointer else {"active": False}), **(audited or {})},
    )


# --- λ-calibrations, one version line per (subject, muscle) --------------------------------------


def create_calibration_version(
    db: Session,
    *,
    subject: Subject,
    muscle: str,
    values: dict[str, Any],
    actor: User,
    quality: float | None = None,
    raw_data: dict[str, Any] | None = None,
) -> LambdaCalibration:
    """Save a new calibration version of ``subject``'s ``muscle`` and make it the active one."""
    _check_muscle(muscle)
    content = {"values": values, "quality": quality, "raw_data": raw_data}
    return create_version(
        db, CALIBRATIONS, CALIBRATIONS.key(subject, muscle), subject, actor, content
    )


def set_active_calibration(db: Session, calibration: LambdaCalibration, actor: User) -> None:
    """Make an existing (e.g. last session's) calibration version the active one again."""
    set_active_version(db, CALIBRATIONS, calibration, actor)


def get_active_calibration(db: Session, subject: Subject, muscle: str) -> LambdaCalibration | None:
    """The active calibration of ``subject``'s ``muscle``, or None if it was never calibrated."""
    return get_active_version(db, CALIBRATIONS, CALIBRATIONS.key(subject, muscle))


def list_calibration_versions(
    db: Session, subject: Subject, muscle: str
) -> list[LambdaCalibration]:
    """Every calibration version of ``subject``'s ``muscle``, oldest first."""
    return list_versions(db, CALIBRATIONS, CALIBRATIONS.key(subject, muscle))


def get_calibration_version(
    db: Session, subject: Subject, muscle: str, version: int
) -> LambdaCalibration:
    """Version ``version`` of the calibration of ``subject``'s ``muscle``."""
    return get_version(db, CALIBRATIONS, CALIBRATIONS.key(subject, muscle), subject, version)


def list_active_calibrations(db: Session, subject: Subject) -> list[LambdaCalibration]:
    """The active calibration of each of ``subject``'s calibrated muscles, by muscle name."""
    return list_active_versions(db, CALIBRATIONS, subject, LambdaCalibration.muscle)


# --- model identifications, one version line per subject -----------------------------------------


def create_identification_version(
    db: Session,
    *,
    subject: Subject,
    parameters: dict[str, Any],
    fit_metrics: dict[str, Any],
    provenance: dict[str, Any],
    actor: User,
    active: bool = True,
) -> ModelIdentification:
    """Save a new identified parameter set of ``subject`` and make it the active one (unless
    ``active`` is False: then a clinician activates it later)."""
    content = {"parameters": parameters, "fit_metrics": fit_metrics, "provenance": provenance}
    return create_version(
        db, IDENTIFICATIONS, IDENTIFICATIONS.key(subject), subject, actor, content, active=active
    )


def set_active_identification(
    db: Session, identification: ModelIdentification, actor: User
) -> None:
    """Make an existing identification version the active one again."""
    set_active_version(db, IDENTIFICATIONS, identification, actor)


def get_active_identification(db: Session, subject: Subject) -> ModelIdentification | None:
    """The active model identification of ``subject``, or None."""
    return get_active_version(db, IDENTIFICATIONS, IDENTIFICATIONS.key(subject))


def list_identification_versions(db: Session, subject: Subject) -> list[ModelIdentification]:
    """Every model identification of ``subject``, oldest first."""
    return list_versions(db, IDENTIFICATIONS, IDENTIFICATIONS.key(subject))


def get_identification_version(db: Session, subject: Subject, version: int) -> ModelIdentification:
    """Version ``version`` of ``subject``'s model identification."""
    return get_version(db, IDENTIFICATIONS, IDENTIFICATIONS.key(subject), subject, version)


# --- stimulation set-ups and channel limits ------------------------------------------------------


@dataclass(frozen=True, slots=True)
class ChannelSetup:
    """Which muscle a stimulator channel of a set-up stimulates, and the clinician's limits."""

    channel: int
    muscle: str
    limits: ChannelLimits

    def __post_init__(self) -> None:
        if self.channel < 1:
            raise ParameterError(
                "channel", f"must be >= 1 (channels are numbered from 1), got {self.channel}"
            )
        _check_muscle(self.muscle)

    def as_record(self) -> dict[str, Any]:
        """The channel, muscle and every limit in one flat mapping (as the audit log keeps it)."""
        return {"channel": self.channel, "muscle": self.muscle, **asdict(self.limits)}


def create_setup_version(
    db: Session,
    *,
    subject: Subject,
    channel_limits: Sequence[ChannelSetup],
    actor: User,
    notes: str = "",
    range_of_motion_rad: tuple[float, float] | None = None,
) -> StimulationSetup:
    """Save a new set-up (channels and their limits, optionally the clinician's range of motion
    (angle_min_rad, angle_max_rad)) of ``subject`` and make it active."""
    angle_min, angle_max = (None, None) if range_of_motion_rad is None else range_of_motion_rad
    if range_of_motion_rad is not None:
        angle_min, angle_max = check_range_of_motion(*range_of_motion_rad)
    if not channel_limits:
        raise ParameterError("channel_limits", "a set-up needs at least one channel")
    channels = [limits.channel for limits in channel_limits]
    if len(set(channels)) != len(channels):
        raise ParameterError("channel_limits", f"each channel at most once, got {channels}")
    rows = [
        StimulationChannelLimit(channel=each.channel, muscle=each.muscle, limits=each.limits)
        for each in channel_limits
    ]
    return create_version(
        db,
        SETUPS,
        SETUPS.key(subject),
        subject,
        actor,
        {
            "notes": notes,
            "channel_limits": rows,
            "angle_min_rad": angle_min,
            "angle_max_rad": angle_max,
        },
        audited={
            "channel_limits": [limits.as_record() for limits in channel_limits],
            "angle_min_rad": angle_min,
            "angle_max_rad": angle_max,
        },
    )


def get_active_setup(db: Session, subject: Subject) -> StimulationSetup | None:
    """The active stimulation set-up of ``subject`` (with its channel limits), or None."""
    return get_active_version(db, SETUPS, SETUPS.key(subject))


def set_active_setup(db: Session, setup: StimulationSetup, actor: User) -> None:
    """Make an existing set-up version (and so its channel limits) the active one again."""
    set_active_version(db, SETUPS, setup, actor)


def list_setup_versions(db: Session, subject: Subject) -> list[StimulationSetup]:
    """Every stimulation set-up of ``subject``, oldest first."""
    return list_versions(db, SETUPS, SETUPS.key(subject))


def get_setup_version(db: Session, subject: Subject, version: int) -> StimulationSetup:
    """Version ``version`` of ``subject``'s stimulation set-up."""
    return get_version(db, SETUPS, SETUPS.key(subject), subject, version)


# --- reference profiles --------------------------------------------------------------------------


def create_reference_profile(
    db: Session,
    *,
    name: str,
    kind: str,
    parameters: dict[str, Any],
    actor: User,
    samples: Sequence[float] | None = None,
) -> ReferenceProfile:
    """Save a reference profile as the next version of ``name``."""
    version = _next_version(db, ReferenceProfile.version, ReferenceProfile.name == name)
    profile = ReferenceProfile(
        name=name,
        version=version,
        kind=kind,
        parameters=parameters,
        samples=None if samples is None else [float(sample) for sample in samples],
        created_by_id=actor.id,
    )
    db.add(profile)
    _flush_version(db, f"reference profile {name!r} v{version}")
    append_audit(
        db,
        actor=actor,
        action="profile.create",
        target=f"profile:{name}",
        after={**_version_ref(profile), "kind": kind, "parameters": audited_document(parameters)},
    )
    return profile


def list_reference_profiles(db: Session) -> list[ReferenceProfile]:
    """Every version of every reference profile, by name then version."""
    return list(
        db.scalars(
            select(ReferenceProfile).order_by(ReferenceProfile.name, ReferenceProfile.version)
        )
    )


def get_reference_profile(db: Session, name: str, version: int | None = None) -> ReferenceProfile:
    """Version ``version`` of the profile ``name``; its newest version when ``version`` is None."""
    query = select(ReferenceProfile).where(ReferenceProfile.name == name)
    if version is not None:
        query = query.where(ReferenceProfile.version == version)
    profile = db.scalar(query.order_by(ReferenceProfile.version.desc()).limit(1))
    if profile is None:
        which = "" if version is None else f" v{version}"
        raise NotFoundError(f"no reference profile {name!r}{which}")
    return profile


# --- sessions and events -------------------------------------------------------------------------


def create_session(
    db: Session,
    *,
    subject: Subject,
    clinician: User,
    station_id: str,
    protocol: dict[str, Any],
    parameter_snapshot: dict[str, Any],
) -> StimulationSession:
    """Open a session in state ``created`` with its protocol and full parameter snapshot."""
    stim_session = StimulationSession(
        subject_id=subject.id,
        clinician_id=clinician.id,
        station_id=station_id,
        protocol=protocol,
        state=SessionState.CREATED,
        parameter_snapshot=parameter_snapshot,
    )
    db.add(stim_session)
    db.flush()
    append_audit(
        db,
        actor=clinician,
        action="session.create",
        target=f"session:{stim_session.id}",
        after={"subject": subject.code, "protocol": audited_document(protocol)},
        station_id=station_id,
    )
    return stim_session


def transition_session(
    db: Session,
    stim_session: StimulationSession,
    new_state: SessionState,
    *,
    actor: User | None,
    end_reason: str | None = None,
    now: datetime | None = None,
) -> None:
    """Move ``stim_session`` to ``new_state``, stamp the time and audit it."""
    old_state = stim_session.state
    if new_state not in SESSION_TRANSITIONS.get(old_state, frozenset()):
        raise InvalidSessionTransitionError(
            f"session {stim_session.id} cannot go from {old_state.value} to {new_state.value}"
        )
    now = now or utcnow()
    stim_session.state = new_state
    if new_state is SessionState.ARMED:
        stim_session.armed_at = now
    elif new_state is SessionState.RUNNING and stim_session.started_at is None:
        stim_session.started_at = now
    elif new_state in TERMINAL_SESSION_STATES:
        stim_session.ended_at = now
        stim_session.end_reason = end_reason
    db.flush()
    append_audit(
        db,
        actor=actor,
        action=f"session.{new_state.value}",
        target=f"session:{stim_session.id}",
        before={"state": old_state.value},
        after={"state": new_state.value, "end_reason": end_reason},
        station_id=stim_session.station_id,
        at=now,
    )


def interrupt_open_sessions(
    db: Session, station_id: str, *, now: datetime | None = None
) -> list[StimulationSession]:
    """Mark the sessions this station left open (crash, power cut) as ``interrupted``, each
    with a :data:`SESSION_INTERRUPTED` event naming the last tick its recording holds.

    Call once at start-up, before the runtime accepts a new session.
    """
    open_sessions = list(
        db.scalars(
            select(StimulationSession)
            .where(
                StimulationSession.station_id == station_id,
                StimulationSession.state.not_in(TERMINAL_SESSION_STATES),
            )
            .order_by(StimulationSession.id)
            .with_for_update()
        )
    )
    for stim_session in open_sessions:
        transition_session(
            db,
            stim_session,
            SessionState.INTERRUPTED,
            actor=None,
            end_reason="station restarted while the session was open",
            now=now,
        )
        _add_interrupted_event(db, stim_session.id)
    return open_sessions


def _add_interrupted_event(db: Session, session_id: int) -> None:
    """The event of an interrupted session, at the time of its last recorded tick."""
    last = last_recording_chunk(db, session_id)
    if last is None:
        add_event(
            db,
            session_id=session_id,
            t_s=0.0,
            kind=SESSION_INTERRUPTED,
            message="The station stopped while the session was open; nothing was recorded.",
            data={"last_tick": None, "last_t_s": None},
        )
        return
    last_tick = last.first_tick + last.tick_count - 1
    values = decode_payload(last.payload, last.tick_count, len(last.column_names))
    last_t_s = float(values[-1, last.column_names.index("t")]) if "t" in last.column_names else None
    if last_t_s is not None and not math.isfinite(last_t_s):
        last_t_s = None  # a lost tick (NaN row)
    at = "" if last_t_s is None else f" (t = {last_t_s:.3f} s)"
    add_event(
        db,
        session_id=session_id,
        t_s=0.0 if last_t_s is None else last_t_s,
        kind=SESSION_INTERRUPTED,
        message=(
            f"The station stopped while the session was open; the recording ends at tick "
            f"{last_tick}{at}. Found and closed when the station restarted."
        ),
        data={"last_tick": last_tick, "last_t_s": last_t_s},
    )


def add_event(
    db: Session,
    *,
    session_id: int,
    t_s: float,
    kind: str,
    message: str = "",
    data: dict[str, Any] | None = None,
    occurred_at: datetime | None = None,
) -> Event:
    """Record that ``kind`` happened at session time ``t_s`` (UTC wall time ``occurred_at``)."""
    event = Event(
        session_id=session_id,
        t_s=t_s,
        kind=kind,
        message=message,
        data=data,
        occurred_at=occurred_at,
    )
    db.add(event)
    db.flush()
    return event


# --- helpers -------------------------------------------------------------------------------------


def _check_muscle(muscle: str) -> None:
    if not muscle or len(muscle) > MUSCLE_LENGTH:
        raise ParameterError("muscle", f"a muscle name of 1-{MUSCLE_LENGTH} characters")


def _next_version(db: Session, version_column: Any, *where: Any) -> int:
    """One more than the newest version of the line selected by ``where`` (1 for the first)."""
    newest = db.scalar(select(func.max(version_column)).where(*where))
    return 1 if newest is None else newest + 1


VersionedRow = LambdaCalibration | ModelIdentification | StimulationSetup | ReferenceProfile


def _version_ref(row: VersionedRow) -> dict[str, int]:
    return {"id": row.id, "version": row.version}


def _move_pointer(
    db: Session,
    pointer_type: type[ActivePointer],
    key: dict[str, Any],
    target_field: str,
    target: VersionedRow,
    actor: User,
    what: str,
) -> dict[str, int] | None:
    """Point the ``pointer_type`` row identified by ``key`` at ``target`` (creating the row the
    first time) and return a reference to the version it pointed at before; ``what`` names the
    pointer in a conflict message."""
    pointer = db.scalar(
        select(pointer_type).filter_by(**key).with_for_update()  # serialise on PostgreSQL
    )
    before = None
    if pointer is None:
        pointer = pointer_type(**key)
        db.add(pointer)
    else:
        # get_one(type(target), …) is a row of target's own type, which mypy widens to Base.
        before = _version_ref(db.get_one(type(target), getattr(pointer, target_field)))  # type: ignore[arg-type]
    setattr(pointer, target_field, target.id)
    pointer.updated_by_id = actor.id
    pointer.updated_at = utcnow()
    _flush_version(db, what)
    return before


def _is_unique_violation(error: IntegrityError) -> bool:
    # PostgreSQL reports SQLSTATE 23505; SQLite only says so in the message.
    sqlstate = getattr(error.orig, "sqlstate", None)
    if sqlstate is not None:
        return sqlstate == "23505"
    return "UNIQUE constraint failed" in str(error.orig)


def _flush_version(db: Session, what: str) -> None:
    """Flush; a unique violation here means a concurrent writer saved the same version."""
    try:
        db.flush()
    except IntegrityError as error:
        if _is_unique_violation(error):
            raise VersionConflictError(
                f"{what} was saved concurrently by another user or station; reload and retry"
            ) from error
        raise


def _flush_unique(db: Session, message: str) -> None:
    try:
        db.flush()
    except IntegrityError as error:
        if _is_unique_violation(error):
            raise AlreadyExistsError(message) from error
        raise
