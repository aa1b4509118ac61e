"""The station's guard takes its device limits from the configured stimulator.

A ScienceMode 1 station (the real RehaStim 1 driver on the byte-level emulator) guards in the
RehaStim 1's 2 mA steps, so the driver, which refuses every value off its resolution, accepts
every pulse of a ramp up to the clinician's (off-grid) limits; a simulated station and the
headless runtime guard with the simulated stimulator's limits.
"""

from __future__ import annotations

import numpy as np

from control_core.pipeline import PipelineConfig
from control_core.signals import PulseCommand
from devices.interfaces import DeviceState
from devices.rehastim1 import codec as sm1
from devices.simulated import load_subject_config
from devices.simulated.rig import SIMULATED_STIMULATOR_LIMITS
from devices.station import station_config_from_mapping
from server.runtime.headless import simulated_station
from server.safety.limits import ChannelLimits
from server.safety.supervisor import SupervisorConfig
from server.simulation import true_parameters
from server.station_service import RuntimePlan, Station

SUBJECT = load_subject_config("nominal")
PERIOD_S = 0.036
TIMEOUT_S = 1.0
RAMP_TICKS = 40
REQUEST = {
    1: PulseCommand(current_mA=30.0, pulse_width_us=300.0),
    2: PulseCommand(current_mA=25.0, pulse_width_us=280.0),
}
#: Clinician figures off the RehaStim 1's grid: the wire must stay at or below each of them.
LIMITS = ChannelLimits(
    max_current_mA=19.5,
    max_pulse_width_us=333.3,
    max_charge_nC=4321.0,
    max_current_slew_mA_per_pulse=2.6,
    max_pulse_width_slew_us_per_pulse=25.3,
)


def _plan() -> RuntimePlan:
    parameters = true_parameters(SUBJECT)
    return RuntimePlan(
        PipelineConfig(parameters=parameters),
        {1: LIMITS, 2: LIMITS},
        SupervisorConfig.for_plant(parameters.plant),
    )


def test_a_sciencemode1_station_guards_in_2_mA_steps() -> None:
    config = station_config_from_mapping(
        {"stimulator": {"driver": "emulated", "emulator": "rehastim1"}}
    )
    station = Station.from_config("sm1", config, virtual=True)
    sent: list[dict[int, PulseCommand]] = []
    try:
        assert station.stimulator_limits == sm1.LIMITS
        guard = station.begin(1, _plan()).tick.guard
        assert guard.device == sm1.LIMITS
        stimulator = station.devices.stimulator
        stimulator.init(list(station.channels), PERIOD_S, TIMEOUT_S)
        guard.arm()
        for _ in range(RAMP_TICKS):  # the tick's path: guard, then the driver, which never rounds
            sent.append(guard.apply(REQUEST).pulses)
            stimulator.update(sent[-1], TIMEOUT_S)
        assert stimulator.state is DeviceState.STIMULATING
    finally:
        station.close("test over")
    current = np.array([[p.current_mA for p in tick.values()] for tick in sent])
    width = np.array([[p.pulse_width_us for p in tick.values()] for tick in sent])
    assert current.max() == 18.0  # 19.5 mA rounded down to the 2 mA grid
    assert np.all(current % 2.0 == 0.0)
    assert np.all(width % 1.0 == 0.0)
    assert np.all(current * width <= LIMITS.max_charge_nC)
    assert np.all(np.diff(current, axis=0) <= LIMITS.max_current_slew_mA_per_pulse)
    assert np.all(np.diff(width, axis=0) <= LIMITS.max_pulse_width_slew_us_per_pulse)
    assert width.max() == 240.0  # 4321 nC / 18 mA = 240.06 us


def test_simulated_stations_guard_with_the_simulated_stimulators_limits() -> None:
    station = Station.from_config("simulated", virtual=True)
    try:
        assert station.stimulator_limits is SIMULATED_STIMULATOR_LIMITS
        runtime = station.begin(1, _plan())
        assert runtime.tick.guard.device is SIMULATED_STIMULATOR_LIMITS
    finally:
        station.close("test over")
    headless = simulated_station(SUBJECT, seed=1, eemg_mode="feature", duration_s=1.0)
    assert headless.runtime.tick.guard.device is SIMULATED_STIMULATOR_LIMITS
