"""The guided session's identification step: its plan, the version it stored, and accept.

The step runs one session whose protocol is one identification phase
(:func:`identification_protocol`: the open-loop PRBS with the stop at the safe range's edge that
protocols and ``fes-station simulate session`` run, docs/identification.md). The therapist
chooses the segment length; the plan of that phase (its duration, segments, and the verdict
expected with its reason) is shown before anything runs, from the function that writes the
session's ``identification_plan`` snapshot, and once the session is created from that snapshot.

When the session has ended, the station identifies the phase's rows on a thread of its own and
stores the result as a new, inactive identification version (server.services.
identification_phase); the step waits for that outcome in the session's event log
(:func:`~server.services.identification_phase.phase_outcome`), then shows the stored version:
its verdict in words with the reason, every parameter with its standard error next to the model
in use, and the figure of the held-out θ measured and simulated (the traces of
``fes-station identify``'s figure, from the same fit on the same rows). *Accept* activates that
version (:func:`~web.panels.model_activation.activate_version`, a clinician's decision as over
REST): no second version is saved. A researcher sees that it waits for a clinician.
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
from server.db import repository
from server.db.models import Subject
from server.identification_output import held_out_traces
from server.protocol_schemas import Identification, identification_plan
from server.services.identification_phase import PhaseOutcome, phase_outcome
from server.services.session_identification import IdentificationOptions, fit_session
from server.services.session_queries import get_session
from web.panel_context import PanelContext
from web.panels.no_data import no_data

DEFAULT_SEGMENT_S: float = Identification.model_fields["segment_s"].default
"""The segment length the step proposes: the phase's default (six segments, 60 s)."""

OPTIONS = IdentificationOptions()
"""How the stored version was fitted (the identification phase's service uses the defaults): the
step fits the same rows the same way for the figure's traces."""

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

_DRIVEN = {"1": "muscle 1", "2": "muscle 2", "both": "both muscles"}

_SERIES: tuple[viser.uplot.Series, ...] = (
    {"label": "Time (s)"},
    {"label": "Measured θ (rad)", "stroke": "steelblue"},
    {"label": "Simulated θ (rad)", "stroke": "red", "dash": (4.0, 4.0)},
)


def identification_protocol(segment_s: float = DEFAULT_SEGMENT_S, seed: int = 1) -> dict[str, Any]:
    """The protocol of the step's session: one identification phase of six ``segment_s``
    segments, its PRBS seeded with ``seed`` (a redo plays a new sequence)."""
    return {"phases": [{"kind": "identification", "segment_s": segment_s, "seed": seed}]}


def plan_of(protocol: Mapping[str, Any]) -> dict[str, Any]:
    """The plan of the protocol's identification phase, as the session's snapshot will hold it
    (a ParameterError names a field the phase does not accept)."""
    (plan,) = identification_plan(protocol)
    return plan


def plan_markdown(plan: Mapping[str, Any], source: str) -> str:
    """The phase's plan in words: duration, segments, fit and held-out parts, expected verdict.
    ``source``: where the plan comes from (the session's snapshot, or the phase if started)."""
    segments = ", ".join(
        f"{_DRIVEN[s['muscles']]} (floor {s['floor']:.2f})" for s in plan["segments"]
    )
    verdict = Verdict(plan["expected_verdict"])
    return (
        f"**Plan** ({source}): the PRBS runs **{plan['duration_s']:.1f} s** in "
        f"{len(plan['segments'])} segments of {plan['segments'][0]['duration_s']:.1f} s: "
        f"{segments}. The arm moves freely; a muscle that drives θ near the safe range's edge "
        f"is dropped to its floor until θ is back. The first {plan['fit_s']:.1f} s are fitted, "
        f"the last {plan['validation_s']:.1f} s judge the fit.\n\n"
        f"**Expected verdict: {verdict.value}**, from the duration alone "
        f"({plan['expected_reason']}): it promises a record long enough, not a subject that "
        "matches the model."
    )


def segment_words(plan: Mapping[str, Any], elapsed_s: float) -> str:
    """Which segment of the plan runs at ``elapsed_s`` into the phase, in words."""
    segments = plan["segments"]
    index = next(
        (i for i, s in enumerate(segments) if elapsed_s < s["start_s"] + s["duration_s"]),
        len(segments) - 1,
    )
    segment = segments[index]
    return (
        f" Segment {index + 1} of {len(segments)}: {_DRIVEN[segment['muscles']]} driven, "
        f"floor {segment['floor']:.2f}."
    )


@dataclass(frozen=True, slots=True)
class StoredVersion:
    """The identification version a session's phase stored, the model in use when it was read
    and the held-out traces of its fit (t, measured θ, simulated θ)."""

    subject_code: str
    version: int
    parameters: Mapping[str, Any]
    quality: Mapping[str, Any]
    in_use_version: int | None
    in_use: Mapping[str, Any]
    traces: tuple[np.ndarray, np.ndarray, np.ndarray]

    @property
    def verdict(self) -> Verdict:
        return Verdict(self.quality["verdict"])


@dataclass(frozen=True, slots=True)
class PhaseResult:
    """What came of a session's identification phase and, if a version was stored, that
    version."""

    outcome: PhaseOutcome
    stored: StoredVersion | None


def phase_result(db: Session, session_id: int) -> PhaseResult | None:
    """The result of ended session ``session_id``'s identification phase (None: still being
    fitted). A stored version is shown with the traces of the same fit on the same rows
    (seconds of work)."""
    outcome = phase_outcome(db, session_id)
    if outcome is None or outcome.version is None:
        return None if outcome is None else PhaseResult(outcome, None)
    subject = db.get_one(Subject, get_session(db, session_id).subject_id)
    row = repository.get_identification_version(db, subject, outcome.version)
    fit = fit_session(db, session_id, OPTIONS)
    active = repository.get_active_identification(db, subject)
    stored = StoredVersion(
        subject.code,
        row.version,
        row.parameters,
        row.provenance["quality"],
        None if active is None else active.version,
        {} if active is None else active.parameters,
        held_out_traces(fit.result, fit.rows.selected),
    )
    return PhaseResult(outcome, stored)


def _number(value: object) -> str:
    return f"{value:.3f}" if isinstance(value, int | float) and math.isfinite(value) else "–"


def _error(name: str, value: object, quality: Mapping[str, Any]) -> str:
    if name in quality["loop_r_squared"]:
        return f"loop fit r² {_number(quality['loop_r_squared'][name])}"
    error = quality["standard_errors"].get(name)
    if not isinstance(error, int | float):
        return "–"
    relative = (
        f" ({100.0 * abs(error / value):.0f} %)" if isinstance(value, int | float) and value else ""
    )
    return f"± {error:.3f}{relative}"


def result_markdown(stored: StoredVersion) -> str:
    """The verdict with its reason in words, the fit's numbers and the parameter table."""
    quality = stored.quality
    angles = quality["angle_range_rad"]
    visited = "" if angles is None else " with θ from {} to {} rad".format(*map(_number, angles))
    lines = [
        f"**Version v{stored.version}, verdict: {stored.verdict.value}**: "
        f"{VERDICT_WORDS[stored.verdict]}.",
        f"Reason: {quality['reason']}.",
        "",
        f"Held-out NRMSE of θ {_number(quality['nrmse'])} on {quality['n_validation']} ticks, "
        f"fitted on {quality['n_fit']} ticks{visited}.",
        "",
    ]
    in_use = "none" if stored.in_use_version is None else f"v{stored.in_use_version}"
    lines += [
        f"| Parameter | Identified | Standard error | In use ({in_use}) |",
        "|---|---|---|---|",
    ]
    for name in PARAMETER_FIELDS:
        value = stored.parameters.get(name)
        lines.append(
            f"| {PARAMETER_LABELS[name]} | {_number(value)} | {_error(name, value, quality)} | "
            f"{_number(stored.in_use.get(name))} |"
        )
    return "\n".join(lines)


class FitView:
    """The step's result: the figure of the held-out θ and the numbers."""

    def __init__(self, context: PanelContext) -> None:
        gui = context.gui
        self.plot = gui.add_uplot(
            no_data(3), _SERIES, scales={"x": {"time": False}}, aspect=2.0,
            title="Held-out θ: measured and simulated with the identified model",
        )  # fmt: skip
        self.numbers = gui.add_markdown("")

    def show(self, stored: StoredVersion | None) -> None:
        """Show ``stored`` (None: clear)."""
        if stored is None:
            self.plot.data = no_data(3)
            self.numbers.content = ""
            return
        self.plot.data = stored.traces
        self.numbers.content = result_markdown(stored)
