"""The session's safe range: the model's ]θmax2, θmax1[ shrunk by 10 %, intersected with the
clinician's range of motion; it always contains the rest angle, never exceeds the clinician's."""

from __future__ import annotations

from dataclasses import replace

import pytest

from control_core.errors import ParameterError
from control_core.parameters import PRESETS
from server.safety.supervisor import SupervisorConfig

PLANT = PRESETS["table-1b"].plant
"""]−2.61, 1.047[ shrunk by 0.3657 at each end: −2.2443 .. 0.6813 rad."""
MODEL_RANGE = (-2.2443, 0.6813)


def test_without_a_clinician_range_the_model_range_applies() -> None:
    assert SupervisorConfig.for_plant(PLANT).angle_range_rad == pytest.approx(MODEL_RANGE)


def test_the_clinicians_range_narrows_the_safe_range() -> None:
    config = SupervisorConfig.for_plant(PLANT, clinician_range_rad=(-0.5, 0.4))
    assert config.angle_range_rad == (-0.5, 0.4)


def test_a_model_narrows_the_clinicians_range_but_never_widens_it() -> None:
    """Upper end from the model (0.6813 < 1.2), lower end from the clinician (−1.0 > −2.2443)."""
    config = SupervisorConfig.for_plant(PLANT, clinician_range_rad=(-1.0, 1.2))
    assert config.angle_range_rad == pytest.approx((-1.0, MODEL_RANGE[1]))


@pytest.mark.parametrize("explicit", [(-0.6, 0.3), (-0.5, 0.41), (-2.0, 0.6)])
def test_a_range_wider_than_the_clinicians_is_refused(explicit: tuple[float, float]) -> None:
    """A saved session's range (inside the model's) that leaves the clinician's is refused."""
    with pytest.raises(
        ParameterError, match=r"clinician's range of motion -0.5 \.\. 0.4 rad"
    ) as info:
        SupervisorConfig.for_plant(PLANT, explicit, clinician_range_rad=(-0.5, 0.4))
    assert info.value.field == "angle_range_rad"


def test_an_explicit_range_inside_both_is_kept() -> None:
    config = SupervisorConfig.for_plant(PLANT, (-0.5, 0.4), clinician_range_rad=(-0.5, 0.4))
    assert config.angle_range_rad == (-0.5, 0.4)


@pytest.mark.parametrize(
    ("theta_max1", "theta_max2", "field"),
    [(3.0, -0.2, "theta_max2"), (0.2, -3.0, "theta_max1")],
)
def test_a_model_whose_safe_range_leaves_out_the_rest_angle_is_refused(
    theta_max1: float, theta_max2: float, field: str
) -> None:
    """]−0.2, 3[ shrunk by 0.32: 0.12 .. 2.68 rad, which the arm at rest (0) lies outside."""
    plant = replace(PLANT, theta_max1=theta_max1, theta_max2=theta_max2)
    with pytest.raises(ParameterError, match="must contain the rest angle 0 rad") as info:
        SupervisorConfig.for_plant(plant, clinician_range_rad=(-1.0, 1.0))
    assert info.value.field == field


def test_an_explicit_range_must_contain_the_rest_angle() -> None:
    with pytest.raises(ParameterError, match="rest angle") as info:
        SupervisorConfig.for_plant(PLANT, (0.1, 0.5))
    assert info.value.field == "angle_range_rad"
