"""Request and response bodies of the REST API (pydantic v2).

Every request model forbids unknown fields and non-finite numbers, so a misspelt or invented
field is a 422 that names it, never silently dropped, and is strict about types: a number is a
JSON number (an integer where a float is due too), never ``"25"`` or ``true``. Response models
read the ORM rows directly (``from_attributes``).
"""

from __future__ import annotations

from dataclasses import fields
from datetime import datetime
from typing import Annotated, Any, Literal

from pydantic import (
    AfterValidator,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    SecretStr,
    Strict,
    ValidationInfo,
    create_model,
    field_validator,
)

from control_core.errors import ParameterError
from control_core.plausible_ranges import (
    LAMBDA_FEATURE_MAX,
    MAX_JOINT_ANGLE_RAD,
    MAX_LAMBDA_GAIN,
)
from control_core.recruitment import RecruitmentShape
from server.db.models import MUSCLE_LENGTH, USERNAME_LENGTH, ReferenceProfile, SessionState
from server.db.repository import SUBJECT_CODE_PATTERN, SUBJECT_CODE_RULE, ChannelSetup
from server.password_lengths import MAX_PASSWORD_LENGTH, MIN_PASSWORD_LENGTH
from server.protocol_schemas import ProfileName, ProtocolBody
from server.safety.limits import CHANNEL_LIMIT_NAMES, UNIT, ChannelLimits
from server.security import Role
from server.services import profiles, users
from server.services.sessions import MAX_HEARTBEAT_TIMEOUT_S, MIN_HEARTBEAT_TIMEOUT_S
from server.services.validation import storable_json, storable_text

# PostgreSQL INTEGER: the largest version number or id a row can hold.
MAX_INT32 = 2**31 - 1
MAX_NOTES_LENGTH = 10_000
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


def _decimal_digits(value: object) -> object:
    """A path parameter's integer as plain decimal digits: ``"7"``, not ``"7.0"``, ``"+7"``,
    ``" 7"`` or ``"1_0"``, which pydantic's parsing of text would also read as a number."""
    if isinstance(value, str) and not (value.isascii() and value.isdigit()):
        raise ValueError("must be an integer written in decimal digits, e.g. 7")
    return value


# An integer that may come from a URL path as text: decimal digits only (in a body, a JSON number).
DecimalInteger = Annotated[int, BeforeValidator(_decimal_digits)]
Version = Annotated[DecimalInteger, Field(ge=1, le=MAX_INT32)]


# A field whose JSON form is a string of another type (an enum's value, a datetime) opts out of
# the request models' strict mode, which would want an instance of that type.
FromJsonString = Strict(False)


class RequestModel(BaseModel):
    """Base of every request body: unknown fields, NaN/Infinity and a value of the wrong JSON
    type (``"25"`` or ``true`` for a number, ``1`` for a boolean) are errors."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True)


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
    role: Annotated[Role, FromJsonString]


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
LARGEST_LIMIT = {"mA": MAX_CURRENT_MA, "us": MAX_PULSE_WIDTH_US, "nC": MAX_CHARGE_NC}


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
            Annotated[float, Field(gt=0.0, le=LARGEST_LIMIT[limit.metadata[UNIT]])],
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
    """A new set-up version; it becomes the active one.

    ``angle_min_rad`` and ``angle_max_rad`` (both or neither): the clinician's range of motion
    around the rest angle 0. A session's safe range is the model's intersected with it: a
    model can narrow the clinician's range, never widen it (docs/physiological-bounds.md).
    """

    channel_limits: list[ChannelLimitsIn] = Field(
        min_length=1,
        max_length=MAX_CHANNEL,
        description="The stimulated channels and their limits, each channel at most once.",
    )
    notes: Notes = ""
    angle_min_rad: Annotated[float, Field(ge=-MAX_JOINT_ANGLE_RAD, lt=0.0)] | None = None
    angle_max_rad: Annotated[float, Field(gt=0.0, le=MAX_JOINT_ANGLE_RAD)] | None = None

    def range_of_motion_rad(self) -> tuple[float, float] | None:
        """(angle_min_rad, angle_max_rad), None if neither is set; one alone is an error."""
        if self.angle_min_rad is None and self.angle_max_rad is None:
            return None
        if self.angle_min_rad is None:
            raise ParameterError("angle_min_rad", "needed with angle_max_rad (both or neither)")
        if self.angle_max_rad is None:
            raise ParameterError("angle_max_rad", "needed with angle_min_rad (both or neither)")
        return (self.angle_min_rad, self.angle_max_rad)


class SetupRead(ResponseModel):
    version: int
    notes: str
    channel_limits: list[ChannelLimitsRead]
    angle_min_rad: float | None
    angle_max_rad: float | None
    created_by_id: int
    created_at: datetime


class SetupVersions(ResponseModel):
    active_version: int | None
    versions: list[SetupRead]


# --- λ-calibrations ------------------------------------------------------------------------------


# The plausible ranges of control_core.plausible_ranges (docs/physiological-bounds.md); the
# service checks the rules between fields (threshold < saturation, the λ-loop's stability).
LambdaLevel = Annotated[float, Field(ge=0.0, le=LAMBDA_FEATURE_MAX)]
Intensity = Annotated[float, Field(ge=0.0, le=1.0)]


class RecruitmentCurveIn(RequestModel):
    """rc(v) in normalised units (``control_core.recruitment.RecruitmentCurve``):
    0 ≤ threshold < saturation ≤ 1."""

    shape: Annotated[RecruitmentShape, FromJsonString]
    threshold: Intensity
    saturation: Intensity
    lambda_max: Annotated[float, Field(gt=0.0, le=LAMBDA_FEATURE_MAX)] = 1.0


class LambdaControllerIn(RequestModel):
    """The λ-controller of the muscle (``control_core.lambda_control.LambdaControllerParams``);
    with a curve, gain · max rc′ < 2 keeps the λ-loop's pole inside the unit circle."""

    gain: Annotated[float, Field(gt=0.0, le=MAX_LAMBDA_GAIN)]
    v_min: Annotated[float, Field(ge=0.0, lt=1.0)]
    v_max: Annotated[float, Field(gt=0.0, le=1.0)]


class CalibrationValues(RequestModel):
    """What the runtime needs of a calibration: the levels that normalise λ̂
    (0 ≤ lambda_base < lambda_max), optionally the baseline noise (at most a fifth of that
    range), the recruitment curve and the controller designed on it (docs/control-core.md)."""

    lambda_base: LambdaLevel
    lambda_max: LambdaLevel
    noise_std: Annotated[float, Field(ge=0.0, le=LAMBDA_FEATURE_MAX)] | None = None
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
    """A Table-I parameter set with its fit, checked by ``control_core.plausible_ranges``:
    Ta equal to the station's period (0.036 s), Km_J, Rm_J, ks1_J, ks2_J within a decade of the
    paper's Table I, 0.1 ≤ theta_max1 ≤ π, −π ≤ theta_max2 ≤ −0.1 rad, a and b1, b2 from
    physiological time constants, Rm_J > Ta·Km_J, and a safe range (]theta_max2, theta_max1[
    shrunk by 10 %) containing the rest angle 0 (docs/physiological-bounds.md). A refusal is
    a 422 naming ``parameters.<field>`` and the allowed range.
    """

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

    ``definition`` is a reference shape in the protocol's vocabulary (angles in rad) or a CSV
    upload. With ``subject_code`` the angles are checked against that subject's safe range
    (of the given ``identification_version`` or the active one), as a session's phases are.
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
    """A saved profile: the shape of each of its signals (``theta_ref``, or ``Td`` and
    ``Tcc_d``) in the protocol's vocabulary, as a phase naming it will play it."""

    parameters: dict[str, Any]
    signals: dict[str, dict[str, Any]]

    @classmethod
    def of(cls, profile: ReferenceProfile) -> ReferenceProfileRead:
        """The response for ``profile``."""
        return cls(
            name=profile.name,
            version=profile.version,
            kind=profile.kind,
            created_by_id=profile.created_by_id,
            created_at=profile.created_at,
            parameters=profile.parameters,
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

    status: Literal["ok", "degraded", "starting"]
    database: DatabaseHealthRead
    version: str
    station_id: str
    problems: list[str]
    devices: dict[str, Any] | None
    runtime_timing: dict[str, float] | None


# --- sessions ------------------------------------------------------------------------------------


class SessionCreate(RequestModel):
    """A new session of a subject on this station with its protocol (``{"phases": [...]}``,
    see ``ProtocolBody``), checked against the subject's safe range before it is saved.

    ``heartbeat_timeout_s`` (null or absent: off): while armed, a heartbeat
    (``POST /sessions/{id}/heartbeat``) must arrive at least this often, else stimulation
    latches off (fault ``heartbeat_lost``). Strict: a number, never a boolean or a string.
    """

    subject_code: SubjectCode
    protocol: ProtocolBody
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
    t_s: float = Field(
        description="session time [s]: since the session's runtime started (its first arming)"
    )
    occurred_at: datetime | None = Field(
        description="UTC wall time it happened (session start + t_s); null if not recorded"
    )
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
