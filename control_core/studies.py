"""The simulation studies of Sec. VI as batch loops over the control blocks.

* torque study (Figs. 5-6): Td and Tcc_d drive the linearizer on the nominal plant;
* angle study (Fig. 7): the joint-angle controller on the linearizer on the nominal plant.

Both start at rest. The loops are the same tick as the station's: measure, control, apply.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from control_core.joint_angle import make_angle_controller
from control_core.linearizing import LinearizerOptions, LinearizerOutput, LinearizingController
from control_core.parameters import ParameterSet, PlantParameters
from control_core.plant import NominalPlant

TORQUE_STUDY_COLUMNS = (
    "k",
    "t",
    "Td",
    "Tcc_d",
    "T",
    "Tcc",
    "r_lambda1",
    "r_lambda2",
    "r_lambda1_demand",
    "r_lambda2_demand",
    "theta",
    "theta_dot",
)
ANGLE_STUDY_COLUMNS = (
    "k",
    "t",
    "theta_ref",
    "theta",
    "theta_nom",
    "Td",
    "T",
    "Tcc",
    "r_lambda1",
    "r_lambda2",
)


@dataclass(frozen=True, slots=True)
class StudyResult:
    """Columns of equal length, one row per sample k, plus the linearizer's per-sample report."""

    columns: dict[str, np.ndarray]
    cases: list[str]
    feasible: np.ndarray


def _record(columns: dict[str, list[float]], **values: float) -> None:
    for name, value in values.items():
        columns[name].append(value)


def run_torque_study(
    params: PlantParameters,
    t: np.ndarray,
    Td: np.ndarray,
    Tcc_d: np.ndarray,
    *,
    options: LinearizerOptions | None = None,
    arm: str = "euler",
) -> StudyResult:
    """Figs. 5-6: the linearizer tracks (Td, Tcc_d) on the nominal plant of Sec. III."""
    options = options or LinearizerOptions()
    plant = NominalPlant(params, arm=arm, r_max=options.r_max)
    linearizer = LinearizingController(params, options)
    columns: dict[str, list[float]] = {name: [] for name in TORQUE_STUDY_COLUMNS}
    reports: list[LinearizerOutput] = []
    for k in range(len(t)):
        now = plant.sample()
        out = linearizer.step(float(Td[k]), float(Tcc_d[k]), now.theta, now.theta_dot)
        plant.step(out.r1, out.r2)
        reports.append(out)
        _record(
            columns,
            k=k,
            t=float(t[k]),
            Td=float(Td[k]),
            Tcc_d=float(Tcc_d[k]),
            T=now.T,
            Tcc=now.Tcc,
            r_lambda1=out.r1,
            r_lambda2=out.r2,
            r_lambda1_demand=out.r1_demand,
            r_lambda2_demand=out.r2_demand,
            theta=now.theta,
            theta_dot=now.theta_dot,
        )
    return _result(columns, reports)


def run_angle_study(
    controller_params: ParameterSet,
    plant_params: PlantParameters,
    t: np.ndarray,
    theta_ref: np.ndarray,
    *,
    Tcc_d: float = 0.0,
    options: LinearizerOptions | None = None,
    arm: str = "euler",
) -> StudyResult:
    """Fig. 7: joint-angle controller + linearizer (designed on ``controller_params``) on a
    nominal plant with ``plant_params`` (the same set, or another to study model mismatch)."""
    options = options or LinearizerOptions()
    plant = NominalPlant(plant_params, arm=arm, r_max=options.r_max)
    linearizer = LinearizingController(controller_params.plant, options)
    angle = make_angle_controller(controller_params.plant, controller_params.controller)
    columns: dict[str, list[float]] = {name: [] for name in ANGLE_STUDY_COLUMNS}
    reports: list[LinearizerOutput] = []
    achieved: float | None = None
    for k in range(len(t)):
        now = plant.sample()
        command = angle.step(float(theta_ref[k]), now.theta, achieved)
        out = linearizer.step(command.Td, Tcc_d, now.theta, now.theta_dot)
        achieved = out.T_achievable
        plant.step(out.r1, out.r2)
        reports.append(out)
        _record(
            columns,
            k=k,
            t=float(t[k]),
            theta_ref=float(theta_ref[k]),
            theta=now.theta,
            theta_nom=command.theta_nom,
            Td=command.Td,
            T=now.T,
            Tcc=now.Tcc,
            r_lambda1=out.r1,
            r_lambda2=out.r2,
        )
    return _result(columns, reports)


def _result(columns: dict[str, list[float]], reports: list[LinearizerOutput]) -> StudyResult:
    return StudyResult(
        columns={name: np.asarray(values) for name, values in columns.items()},
        cases=[out.case.value for out in reports],
        feasible=np.fromiter((out.feasible for out in reports), dtype=bool, count=len(reports)),
    )
