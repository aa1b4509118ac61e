"""Sec. V: pole placement, integral action, prefilter, nominal response, no wind-up."""

from __future__ import annotations

import cmath
import math

import numpy as np
import pytest

from control_core.joint_angle import design_angle_controller, make_angle_controller
from control_core.linearizing import LinearizerOptions, LinearizingController
from control_core.mechanics import EulerArm
from control_core.parameters import PRESETS, AngleControllerParameters
from control_core.plant import NominalPlant
from control_core.references import default_angle_reference

SUBJECT = PRESETS["table-1b"]
PLANT, SPEC = SUBJECT.plant, SUBJECT.controller
Ta = PLANT.Ta


def _ar_poles(y: np.ndarray, order: int) -> np.ndarray:
    """Poles of the autoregression y(k) = -sum c_j y(k-j) that fits a free response exactly."""
    rows = np.column_stack([y[order - j - 1 : len(y) - j - 1] for j in range(order)])
    coefficients, *_ = np.linalg.lstsq(rows, y[order:], rcond=None)
    return np.roots(np.concatenate([[1.0], -coefficients]))


def _sorted(values: np.ndarray) -> np.ndarray:
    return np.asarray(sorted(values, key=lambda z: (round(z.real, 6), z.imag)))


def _run_on_linear_plant(
    theta_ref: np.ndarray, theta0: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """The controller on G(z) itself (no linearizer, no delay): theta and theta_nom."""
    controller = make_angle_controller(PLANT, SPEC)
    arm = EulerArm(PLANT, theta0, 0.0)
    theta, nominal = [], []
    for reference in theta_ref:
        out = controller.step(float(reference), arm.theta)
        theta.append(arm.theta)
        nominal.append(out.theta_nom)
        arm.step_torque(out.Td)
    return np.asarray(theta), np.asarray(nominal)


def test_designed_poles_follow_the_rise_time_convention() -> None:
    design = design_angle_controller(PLANT, SPEC)
    phi = math.acos(SPEC.d)
    omega0 = math.exp(phi / math.tan(phi)) / SPEC.Tr
    s = omega0 * complex(-SPEC.d, math.sqrt(1 - SPEC.d**2))
    expected = _sorted(np.array([cmath.exp(s * Ta), cmath.exp(s.conjugate() * Ta)]))
    np.testing.assert_allclose(_sorted(np.array(design.designed_poles)), expected, atol=1e-12)
    # Astrom-Wittenmark: Tr is the inverse of the steepest slope of the unit step response.
    t = np.linspace(0.0, 3.0 * SPEC.Tr, 200_001)
    wd = omega0 * math.sqrt(1 - SPEC.d**2)
    slope = omega0 / math.sqrt(1 - SPEC.d**2) * np.exp(-SPEC.d * omega0 * t) * np.sin(wd * t)
    assert 1.0 / slope.max() == pytest.approx(SPEC.Tr, rel=1e-6)


def test_closed_loop_poles_are_where_designed() -> None:
    """A free response of the loop on G, identified as AR(4), has the designed pole pair
    (and the plant's poles, which K cancels and an initial condition on the plant excites)."""
    theta, _ = _run_on_linear_plant(np.zeros(80), theta0=0.05)
    poles = _sorted(_ar_poles(theta, 4))
    design = design_angle_controller(PLANT, SPEC)
    plant_poles = np.roots(design.plant_denominator)
    expected = _sorted(np.concatenate([np.array(design.designed_poles), plant_poles]))
    np.testing.assert_allclose(poles, expected, atol=1e-8)


def test_unit_dc_gain_from_integral_action() -> None:
    design = design_angle_controller(PLANT, SPEC)
    assert design.closed_loop_dc_gain() == pytest.approx(1.0, abs=1e-14)
    assert design.b0 == pytest.approx(-1.0 - design.b1)  # (z - 1) in K's denominator
    theta, _ = _run_on_linear_plant(np.full(600, 0.12))
    assert theta[-1] == pytest.approx(0.12, abs=1e-9)


def test_prefilter_poles_are_exp_of_s_times_Ta() -> None:
    """The nominal step response is (1 - e1)(1 - e2) / ((z - e1)(z - e2)), e_j = exp(s_j Ta)."""
    _, nominal = _run_on_linear_plant(np.ones(200))
    poles = np.sort(_ar_poles(nominal[2:] - 1.0, 2).real)  # the step's error decays freely
    np.testing.assert_allclose(
        poles, np.sort([math.exp(-4.0 * Ta), math.exp(-3.0 * Ta)]), atol=1e-10
    )
    assert nominal[-1] == pytest.approx(1.0, abs=1e-6)


def test_theta_equals_theta_nom_on_the_linear_plant_model() -> None:
    reference = default_angle_reference(Ta).signals["theta_ref"]
    theta, nominal = _run_on_linear_plant(reference)
    assert np.max(np.abs(theta - nominal)) <= 1e-12
    assert np.max(np.abs(nominal)) > 0.19  # the reference really moved the arm


def test_reset_holds_a_steady_state_away_from_zero() -> None:
    controller = make_angle_controller(PLANT, SPEC, theta0=0.1)
    out = controller.step(0.1, 0.1)
    assert out.Td == pytest.approx(PLANT.Km_J * 0.1, abs=1e-12)
    assert out.theta_nom == pytest.approx(0.1, abs=1e-15)


STEP_RAD = 0.1


def _saturating_step_response(conditioned: bool) -> tuple[np.ndarray, int]:
    """theta after a step to 0.1 rad and back, recruitment limited to r_max = 0.5; and the
    number of samples in which the linearizer could not deliver Td."""
    options = LinearizerOptions(r_max=0.5)
    plant = NominalPlant(PLANT, arm="continuous", r_max=options.r_max)
    linearizer = LinearizingController(PLANT, options)
    controller = make_angle_controller(PLANT, SPEC)
    achieved = None
    theta = []
    saturated = 0
    for k in range(500):
        now = plant.sample()
        reference = STEP_RAD if k < 250 else 0.0
        command = controller.step(reference, now.theta, achieved if conditioned else None)
        out = linearizer.step(command.Td, 0.0, now.theta, now.theta_dot)
        achieved = out.T_achievable
        saturated += not out.feasible
        plant.step(out.r1, out.r2)
        theta.append(now.theta)
    return np.asarray(theta), saturated


def test_no_wind_up_when_the_linearizer_saturates() -> None:
    conditioned, saturated = _saturating_step_response(conditioned=True)
    unconditioned, _ = _saturating_step_response(conditioned=False)
    assert saturated >= 10  # the steps really drive r_1 and r_2 into their bound
    overshoot = conditioned[:250].max() - STEP_RAD
    wound_up_overshoot = unconditioned[:250].max() - STEP_RAD
    assert overshoot < 0.005  # 5 % of the step
    assert wound_up_overshoot > 5 * overshoot
    # Recovery after the reference returns to 0: within 0.5 mrad 3 s (83 samples) later.
    assert np.max(np.abs(conditioned[250 + 83 :])) < 5e-4


def test_design_rejects_overdamped_specification() -> None:
    with pytest.raises(ValueError, match="d"):
        AngleControllerParameters(d=1.2)
