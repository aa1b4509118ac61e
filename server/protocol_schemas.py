"""The JSON form of a protocol and of its references: one definition for the API and the CLI.

A session's ``protocol`` (``POST /api/v1/sessions``), a ``--protocol`` file of
``fes-station simulate session`` and a stored reference profile (``/reference-profiles``) are
parsed by these pydantic models, so OpenAPI shows every phase and shape with its units, ranges,
defaults and examples. :func:`build_protocol` turns a parsed protocol into the dataclasses of
``control_core.protocol`` that the runtime plays, checking what depends on the subject: the
sample period Ta and the safe angle range (the supervisor's ``angle_range_rad``, derived for
the subject's model by ``server.safety.supervisor``).

Nothing here samples a reference over time: the shapes are evaluated per tick by
``control_core.references``, and every range check uses a shape's closed-form bounds (steps:
its levels; sine: offset ± amplitude; samples: the samples). Every duration, count and rate has
a maximum (the ``MAX_*`` constants, stated in the schema), so the largest accepted protocol is
small in memory however long it lasts.

One vocabulary of reference shapes, discriminated by ``shape``. The value fields carry the
signal's unit in their name where it has one: an angle reference (θ_ref, a stored profile) is in
rad (``levels_rad``, ``amplitude_rad``, ...); a torque reference (Td, Tcc_d, torques per unit of
inertia J in rad/s²) uses the same shapes with plain names (``levels``, ``amplitude``, ...).
Wherever a reference is taken, a plain number is a constant and ``{"profile": name,
"version": n}`` names a stored profile (resolved when a session is created: see
:func:`resolve_profiles`).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Annotated, Any, Literal, Union, get_args

from pydantic import (
    BaseModel,
    ConfigDict,
    Discriminator,
    Field,
    Tag,
    TypeAdapter,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)

from control_core import references
from control_core.errors import ParameterError
from control_core.identification.excitation import (
    GOOD_FIT_S,
    SEGMENTS,
    STOP_FRACTION,
    IdentificationExcitation,
)
from control_core.identification.quality import MIN_RECORD_S
from control_core.pipeline import PipelinePhase
from control_core.protocol import Protocol, ProtocolPhase
from control_core.signals import SAMPLE_PERIOD_S
from server.services.validation import error_location

MAX_PHASES = 100
MAX_PHASE_DURATION_S = 4 * 3600.0
"""The longest timed phase (4 h); so is every time within a shape."""
DEFAULT_PROCEDURE_TIMEOUT_S = 60.0
"""A calibration or tuning that has not finished after this long has failed (Klauer's range
calibration takes about 6 s per muscle, iterative tuning up to 6 x 5 s)."""
MAX_PROCEDURE_TIMEOUT_S = 600.0
MAX_LEVELS = 1000
MAX_SAMPLES = 50_000
"""Samples of one ``samples`` shape: 30 min at the station's Ta of 36 ms."""
MAX_PROTOCOL_POINTS = 200_000
"""Levels and samples of all the references of one protocol together."""
MAX_REPETITIONS = 1000
MAX_FREQUENCY_HZ = 0.5 / SAMPLE_PERIOD_S
"""The Nyquist frequency of the station's Ta (exclusive): a faster sine cannot be played."""
MAX_REFERENCE_VALUE = 100.0
"""|value| of any reference (rad, or rad/s² for torques): larger ones are typing errors. The
angles are further bound by the subject's safe range."""
PROFILE_NAME_LENGTH = 128

ProfileName = Annotated[
    str,
    Field(pattern=rf"^[A-Za-z0-9][A-Za-z0-9 ._-]{{0,{PROFILE_NAME_LENGTH - 1}}}$"),
]
Value = Annotated[float, Field(ge=-MAX_REFERENCE_VALUE, le=MAX_REFERENCE_VALUE)]
Seconds = Annotated[float, Field(ge=0.0, le=MAX_PHASE_DURATION_S)]
PositiveSeconds = Annotated[float, Field(gt=0.0, le=MAX_PHASE_DURATION_S)]

_VALUE_FIELDS = frozenset(
    {"value", "levels", "start", "end", "amplitude", "offset", "low", "high", "values"}
)
_UNIT_NOTE = " (rad for an angle reference, field name ending in _rad; rad/s² for Td, Tcc_d)"
SIGNAL_FIELDS = ("reference", "Td", "Tcc_d")
"""The fields of a phase that take a reference."""


_SHAPE_EXAMPLES: dict[str, dict[str, Any]] = {
    "constant": {"value": 0.05},
    "steps": {"levels": [0.0, 0.1, 0.0, -0.1], "step_duration_s": 4.0},
    "sine": {"amplitude": 0.1, "frequency_hz": 0.2, "offset": 0.05},
    "ramp": {"start": 0.0, "end": 0.15, "ramp_duration_s": 5.0, "start_s": 2.0},
    "trapezoid": {"low": 0.0, "high": 0.15, "rise_s": 1.0, "hold_s": 3.0, "fall_s": 1.0,
                  "rest_s": 2.0, "repetitions": 5},
    "samples": {"t_s": [0.0, 2.5, 4.0], "values": [0.0, 0.08, 0.02]},
}  # fmt: skip


def _in_rad(name: str) -> str:
    return f"{name}_rad" if name in _VALUE_FIELDS else name


def _example(shape: str, *, angle: bool) -> ConfigDict:
    """The schema's example of ``shape``, in the angle (``_rad``) or the torque names."""
    fields = _SHAPE_EXAMPLES[shape]
    if angle:
        fields = {_in_rad(name): value for name, value in fields.items()}
    return ConfigDict(json_schema_extra={"examples": [{"shape": shape, **fields}]})


class StrictModel(BaseModel):
    """Unknown fields, NaN/Infinity and strings or booleans for numbers are errors."""

    model_config = ConfigDict(
        extra="forbid", strict=True, allow_inf_nan=False, frozen=True, serialize_by_alias=True
    )


# --- reference shapes ----------------------------------------------------------------------------


class ShapeModel(StrictModel):
    """A reference shape; a torque reference in these names, an angle one with ``_rad``."""

    shape: str

    def to_shape(self) -> references.ReferenceShape:
        """The control_core shape the runtime evaluates per tick."""
        raise NotImplementedError

    @property
    def points(self) -> int:
        """Levels or samples held (counted against :data:`MAX_PROTOCOL_POINTS`)."""
        return 1


class ConstantShape(ShapeModel):
    """r(t) = value."""

    model_config = _example("constant", angle=False)

    shape: Literal["constant"]
    value: Value = Field(description="the value" + _UNIT_NOTE)

    def to_shape(self) -> references.ReferenceShape:
        return references.Constant(self.value)


class StepsShape(ShapeModel):
    """Each level held for ``step_duration_s`` in turn, the last one to the phase's end (the
    angle steps of the paper's Fig. 7)."""

    model_config = _example("steps", angle=False)

    shape: Literal["steps"]
    levels: list[Value] = Field(
        min_length=1, max_length=MAX_LEVELS, description="the levels in turn" + _UNIT_NOTE
    )
    step_duration_s: PositiveSeconds = Field(description="how long each level is held [s]")

    def to_shape(self) -> references.ReferenceShape:
        return references.Steps(tuple(self.levels), self.step_duration_s)

    @property
    def points(self) -> int:
        return len(self.levels)


class SineShape(ShapeModel):
    """r(t) = offset + amplitude · sin(2π f (t - start_s) + phase_rad) from ``start_s`` on;
    ``offset`` before."""

    model_config = _example("sine", angle=False)

    shape: Literal["sine"]
    amplitude: Annotated[float, Field(ge=0.0, le=MAX_REFERENCE_VALUE)] = Field(
        description="the amplitude" + _UNIT_NOTE
    )
    frequency_hz: Annotated[float, Field(gt=0.0, lt=MAX_FREQUENCY_HZ)] = Field(
        description="f [Hz], below the Nyquist frequency 1/(2 Ta)"
    )
    offset: Value = Field(0.0, description="the mean value" + _UNIT_NOTE)
    phase_rad: Annotated[float, Field(ge=-math.tau, le=math.tau)] = Field(
        0.0, description="the phase at start_s [rad]"
    )
    start_s: Seconds = Field(0.0, description="when the oscillation begins [s]")

    def to_shape(self) -> references.ReferenceShape:
        return references.Sine(
            self.amplitude, self.frequency_hz, self.offset, self.phase_rad, self.start_s
        )


class RampShape(ShapeModel):
    """``start`` until ``start_s``, linearly to ``end`` in ``ramp_duration_s``, then ``end``."""

    model_config = _example("ramp", angle=False)

    shape: Literal["ramp"]
    start: Value = Field(description="the value before and at start_s" + _UNIT_NOTE)
    end: Value = Field(description="the value after the ramp" + _UNIT_NOTE)
    ramp_duration_s: PositiveSeconds = Field(description="how long the ramp takes [s]")
    start_s: Seconds = Field(0.0, description="when the ramp begins [s]")

    def to_shape(self) -> references.ReferenceShape:
        return references.Ramp(self.start, self.end, self.ramp_duration_s, self.start_s)


class TrapezoidShape(ShapeModel):
    """From ``start_s`` on, ``repetitions`` times: rise from ``low`` to ``high`` in
    ``rise_s``, hold ``hold_s``, fall back in ``fall_s``, rest at ``low`` for ``rest_s``;
    ``low`` before and after."""

    model_config = _example("trapezoid", angle=False)

    shape: Literal["trapezoid"]
    low: Value = Field(description="the base value" + _UNIT_NOTE)
    high: Value = Field(description="the plateau" + _UNIT_NOTE)
    rise_s: Seconds = Field(description="rise time [s]")
    hold_s: Seconds = Field(description="plateau time [s]")
    fall_s: Seconds = Field(description="fall time [s]")
    rest_s: Seconds = Field(0.0, description="time at low before the next repetition [s]")
    repetitions: Annotated[int, Field(ge=1, le=MAX_REPETITIONS)] = 1
    start_s: Seconds = Field(0.0, description="when the first rise begins [s]")

    @model_validator(mode="after")
    def _has_a_period(self) -> TrapezoidShape:
        if self.rise_s + self.hold_s + self.fall_s + self.rest_s <= 0.0:
            raise ValueError("rise_s + hold_s + fall_s + rest_s must be > 0")
        return self

    def to_shape(self) -> references.ReferenceShape:
        return references.Trapezoid(
            self.low,
            self.high,
            self.rise_s,
            self.hold_s,
            self.fall_s,
            self.rest_s,
            self.repetitions,
            self.start_s,
        )


class SamplesShape(ShapeModel):
    """A table: each value held from its time until the next (zero-order hold), the last one to
    the phase's end; the times start at 0 and increase strictly."""

    model_config = _example("samples", angle=False)

    shape: Literal["samples"]
    t_s: list[Seconds] = Field(
        min_length=1, max_length=MAX_SAMPLES, description="sample times from 0 [s]"
    )
    values: list[Value] = Field(
        min_length=1, max_length=MAX_SAMPLES, description="one value per time" + _UNIT_NOTE
    )

    @field_validator("t_s")
    @classmethod
    def _increasing_from_zero(cls, times: list[float]) -> list[float]:
        if times[0] != 0.0 or any(b <= a for a, b in itertools.pairwise(times)):
            raise ValueError("must start at 0 and increase strictly")
        return times

    @field_validator("values")
    @classmethod
    def _one_per_time(cls, values: list[float], info: ValidationInfo) -> list[float]:
        times = info.data.get("t_s")
        if times is not None and len(times) != len(values):
            raise ValueError(f"needs one value per time ({len(times)})")
        return values

    def to_shape(self) -> references.ReferenceShape:
        return references.Samples(tuple(self.t_s), tuple(self.values))

    @property
    def points(self) -> int:
        return len(self.values)


class _InRad(ShapeModel):
    """The angle form of a shape: value fields in rad, named with ``_rad``."""

    model_config = ConfigDict(alias_generator=_in_rad)


class ConstantAngle(ConstantShape, _InRad):
    __doc__ = ConstantShape.__doc__
    model_config = _example("constant", angle=True)


class StepsAngle(StepsShape, _InRad):
    __doc__ = StepsShape.__doc__
    model_config = _example("steps", angle=True)


class SineAngle(SineShape, _InRad):
    __doc__ = SineShape.__doc__
    model_config = _example("sine", angle=True)


class RampAngle(RampShape, _InRad):
    __doc__ = RampShape.__doc__
    model_config = _example("ramp", angle=True)


class TrapezoidAngle(TrapezoidShape, _InRad):
    __doc__ = TrapezoidShape.__doc__
    model_config = _example("trapezoid", angle=True)


class SamplesAngle(SamplesShape, _InRad):
    __doc__ = SamplesShape.__doc__
    model_config = _example("samples", angle=True)


class StoredProfile(StrictModel):
    """A stored reference profile (``/reference-profiles``), by name; the given version or,
    without one, the newest when the session is created. The session's snapshot keeps the
    profile itself, so a later version does not change a created session."""

    profile: ProfileName
    version: Annotated[int, Field(ge=1, le=2**31 - 1)] | None = None


def _signal_tag(value: object) -> str | None:
    """Which alternative of a reference ``value`` is: a number, a stored profile or a shape."""
    if isinstance(value, Mapping):
        return "profile" if "profile" in value else value.get("shape")
    if isinstance(value, StoredProfile):
        return "profile"
    if isinstance(value, ShapeModel):
        return value.shape
    return "number"


_TORQUE_SHAPES = (ConstantShape, StepsShape, SineShape, RampShape, TrapezoidShape, SamplesShape)
_ANGLE_SHAPES = (ConstantAngle, StepsAngle, SineAngle, RampAngle, TrapezoidAngle, SamplesAngle)


def _reference_union(shapes: tuple[type[ShapeModel], ...], what: str) -> Any:
    """A reference: a number (a constant), one of ``shapes`` by its ``shape``, or a stored
    profile, told apart by :func:`_signal_tag`."""
    alternatives = [
        Annotated[Value, Tag("number")],
        *(
            Annotated[shape, Tag(get_args(shape.model_fields["shape"].annotation)[0])]
            for shape in shapes
        ),
        Annotated[StoredProfile, Tag("profile")],
    ]
    return Annotated[
        Union[tuple(alternatives)],  # noqa: UP007  # built at run time, no | to chain
        Discriminator(
            _signal_tag,
            custom_error_type="reference",
            custom_error_message=f"{what} is a number, a shape (constant, steps, sine, ramp, "
            'trapezoid, samples) or a stored profile {"profile": name, "version": n}',
        ),
    ]


if TYPE_CHECKING:
    AngleSignal = Any
    TorqueSignal = Any
else:
    AngleSignal = _reference_union(_ANGLE_SHAPES, "an angle reference [rad]")
    TorqueSignal = _reference_union(_TORQUE_SHAPES, "a torque reference [rad/s²]")
_SIGNAL_ADAPTERS: dict[str, TypeAdapter[Any]] = {
    "reference": TypeAdapter(AngleSignal),
    "Td": TypeAdapter(TorqueSignal),
    "Tcc_d": TypeAdapter(TorqueSignal),
}
STORED_SIGNAL = {"reference": "theta_ref", "Td": "Td", "Tcc_d": "Tcc_d"}
"""The signal of a stored profile each reference field of a phase takes."""


# --- phases --------------------------------------------------------------------------------------

Duration = Annotated[
    float, Field(gt=0.0, le=MAX_PHASE_DURATION_S, description="how long the phase lasts [s]")
]
Muscle = Annotated[
    Literal[1, 2] | None,
    Field(description="1 (adduction) or 2 (abduction); absent or null: both, 1 then 2"),
]
Timeout = Annotated[
    float,
    Field(
        gt=0.0,
        le=MAX_PROCEDURE_TIMEOUT_S,
        description="the procedure has failed if not done after this long [s]",
    ),
]
CoContraction = Annotated[
    TorqueSignal,
    Field(description="desired co-contraction torque per unit J Tcc_d [rad/s²], >= 0"),
]


EXAMPLE: dict[str, Any] = {
    "phases": [
        {"kind": "lambda_range_calibration", "muscle": 1, "timeout_s": 20},
        {"kind": "lambda_gain_tuning"},
        {
            "kind": "angle_control",
            "duration_s": 60,
            "Tcc_d": 0.05,
            "reference": {
                "shape": "steps",
                "levels_rad": [0.1, 0, -0.1, 0],
                "step_duration_s": 4,
            },
        },
        {"kind": "angle_control", "duration_s": 30, "reference": {"profile": "fig7-steps"}},
        {
            "kind": "torque_control",
            "duration_s": 10,
            "Td": {"shape": "sine", "amplitude": 0.3, "frequency_hz": 0.5},
            "Tcc_d": {"shape": "constant", "value": 0.05},
        },
        {"kind": "rest", "duration_s": 5},
    ]
}


def _phase_example(kind: str) -> ConfigDict:
    """The schema's example of a ``kind`` phase: the first of :data:`EXAMPLE`'s."""
    phase = next(phase for phase in EXAMPLE["phases"] if phase["kind"] == kind)
    return ConfigDict(json_schema_extra={"examples": [phase]})


class _Phase(StrictModel):
    def signals(self) -> dict[str, Any]:
        """The phase's reference fields and their values."""
        return {name: getattr(self, name) for name in SIGNAL_FIELDS if hasattr(self, name)}


class LambdaRangeCalibration(_Phase):
    """Klauer's λ-range calibration of a muscle: ends when done, fails after ``timeout_s``."""

    model_config = _phase_example("lambda_range_calibration")

    kind: Literal["lambda_range_calibration"]
    muscle: Muscle = None
    timeout_s: Timeout = DEFAULT_PROCEDURE_TIMEOUT_S


class LambdaGainTuning(_Phase):
    """Iterative tuning of a λ-controller's gain: ends when done, fails after ``timeout_s``."""

    model_config = _phase_example("lambda_gain_tuning")

    kind: Literal["lambda_gain_tuning"]
    muscle: Muscle = None
    timeout_s: Timeout = DEFAULT_PROCEDURE_TIMEOUT_S


class AngleControl(_Phase):
    """Joint-angle control: θ follows ``reference`` [rad], strictly inside the subject's safe
    range, with co-contraction ``Tcc_d``."""

    model_config = _phase_example("angle_control")

    kind: Literal["angle_control"]
    duration_s: Duration
    reference: Annotated[AngleSignal, Field(description="θ_ref [rad]")]
    Tcc_d: CoContraction = 0.0


class TorqueControl(_Phase):
    """Torque control (the linearizer study): the muscles produce ``Td`` and ``Tcc_d``."""

    model_config = _phase_example("torque_control")

    kind: Literal["torque_control"]
    duration_s: Duration
    Td: Annotated[
        TorqueSignal, Field(description="desired accelerating torque per unit J [rad/s²]")
    ]
    Tcc_d: CoContraction = 0.0


IDENTIFICATION_EXAMPLE: dict[str, Any] = {
    "kind": "identification",
    "segment_s": 10.0,
    "hold_s": 0.4,
    "low": 0.05,
    "high": 0.9,
    "co_contraction": [0.0, 0.1],
    "seed": 1,
}
MAX_IDENTIFICATION_SEGMENT_S = 600.0
Recruitment = Annotated[float, Field(ge=0.0, le=1.0)]


class Identification(_Phase):
    __doc__ = (
        "Model identification: a random binary sequence (PRBS) on the lambda references "
        "r_lambda_i, switching between ``low`` and ``high`` about every ``hold_s``, in "
        f"{len(SEGMENTS)} segments of ``segment_s``: muscle 1, muscle 2 and both driven, each "
        "at the two floors ``co_contraction`` (the quiet muscle's r_lambda). The closed "
        "lambda-loops follow it; the arm is free, and a muscle that drives the angle to "
        f"{STOP_FRACTION:.0%} of the way to the safe range's edge is dropped to the floor "
        "until the angle is back. The phase lasts "
        f"{len(SEGMENTS)} x segment_s. Expected quality, shown in the session's "
        "``identification_plan`` before it starts: good from a fit part (70 %) of "
        f"{GOOD_FIT_S:g} s, usable from {MIN_RECORD_S:g} s in all, redo below. When the session "
        "ends its rows are identified and stored as a new, inactive identification version "
        "of the subject."
    )

    model_config = ConfigDict(json_schema_extra={"examples": [IDENTIFICATION_EXAMPLE]})

    kind: Literal["identification"]
    segment_s: Annotated[float, Field(ge=1.0, le=MAX_IDENTIFICATION_SEGMENT_S)] = Field(
        10.0, description=f"length of each of the {len(SEGMENTS)} segments [s]"
    )
    hold_s: Annotated[float, Field(ge=0.1, le=MAX_IDENTIFICATION_SEGMENT_S)] = Field(
        0.4, description="how long each PRBS bit is held [s]"
    )
    low: Recruitment = Field(0.05, description="the PRBS's low level of r_lambda (0 .. 1)")
    high: Recruitment = Field(0.9, description="the PRBS's high level of r_lambda (0 .. 1)")
    co_contraction: list[Recruitment] = Field(
        [0.0, 0.1],
        min_length=2,
        max_length=2,
        description="the two floors of r_lambda (0 .. 1, below high): the quiet muscle's level",
    )
    seed: Annotated[int, Field(ge=0, le=2**31 - 1)] = Field(
        1, description="seed of the PRBS (same seed, same sequence)"
    )

    def excitation(
        self, stop_range_rad: tuple[float, float] = (-math.inf, math.inf)
    ) -> IdentificationExcitation:
        """The design (a ParameterError names a field that does not fit with another)."""
        return IdentificationExcitation(
            self.segment_s,
            self.hold_s,
            self.low,
            self.high,
            (self.co_contraction[0], self.co_contraction[1]),
            self.seed,
            stop_range_rad,
        )


class Rest(_Phase):
    """No stimulation for ``duration_s``."""

    model_config = _phase_example("rest")

    kind: Literal["rest"]
    duration_s: Duration


Phase = Annotated[
    LambdaRangeCalibration
    | LambdaGainTuning
    | AngleControl
    | TorqueControl
    | Identification
    | Rest,
    Field(discriminator="kind"),
]


class ProtocolBody(StrictModel):
    """A session's protocol: its phases in order, validated as a whole before anything runs."""

    model_config = ConfigDict(json_schema_extra={"examples": [EXAMPLE]})

    phases: list[Phase] = Field(min_length=1, max_length=MAX_PHASES)

    @model_validator(mode="after")
    def _bounded_points(self) -> ProtocolBody:
        total = sum(
            value.points
            for phase in self.phases
            for value in phase.signals().values()
            if isinstance(value, ShapeModel)
        )
        if total > MAX_PROTOCOL_POINTS:
            raise ValueError(
                f"holds {total} levels and samples; at most {MAX_PROTOCOL_POINTS} in all phases"
            )
        return self


_PROTOCOL = TypeAdapter(ProtocolBody)
_PHASE_KINDS = frozenset(kind.value for kind in PipelinePhase)


def _field_path(location: tuple[int | str, ...]) -> str:
    """``phases[2].reference.levels_rad[0]`` from pydantic's location, without the union tags
    (the phase's kind, the reference's shape) pydantic puts in it."""
    parts = list(location)
    if parts[:1] == ["phases"] and len(parts) > 2 and parts[2] in _PHASE_KINDS:
        del parts[2]
    path = ""
    skip_next = False
    for part in parts:
        if not skip_next:
            path += f"[{part}]" if isinstance(part, int) else f".{part}" if path else part
        skip_next = part in SIGNAL_FIELDS and not skip_next  # the reference's shape follows
    return path


def parameter_error(error: ValidationError, within: tuple[int | str, ...] = ()) -> ParameterError:
    """The first problem of ``error`` as a ParameterError naming its field; ``within`` is the
    location of the validated value inside the protocol."""
    first = error.errors(include_url=False)[0]
    return ParameterError(_field_path((*within, *error_location(first))) or "phases", first["msg"])


def parse_protocol(data: object) -> ProtocolBody:
    """A protocol mapping (a ``--protocol`` file, a snapshot) parsed, or a ParameterError
    naming the field (``phases[1].duration_s``)."""
    if isinstance(data, ProtocolBody):
        return data
    try:
        return _PROTOCOL.validate_python(data)
    except ValidationError as error:
        raise parameter_error(error) from None


# --- stored profiles -----------------------------------------------------------------------------

ProfileLookup = Callable[[StoredProfile, str, str], tuple[int, Mapping[str, Any]]]
"""(reference, signal, field) -> (version, the stored shape of that signal), or an error."""


def resolve_profiles(
    body: ProtocolBody, lookup: ProfileLookup
) -> tuple[ProtocolBody, dict[str, dict[str, Any]]]:
    """``body`` with every stored-profile reference replaced by that profile's shape, and which
    profile version each field came from (``{"phases[3].reference": {"name", "version"}}``)."""
    phases: list[Any] = []
    sources: dict[str, dict[str, Any]] = {}
    for i, phase in enumerate(body.phases):
        changes: dict[str, Any] = {}
        for name, value in phase.signals().items():
            if not isinstance(value, StoredProfile):
                continue
            field = f"phases[{i}].{name}"
            version, stored = lookup(value, STORED_SIGNAL[name], field)
            try:
                changes[name] = _SIGNAL_ADAPTERS[name].validate_python(dict(stored))
            except ValidationError as error:
                raise parameter_error(error, ("phases", i, phase.kind, name)) from None
            sources[field] = {"name": value.profile, "version": version}
        phases.append(phase.model_copy(update=changes) if changes else phase)
    return ProtocolBody(phases=phases), sources


# --- what the runtime plays ----------------------------------------------------------------------


def check_angle_range(field: str, shape: ShapeModel, angle_range_rad: tuple[float, float]) -> None:
    """Every value of the angle reference ``shape`` strictly inside ``angle_range_rad``,
    checked on its bounds (nothing sampled)."""
    low, high = angle_range_rad
    lowest, highest = shape.to_shape().bounds()
    if not (low < lowest and highest < high):
        raise ParameterError(
            field,
            f"the angle reaches {lowest:g} .. {highest:g} rad; it must stay strictly within "
            f"the subject's safe range {low:g} .. {high:g} rad",
        )


def _ticks(field: str, seconds: float, period_s: float) -> int:
    ticks = round(seconds / period_s)
    if ticks < 1:
        raise ParameterError(field, f"must last at least one period ({period_s} s)")
    return ticks


def _reference(
    field: str,
    value: Any,
    period_s: float,
    *,
    angle_range_rad: tuple[float, float] | None = None,
    minimum: float | None = None,
) -> references.ReferenceShape:
    if isinstance(value, StoredProfile):
        raise ParameterError(
            field,
            f"names the stored profile {value.profile!r}, which only a server session resolves; "
            "give the shape itself",
        )
    shape: ShapeModel = value
    if isinstance(value, int | float):
        shape = ConstantShape(shape="constant", value=value)
    if isinstance(shape, SineShape) and shape.frequency_hz >= 0.5 / period_s:
        raise ParameterError(
            f"{field}.frequency_hz",
            f"must be below the Nyquist frequency 1/(2 Ta) = {0.5 / period_s:g} Hz",
        )
    if angle_range_rad is not None:
        check_angle_range(field, shape, angle_range_rad)
    reference = shape.to_shape()
    if minimum is not None and reference.bounds()[0] < minimum:
        raise ParameterError(field, f"must be >= {minimum:g} everywhere")
    return reference


def build_protocol(
    data: object, period_s: float, *, angle_range_rad: tuple[float, float] | None = None
) -> Protocol:
    """The protocol the runtime plays at ``period_s``, every angle reference checked against
    ``angle_range_rad`` (strictly inside); errors name ``phases[i].field``."""
    body = parse_protocol(data)
    phases = []
    for i, phase in enumerate(body.phases):
        where = f"phases[{i}]"
        kind = PipelinePhase(phase.kind)
        if isinstance(phase, LambdaRangeCalibration | LambdaGainTuning):
            ticks = _ticks(f"{where}.timeout_s", phase.timeout_s, period_s)
            phases.append(ProtocolPhase(kind=kind, ticks=ticks, muscle=phase.muscle))
            continue
        if isinstance(phase, Identification):
            phases.append(_identification_phase(where, phase, period_s, angle_range_rad))
            continue
        ticks = _ticks(f"{where}.duration_s", phase.duration_s, period_s)
        if isinstance(phase, Rest):
            phases.append(ProtocolPhase(kind=kind, ticks=ticks))
            continue
        Tcc_d = _reference(f"{where}.Tcc_d", phase.Tcc_d, period_s, minimum=0.0)
        if isinstance(phase, AngleControl):
            theta_ref = _reference(
                f"{where}.reference", phase.reference, period_s, angle_range_rad=angle_range_rad
            )
            phases.append(ProtocolPhase(kind=kind, ticks=ticks, theta_ref=theta_ref, Tcc_d=Tcc_d))
        else:
            Td = _reference(f"{where}.Td", phase.Td, period_s)
            phases.append(ProtocolPhase(kind=kind, ticks=ticks, Td=Td, Tcc_d=Tcc_d))
    return Protocol(phases=tuple(phases), period_s=period_s)


def _identification_phase(
    where: str,
    phase: Identification,
    period_s: float,
    angle_range_rad: tuple[float, float] | None,
) -> ProtocolPhase:
    """The identification phase, its stop at the edges of ``angle_range_rad``."""
    try:
        excitation = phase.excitation(angle_range_rad or (-math.inf, math.inf))
    except ParameterError as error:
        raise ParameterError(f"{where}.{error.field}", error.reason) from None
    ticks = _ticks(f"{where}.segment_s", excitation.duration_s, period_s)
    return ProtocolPhase(kind=PipelinePhase.IDENTIFICATION, ticks=ticks, excitation=excitation)


def identification_plan(data: object) -> list[dict[str, Any]]:
    """What each identification phase of a protocol will do, shown before it starts: its
    index, duration, fit and held-out seconds, segments and expected verdict with the reason."""
    body = parse_protocol(data)
    plan = []
    for i, phase in enumerate(body.phases):
        if not isinstance(phase, Identification):
            continue
        excitation = phase.excitation()
        expected = excitation.expected_quality()
        plan.append(
            {
                "phase": i,
                "duration_s": excitation.duration_s,
                "fit_s": expected.fit_s,
                "validation_s": expected.validation_s,
                "segments": [
                    {
                        "muscles": segment.muscles,
                        "floor": segment.floor,
                        "start_s": segment.start_s,
                        "duration_s": segment.duration_s,
                    }
                    for segment in excitation.segments
                ],
                "expected_verdict": expected.verdict.value,
                "expected_reason": expected.reason,
            }
        )
    return plan
