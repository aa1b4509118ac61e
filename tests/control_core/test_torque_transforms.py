"""Eqs. (2)-(5): the inverse transforms reproduce any Td and any Tcc_d >= 0."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from control_core.torque_transforms import (
    accelerating_torque,
    cocontraction_torque,
    muscle_torques,
)

torques = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False)
cocontractions = st.floats(min_value=0.0, max_value=1e6, allow_nan=False)


@given(Td=torques, Tcc_d=cocontractions)
def test_inverse_transforms_reproduce_the_demand(Td: float, Tcc_d: float) -> None:
    T1, T2 = muscle_torques(Td, Tcc_d)
    assert T1 >= 0.0 >= T2
    assert accelerating_torque(T1, T2) == pytest.approx(Td, rel=1e-12, abs=1e-9)
    assert cocontraction_torque(T1, T2) == pytest.approx(Tcc_d, rel=1e-12, abs=1e-9)


def test_the_agonist_carries_the_accelerating_torque() -> None:
    assert muscle_torques(0.3, 0.1) == (pytest.approx(0.4), -0.1)
    assert muscle_torques(-0.3, 0.1) == (0.1, pytest.approx(-0.4))
    assert muscle_torques(0.0, 0.0) == (0.0, 0.0)


def test_negative_cocontraction_is_rejected() -> None:
    with pytest.raises(ValueError, match="Tcc_d"):
        muscle_torques(0.1, -0.01)
