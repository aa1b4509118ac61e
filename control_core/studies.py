"""The simulation studies of Sec. VI as batch loops over the control blocks.

* torque study (Figs. 5-6): Td and Tcc_d drive the linearizer on the nominal plant;
* angle study (Fig. 7): the joint-angle controller on the linearizer on the nominal plant.

Both start at rest. The loops are the same tick as the station's: measure, control, apply.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from control_core.joint_angle import make_angle_controller
from control_core.linearizing import LinearizerOptions, LinearizerOutput, LinearizingController
from control_core.parameters import ParameterSet, PlantParameters
from control_core.plant import NominalPlant, PlantSample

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


Demand = Callable[
    [int, PlantSample, LinearizerOutput | None], tuple[float, float, dict[str, float]]
]
"""(k, plant at k, linearizer's previous report) -> (Td(k), Tcc_d(k), extra columns)."""


def _run(
    plant: NominalPlant,
    linearizer: LinearizingController,
    t: np.ndarray,
    names: tuple[str, ...],
    demand: Demand,
) -> StudyResult:
    """The tick of every study: measure the plant, decide, linearize, apply, record."""
    columns: dict[str, list[float]] = {name: [] for name in names}
    reports: list[LinearizerOutput] = []
    out: LinearizerOutput | None = None
    for k in range(len(t)):
        now = plant.sample()
        Td, Tcc_d, extra = demand(k, now, out)
        out = linearizer.step(Td, Tcc_d, now.theta, now.theta_dot)
        plant.step(out.r1, out.r2)
        reports.append(out)
        row = {
            "k": k,
            "t": float(t[k]),
            "Td": Td,
            "Tcc_d": Tcc_d,
            "T": now.T,
            "Tcc": now.Tcc,
            "r_lambda1": out.r1,
            "r_lambda2": out.r2,
            "r_lambda1_demand": out.r1_demand,
            "r_lambda2_demand": out.r2_demand,
            "theta": now.theta,
            "theta_dot": now.theta_dot,
        } | extra
        for name in names:
            columns[name].append(row[name])
    return _result(columns, reports)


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
    return _run(
        plant,
        linearizer,
        t,
        TORQUE_STUDY_COLUMNS,
        lambda k, _now, _out: (float(Td[k]), float(Tcc_d[k]), {}),
    )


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

    def demand(
        k: int, now: PlantSample, previous: LinearizerOutput | None
    ) -> tuple[float, float, dict[str, float]]:
        achieved = previous.T_achievable if previous else None
        command = angle.step(float(theta_ref[k]), now.theta, achieved)
        extra = {"theta_ref": float(theta_ref[k]), "theta_nom": command.theta_nom}
        return command.Td, Tcc_d, extra

    return _run(plant, linearizer, t, ANGLE_STUDY_COLUMNS, demand)


def _result(columns: dict[str, list[float]], reports: list[LinearizerOutput]) -> StudyResult:
    return StudyResult(
        columns={name: np.asarray(values) for name, values in columns.items()},
        cases=[out.case.value for out in reports],
        feasible=np.fromiter((out.feasible for out in reports), dtype=bool, count=len(reports)),
    )
