"""The guided session's identification step: its excitation, the fit shown, and accept.

The step runs one session with :func:`identification_protocol`. Today that is one angle-control
phase whose reference steps between −0.25 and 0.25 rad every 2 s while the co-contraction steps
too, so each muscle works on its own and both together: the excitation on which the station's
identification of a recorded session was tested. A dedicated identification phase replaces it
by changing that function's one line.

When the session has ended, the step fits the subject's model on its recording with the service
behind ``POST /sessions/{id}/identification`` (:func:`~server.services.session_identification.
fit_session`: the same rows, the same fit, the same refusals) and shows the held-out θ measured
and simulated (the traces of ``fes-station identify``'s figure), every parameter with its
standard error next to the model in use, and the verdict with its reason. Nothing is saved until
*accept*: :func:`accept_fit` saves the fit as a new identification version and, for a clinician,
activates it in the same transaction, with the permissions of the two REST routes that do the
same (a researcher's stays inactive for a clinician).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import viser
from sqlalchemy.orm import Session

from control_core.identification import Verdict
from control_core.identification.identify import PARAMETER_FIELDS
from control_core.identification.quality import (
    NRMSE_GOOD,
    NRMSE_USABLE,
    RELATIVE_SE_GOOD,
    RELATIVE_SE_USABLE,
)
from server.db import repository
from server.db.models import ModelIdentification, Subject, User
from server.identification_output import held_out_traces
from server.protocol_schemas import DEFAULT_PROCEDURE_TIMEOUT_S
from server.security import Permission, has_permission, require_permission
from server.services.identification import activate_identification
from server.services.session_identification import (
    IdentificationOptions,
    SessionFit,
    fit_session,
    store_fit,
)
from server.services.session_queries import get_session
from web.panel_context import PanelContext, UiUser

EXCITATION: dict[str, Any] = {
    "kind": "angle_control",
    "duration_s": 40.0,
    "reference": {
        "shape": "steps",
        "levels_rad": [
            *(0.0, 0.2, -0.2, 0.15, -0.25, 0.25, 0.0, -0.2, 0.1, 0.2),
            *(-0.1, 0.05, -0.25, 0.2, 0.0, 0.1, -0.2, 0.25, -0.15, 0.0),
        ],
        "step_duration_s": 2.0,
    },
    "Tcc_d": {"shape": "steps", "levels": [0.0, 0.3, 0.1, 0.5], "step_duration_s": 7.1},
}
"""Angle steps to both sides every 2 s with co-contraction steps (rad/s²) every 7.1 s: muscle 1
pulls to positive angles, muscle 2 to negative ones, and the co-contraction drives both at once.
Steps to one side only leave the other muscle's torque factor undetermined."""

OPTIONS = IdentificationOptions()
"""How the step identifies: the REST route's defaults (the first 70 % of the closed-loop ticks
fitted, the rest held out; the continuous arm)."""

STORE = Permission.IDENTIFY_MODEL
"""What saving a fit needs, as ``POST /sessions/{id}/identification``."""
ACTIVATE = Permission.ACTIVATE_MODEL
"""What activating a version needs, as ``POST /subjects/{code}/identifications/{v}/activate``
(a clinician: a researcher's accepted fit is saved inactive and waits for one)."""

VERDICT_WORDS = {
    Verdict.GOOD: "use it: the model predicts the held-out angle closely and every parameter "
    "is well determined",
    Verdict.USABLE: "use it with care: the controller will work, but a longer or richer "
    "excitation would help",
    Verdict.REDO: "do not use it: run the identification again",
}

PARAMETER_LABELS = {
    "Km_J": "Km/J, stiffness (s⁻²)",
    "Rm_J": "Rm/J, damping (s⁻¹)",
    "theta_max1": "θmax1, muscle 1 (rad)",
    "theta_max2": "θmax2, muscle 2 (rad)",
    "ks1_J": "ks1/J, muscle 1 (s⁻²)",
    "ks2_J": "ks2/J, muscle 2 (s⁻²)",
    "a": "a, calcium pole",
    "b1": "b1, λ-loop pole of muscle 1",
    "b2": "b2, λ-loop pole of muscle 2",
}
"""Each identified field (a parameter file's name) in the therapist's words, with its unit."""

_SERIES: tuple[viser.uplot.Series, ...] = (
    {"label": "Time (s)"},
    {"label": "Measured θ (rad)", "stroke": "steelblue"},
    {"label": "Simulated θ (rad)", "stroke": "red", "dash": (4.0, 4.0)},
)


def identification_protocol() -> dict[str, Any]:
    """The protocol of the step's session (module docstring)."""
    return {"phases": [EXCITATION]}


def _phase_s(phase: Mapping[str, Any]) -> float:
    """How long a phase runs (a timed one) or may run (a procedure, until its timeout)."""
    return float(phase.get("duration_s", phase.get("timeout_s", DEFAULT_PROCEDURE_TIMEOUT_S)))


def planned_s(protocol: Mapping[str, Any]) -> float:
    """How long a session of ``protocol`` runs at most (its live progress is against it)."""
    return sum(_phase_s(phase) for phase in protocol["phases"])


def plan_words(protocol: Mapping[str, Any]) -> str:
    """What the step's session will run and how its fit is judged, before it starts."""
    phases = ", then ".join(
        f"{phase['kind'].replace('_', ' ')} for {_phase_s(phase):.3f} s"
        for phase in protocol["phases"]
    )
    fitted = 100.0 * OPTIONS.fit_fraction
    return (
        f"Runs one session: {phases}. The first {fitted:.0f} % of its closed-loop ticks are "
        f"fitted, the rest judge the fit: good with an NRMSE of θ ≤ {NRMSE_GOOD:g} and every "
        f"standard error ≤ {100 * RELATIVE_SE_GOOD:g} %; redo beyond {NRMSE_USABLE:g} or "
        f"{100 * RELATIVE_SE_USABLE:g} %."
    )


@dataclass(frozen=True, slots=True)
class ShownFit:
    """A session's fit and the model that was in use when it was made."""

    fit: SessionFit
    in_use_version: int | None
    in_use: Mapping[str, Any]

    @property
    def verdict(self) -> Verdict:
        return self.fit.result.quality.verdict

    @property
    def acceptable(self) -> bool:
        """Whether accept may save it: a plausible model whose verdict is not ``redo``."""
        return self.fit.result.parameters is not None and self.verdict is not Verdict.REDO


def fit_of(db: Session, session_id: int) -> ShownFit:
    """The fit of session ``session_id``'s recording, nothing saved (the service's refusals)."""
    fit = fit_session(db, session_id, OPTIONS)
    subject = db.get_one(Subject, get_session(db, session_id).subject_id)
    active = repository.get_active_identification(db, subject)
    return ShownFit(fit, *((None, {}) if active is None else (active.version, active.parameters)))


def accept_fit(db: Session, shown: ShownFit, user: UiUser) -> tuple[ModelIdentification, bool]:
    """Save ``shown`` as a new identification version and, if ``user`` may activate models,
    make it the active one (the next session's linearizer and angle controller are designed
    from it); returns the version and whether it is active. A researcher's accepted fit stays
    inactive until a clinician activates it."""
    require_permission(user.role, STORE)
    actor = db.get_one(User, user.actor.id)
    row = store_fit(db, shown.fit, actor)
    if not has_permission(user.role, ACTIVATE):
        return row, False
    return activate_identification(db, db.get_one(Subject, row.subject_id), row, actor), True


def _number(value: float | None) -> str:
    return "–" if value is None or not math.isfinite(value) else f"{value:.3f}"


def _error(name: str, value: float | None, shown: ShownFit) -> str:
    quality = shown.fit.result.quality
    if name in quality.loop_r_squared:
        return f"loop fit r² {_number(quality.loop_r_squared[name])}"
    error = quality.standard_errors.get(name)
    if error is None or not math.isfinite(error):
        return "–"
    relative = "" if not value else f" ({100.0 * abs(error / value):.0f} %)"
    return f"± {error:.3f}{relative}"


def result_markdown(shown: ShownFit) -> str:
    """The verdict with its reason in words, the fit's numbers and the parameter table."""
    result = shown.fit.result
    quality = result.quality
    lines = [
        f"**Verdict: {quality.verdict.value}**: {VERDICT_WORDS[quality.verdict]}.",
        f"Reason: {quality.reason}.",
        "",
        f"Held-out NRMSE of θ {_number(quality.nrmse)} on {quality.n_validation} ticks, "
        f"fitted on {quality.n_fit} ticks"
        + (
            ""
            if quality.angle_range_rad is None
            else " with θ from {} to {} rad".format(*map(_number, quality.angle_range_rad))
        )
        + ".",
        "",
    ]
    version = "none" if shown.in_use_version is None else f"v{shown.in_use_version}"
    lines += [
        f"| Parameter | Identified | Standard error | In use ({version}) |",
        "|---|---|---|---|",
    ]
    for name in PARAMETER_FIELDS:
        value = result.estimates.get(name)
        in_use = shown.in_use.get(name)
        lines.append(
            f"| {PARAMETER_LABELS[name]} | {_number(value)} | {_error(name, value, shown)} | "
            f"{_number(in_use if isinstance(in_use, int | float) else None)} |"
        )
    return "\n".join(lines)


class FitView:
    """The step's result: the figure of the held-out θ and the numbers."""

    def __init__(self, context: PanelContext) -> None:
        gui = context.gui
        self.plot = gui.add_uplot(
            (np.zeros(0),) * 3, _SERIES, scales={"x": {"time": False}}, aspect=2.0,
            title="Held-out θ: measured and simulated with the identified model",
        )  # fmt: skip
        self.numbers = gui.add_markdown("")

    def show(self, shown: ShownFit | None) -> None:
        """Show ``shown`` (None: clear)."""
        if shown is None:
            self.plot.data = (np.zeros(0),) * 3
            self.numbers.content = ""
            return
        self.plot.data = held_out_traces(shown.fit.result, shown.fit.rows.selected)
        self.numbers.content = result_markdown(shown)
