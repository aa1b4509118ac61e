"""End to end: the subject-driven emulated station under the station tick, in wall-clock time.

``tests/data/stations/emulated_subject.toml``: one virtual subject behind the RehaStim 2, EMG,
Razor and encoder emulators; the real drivers (RehaStim2Session, FramedEmgAmplifier, the
FusedAngleSource over RazorImu and FramedAngleEncoder) talk to them over ptys, and
:class:`server.runtime.tick.StationTick` runs the pipeline and the stimulation guard on them,
assembled as :mod:`server.simulation` does on the simulated rig.

The ticks follow the stimulus clock as the runtime's do
(:class:`server.runtime.tick_source.TickClock`): each starts when the EMG frame of the last
pulse arrives, so each tick reads one new frame. Wall-clock scheduling makes single ticks
jitter, so the assertions are on the λ-range calibration as a whole (about 6 s:
baseline, ramp up, ramp down) with margins far from the values measured here and on the
simulated rig (feature 4.8e-6 V → 6.9e-4 V, θ up to 0.227 rad), not on individual samples.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from control_core.pipeline import ControlPipeline, PipelineConfig, PipelinePhase, Setpoints
from control_core.signals import SAMPLE_PERIOD_S, PulseCommand
from devices.framed.driver import FramedEmgAmplifier
from devices.framed.emg_emulator import EmgEmulator
from devices.fusion.driver import FusedAngleSource
from devices.interfaces import (
    DeviceState,
    DeviceTimeout,
)
from devices.rehastim2.emulator import RehaStim2Emulator
from devices.rehastim2.session import RehaStim2Session
from devices.station import build_station, load_station_config
from devices.stimulator_session import CommandCancelled
from server.runtime.tick import StationDevices, StationTick
from server.runtime.tick_source import NO_FRAMES, TickClock
from server.safety.guard import StimulationGuard
from server.simulation import SIMULATION_CHANNEL_LIMITS, true_parameters
from tests import budgets
from tests.waiting import wait_until

STATION = Path(__file__).parent.parent / "data" / "stations" / "emulated_subject.toml"
START_TIMEOUT_S = 2.0
#: Enough for the calibration on muscle 1: ramp-in, 54 baseline, 81 up, 27 down ticks.
TICKS = 200
IDLE_DEADLINE_S = 2.0


@pytest.mark.timing  # the ticks follow the wall clock: a loaded host misses frames
def test_subject_moves_under_the_real_drivers_and_stop_reaches_the_emulator() -> None:
    config = load_station_config(STATION)
    with build_station(config) as station:
        assert isinstance(station.stimulator, RehaStim2Session)
        assert isinstance(station.emg, FramedEmgAmplifier)
        assert isinstance(station.angle, FusedAngleSource)
        drive = station.drive
        assert drive is not None
        emulators = {item.role: item.emulator for item in station.emulators}
        stimulator_emulator = emulators["stimulator"]
        assert isinstance(stimulator_emulator, RehaStim2Emulator)
        devices = StationDevices(*station.runtime())

        subject = drive.subject.config
        pipeline = ControlPipeline(PipelineConfig(parameters=true_parameters(subject)))
        guard = StimulationGuard(
            devices.stimulator.limits, dict.fromkeys(devices.channels, SIMULATION_CHANNEL_LIMITS)
        )
        tick = StationTick(devices, pipeline, guard)

        devices.stimulator.connect(START_TIMEOUT_S)
        assert devices.stimulator.init(list(devices.channels), SAMPLE_PERIOD_S, 0.5) == (
            pytest.approx(SAMPLE_PERIOD_S)
        )
        devices.emg.start(START_TIMEOUT_S)
        devices.angle.start(START_TIMEOUT_S)
        # Run the channel list at zero from the start: every period is then a stimulus with
        # its trigger, so the ticks have frames to follow (arming starts at zero).
        zero = dict.fromkeys(devices.channels, PulseCommand(current_mA=0.0, pulse_width_us=0.0))
        devices.stimulator.update(zero, 0.5)
        guard.arm()

        # Ticks on the stimulus clock, as the runtime's: each starts when the frame of the last
        # pulse arrives (the first one after a tick on the timer).
        tick_clock = TickClock(tick.clock, round(SAMPLE_PERIOD_S * 1e9), devices.emg)
        setpoints = Setpoints(phase=PipelinePhase.LAMBDA_RANGE_CALIBRATION, muscle=1)
        records: list[dict[str, float]] = []
        missed = 0
        for _ in range(TICKS + budgets.EMULATED_MISSED_TICKS):
            if len(records) == TICKS:
                break
            start = tick_clock.next_tick(devices.stimulator.state is DeviceState.STIMULATING)
            budget_end = tick.budget_end_ns(start.deadline_ns)
            try:
                if start.frames is not NO_FRAMES:  # a frame's tick: the pipeline steps
                    step = pipeline.step(tick.measure(budget_end, start.frames), setpoints)
                    records.append(tick.actuate(step, budget_end_ns=budget_end))
                else:
                    missed += start.missing_frames > 0  # the watchdog's tick of a lost frame
            except (DeviceTimeout, CommandCancelled):
                # The host was late (a loaded machine): the tick's 30 ms device budget ran
                # out before an angle or an acknowledgement. A stimulator that missed an ack
                # deadline stops itself (safety); it is initialised again, as a re-arm would,
                # and the ticks follow the frames of its new channel list.
                missed += 1
                devices.stimulator.stop(budgets.EMULATED_STOP_S)
                devices.stimulator.init(list(devices.channels), SAMPLE_PERIOD_S, 0.5)
                devices.stimulator.update(zero, 0.5)
            tick_clock.end_tick(start, tick.clock.now_ns())

        stop_called = time.monotonic()
        devices.stimulator.stop(budgets.EMULATED_STOP_S)
        assert stimulator_emulator.stop_received.is_set()
        stop_latency_s = stimulator_emulator.received("stop")[-1].t_s - stop_called
        assert devices.stimulator.state is DeviceState.READY
        assert not stimulator_emulator.stimulating

        # Without stimulation the subject keeps evolving: zero-pulse steps every Ta, and
        # the EMG stream carries no more triggers.
        stimuli = drive.stimuli
        idle = drive.idle_steps
        wait_until(lambda: drive.idle_steps >= idle + 10, IDLE_DEADLINE_S)
        assert drive.stimuli == stimuli
        emg_emulator = emulators["emg"]
        assert isinstance(emg_emulator, EmgEmulator)
        assert emg_emulator.stimuli == stimuli  # EMG trigger k was stimulator stimulus k
        late_triggers = emg_emulator.late_triggers

    v1 = np.array([r["v1"] for r in records])
    feature1 = np.array([r["feature1"] for r in records])
    theta = np.array([r["theta"] for r in records])
    current1 = np.array([r["stim_current_mA1"] for r in records])
    width2 = np.array([r["stim_pulse_width_us2"] for r in records])
    baseline = feature1[(v1 > 0) & (v1 <= 0.05 + 1e-9)]
    peak = feature1[v1 >= 0.9]
    print(
        f"feature1 baseline {np.median(baseline):.3g} V, at v1 >= 0.9 {np.median(peak):.3g} V; "
        f"theta max {theta.max():.3f} rad; Stop after {1e3 * stop_latency_s:.1f} ms; "
        f"late EMG triggers {late_triggers}; missed ticks {missed} (frames missing "
        f"{tick_clock.missing_frames}, late {tick_clock.late_frames})"
    )
    assert len(records) == TICKS
    # The open-loop ramp went up to full intensity on muscle 1 only, through the guard.
    assert v1.max() == pytest.approx(1.0)
    assert current1.max() == pytest.approx(20.0)
    assert np.all(width2 == 0.0)
    # λ̂'s feature rises with v: the subject's M-waves came back through the EMG driver.
    assert len(baseline) > 20
    assert len(peak) > 5
    assert np.median(baseline) < 2e-5
    assert np.median(peak) > 4e-4
    # The arm moved towards adduction (theta > 0) under the anterior deltoid, seen through
    # the encoder + Razor fusion.
    assert theta[0] == pytest.approx(0.0, abs=0.01)
    assert theta.max() > 0.15
    assert 0 <= stop_latency_s < budgets.EMULATED_STOP_S
    result = pipeline.results.muscle(1)
    assert result.lambda_range is not None, result.lambda_range_failure
    assert result.lambda_range.snr > 100
