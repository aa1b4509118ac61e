"""The model of a recorded session's subject, identified from the session's stored ticks.

The rows are the ones ``fes-station identify`` takes from the session's CSV export (the longest
unbroken run of closed-loop rows, :func:`server.identification_output.select_rows`), read from
the database recording instead. :func:`identify_session` fits the Table I model on them
(:func:`control_core.identification.identify_model`) and saves the result as a new
identification version of the subject, **inactive**: the running or next session keeps the
active model until a clinician activates the new version (the activation checks plausibility
and the safe range again, as for any version). :func:`fit_session` and :func:`store_fit` are
its two halves: the clinician UI fits a stored version's rows again for its figure's traces.

A ``redo`` verdict is refused (a ParameterError on ``store_redo``, 422) unless the request sets
``store_redo``: by default nobody meets a version its own fit says not to use, yet a researcher
may keep a poor fit of plausible parameters (inactive, with its verdict in the provenance) to
compare it with a later one. A fit without a plausible parameter set cannot be saved at all.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import asdict, dataclass
from typing import Any

from sqlalchemy.orm import Session

from control_core.errors import ParameterError
from control_core.identification import IdentificationResult, Verdict, identify_model
from control_core.identification.identify import DEFAULT_ARM_MODEL, DEFAULT_FIT_FRACTION
from control_core.parameters import CONTROLLER_FIELDS, PLANT_FIELDS, PlantParameters
from control_core.pipeline.config import PHASE_CODES
from server.db import repository
from server.db.errors import NotFoundError
from server.db.models import (
    TERMINAL_SESSION_STATES,
    ModelIdentification,
    StimulationSession,
    Subject,
    User,
)
from server.db.recording import read_recording
from server.identification_output import SelectedRows, identification_columns, select_rows
from server.input_error import InputError
from server.services.errors import StateConflictError
from server.services.health import package_version
from server.services.identification import create_identification
from server.services.session_queries import get_session

METHOD = "station identification of a recorded session"
"""The provenance ``method`` of an identification made here."""

_PHASE_OF_CODE = {code: phase.value for phase, code in PHASE_CODES.items()}


@dataclass(frozen=True, slots=True)
class IdentificationOptions:
    """How to identify: the fit's share of the rows, the arm simulated and the time window
    (the record's ``t``, s) the rows are taken from."""

    fit_fraction: float = DEFAULT_FIT_FRACTION
    arm_model: str = DEFAULT_ARM_MODEL
    start_s: float | None = None
    end_s: float | None = None


@dataclass(frozen=True, slots=True)
class SessionRows:
    """The rows of a session identified, where they lie and what excited them."""

    session: StimulationSession
    selected: SelectedRows
    first_tick: int
    """The tick of the record's row 0."""
    excitation: dict[str, Any]


def _excitation(session: StimulationSession, phases: list[float]) -> dict[str, Any]:
    """The pipeline phases of the rows (ticks of each) and the protocol's phases of those kinds
    (what the reference and the co-contraction were)."""
    ticks = Counter(_PHASE_OF_CODE.get(code, "unknown") for code in phases)
    protocol = session.parameter_snapshot.get("protocol", {}).get("phases", [])
    return {
        "phase_ticks": dict(sorted(ticks.items())),
        "protocol_phases": [phase for phase in protocol if phase.get("kind") in ticks],
    }


def session_rows(
    db: Session, session_id: int, *, start_s: float | None = None, end_s: float | None = None
) -> SessionRows:
    """The identification record of an ended session's recording (404 for an unknown session;
    StateConflictError, 409, for one still open, without ticks or without usable rows)."""
    session = get_session(db, session_id)
    if session.state not in TERMINAL_SESSION_STATES:
        raise StateConflictError(
            f"session {session_id} is {session.state.value}: identify it once it has ended"
        )
    try:
        recording = read_recording(db, session_id)
    except NotFoundError:
        raise StateConflictError(f"session {session_id} has no recorded ticks") from None
    source = f"session {session_id}"
    try:
        names = identification_columns(source, recording.column_names)
        columns = {name: recording.column(name) for name in names}
        codes = recording.column("phase") if "phase" in recording.column_names else None
        selected = select_rows(source, columns, start_s=start_s, end_s=end_s, phases=codes)
    except InputError as error:
        raise StateConflictError(str(error)) from None
    rows = slice(selected.first_row, selected.first_row + selected.record.n_samples)
    phases = [] if codes is None else codes[rows].tolist()
    return SessionRows(session, selected, recording.first_tick, _excitation(session, phases))


def identify_rows(rows: SessionRows, options: IdentificationOptions) -> IdentificationResult:
    """The model fitted on ``rows`` (seconds of work: call it off the control thread)."""
    return identify_model(
        rows.selected.record, fit_fraction=options.fit_fraction, arm_model=options.arm_model
    )


def _fit_metrics(result: IdentificationResult) -> dict[str, float]:
    """The quality's numbers, flat (the finite ones): ``nrmse``, ``standard_error.<field>``,
    ``loop_r_squared.<b_i>``."""
    quality = result.quality.to_dict()
    metrics = {"nrmse": quality["nrmse"]}
    for group in ("standard_errors", "loop_r_squared"):
        prefix = group.removesuffix("s")
        metrics |= {f"{prefix}.{name}": value for name, value in quality[group].items()}
    return {name: value for name, value in metrics.items() if value is not None}


def _provenance(
    rows: SessionRows, options: IdentificationOptions, result: IdentificationResult, method: str
) -> dict[str, Any]:
    record = rows.selected.record
    first = rows.first_tick + rows.selected.first_row
    return {
        "method": method,
        "source_session_ids": [rows.session.id],
        "software_version": package_version(),
        "notes": "",
        "ticks": {"first": first, "count": record.n_samples, "Ta": record.Ta},
        "velocity": "measured" if record.theta_dot is not None else "from the angle",
        "excitation": rows.excitation,
        "options": asdict(options),
        "quality": result.quality.to_dict(),
    }


def _parameters(db: Session, subject: Subject, plant: PlantParameters) -> dict[str, Any]:
    """The identified plant, with the angle controller's design fields (d, Tr, s1, s2: choices,
    not identified) of the subject's active identification, if it has one."""
    parameters: dict[str, Any] = {name: getattr(plant, name) for name in PLANT_FIELDS}
    active = repository.get_active_identification(db, subject)
    if active is not None:
        parameters |= {
            name: active.parameters[name] for name in CONTROLLER_FIELDS if name in active.parameters
        }
    return parameters


@dataclass(frozen=True, slots=True)
class SessionFit:
    """The model fitted on a recorded session's rows, not saved yet."""

    rows: SessionRows
    options: IdentificationOptions
    result: IdentificationResult


def fit_session(db: Session, session_id: int, options: IdentificationOptions) -> SessionFit:
    """The model of session ``session_id``'s subject fitted on its rows (the refusals of
    :func:`session_rows`); nothing is saved."""
    rows = session_rows(db, session_id, start_s=options.start_s, end_s=options.end_s)
    return SessionFit(rows, options, identify_rows(rows, options))


def store_fit(
    db: Session, fit: SessionFit, actor: User, *, store_redo: bool = False, method: str = METHOD
) -> ModelIdentification:
    """Save ``fit`` as a new, inactive identification version of the session's subject, ``method``
    in its provenance (module docstring: what is refused)."""
    rows, result = fit.rows, fit.result
    session_id = rows.session.id
    quality = result.quality
    plant = result.parameters
    if plant is None:
        raise StateConflictError(
            f"session {session_id} gives no usable model: {quality.reason}; record a longer "
            "or richer excitation"
        )
    if quality.verdict is Verdict.REDO and not store_redo:
        raise ParameterError(
            "store_redo",
            f"the identification's verdict is 'redo' ({quality.reason}); nothing was saved. "
            "Repeat the excitation, or send store_redo: true to keep it (inactive)",
        )
    subject = db.get_one(Subject, rows.session.subject_id)
    return create_identification(
        db,
        subject=subject,
        parameters=_parameters(db, subject, plant),
        fit_metrics=_fit_metrics(result),
        provenance=_provenance(rows, fit.options, result, method),
        actor=actor,
        active=False,
    )


def identify_session(
    db: Session,
    session_id: int,
    options: IdentificationOptions,
    actor: User,
    *,
    store_redo: bool = False,
    method: str = METHOD,
) -> ModelIdentification:
    """Identify the subject's model from session ``session_id`` and save it as a new, inactive
    identification version (module docstring), ``method`` in its provenance."""
    fit = fit_session(db, session_id, options)
    return store_fit(db, fit, actor, store_redo=store_redo, method=method)
