"""A subject's record as the subject panel shows it: markdown tables read in one session.

The active set-up with its channel limits and range of motion, every calibration version per
muscle and every identification version (the active one marked; for one fitted on a session,
the session, its verdict and held-out NRMSE), and the subject's sessions.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from datetime import datetime
from typing import Any

from sqlalchemy.orm import Session

from server.db import repository
from server.db.models import StimulationSetup, Subject, User
from server.services import session_queries
from web.panels.limit_changes import ANGLE_MAX, ANGLE_MIN, channel_key

LIMIT_LABELS = {
    "max_current_mA": "Max current (mA)",
    "max_pulse_width_us": "Max pulse width (µs)",
    "max_charge_nC": "Max charge per period (nC)",
    "max_current_slew_mA_per_pulse": "Max current rise per pulse (mA)",
    "max_pulse_width_slew_us_per_pulse": "Max pulse-width rise per pulse (µs)",
}
"""Each channel limit in the therapist's words, with its unit (the ChannelLimits fields)."""

ANGLE_LABELS = {ANGLE_MIN: "Lowest angle (rad)", ANGLE_MAX: "Highest angle (rad)"}


def setup_values(setup: StimulationSetup | None) -> dict[str, float | None]:
    """The set-up's limits and range of motion as the panel's form holds them."""
    if setup is None:
        return {ANGLE_MIN: None, ANGLE_MAX: None}
    values: dict[str, float | None] = {
        channel_key(row.channel, limit): float(getattr(row, limit))
        for row in setup.channel_limits
        for limit in LIMIT_LABELS
    }
    values[ANGLE_MIN] = setup.angle_min_rad
    values[ANGLE_MAX] = setup.angle_max_rad
    return values


def value_label(key: str) -> str:
    """``Channel 1: Max current (mA)`` for a form key."""
    if key in ANGLE_LABELS:
        return f"Range of motion: {ANGLE_LABELS[key]}"
    channel, limit = key.removeprefix("ch").split(".", 1)
    return f"Channel {channel}: {LIMIT_LABELS[limit]}"


def _table(header: Sequence[str], rows: Iterable[Sequence[object]]) -> str:
    lines = [
        "| " + " | ".join(header) + " |",
        "|" + "---|" * len(header),
        *("| " + " | ".join(str(cell) for cell in row) + " |" for row in rows),
    ]
    return "\n".join(lines) if len(lines) > 2 else "_none yet_"


def _when(moment: datetime) -> str:
    return moment.strftime("%Y-%m-%d %H:%M")


def _number(value: object) -> str:
    return f"{value:.3f}" if isinstance(value, int | float) else "–"


def _by(db: Session, user_id: int) -> str:
    return db.get_one(User, user_id).username


def _setup_part(db: Session, setup: StimulationSetup | None) -> str:
    if setup is None:
        return "**Set-up:** none yet — a clinician saves the first one below."
    values = setup_values(setup)
    motion = (
        "the model's safe range only"
        if values[ANGLE_MIN] is None
        else f"{_number(values[ANGLE_MIN])} to {_number(values[ANGLE_MAX])} rad"
    )
    rows = [
        [row.channel, row.muscle, *(_number(getattr(row, limit)) for limit in LIMIT_LABELS)]
        for row in setup.channel_limits
    ]
    return (
        f"**Set-up v{setup.version}** (active; by {_by(db, setup.created_by_id)}, "
        f"{_when(setup.created_at)}); range of motion: {motion}\n\n"
        + _table(["Channel", "Muscle", *LIMIT_LABELS.values()], rows)
    )


def _calibrations_part(db: Session, subject: Subject, muscles: Sequence[str]) -> str:
    rows = []
    for muscle in muscles:
        active = repository.get_active_calibration(db, subject, muscle)
        for row in reversed(repository.list_calibration_versions(db, subject, muscle)):
            rows.append(
                [
                    muscle,
                    f"v{row.version}"
                    + (" (active)" if active is not None and active.id == row.id else ""),
                    _number(row.values.get("lambda_base")),
                    _number(row.values.get("lambda_max")),
                    _number((row.values.get("controller") or {}).get("gain")),
                    _number(row.quality),
                    _when(row.created_at),
                ]
            )
    header = ["Muscle", "Version", "λ base", "λ max", "λ-gain", "Fit quality (R²)", "Saved"]
    return "**Calibrations**\n\n" + _table(header, rows)


def _identified_from(provenance: dict[str, Any]) -> list[str]:
    """The sessions an identification was fitted on and its verdict ("–" for one typed in)."""
    sessions = provenance.get("source_session_ids") or []
    verdict = (provenance.get("quality") or {}).get("verdict")
    return [", ".join(map(str, sessions)) or "–", verdict or "–"]


@dataclass(frozen=True, slots=True)
class InactiveVersion:
    """An identification version that is not the active one, as its activate control names it."""

    version: int
    method: str
    sessions: str
    verdict: str

    def describe(self) -> str:
        if self.sessions == "–":
            return self.method
        return f"session {self.sessions}, verdict {self.verdict}"


def inactive_identifications(db: Session, subject: Subject) -> list[InactiveVersion]:
    """The subject's identification versions but the active one, newest first."""
    active = repository.get_active_identification(db, subject)
    return [
        InactiveVersion(
            row.version, row.provenance.get("method", "–"), *_identified_from(row.provenance)
        )
        for row in reversed(repository.list_identification_versions(db, subject))
        if active is None or row.id != active.id
    ]


def _identifications_part(db: Session, subject: Subject) -> str:
    active = repository.get_active_identification(db, subject)
    rows = [
        [
            f"v{row.version}" + (" (active)" if active is not None and active.id == row.id else ""),
            row.provenance.get("method", "–"),
            _by(db, row.created_by_id),
            _when(row.created_at),
            *_identified_from(row.provenance),
            _number(row.fit_metrics.get("nrmse")),
        ]
        for row in reversed(repository.list_identification_versions(db, subject))
    ]
    header = ["Version", "Method", "By", "Saved", "From session", "Verdict", "Held-out NRMSE"]
    return "**Identification (model)**\n\n" + _table(header, rows)


def _sessions_part(db: Session, subject: Subject) -> str:
    rows = [
        [view.id, view.state.value, _when(view.created_at), view.clinician]
        for view in session_queries.list_sessions(db, subject_code=subject.code)
    ]
    return "**Past sessions**\n\n" + _table(["Session", "State", "Created", "By"], rows)


def record_markdown(db: Session, code: str, muscles: Sequence[str]) -> str:
    """The record of subject ``code``; ``muscles``: those whose calibrations are listed."""
    subject = repository.get_subject(db, code)
    setup = repository.get_active_setup(db, subject)
    if setup is not None:
        muscles = [row.muscle for row in setup.channel_limits]
    parts = [
        _setup_part(db, setup),
        _calibrations_part(db, subject, muscles),
        _identifications_part(db, subject),
        _sessions_part(db, subject),
    ]
    return "\n\n".join(parts)
