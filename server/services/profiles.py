"""Reference profiles: a named, versioned reference a session's phases can use.

A profile is defined in the same vocabulary as a phase's reference (``server.protocol_schemas``):
an angle shape (``steps``, ``ramp``, ``sine``, ``trapezoid``, ``constant``, ``samples``, values
in rad with ``_rad`` names), or an uploaded CSV table, ``t,theta_ref`` (an angle) or
``t,Td,Tcc_d`` (the torques of the linearizer study, Figs. 5-6), kept as ``samples`` shapes.

Storage (``parameters``): ``signals``, the shape of each signal the profile gives (``theta_ref``,
or ``Td`` and ``Tcc_d``), and ``angle_range``, the subject's safe range it was checked against
(None when saved without a subject). Nothing is sampled over time: a shape is evaluated per tick
by the session that plays it, and its angles are checked on their closed-form bounds, against
the same safe range as a session's phases (the supervisor's, derived for the subject's model).
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field, ValidationError
from sqlalchemy.orm import Session

from control_core.errors import ParameterError
from server.db import repository
from server.db.errors import NotFoundError
from server.db.models import ReferenceProfile, User
from server.protocol_schemas import (
    MAX_SAMPLES,
    ConstantAngle,
    RampAngle,
    SamplesAngle,
    SamplesShape,
    ShapeModel,
    SineAngle,
    StepsAngle,
    StoredProfile,
    StrictModel,
    TrapezoidAngle,
    check_angle_range,
)
from server.safety.supervisor import SupervisorConfig
from server.services.errors import StateConflictError
from server.services.identification import plant_of
from server.study_inputs import ColumnRule, InputError, read_reference_csv

# A CSV of MAX_SAMPLES rows of three short numbers.
MAX_CSV_CHARACTERS = 2_000_000
# Counted before parsing, so that the rows parsed (each a few Python floats) stay bounded; the
# request carrying the upload is held to the server's max_upload_bytes (server.api.request_limits).
MAX_CSV_ROWS = 100_000

TORQUE_SIGNALS = ("Td", "Tcc_d")


class CsvUpload(StrictModel):
    """An uploaded table: header ``t,theta_ref`` [s, rad] or ``t,Td,Tcc_d`` [s, rad/s²], t
    strictly increasing (shifted to start at 0), each value held until the next time."""

    shape: Literal["csv"]
    csv: Annotated[str, Field(min_length=1, max_length=MAX_CSV_CHARACTERS)]


ProfileDefinition = Annotated[
    ConstantAngle | StepsAngle | SineAngle | RampAngle | TrapezoidAngle | SamplesAngle | CsvUpload,
    Field(discriminator="shape"),
]
AngleDefinition = ConstantAngle | StepsAngle | SineAngle | RampAngle | TrapezoidAngle | SamplesAngle


def create_profile(
    db: Session,
    *,
    name: str,
    definition: AngleDefinition | CsvUpload,
    subject_code: str | None,
    identification_version: int | None,
    actor: User,
) -> ReferenceProfile:
    """Check ``definition`` and save it as the next version of ``name``.

    With ``subject_code``, θ_ref must stay strictly inside that subject's safe range (of the
    given or else the active identification); without, only the schema's bounds apply until a
    session uses the profile (which checks it against its subject's range).
    """
    signals: dict[str, ShapeModel]
    if isinstance(definition, CsvUpload):
        signals = dict(_csv_signals(definition.csv))
    else:
        signals = {"theta_ref": definition}
    theta_ref = signals.get("theta_ref")
    angle_range = None
    if subject_code is not None:
        angle_range = _safe_range(db, subject_code, identification_version)
        if theta_ref is not None:
            check_angle_range("definition", theta_ref, tuple(angle_range["angle_range_rad"]))
    parameters: dict[str, Any] = {
        "signals": {signal: shape.model_dump(mode="json") for signal, shape in signals.items()},
        "angle_range": angle_range,
    }
    return repository.create_reference_profile(
        db, name=name, kind=definition.shape, parameters=parameters, actor=actor
    )


def profile_signals(profile: ReferenceProfile) -> dict[str, dict[str, Any]]:
    """The shape of every signal of ``profile`` (empty for a profile saved before shapes)."""
    signals: dict[str, dict[str, Any]] = profile.parameters.get("signals", {})
    return signals


def stored_signal(
    db: Session, reference: StoredProfile, signal: str, field: str
) -> tuple[int, dict[str, Any]]:
    """The version and the shape of ``signal`` of the profile a phase's ``field`` names."""
    try:
        profile = repository.get_reference_profile(db, reference.profile, reference.version)
    except NotFoundError as error:
        raise ParameterError(field, str(error)) from None
    signals = profile_signals(profile)
    if signal not in signals:
        given = ", ".join(signals) or "no signal in this vocabulary (save it again)"
        raise ParameterError(
            field,
            f"profile {profile.name!r} v{profile.version} has no {signal}; it gives {given}",
        )
    return profile.version, signals[signal]


def _csv_signals(text: str) -> dict[str, SamplesShape]:
    lines = text.splitlines()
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
            t, columns = read_reference_csv(path, rules)
        except InputError as error:
            # "csv:3: field 't': …" points at line 3 of the upload.
            raise ParameterError(
                "definition.csv", str(error).replace(error.path, "csv", 1)
            ) from None
    if len(t) > MAX_SAMPLES:
        raise ParameterError("definition.csv", f"has {len(t)} rows; at most {MAX_SAMPLES}")
    times = (t - t[0]).tolist()
    shape, values_field = (SamplesShape, "values") if torque else (SamplesAngle, "values_rad")
    signals: dict[str, SamplesShape] = {}
    for signal, values in columns.items():
        table = {"shape": "samples", "t_s": times, values_field: values.tolist()}
        try:
            signals[signal] = shape.model_validate(table)
        except ValidationError as error:
            reason = error.errors(include_url=False)[0]["msg"]
            raise ParameterError("definition.csv", f"column {signal}: {reason}") from None
    return signals


def _safe_range(
    db: Session, subject_code: str, identification_version: int | None
) -> dict[str, Any]:
    """The subject's safe angle range (the supervisor's for that model) and whose it is."""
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
    return {
        "angle_range_rad": list(SupervisorConfig.for_plant(plant).angle_range_rad),
        "subject": subject_code,
        "identification_version": identification.version,
    }
