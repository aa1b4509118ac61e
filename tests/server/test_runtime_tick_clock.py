"""Ticks on the stimulus clock: the runtime follows the stimulator's frames, however its clock
drifts from the host's, with the host's timer as the watchdog; session time in the record.

The station is :mod:`tests.server.drifting_station` on the virtual clock: a stimulator on its
own crystal, the frame of each pulse one device period plus 15 ms after it, an angle sensor on
an absolute clock. Nothing sleeps: ten minutes of drift run in seconds.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from control_core.signals import SAMPLE_PERIOD_S
from devices.interfaces import DeviceTimeout, EmgFrames
from devices.simulated import load_subject_config
from devices.simulated.rig import make_simulated_rig
from server.runtime.assembly import assemble_runtime, start_devices
from server.runtime.clock import VirtualClock
from server.runtime.runtime import ControlRuntime
from server.runtime.tick import StationDevices
from server.runtime.tick_source import FRAME_MARGIN_S, NO_FRAMES
from server.safety.events import EventKind
from server.safety.supervisor import (
    DEFAULT_MAX_MISSING_FRAMES,
    FAULT_CODES,
    FaultKind,
    SupervisorState,
)
from server.simulation import simulation_plan
from tests.server.drifting_station import (
    ANGLE_CLOCK_OFFSET_S,
    ClockAngle,
    DriftingEmg,
    DriftingStimulator,
)

TEN_MINUTES_TICKS = round(600.0 / SAMPLE_PERIOD_S)
"""10 simulated minutes of ticks (16 667)."""
CLOCK_PPM = 200.0
"""How far the stimulator's crystal is off the host's: 0.12 s (3.3 periods) in 10 min."""


class DriftingStation:
    """A runtime over the drifting station's devices (not armed)."""

    def __init__(self, ppm: float, *, stimulus_locked: bool = True) -> None:
        self.clock = VirtualClock()
        self.stimulator = DriftingStimulator(self.clock, ppm)
        self.emg = DriftingEmg(self.clock, self.stimulator)
        self.angle = ClockAngle(self.clock)
        devices = StationDevices(
            self.stimulator, self.emg, self.angle, (1, 2), stimulus_locked_emg=stimulus_locked
        )
        plan = simulation_plan(load_subject_config("nominal"), devices.channels)
        self.runtime: ControlRuntime = assemble_runtime(
            devices, plan, device_limits=self.stimulator.limits, clock=self.clock
        )
        start_devices(devices)

    def arm(self) -> None:
        """Arm at the next tick boundary (one tick: it sends the first update)."""
        armed = self.runtime.arm("Dr. Clock")
        self.runtime.run_ticks(1)
        armed.result(0)

    def column(self, name: str) -> np.ndarray:
        ring = self.runtime.ring
        return ring.read(0).rows[:, ring.column(name)]


@pytest.mark.parametrize("ppm", [CLOCK_PPM, -CLOCK_PPM])
def test_ten_minutes_of_drift_without_a_missed_or_doubled_update(ppm: float) -> None:
    station = DriftingStation(ppm)
    station.arm()
    station.runtime.run_ticks(2)  # the timer's last tick, then the first frame's
    first_frame_s = station.column("wake_s")[-1]
    station.runtime.run_ticks(TEN_MINUTES_TICKS - 2)

    updates = station.stimulator.updates_per_pulse()
    # Stimulation ran the whole ten minutes (and the device did drift by ±0.12 s).
    assert station.runtime.supervisor.state is SupervisorState.ARMED
    elapsed_s = station.clock.now_ns() / 1e9
    assert len(updates) == pytest.approx(elapsed_s / SAMPLE_PERIOD_S * (1 + ppm * 1e-6), abs=3)
    # Every pulse after the first got exactly one update since the previous one.
    assert np.count_nonzero(updates == 0) == 0, "missed updates"
    assert np.count_nonzero(updates >= 2) == 0, "doubled updates"
    clock = station.runtime.tick_clock
    assert clock.frame_ticks == TEN_MINUTES_TICKS - 1  # the one after the arming tick: timer
    assert clock.missing_frames == 0
    assert clock.late_frames == 0
    # The ticks came at the stimulator's period, not the host's: over the run they moved
    # 0.12 s (3.3 periods) away from where the host's timer would have put them.
    wake = station.column("wake_s")
    np.testing.assert_allclose(np.diff(wake), SAMPLE_PERIOD_S / (1 + ppm * 1e-6), rtol=0, atol=2e-9)
    host_timer_s = (TEN_MINUTES_TICKS - 2) * SAMPLE_PERIOD_S
    frames_s = wake[-1] - first_frame_s
    assert (host_timer_s - frames_s) * np.sign(ppm) == pytest.approx(0.12, abs=0.001)


class LatestFrameEmg(DriftingEmg):
    """The frame there is at the tick, if any, without waiting for one: a host-timer loop."""

    def read_frames(self, timeout_s: float) -> EmgFrames:
        try:
            return super().read_frames(0.0)
        except DeviceTimeout:
            return NO_FRAMES


@pytest.mark.parametrize(("ppm", "slip"), [(CLOCK_PPM, "missed"), (-CLOCK_PPM, "doubled")])
def test_on_the_host_timer_the_same_drift_slips_updates_against_the_pulses(
    ppm: float, slip: str
) -> None:
    """What the frames prevent: the 0.12 s drift of 10 min is 3.3 periods, so a stimulator
    200 ppm fast has at least 3 pulses without an update; one as slow at least 3 periods with
    two updates (the first never delivered)."""
    station = DriftingStation(ppm, stimulus_locked=False)
    station.emg = LatestFrameEmg(station.clock, station.stimulator)
    station.runtime.tick.devices = replace(station.runtime.tick.devices, emg=station.emg)
    station.arm()
    station.runtime.run_ticks(TEN_MINUTES_TICKS)

    assert station.runtime.supervisor.state is SupervisorState.ARMED
    updates = station.stimulator.updates_per_pulse()
    slips = {"missed": np.count_nonzero(updates == 0), "doubled": np.count_nonzero(updates >= 2)}
    assert slips.pop(slip) >= 3
    assert slips.popitem()[1] == 0


def test_three_missing_frames_in_a_row_latch_stimulation_off_with_a_fault_naming_them() -> None:
    station = DriftingStation(CLOCK_PPM)
    station.arm()
    runtime = station.runtime
    runtime.run_ticks(50)
    station.emg.lost.update(range(station.stimulator.pulses_before(station.clock.now_ns()), 10**6))
    events_before = len(runtime.events.drain())
    assert events_before > 0
    runtime.run_ticks(5)

    supervisor = runtime.supervisor
    assert supervisor.state is SupervisorState.FAULTED
    assert supervisor.faults[0].kind is FaultKind.FRAMES_MISSING
    faults = [event for event in runtime.events.drain() if event.kind is EventKind.FAULT]
    assert faults[0].data["fault"] == "frames_missing"
    assert "3 pulses in a row" in faults[0].message
    assert not runtime.tick.guard.armed
    assert station.stimulator.state.value == "ready"  # Stop reached it
    fault = station.column("fault")
    wake = station.column("wake_s")
    lateness = station.column("lateness_s")
    first_fault = int(np.argmax(fault > 0))
    assert fault[first_fault] == FAULT_CODES[FaultKind.FRAMES_MISSING]
    # The watchdog started the missing frames' ticks, one period apart, the margin late;
    # the third one latched the fault: nothing was sent after it.
    missing = slice(first_fault - DEFAULT_MAX_MISSING_FRAMES + 1, first_fault + 1)
    np.testing.assert_allclose(lateness[missing], FRAME_MARGIN_S, atol=1e-9)
    np.testing.assert_allclose(np.diff(wake[missing]), SAMPLE_PERIOD_S, atol=1e-6)
    assert station.column("armed")[first_fault] == 0.0
    assert station.column("stim_pulse_width_us1")[first_fault] == 0.0
    # Stopped, the runtime ticks on its timer again and reads the angle only.
    reads = station.emg.reads
    runtime.run_ticks(10)
    assert station.emg.reads == reads
    np.testing.assert_allclose(np.diff(station.column("wake_s")[-10:]), SAMPLE_PERIOD_S)


def test_a_lost_and_a_late_frame_cost_no_update_and_no_fault() -> None:
    station = DriftingStation(-CLOCK_PPM)
    station.arm()
    runtime = station.runtime
    runtime.run_ticks(20)
    now_pulse = station.stimulator.pulses_before(station.clock.now_ns())
    station.emg.lost.add(now_pulse + 2)
    station.emg.late_s[now_pulse + 5] = FRAME_MARGIN_S + 0.004  # after its watchdog
    station.emg.late_s[now_pulse + 8] = FRAME_MARGIN_S - 0.004  # within the margin
    runtime.run_ticks(200)

    assert runtime.supervisor.state is SupervisorState.ARMED
    clock = runtime.tick_clock
    assert clock.missing_frames == 2
    assert clock.late_frames == 1
    updates = station.stimulator.updates_per_pulse()
    assert np.count_nonzero(updates != 1) == 0


def test_not_stimulating_the_ticks_follow_the_timer_and_read_only_the_angle() -> None:
    station = DriftingStation(CLOCK_PPM)
    station.runtime.run_ticks(30)

    assert station.emg.reads == 0
    assert station.angle.reads == 30
    np.testing.assert_allclose(np.diff(station.column("wake_s")), SAMPLE_PERIOD_S)
    assert station.runtime.supervisor.conditions == frozenset()


def test_the_recorded_time_is_session_time_whatever_the_sensors_clock() -> None:
    """The angle sensor stamps its samples 5000 s into its clock (a host's monotonic time);
    the record's ``t`` starts at the first tick's session time and keeps its steps."""
    station = DriftingStation(CLOCK_PPM)
    station.runtime.run_ticks(10)
    station.arm()
    station.runtime.run_ticks(100)

    t = station.column("t")
    origin_s = station.runtime.tick.origin_ns / 1e9
    wake_session_s = station.column("wake_s") - origin_s
    assert t[0] == pytest.approx(SAMPLE_PERIOD_S)
    assert t.max() < 10.0 < ANGLE_CLOCK_OFFSET_S
    # The sensor stamps its reads at the tick's start: t is the tick's session time.
    np.testing.assert_allclose(t, wake_session_s, atol=1e-9)


def test_a_second_session_on_the_same_simulated_subject_starts_at_session_time_zero() -> None:
    """The simulated subject's own time runs on from session to session; ``t`` does not."""
    subject = load_subject_config("nominal")
    rig = make_simulated_rig(subject, seed=3, eemg_mode="feature")
    devices = StationDevices(rig.stimulator, rig.emg, rig.angle)
    first_t = []
    for _ in range(2):
        clock = VirtualClock()
        runtime = assemble_runtime(
            devices,
            simulation_plan(subject, devices.channels),
            device_limits=rig.stimulator.limits,
            clock=clock,
        )
        start_devices(devices)
        runtime.run_ticks(50)
        t = runtime.ring.read(0).rows[:, runtime.ring.column("t")]
        np.testing.assert_allclose(np.diff(t), SAMPLE_PERIOD_S)
        first_t.append(t[0])
    assert first_t == [pytest.approx(SAMPLE_PERIOD_S)] * 2
    assert rig.latest is not None
    assert rig.latest.t_s == pytest.approx(100 * SAMPLE_PERIOD_S)  # the subject's own time
