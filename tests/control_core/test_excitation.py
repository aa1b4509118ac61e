"""The identification phase's excitation: the PRBS of each segment, the stop at the safe range's
edge with its hysteresis, and the pipeline's identification phase following the PRBS with the
closed λ-loops."""

from __future__ import annotations

import math

import pytest

from control_core.errors import ParameterError
from control_core.identification.excitation import (
    RELEASE_FRACTION,
    STOP_FRACTION,
    ExcitationPlayer,
    IdentificationExcitation,
)
from control_core.identification.quality import Verdict

TA = 0.036
DESIGN = IdentificationExcitation(
    segment_s=3.6, hold_s=0.36, low=0.05, high=0.9, co_contraction=(0.0, 0.2), seed=5,
    stop_range_rad=(-0.5, 0.4),
)  # fmt: skip
TICKS_PER_SEGMENT = 100


def _played(design: IdentificationExcitation, theta: float = 0.0) -> list[tuple[float, float]]:
    player = ExcitationPlayer(design, TA)
    return [
        (out.r_lambda1, out.r_lambda2)
        for out in (player.step(theta) for _ in range(6 * TICKS_PER_SEGMENT))
    ]


def test_each_segment_drives_its_muscles_above_its_floor() -> None:
    played = _played(DESIGN)
    expected = [("1", 0.0), ("2", 0.0), ("both", 0.2), ("1", 0.2), ("2", 0.2), ("both", 0.0)]
    for i, (muscles, floor) in enumerate(expected):
        rows = played[i * TICKS_PER_SEGMENT : (i + 1) * TICKS_PER_SEGMENT]
        for muscle in (1, 2):
            values = {row[muscle - 1] for row in rows}
            if muscles in (str(muscle), "both"):
                assert values == {max(0.05, floor), 0.9}
            else:
                assert values == {floor}


def test_the_bits_are_held_and_independent_and_repeat_for_a_seed() -> None:
    played = _played(DESIGN)
    both = played[2 * TICKS_PER_SEGMENT : 3 * TICKS_PER_SEGMENT]
    # 10 bits of 10 ticks each: r_λ changes only at multiples of 10 ticks.
    changes = [k for k in range(1, len(both)) if both[k][0] != both[k - 1][0]]
    assert changes
    assert all(k % 10 == 0 for k in changes)
    assert [row[0] for row in both] != [row[1] for row in both]
    assert _played(DESIGN) == played
    other = IdentificationExcitation(3.6, 0.36, 0.05, 0.9, (0.0, 0.2), 6, (-0.5, 0.4))
    assert _played(other) != played


def test_the_stop_drops_the_pushing_muscle_until_the_angle_is_back() -> None:
    player = ExcitationPlayer(DESIGN, TA)
    high = DESIGN.stop_range_rad[1]
    below = STOP_FRACTION * high - 1e-3
    assert not player.step(below).stopped1
    stopped = player.step(STOP_FRACTION * high)
    assert stopped.stopped1
    assert stopped.r_lambda1 == 0.0  # the floor of segment 1
    # Between the release and the stop angle it stays stopped (hysteresis) ...
    assert player.step(0.5 * (RELEASE_FRACTION + STOP_FRACTION) * high).stopped1
    # ... and is released at the release angle; muscle 2 was never stopped.
    released = player.step(RELEASE_FRACTION * high)
    assert not released.stopped1
    assert not released.stopped2
    assert player.step(STOP_FRACTION * DESIGN.stop_range_rad[0]).stopped2


def test_a_lost_angle_changes_no_stop() -> None:
    player = ExcitationPlayer(DESIGN, TA)
    player.step(0.39)
    assert player.step(None).stopped1
    assert player.step(math.nan).stopped1


def test_the_expected_quality_follows_the_duration() -> None:
    def expected(segment_s: float) -> Verdict:
        design = IdentificationExcitation(segment_s, 0.6, 0.05, 0.9, (0.0, 0.2), 1)
        return design.expected_quality().verdict

    # 6 segments, 70 % fitted: good from 40 s of fit part, usable from 30 s in all.
    assert expected(9.6) is Verdict.GOOD
    assert expected(9.5) is Verdict.USABLE
    assert expected(5.0) is Verdict.USABLE
    assert expected(4.9) is Verdict.REDO


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        ({"low": 0.9}, "high"),
        ({"high": 1.1}, "high"),
        ({"co_contraction": (0.0, 0.95)}, "co_contraction"),
        ({"segment_s": 0.0}, "segment_s"),
        ({"stop_range_rad": (0.1, 0.4)}, "stop_range_rad"),
    ],
)
def test_a_bad_design_names_its_field(changes: dict[str, object], field: str) -> None:
    fields: dict[str, object] = {
        "segment_s": 10.0, "hold_s": 0.6, "low": 0.05, "high": 0.9,
        "co_contraction": (0.0, 0.2), "seed": 1,
    }  # fmt: skip
    with pytest.raises(ParameterError) as raised:
        IdentificationExcitation(**(fields | changes))  # type: ignore[arg-type]
    assert raised.value.field == field
