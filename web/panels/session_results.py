"""What the guided session shows of a finished session's recording (pure: arrays in, arrays out).

A recording is the session's per-tick fields (``server.db.recording.Recording``: one column per
field, one row per tick). The calibration step shows the recruitment the λ-range calibration
measured — λ̂ normalised by the calibrated range against the intensity v — and the curve fitted
to it; the summary the tracking error, how each λ-loop followed its reference with the tuned
gain (the loop's measured response), the stimulation delivered and the events.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from control_core.pipeline.config import PHASE_CODES, PipelinePhase
from control_core.recruitment import RecruitmentCurve
from control_core.signals import SAMPLE_PERIOD_S
from server.db.recording import Recording

MUSCLES = (1, 2)
LOOP_FIELDS = ("r_lambda", "lambda_hat")
"""A λ-loop's reference and its measured λ̂ (fields ``r_lambda1``, ``lambda_hat1``, ...)."""


def _rows_in(recording: Recording, phase: PipelinePhase) -> np.ndarray:
    """Which ticks ran ``phase``."""
    return recording.column("phase") == PHASE_CODES[phase]


def recruitment(
    recording: Recording, muscle: int, values: Mapping[str, Any]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(v, measured λ normalised, fitted rc(v) normalised) of ``muscle``'s calibration ticks,
    v ascending; ``values``: the calibration it stored (``lambda_base``, ``lambda_max``,
    ``curve``)."""
    rows = _rows_in(recording, PipelinePhase.LAMBDA_RANGE_CALIBRATION) & (
        recording.column("calibration_muscle") == muscle
    )
    v = recording.column(f"v{muscle}")[rows]
    feature = recording.column(f"feature{muscle}")[rows]
    finite = np.isfinite(v) & np.isfinite(feature)
    v, feature = v[finite], feature[finite]
    order = np.argsort(v, kind="stable")
    v = v[order]
    span = values["lambda_max"] - values["lambda_base"]
    measured = (feature[order] - values["lambda_base"]) / span
    curve_values = values.get("curve")
    if curve_values is None or v.size == 0:
        return v, measured, np.full(v.shape, np.nan)
    curve = RecruitmentCurve(**curve_values)
    return v, measured, curve.values(v) / curve.lambda_max


def loop_response(recording: Recording) -> tuple[np.ndarray, ...]:
    """(t [s] from the first control tick, r_λ1, λ̂1, r_λ2, λ̂2) over the angle control: how
    each muscle's λ-loop, with its tuned gain, followed its reference."""
    rows = _rows_in(recording, PipelinePhase.ANGLE_CONTROL)
    t = recording.column("t")[rows]
    start = t[0] if t.size else 0.0
    loops = [recording.column(f"{name}{m}")[rows] for m in MUSCLES for name in LOOP_FIELDS]
    return (t - start, *loops)


def _loop_rms(recording: Recording, muscle: int) -> float:
    rows = _rows_in(recording, PipelinePhase.ANGLE_CONTROL)
    reference, measured = (recording.column(f"{name}{muscle}")[rows] for name in LOOP_FIELDS)
    error = (reference - measured)[np.isfinite(reference) & np.isfinite(measured)]
    return float(np.sqrt(np.mean(error**2))) if error.size else float("nan")


@dataclass(frozen=True, slots=True)
class Summary:
    """An angle-control session in numbers."""

    control_s: float
    """How long the angle control ran [s]."""
    tracking_rms_rad: float
    """RMS of θ_ref − θ over the angle-control ticks [rad] (NaN without any)."""
    tracking_max_rad: float
    loop_rms: tuple[float, float]
    """RMS of r_λ − λ̂ per muscle over the angle control (λ units)."""
    peak_current_mA: tuple[float, float]
    """The largest current that reached the stimulator, per muscle [mA]."""
    mean_current_mA: tuple[float, float]
    """The mean current of the stimulated ticks, per muscle [mA] (0 if never stimulated)."""
    charge_uC: tuple[float, float]
    """The charge of the pulses that reached the stimulator (current × width, one pulse per
    tick), summed over the session, per muscle [µC]."""
    events: int


def _mean_of_stimulated(current: np.ndarray) -> float:
    stimulated = current[current > 0.0]
    return float(stimulated.mean()) if stimulated.size else 0.0


def summary(recording: Recording, events: int) -> Summary:
    """The numbers of a session's recording with ``events`` events."""
    rows = _rows_in(recording, PipelinePhase.ANGLE_CONTROL)
    error = recording.column("angle_error")[rows]
    error = error[np.isfinite(error)]
    current = (recording.column("stim_current_mA1"), recording.column("stim_current_mA2"))
    width = (recording.column("stim_pulse_width_us1"), recording.column("stim_pulse_width_us2"))
    charge = (current[0] * width[0], current[1] * width[1])  # mA × µs = nC
    return Summary(
        control_s=float(rows.sum()) * SAMPLE_PERIOD_S,
        tracking_rms_rad=float(np.sqrt(np.mean(error**2))) if error.size else float("nan"),
        tracking_max_rad=float(np.abs(error).max()) if error.size else float("nan"),
        loop_rms=(_loop_rms(recording, 1), _loop_rms(recording, 2)),
        peak_current_mA=(float(current[0].max()), float(current[1].max())),
        mean_current_mA=(_mean_of_stimulated(current[0]), _mean_of_stimulated(current[1])),
        charge_uC=(float(np.nansum(charge[0])) / 1e3, float(np.nansum(charge[1])) / 1e3),
        events=events,
    )
