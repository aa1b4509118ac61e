"""Live setpoints reach a new target along the angle controller's nominal response."""

from __future__ import annotations

import math

import numpy as np
import pytest

from control_core.errors import ParameterError
from control_core.joint_angle import design_angle_controller, make_angle_controller
from control_core.parameters import PRESETS
from control_core.pipeline import PipelinePhase, Setpoints
from control_core.reference_shaping import (
    NominalResponseShaper,
    OverrideMode,
    SetpointOverride,
)

SUBJECT = PRESETS["table-1b"]
DESIGN = design_angle_controller(SUBJECT.plant, SUBJECT.controller)
ANGLE = PipelinePhase.ANGLE_CONTROL
LARGEST = NominalResponseShaper.for_design(DESIGN).max_change_per_unit_step()
"""The largest change per tick of a unit step's nominal response (4.6 %)."""


def _response(shaper: NominalResponseShaper, target: float, ticks: int) -> np.ndarray:
    return np.array([shaper.step(target) for _ in range(ticks)])


def test_the_shaper_is_the_controllers_nominal_response_without_its_delay() -> None:
    shaper = NominalResponseShaper.for_design(DESIGN)
    controller = make_angle_controller(SUBJECT.plant, SUBJECT.controller)
    shaped = _response(shaper, 0.1, 200)
    nominal = np.array([controller.step(0.1, 0.0).theta_nom for _ in range(202)])
    np.testing.assert_allclose(shaped, nominal[2:], atol=1e-15)


def test_a_step_is_reached_monotonically_with_a_bounded_change_per_tick() -> None:
    shaper = NominalResponseShaper.for_design(DESIGN, y0=0.05)
    y = _response(shaper, 0.15, 250)  # 9 s
    steps = np.diff(np.concatenate([[0.05], y]))
    assert np.all(steps > 0.0)  # monotone: no overshoot past the target
    assert y[-1] == pytest.approx(0.15, abs=1e-5)
    # Within 2 % after 2.5 s (s1 = -3 1/s dominates: exp(-3 t) · 4 ≤ 0.02 at t ≈ 1.8 s).
    assert abs(y[round(2.5 / DESIGN.Ta)] - 0.15) < 0.02 * 0.1
    # The largest change per tick: 4.6 % of the step (a naive jump moves all of it at once).
    largest = shaper.max_change_per_unit_step()
    assert largest == LARGEST
    assert largest == pytest.approx(0.0456, abs=1e-4)
    assert steps.max() == pytest.approx(largest * 0.1, rel=1e-12)
    assert steps[0] == pytest.approx((1 - DESIGN.e1) * (1 - DESIGN.e2) * 0.1)


@pytest.mark.parametrize("pole", [0.0, 1.0, -0.5, math.nan])
def test_the_shaper_needs_real_stable_poles(pole: float) -> None:
    with pytest.raises(ParameterError, match="e1"):
        NominalResponseShaper(pole, 0.8)


def _protocol(theta_ref: float, Tcc_d: float = 0.05) -> Setpoints:
    return Setpoints(phase=ANGLE, theta_ref=theta_ref, Tcc_d=Tcc_d)


def _step(override: SetpointOverride, base: Setpoints | None) -> Setpoints:
    setpoints = override.step(base)
    assert setpoints is not None
    return setpoints


def test_a_hold_starts_where_the_protocol_was_and_keeps_an_absent_value() -> None:
    override = SetpointOverride(DESIGN)
    assert override.step(_protocol(0.02)) == _protocol(0.02)  # passes through
    override.hold(theta_ref=0.12, Tcc_d=None)
    assert override.holding
    held = [_step(override, None) for _ in range(300)]
    thetas = np.array([s.theta_ref for s in held])
    assert all(s.phase is ANGLE and s.Tcc_d == pytest.approx(0.05) for s in held)
    assert thetas[0] - 0.02 == pytest.approx((1 - DESIGN.e1) * (1 - DESIGN.e2) * 0.1)
    assert np.abs(np.diff(thetas)).max() <= LARGEST * 0.1 + 1e-9
    assert thetas[-1] == pytest.approx(0.12, abs=1e-6)
    # A new target while holding continues from where the reference is (no restart).
    override.hold(theta_ref=None, Tcc_d=0.2)
    nxt = _step(override, None)
    assert nxt.theta_ref == pytest.approx(0.12, abs=1e-6)
    assert 0.05 < nxt.Tcc_d < 0.05 + LARGEST * 0.15 + 1e-9


def test_the_return_to_the_protocol_is_bumpless_and_then_exact() -> None:
    override = SetpointOverride(DESIGN)
    override.step(_protocol(0.0))
    override.hold(theta_ref=0.1, Tcc_d=0.1)
    for _ in range(300):
        last = _step(override, None)
    override.release()
    assert override.mode is OverrideMode.RETURNING
    # The protocol's reference moves meanwhile (a ramp): the output follows it plus an offset
    # that decays from the manual value's along the nominal response.
    out = []
    for k in range(400):
        base = _protocol(0.001 * k, 0.0)
        out.append((base, _step(override, base)))
    offsets = np.array([s.theta_ref - b.theta_ref for b, s in out])
    assert offsets[0] == pytest.approx(last.theta_ref - 0.0, rel=0.02)
    assert np.all(np.diff(offsets) <= 0.0)
    changes = np.diff(np.array([last.theta_ref] + [s.theta_ref for _, s in out]))
    assert np.abs(changes).max() <= LARGEST * 0.1 + 0.001 + 1e-9
    assert override.mode is OverrideMode.PROTOCOL
    assert out[-1][1] == out[-1][0]  # exactly the protocol's once settled


def test_a_return_into_another_phase_leaves_the_switch_to_the_pipeline() -> None:
    override = SetpointOverride(DESIGN)
    override.step(_protocol(0.0))
    override.hold(theta_ref=0.1, Tcc_d=None)
    _step(override, None)
    override.release()
    rest = Setpoints()
    assert override.step(rest) == rest
    assert override.mode is OverrideMode.PROTOCOL


@pytest.mark.parametrize(
    ("theta", "tcc", "field"), [(math.nan, None, "theta_ref_rad"), (None, -0.1, "Tcc_d")]
)
def test_a_bad_target_changes_nothing(theta: float | None, tcc: float | None, field: str) -> None:
    override = SetpointOverride(DESIGN)
    _step(override, _protocol(0.0))
    with pytest.raises(ParameterError, match=field):
        override.hold(theta_ref=theta, Tcc_d=tcc)
    assert override.mode is OverrideMode.PROTOCOL  # not even the hold began
    override.hold(theta_ref=0.1, Tcc_d=None)
    with pytest.raises(ParameterError, match=field):
        override.hold(theta_ref=theta, Tcc_d=tcc)
    assert (override.theta_target, override.Tcc_target) == (0.1, 0.05)
