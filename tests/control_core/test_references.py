"""References on the Ta grid: sample for sample, or zero-order hold."""

from __future__ import annotations

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from control_core.references import (
    Constant,
    Ramp,
    ReferenceShape,
    Samples,
    Sine,
    Steps,
    Trapezoid,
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


_LEVEL = st.floats(-1.0, 1.0)
_TIME = st.floats(0.0, 5.0)
_SHAPES = st.one_of(
    st.builds(Constant, _LEVEL),
    st.builds(
        Steps, st.lists(_LEVEL, min_size=1, max_size=5).map(tuple), st.floats(0.05, 2.0)
    ),
    st.builds(Sine, _LEVEL, st.floats(0.01, 5.0), _LEVEL, st.floats(-6.3, 6.3), _TIME),
    st.builds(Ramp, _LEVEL, _LEVEL, st.floats(0.05, 5.0), _TIME),
    st.builds(
        Trapezoid, _LEVEL, _LEVEL, _TIME, _TIME, _TIME, st.floats(0.05, 2.0),
        st.integers(1, 4), _TIME,
    ),
    st.lists(_LEVEL, min_size=1, max_size=6).map(
        lambda values: Samples(tuple(0.5 * k for k in range(len(values))), tuple(values))
    ),
)  # fmt: skip


@given(shape=_SHAPES)
def test_every_value_of_a_shape_lies_within_its_bounds(shape: ReferenceShape) -> None:
    """The range check of a protocol relies on bounds() alone, never on samples."""
    low, high = shape.bounds()
    values = [shape.value_at(k * Ta) for k in range(400)]  # 14.4 s, past every shape's end
    assert low - 1e-12 <= min(values)
    assert max(values) <= high + 1e-12


def test_shapes_hold_their_last_value_after_their_end() -> None:
    far = 4 * 3600.0
    assert Steps((0.1, 0.2), 1.0).value_at(far) == 0.2
    assert Ramp(0.0, 0.3, 2.0, start_s=1.0).value_at(far) == 0.3
    assert Trapezoid(-0.1, 0.4, 1.0, 1.0, 1.0, repetitions=2).value_at(far) == -0.1
    assert Samples((0.0, 1.0), (0.5, 0.7)).value_at(far) == 0.7
    assert Sine(0.2, 0.5, offset=0.1, start_s=2.0).value_at(1.0) == 0.1  # before its start
