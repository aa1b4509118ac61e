"""Request and response bodies of the REST API (pydantic v2).

Every request model forbids unknown fields and non-finite numbers, so a misspelt or invented
field is a 422 that names it, never silently dropped. Response models read the
ORM rows directly (``from_attributes``).
"""

from __future__ import annotations

from dataclasses import fields
from datetime import datetime
from typing import Annotated, Any, Literal

from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    SecretStr,
    ValidationInfo,
    create_model,
    field_validator,
)

from control_core.recruitment import RecruitmentShape
from server.db.models import MUSCLE_LENGTH, USERNAME_LENGTH, ReferenceProfile, SessionState
from server.db.repository import SUBJECT_CODE_PATTERN, SUBJECT_CODE_RULE, ChannelSetup
from server.password_lengths import MAX_PASSWORD_LENGTH, MIN_PASSWORD_LENGTH
from server.safety.limits import CHANNEL_LIMIT_NAMES, UNIT, ChannelLimits
from server.security import Role
from server.services import profiles, users
from server.services.sessions import MAX_HEARTBEAT_TIMEOUT_S, MIN_HEARTBEAT_TIMEOUT_S
from server.services.validation import storable_json, storable_text

# PostgreSQL INTEGER: the largest version number or id a row can hold.
MAX_INT32 = 2**31 - 1
MAX_NOTES_LENGTH = 10_000
PROFILE_NAME_LENGTH = 128
# Stimulator channels are numbered from 1, as on the devices; no supported device has more than 16.
MAX_CHANNEL = 16
# Upper bounds of the stimulators the station may drive (RehaMove3: 150 mA, 4 ms pulses).
# The device guard applies each device's own, tighter limits.
MAX_CURRENT_MA = 150.0
MAX_PULSE_WIDTH_US = 4000.0
MAX_CHARGE_NC = MAX_CURRENT_MA * MAX_PULSE_WIDTH_US  # mA · µs = nC

Text = Annotated[str, AfterValidator(storable_text)]
Notes = Annotated[Text, Field(max_length=MAX_NOTES_LENGTH)]
JsonDocument = Annotated[dict[str, Any], AfterValidator(storable_json)]
MuscleName = Annotated[
    str, Field(pattern=rf"^[A-Za-z0-9][A-Za-z0-9 ._-]{{0,{MUSCLE_LENGTH - 1}}}$")
]
SubjectCode = Annotated[
    str, Field(pattern=f"^{SUBJECT_CODE_PATTERN}$", description=SUBJECT_CODE_RULE.capitalize())
]
Username = Annotated[
    str,
    Field(
        min_length=1,
        max_length=USERNAME_LENGTH,
        pattern=f"^{users.USERNAME_PATTERN.pattern}$",
        description=f"A login name: {users.USERNAME_RULE}.",
    ),
]
NewPassword = Annotated[
    SecretStr,
    Field(
        min_length=MIN_PASSWORD_LENGTH,
        max_length=MAX_PASSWORD_LENGTH,
        description=f"The password policy: {users.PASSWORD_POLICY}.",
    ),
]
ProfileName = Annotated[
    str,
    Field(pattern=rf"^[A-Za-z0-9][A-Za-z0-9 ._-]{{0,{PROFILE_NAME_LENGTH - 1}}}$"),
]
Version = Annotated[int, Field(ge=1, le=MAX_INT32)]


class RequestModel(BaseModel):
    """Base of every request body: unknown fields and NaN/Infinity are errors."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class ResponseModel(BaseModel):
    """Base of every response body: built from ORM rows or service dataclasses."""

    model_config = ConfigDict(from_attributes=True)


# --- auth and users ------------------------------------------------------------------------------


class Token(ResponseModel):
    """An OAuth2 bearer token (RFC 6750)."""

    access_token: str
    token_type: Literal["bearer"] = "bearer"


class UserCreate(RequestModel):
    """A new account (``server.services.users`` checks the same credential policy for the CLI)."""

    username: Username
    password: NewPassword
    role: Role


class UserRead(ResponseModel):
    username: str
    role: Role
    is_active: bool
    created_at: datetime


# --- subjects ------------------------------------------------------------------------------------


class SubjectCreate(RequestModel):
    """A subject under a pseudonymous code (checked by the repository: never a name)."""

    code: SubjectCode
    notes: Notes = ""


class SubjectRead(ResponseModel):
    code: str
    notes: str
    created_at: datetime


# --- stimulation set-ups -------------------------------------------------------------------------


# The largest limit a request may set, by unit: those of the stimulators the station may drive.
_LARGEST_LIMIT = {"mA": MAX_CURRENT_MA, "us": MAX_PULSE_WIDTH_US, "nC": MAX_CHARGE_NC}


class _ChannelIn(RequestModel):
    channel: Annotated[int, Field(ge=1, le=MAX_CHANNEL)]
    muscle: MuscleName

    def channel_setup(self) -> ChannelSetup:
        """The channel, its muscle and its limits, as the repository saves them."""
        return ChannelSetup(
            channel=self.channel, muscle=self.muscle, limits=ChannelLimits.of(self.model_dump())
        )


class _ChannelRead(ResponseModel):
    channel: int
    muscle: str


# One field per ChannelLimits field, under its name: the API, the guard and the database share
# one vocabulary.
# pydantic types create_model's result as a value, not a class usable in annotations.
ChannelLimitsIn = create_model(  # type: ignore[call-overload]
    "ChannelLimitsIn",
    __base__=_ChannelIn,
    __module__=__name__,
    __doc__="""The clinician's limits for one channel, enforced by the stimulation guard: the charge
    per stimulation period (every pulse of a doublet or triplet counted), the rest per pulse.""",
    **{
        limit.name: (
            Annotated[float, Field(gt=0.0, le=_LARGEST_LIMIT[limit.metadata[UNIT]])],
            ...,
        )
        for limit in fields(ChannelLimits)
    },
)
ChannelLimitsRead = create_model(  # type: ignore[call-overload]
    "ChannelLimitsRead",
    __base__=_ChannelRead,
    __module__=__name__,
    **dict.fromkeys(CHANNEL_LIMIT_NAMES, (float, ...)),
)


class SetupCreate(RequestModel):
    """A new set-up version; it becomes the active one."""

    channel_limits: list[ChannelLimitsIn] = Field(
        min_length=1,
        max_length=MAX_CHANNEL,
        description="The stimulated channels and their limits, each channel at most once.",
    )
    notes: Notes = ""


class SetupRead(ResponseModel):
    version: int
    notes: str
    channel_limits: list[ChannelLimitsRead]
    created_by_id: int
    created_at: datetime


class SetupVersions(ResponseModel):
    active_version: int | None
    versions: list[SetupRead]


# --- λ-calibrations ------------------------------------------------------------------------------


class RecruitmentCurveIn(RequestModel):
    """rc(v) in normalised units (``control_core.recruitment.RecruitmentCurve``)."""

    shape: RecruitmentShape
    threshold: float
    saturation: float
    lambda_max: Annotated[float, Field(gt=0.0)] = 1.0


class LambdaControllerIn(RequestModel):
    """The λ-controller of the muscle (``control_core.lambda_control.LambdaControllerParams``)."""

    gain: Annotated[float, Field(gt=0.0)]
    v_min: Annotated[float, Field(ge=0.0, lt=1.0)]
    v_max: Annotated[float, Field(gt=0.0, le=1.0)]


class CalibrationValues(RequestModel):
    """What the runtime needs of a calibration: the levels that normalise λ̂, optionally the
    recruitment curve and the controller designed on it (docs/control-core.md)."""

    lambda_base: float
    lambda_max: float
    noise_std: Annotated[float, Field(ge=0.0)] | None = None
    curve: RecruitmentCurveIn | None = None
    controller: LambdaControllerIn | None = None


class CalibrationCreate(RequestModel):
    """A new calibration version of one muscle; it becomes that muscle's active one."""

    muscle: MuscleName
    values: CalibrationValues
    quality: Annotated[float, Field(ge=0.0, le=1.0)] | None = None
    raw_data: JsonDocument | None = None


class CalibrationRead(ResponseModel):
    muscle: str
    version: int
    values: dict[str, Any]
    quality: float | None
    raw_data: dict[str, Any] | None
    created_by_id: int
    created_at: datetime


class CalibrationVersions(ResponseModel):
    active_version: int | None
    versions: list[CalibrationRead]


# --- model identifications ----------------------------------------------------------------------


class Provenance(RequestModel):
    """Where an identification came from."""

    method: Annotated[Text, Field(min_length=1, max_length=128)]
    source_session_ids: list[Annotated[int, Field(ge=1, le=MAX_INT32)]] = []
    software_version: Annotated[Text, Field(max_length=64)] = ""
    notes: Notes = ""


class IdentificationCreate(RequestModel):
    """A Table-I parameter set (checked by ``control_core.parameters``) with its fit."""

    parameters: JsonDocument
    fit_metrics: dict[Annotated[Text, Field(min_length=1, max_length=64)], float] = {}
    provenance: Provenance


class IdentificationRead(ResponseModel):
    version: int
    parameters: dict[str, float]
    fit_metrics: dict[str, float]
    provenance: dict[str, Any]
    created_by_id: int
    created_at: datetime


class IdentificationVersions(ResponseModel):
    active_version: int | None
    versions: list[IdentificationRead]


# --- reference profiles --------------------------------------------------------------------------


class ReferenceProfileCreate(RequestModel):
    """A new version of the profile ``name``.

    With ``subject_code`` the angles are checked against that subject's model (the given
    ``identification_version`` or the active one) and sampled at its Ta.
    """

    name: ProfileName
    definition: profiles.ProfileDefinition
    subject_code: SubjectCode | None = None
    identification_version: Version | None = None

    @field_validator("identification_version")
    @classmethod
    def _version_needs_subject(cls, version: int | None, info: ValidationInfo) -> int | None:
        # A field validator (not a model validator), so that the error points at this field.
        if version is not None and info.data.get("subject_code") is None:
            raise ValueError("needs subject_code: the version of whose identification?")
        return version


class ReferenceProfileSummary(ResponseModel):
    name: str
    version: int
    kind: str
    created_by_id: int
    created_at: datetime


class ReferenceProfileRead(ReferenceProfileSummary):
    """A saved profile with its samples: signal k is at t0_s + k · Ta_s."""

    parameters: dict[str, Any]
    Ta_s: float
    t0_s: float
    signals: dict[str, list[float]]

    @classmethod
    def of(cls, profile: ReferenceProfile) -> ReferenceProfileRead:
        """The response for ``profile``."""
        parameters = {k: v for k, v in profile.parameters.items() if k != "samples"}
        return cls(
            name=profile.name,
            version=profile.version,
            kind=profile.kind,
            created_by_id=profile.created_by_id,
            created_at=profile.created_at,
            parameters=parameters,
            Ta_s=parameters["Ta_s"],
            t0_s=parameters["t0_s"],
            signals=profiles.profile_signals(profile),
        )


# --- audit and health ----------------------------------------------------------------------------


class AuditEntryRead(ResponseModel):
    id: int
    at: datetime
    actor: str
    station_id: str | None
    action: str
    target: str
    before: dict[str, Any] | None
    after: dict[str, Any] | None


class DatabaseHealthRead(ResponseModel):
    reachable: bool
    backend: str


class HealthRead(ResponseModel):
    """``devices`` and ``runtime_timing`` stay null until a control runtime is attached."""

    status: Literal["ok", "degraded"]
    database: DatabaseHealthRead
    version: str
    station_id: str
    problems: list[str]
    devices: dict[str, Any] | None
    runtime_timing: dict[str, float] | None


# --- sessions ------------------------------------------------------------------------------------


class SessionCreate(RequestModel):
    """A new session of a subject on this station with its protocol (``control_core.protocol``:
    ``{"phases": [...]}``), checked against the subject's model before it is saved.

    ``heartbeat_timeout_s`` (null or absent: off): while armed, a heartbeat
    (``POST /sessions/{id}/heartbeat``) must arrive at least this often, else stimulation
    latches off (fault ``heartbeat_lost``). Strict: a number, never a boolean or a string.
    """

    subject_code: SubjectCode
    protocol: JsonDocument
    heartbeat_timeout_s: (
        Annotated[float, Field(ge=MIN_HEARTBEAT_TIMEOUT_S, le=MAX_HEARTBEAT_TIMEOUT_S, strict=True)]
        | None
    ) = None


class SessionRead(ResponseModel):
    """A session; ``parameter_snapshot`` is everything its runtime is built from."""

    id: int
    subject_code: str
    clinician: str
    station_id: str
    state: SessionState
    end_reason: str | None
    protocol: dict[str, Any]
    parameter_snapshot: dict[str, Any]
    created_at: datetime
    armed_at: datetime | None
    started_at: datetime | None
    ended_at: datetime | None


class HeartbeatRead(ResponseModel):
    """An accepted heartbeat: the session is armed or running; its timeout restarted."""

    session_id: int
    state: SessionState
    heartbeat_timeout_s: float | None


class EmergencyStopRead(ResponseModel):
    """An emergency stop (never refused): stimulation is latched off on the station.

    ``session_id``: the session that was running and now ends aborted (null: none was);
    ``state``: the station's stimulation state after the stop; ``detail`` says what happened,
    e.g. that no running session had the id the request named.
    """

    stopped: bool
    station_id: str
    session_id: int | None
    state: str
    detail: str


class AnnotationCreate(RequestModel):
    """A note for the session's event log, with optional structured data."""

    note: Annotated[Text, Field(min_length=1, max_length=MAX_NOTES_LENGTH)]
    data: JsonDocument | None = None


class EventRead(ResponseModel):
    """One entry of a session's event log (supervisor, recorder and users' notes)."""

    id: int
    t_s: float
    kind: str
    message: str
    data: dict[str, Any] | None
    created_at: datetime


class LiveStatisticsRead(ResponseModel):
    """The running (or last run) session's runtime: ticks, loop timing, recorder, supervisor."""

    session_id: int
    state: SessionState
    ticks: int
    timing: dict[str, float]
    recorder: dict[str, Any]
    recording_problem: str | None
    supervisor: str
    faults: list[str]
    phase: str | None
    latest: dict[str, float | None] | None
