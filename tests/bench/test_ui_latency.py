"""The UI latency benchmark's matching of a value a tab showed to the tick it came from."""

from __future__ import annotations

import numpy as np
import pytest

from bench.ui_latency import delays

WAKE_S = np.array([10.000, 10.036, 10.072, 10.108])
THETA = np.array([0.1001, 0.1104, 0.1204, 0.1104])


def test_a_value_is_matched_to_the_latest_tick_before_its_arrival_that_rounds_to_it() -> None:
    found = delays(WAKE_S, THETA, [(10.050, 0.1), (10.150, 0.11), (10.090, 0.11)])
    # 0.1 ← tick 0; 0.11 at 10.150 ← tick 3 (the latest 0.11), at 10.090 ← tick 1.
    assert found == pytest.approx([0.050, 0.042, 0.054])


def test_a_value_no_earlier_tick_had_is_left_out() -> None:
    # 0.12 arrives before its tick woke; 0.5 no tick had.
    assert delays(WAKE_S, THETA, [(10.060, 0.12), (10.200, 0.5)]) == []
