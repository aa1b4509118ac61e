"""Eqs. (7)-(11): the two-step torque function and its inverse agree with the muscle path."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from control_core.muscle import MusclePath, muscle_pair
from control_core.parameters import PRESETS

unit = st.floats(min_value=0.0, max_value=1.0)


@given(lam=unit, sigma=unit, r=st.floats(min_value=-2.0, max_value=3.0))
def test_two_step_torque_predicts_the_path(lam: float, sigma: float, r: float) -> None:
    """T_i(k+2) = T_i(r_i(k)) for a constant torque factor (eq. 10)."""
    path = MusclePath(a=0.678, b=0.811, ks=4.84, theta_max=0.52, lam=lam, sigma=sigma)
    f = path.torque_factor(0.1)
    predicted = path.two_step(f).torque(r)
    path.step(r)
    path.step(0.123)  # r(k+1) cannot reach sigma(k+2)
    assert path.torque(0.1) == pytest.approx(predicted, rel=1e-12, abs=1e-14)


@given(lam=unit, sigma=unit, u=st.floats(min_value=-5.0, max_value=5.0))
def test_inverse_is_exact(lam: float, sigma: float, u: float) -> None:
    """R_i inverts T_i for either sign of f (eq. 11)."""
    for path in muscle_pair(PRESETS["table-1b"].plant):
        path.lam, path.sigma = lam, sigma
        two_step = path.two_step(path.torque_factor(-0.2))
        assert two_step.torque(two_step.inverse(u)) == pytest.approx(u, rel=1e-12, abs=1e-12)


def test_minimum_torque_is_the_torque_at_zero_recruitment() -> None:
    path = MusclePath(a=0.678, b=0.65, ks=1.188, theta_max=1.047, lam=0.4, sigma=0.3)
    f = path.torque_factor(0.0)
    expected = f * (0.678 * (0.678 * 0.3 + 0.322 * 0.4) + 0.322 * 0.65 * 0.4)
    two_step = path.two_step(f)
    assert two_step.minimum == pytest.approx(expected, rel=1e-14)
    assert two_step.torque(0.0) == two_step.minimum
    assert two_step.slope == pytest.approx(f * 0.322 * 0.35, rel=1e-12)
