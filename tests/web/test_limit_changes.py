"""What counts as a raise of a set-up's limits (the subject panel confirms those first)."""

from __future__ import annotations

from web.panels.limit_changes import ANGLE_MAX, ANGLE_MIN, LimitChange, limit_changes

CURRENT = "ch1.max_current_mA"


def raised(old: dict[str, float | None], new: dict[str, float | None]) -> list[str]:
    return [change.key for change in limit_changes(old, new) if change.raises]


def test_a_higher_limit_is_a_raise_and_a_lower_one_is_not() -> None:
    assert raised({CURRENT: 25.0}, {CURRENT: 25.5}) == [CURRENT]
    assert raised({CURRENT: 25.0}, {CURRENT: 24.0}) == []
    assert limit_changes({CURRENT: 25.0}, {CURRENT: 25.0}) == []


def test_a_new_channel_is_a_raise_from_nothing() -> None:
    assert raised({}, {"ch3.max_pulse_width_us": 100.0}) == ["ch3.max_pulse_width_us"]
    assert LimitChange("ch3.max_pulse_width_us", None, 100.0).describe() == "none -> 100"


def test_the_range_of_motion_is_raised_by_widening_or_removing_it() -> None:
    none: dict[str, float | None] = {ANGLE_MIN: None, ANGLE_MAX: None}
    assert raised(none, {ANGLE_MIN: -0.2, ANGLE_MAX: 0.2}) == []  # narrows the model's range
    assert raised({ANGLE_MIN: -0.2, ANGLE_MAX: 0.2}, {ANGLE_MIN: -0.25, ANGLE_MAX: 0.1}) == [
        ANGLE_MIN
    ]
    assert raised({ANGLE_MIN: -0.2, ANGLE_MAX: 0.2}, {ANGLE_MIN: -0.1, ANGLE_MAX: 0.3}) == [
        ANGLE_MAX
    ]
    assert raised({ANGLE_MIN: -0.2, ANGLE_MAX: 0.2}, none) == [ANGLE_MIN, ANGLE_MAX]
