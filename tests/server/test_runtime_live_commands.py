"""The runtime's live-control commands refuse, at their tick boundary, what the state rules
out, and change nothing then."""

from __future__ import annotations

import pytest

from devices.simulated import load_subject_config
from server.runtime.headless import simulated_station
from server.runtime.runtime import CommandRefused
from server.safety.events import EventKind

SEED = 7


def test_a_hold_outside_angle_control_is_refused_and_changes_nothing() -> None:
    runtime = simulated_station(load_subject_config("nominal"), seed=SEED).runtime
    runtime.run_ticks(2)  # its protocol starts with a λ-range calibration
    refused = runtime.hold_setpoints(0.1, None)
    runtime.run_ticks(1)
    with pytest.raises(
        CommandRefused,
        match="need a running angle control; the pipeline is in lambda_range_calibration",
    ):
        refused.result(timeout=0)
    assert not runtime.setpoint_override.holding
    assert EventKind.SETPOINTS_MANUAL not in [event.kind for event in runtime.events.drain()]


def test_a_reconfiguration_of_a_stale_configuration_is_refused() -> None:
    runtime = simulated_station(load_subject_config("nominal"), seed=SEED).runtime
    pipeline = runtime.tick.pipeline
    read = pipeline.config
    applied = read.with_lambda_gain(1, 0.2)  # e.g. a tuning result applied meanwhile
    runtime.reconfigure(applied)
    runtime.run_ticks(1)
    stale = runtime.reconfigure(read.with_lambda_gain(1, 0.3), based_on=read)
    runtime.run_ticks(1)
    with pytest.raises(CommandRefused, match="configuration changed since it was read"):
        stale.result(timeout=0)
    assert pipeline.config is applied
    fresh = runtime.reconfigure(applied.with_lambda_gain(1, 0.3), based_on=applied)
    runtime.run_ticks(1)
    fresh.result(timeout=0)
    assert pipeline.config.muscle(1).lambda_gain == 0.3
