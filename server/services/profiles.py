"""Reference profiles: θ_ref (or Td, Tcc_d) over time, defined by parameters or an uploaded CSV,
sampled at Ta once when saved and validated on those samples.

Parametric kinds give a joint-angle reference θ_ref [rad]: ``steps`` (a sequence of levels, like
the paper's Fig. 7), ``ramp``, ``sine`` and ``trapezoid``. A ``csv`` upload gives θ_ref
(header ``t,theta_ref``) or the torques of the linearizer study (``t,Td,Tcc_d``, Figs. 5-6).

Storage: the definition and the sampling grid go to ``parameters``; θ_ref samples go to the
model's ``samples`` column (one value per tick). The torque profiles' two signals do not fit
that column and are kept in ``parameters["samples"]``.
"""

from __future__ import annotations

import math
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator
from sqlalchemy.orm import Session

from control_core.errors import ParameterError
from control_core.references import profile, to_sample_grid
from control_core.signals import SAMPLE_PERIOD_S
from server.db import repository
from server.db.models import ReferenceProfile, User
from server.services.errors import StateConflictError
from server.services.identification import plant_of
from server.study_inputs import ColumnRule, InputError, read_reference_csv

# The longest profile: a long session. Bounds the samples saved per profile (50 000 at Ta).
MAX_DURATION_S = 1800.0
# An upload: a table of the longest profile's samples (50 000) twice over, as short rows; the
# request carrying it is held to the server's max_upload_bytes (server.api.request_limits).
MAX_CSV_CHARACTERS = 2_000_000
MAX_CSV_ROWS = 100_000
MAX_LEVELS = 1000
MAX_REPETITIONS = 1000

ANGLE_SIGNALS = ("theta_ref",)
TORQUE_SIGNALS = ("Td", "Tcc_d")

Duration = Annotated[float, Field(gt=0.0, le=MAX_DURATION_S)]
OptionalDuration = Annotated[float, Field(ge=0.0, le=MAX_DURATION_S)]
# Angles beyond a full turn are typing errors; the model's range is checked separately.
Angle = Annotated[float, Field(ge=-math.tau, le=math.tau)]


class _Definition(BaseModel):
    # Strict, as the API's request models: "25" or true is no number.
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True, strict=True)

    def spec(self) -> dict[str, object]:
        """The same profile in control_core.references.profile's terms (one implementation)."""
        raise NotImplementedError

    def theta_ref(self, t: np.ndarray) -> np.ndarray:
        """θ_ref sampled at ``t`` (seconds from the profile's start)."""
        return profile("reference", self.spec(), t)


class StepsProfile(_Definition):
    """θ_ref holds each level for ``step_duration_s`` in turn (paper, Fig. 7)."""

    kind: Literal["steps"]
    levels_rad: list[Angle] = Field(min_length=1, max_length=MAX_LEVELS)
    step_duration_s: Duration

    @property
    def duration_s(self) -> float:
        return len(self.levels_rad) * self.step_duration_s

    def spec(self) -> dict[str, object]:
        return {"shape": "steps", "levels": self.levels_rad, "step_s": self.step_duration_s}


class RampProfile(_Definition):
    """Hold ``start_rad``, move linearly to ``end_rad`` in ``ramp_duration_s``, hold."""

    kind: Literal["ramp"]
    start_rad: Angle
    end_rad: Angle
    ramp_duration_s: Duration
    hold_before_s: OptionalDuration = 0.0
    hold_after_s: OptionalDuration = 0.0

    @property
    def duration_s(self) -> float:
        return self.hold_before_s + self.ramp_duration_s + self.hold_after_s

    def spec(self) -> dict[str, object]:
        return {
            "shape": "ramp",
            "start": self.start_rad,
            "end": self.end_rad,
            "duration_s": self.ramp_duration_s,
            "start_s": self.hold_before_s,
        }


class SineProfile(_Definition):
    """θ_ref = offset + amplitude · sin(2π f t + phase)."""

    kind: Literal["sine"]
    offset_rad: Angle = 0.0
    amplitude_rad: Annotated[float, Field(ge=0.0, le=math.tau)]
    frequency_hz: Annotated[float, Field(gt=0.0)]
    phase_rad: Angle = 0.0
    duration_s: Duration

    def spec(self) -> dict[str, object]:
        return {
            "shape": "sine",
            "amplitude": self.amplitude_rad,
            "frequency_hz": self.frequency_hz,
            "offset": self.offset_rad,
            "phase_rad": self.phase_rad,
        }


class TrapezoidProfile(_Definition):
    """Repeated rise from ``low_rad`` to ``high_rad``, hold, fall back, rest."""

    kind: Literal["trapezoid"]
    low_rad: Angle
    high_rad: Angle
    rise_s: OptionalDuration
    hold_s: OptionalDuration
    fall_s: OptionalDuration
    rest_s: OptionalDuration = 0.0
    repetitions: Annotated[int, Field(ge=1, le=MAX_REPETITIONS)] = 1

    @model_validator(mode="after")
    def _has_a_period(self) -> TrapezoidProfile:
        if self.period_s <= 0.0:
            raise ValueError("rise_s + hold_s + fall_s + rest_s must be > 0")
        return self

    @property
    def period_s(self) -> float:
        return self.rise_s + self.hold_s + self.fall_s + self.rest_s

    @property
    def duration_s(self) -> float:
        return self.repetitions * self.period_s

    def spec(self) -> dict[str, object]:
        return {
            "shape": "trapezoid",
            "base": self.low_rad,
            "level": self.high_rad,
            "rise_s": self.rise_s,
            "hold_s": self.hold_s,
            "fall_s": self.fall_s,
            "period_s": self.period_s,
        }


class CsvProfile(_Definition):
    """An uploaded table: header ``t,theta_ref`` or ``t,Td,Tcc_d``, t strictly increasing [s].

    Resampled onto the Ta grid with a zero-order hold unless already on it
    (:func:`control_core.references.to_sample_grid`).
    """

    kind: Literal["csv"]
    csv: Annotated[str, Field(min_length=1, max_length=MAX_CSV_CHARACTERS)]


ParametricProfile = StepsProfile | RampProfile | SineProfile | TrapezoidProfile
ProfileDefinition = Annotated[ParametricProfile | CsvProfile, Field(discriminator="kind")]


@dataclass(frozen=True, slots=True)
class AngleRange:
    """The open interval ]low, high[ of angles the subject's model can reach (Sec. III)."""

    low_rad: float
    high_rad: float
    subject: str
    identification_version: int


@dataclass(frozen=True, slots=True)
class SampledProfile:
    """A profile on the grid t = t0 + k Ta."""

    t0_s: float
    Ta_s: float
    signals: dict[str, np.ndarray]


def create_profile(
    db: Session,
    *,
    name: str,
    definition: ParametricProfile | CsvProfile,
    subject_code: str | None,
    identification_version: int | None,
    actor: User,
) -> ReferenceProfile:
    """Sample ``definition``, check it and save it as the next version of ``name``.

    With ``subject_code``, θ_ref must stay inside that subject's model range (of the given or
    else the active identification), and the samples use that model's Ta.
    """
    angle_range, Ta = None, SAMPLE_PERIOD_S
    if subject_code is not None:
        angle_range, Ta = _model_range(db, subject_code, identification_version)
    sampled = sample(definition, Ta)
    if angle_range is not None and "theta_ref" in sampled.signals:
        _check_range(sampled, angle_range)
    parameters: dict[str, Any] = {
        "definition": definition.model_dump(mode="json"),
        "Ta_s": sampled.Ta_s,
        "t0_s": sampled.t0_s,
        "signals": list(sampled.signals),
        "angle_range": None if angle_range is None else asdict(angle_range),
    }
    samples = None
    if "theta_ref" in sampled.signals:
        samples = sampled.signals["theta_ref"].tolist()
    else:
        parameters["samples"] = {name: values.tolist() for name, values in sampled.signals.items()}
    return repository.create_reference_profile(
        db, name=name, kind=definition.kind, parameters=parameters, samples=samples, actor=actor
    )


def profile_signals(profile: ReferenceProfile) -> dict[str, list[float]]:
    """The saved samples of every signal of ``profile``, one value per tick."""
    if profile.samples is not None:
        return {"theta_ref": profile.samples}
    return profile.parameters["samples"]


def sample(definition: ParametricProfile | CsvProfile, Ta: float) -> SampledProfile:
    """``definition`` on the grid t = t0 + k Ta."""
    if isinstance(definition, CsvProfile):
        return _sample_csv(definition.csv, Ta)
    duration_s = _check_duration("definition", definition.duration_s, Ta)
    if isinstance(definition, SineProfile) and definition.frequency_hz >= 0.5 / Ta:
        raise ParameterError(
            "definition.frequency_hz",
            f"must be below the Nyquist frequency 1/(2 Ta) = {0.5 / Ta:g} Hz",
        )
    t = np.arange(round(duration_s / Ta)) * Ta
    return SampledProfile(t0_s=0.0, Ta_s=Ta, signals={"theta_ref": definition.theta_ref(t)})


def _check_duration(field: str, duration_s: float, Ta: float) -> float:
    if not Ta <= duration_s <= MAX_DURATION_S:
        raise ParameterError(
            field,
            f"lasts {duration_s:g} s; a profile lasts from one sample period "
            f"({Ta:g} s) to {MAX_DURATION_S:g} s",
        )
    return duration_s


def _sample_csv(text: str, Ta: float) -> SampledProfile:
    lines = text.splitlines()
    # Counted before parsing, so that the rows parsed (each a few Python floats) stay bounded.
    if len(lines) > MAX_CSV_ROWS + 1:
        raise ParameterError(
            "definition.csv",
            f"has {len(lines) - 1} rows after the header; at most {MAX_CSV_ROWS} are taken",
        )
    header = lines[0] if text.strip() else ""
    torque = any(name.strip() in TORQUE_SIGNALS for name in header.split(","))
    # Tcc_d is a co-contraction: never negative (as in `fes-station simulate torque-study`).
    rules = (
        [ColumnRule("Td"), ColumnRule("Tcc_d", minimum=0.0)]
        if torque
        else [ColumnRule("theta_ref")]
    )
    # The study-input reader (one set of CSV rules for the CLI and the API) reads files.
    with tempfile.TemporaryDirectory(prefix="fes-profile-") as directory:
        path = Path(directory) / "upload.csv"
        path.write_text(text, encoding="utf-8")
        try:
            t, signals = read_reference_csv(path, rules)
        except InputError as error:
            # "csv:3: field 't': …" points at line 3 of the upload.
            raise ParameterError(
                "definition.csv", str(error).replace(error.path, "csv", 1)
            ) from None
    # Checked before resampling, so that a huge time span cannot allocate a huge grid.
    _check_duration("definition.csv", float(t[-1] - t[0]) + Ta, Ta)
    reference = to_sample_grid(t, signals, Ta)
    return SampledProfile(t0_s=float(reference.t[0]), Ta_s=Ta, signals=reference.signals)


def _model_range(
    db: Session, subject_code: str, identification_version: int | None
) -> tuple[AngleRange, float]:
    subject = repository.get_subject(db, subject_code)
    if identification_version is None:
        identification = repository.get_active_identification(db, subject)
        if identification is None:
            raise StateConflictError(
                f"subject {subject_code!r} has no model identification to check the angles "
                "against; save one first, or leave subject_code out"
            )
    else:
        identification = repository.get_identification_version(db, subject, identification_version)
    plant = plant_of(identification)
    angle_range = AngleRange(
        low_rad=plant.theta_max2,
        high_rad=plant.theta_max1,
        subject=subject_code,
        identification_version=identification.version,
    )
    return angle_range, plant.Ta


def _check_range(sampled: SampledProfile, angle_range: AngleRange) -> None:
    theta = sampled.signals["theta_ref"]
    outside = np.flatnonzero((theta <= angle_range.low_rad) | (theta >= angle_range.high_rad))
    if outside.size:
        k = int(outside[0])
        raise ParameterError(
            "definition",
            f"theta_ref is {theta[k]:g} rad at t = {sampled.t0_s + k * sampled.Ta_s:g} s, "
            f"outside ]{angle_range.low_rad:g}, {angle_range.high_rad:g}[ rad, the range of "
            f"{angle_range.subject}'s model (identification v{angle_range.identification_version})",
        )
