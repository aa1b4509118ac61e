"""References on the Ta grid: sample for sample, or zero-order hold."""

from __future__ import annotations

import numpy as np

from control_core.references import (
    default_angle_reference,
    default_torque_reference,
    on_sample_grid,
    to_sample_grid,
)

Ta = 0.036


def test_reference_on_the_grid_is_used_sample_for_sample() -> None:
    t = np.arange(10) * Ta + 1e-9  # "up to rounding"
    values = np.linspace(0.0, 1.0, 10)
    assert on_sample_grid(t, Ta)
    reference = to_sample_grid(t, {"Td": values}, Ta)
    np.testing.assert_array_equal(reference.signals["Td"], values)
    np.testing.assert_allclose(reference.t, np.arange(10) * Ta, atol=1e-15)


def test_other_sample_times_are_held() -> None:
    t = np.array([0.0, 0.1, 0.25, 0.3])
    values = np.array([1.0, 2.0, 3.0, 4.0])
    assert not on_sample_grid(t, Ta)
    reference = to_sample_grid(t, {"Td": values}, Ta)
    # Grid 0, 0.036, ..., 0.288: each takes the last sample at or before it.
    np.testing.assert_allclose(reference.t, np.arange(9) * Ta)
    np.testing.assert_array_equal(reference.signals["Td"], [1, 1, 1, 2, 2, 2, 2, 3, 3])


def test_a_sample_exactly_on_a_grid_point_is_taken_at_that_point() -> None:
    t = np.array([0.0, 2 * Ta, 2.5 * Ta])
    reference = to_sample_grid(t, {"x": np.array([0.0, 5.0, 7.0])}, Ta)
    np.testing.assert_array_equal(reference.signals["x"], [0.0, 0.0, 5.0])


def test_missing_grid_steps_are_not_sample_for_sample() -> None:
    assert not on_sample_grid(np.array([0.0, Ta, 3 * Ta]), Ta)


def test_default_profiles_start_at_rest() -> None:
    torque = default_torque_reference(Ta)
    assert torque.signals["Td"][0] == 0.0
    assert torque.signals["Tcc_d"][0] == 0.0
    assert np.all(torque.signals["Tcc_d"] >= 0.0)
    angle = default_angle_reference(Ta)
    assert angle.signals["theta_ref"][0] == 0.0
    assert np.abs(angle.signals["theta_ref"]).max() == 0.2
