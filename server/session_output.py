"""Writing a simulated session: one CSV row per tick, the calibration results, the
identification (if the protocol had an identification phase), the figures."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

from control_core.pipeline import MuscleResults
from server.figures import session_figures
from server.identification_output import write_identification
from server.simulation import SessionResult

LEADING_COLUMNS = (
    "t",
    "phase",
    "theta",
    "theta_ref",
    "theta_nom",
    "Td",
    "T_est",
    "Tcc_d",
    "lambda_hat1",
    "lambda_hat2",
    "r_lambda1",
    "r_lambda2",
    "v1",
    "v2",
    "current_mA1",
    "current_mA2",
    "pulse_width_us1",
    "pulse_width_us2",
)
"""The columns a reader looks for first; every other signal of the tick follows them.
``current_mA``/``pulse_width_us`` are the pipeline's commands, ``stim_*`` what the guard sent."""


def session_columns(result: SessionResult) -> list[str]:
    others = [name for name in result.columns if name not in LEADING_COLUMNS]
    return [*LEADING_COLUMNS, *others]


def write_session(out: Path, result: SessionResult) -> None:
    """DIR/result.csv, DIR/calibration.json, DIR/identification.json (the last identification
    phase's, as ``fes-station identify`` writes it, plus the model the run controlled with) and
    DIR/*.png."""
    out.mkdir(parents=True, exist_ok=True)
    names = session_columns(result)
    numeric = [result.columns[name] for name in names if name != "phase"]
    with (out / "result.csv").open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(names)
        for i, phase in enumerate(result.phases):
            values = [format(float(column[i]), ".12g") for column in numeric]
            writer.writerow([values[0], phase, *values[1:]])
    (out / "calibration.json").write_text(json.dumps(calibration_report(result), indent=2))
    if result.identifications:
        found = result.identifications[-1]
        path, _ = write_identification(out, found.result, found.rows, "the simulated session")
        document = json.loads(path.read_text(encoding="utf-8"))
        document["controller_model"] = result.model
        document["applied"] = found.applied
        path.write_text(json.dumps(document, indent=2, allow_nan=False), encoding="utf-8")
    session_figures(result, out)


def _muscle_report(results: MuscleResults) -> dict[str, Any]:
    def as_dict(item: Any) -> Any:
        return None if item is None else item.to_dict()

    return {
        "lambda_range": as_dict(results.lambda_range),
        "lambda_range_feature_level": results.lambda_range_feature_level,
        "lambda_range_failure": as_dict(results.lambda_range_failure),
        "gain_design": as_dict(results.gain_design),
        "gain_tuning": as_dict(results.gain_tuning),
        "gain_failure": as_dict(results.gain_failure),
        "lambda_gain": results.gain,
    }


def calibration_report(result: SessionResult) -> dict[str, Any]:
    """What the session's procedures found, per muscle, with the data they came from."""
    return {
        "subject": result.subject.name,
        "failure": result.failure,
        "muscle1": _muscle_report(result.results.muscle1),
        "muscle2": _muscle_report(result.results.muscle2),
    }
