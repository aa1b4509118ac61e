"""The safety supervisor under the runtime: every fault of docs/safety.md stops stimulation
within one tick, is an event, and needs a clinician's re-arm; arming starts at zero (§6.1).

Each fault is injected on the simulated rig through device wrappers (or a virtual clock that a
slow device advances); the runtime runs on the virtual clock, so every tick is deterministic.
"""

from __future__ import annotations

import itertools
import threading
from dataclasses import replace
from typing import Any, cast

import pytest

from devices.interfaces import (
    AngleSample,
    DeviceError,
    DeviceEvent,
    DeviceFault,
    DeviceState,
    DeviceTimeout,
    EmgFrames,
)
from devices.simulated import load_subject_config
from server.runtime.clock import VirtualClock
from server.runtime.headless import simulated_station
from server.runtime.tick import StationDevices
from server.safety.events import EventKind
from server.safety.supervisor import (
    ArmRefused,
    FaultKind,
    LimitsRefused,
    SupervisorConfig,
    SupervisorState,
)
from server.simulation import SIMULATION_CHANNEL_LIMITS, session_protocol, true_parameters
from tests.server.device_wrappers import FaultyAngle, FaultyEmg, SpyStimulator

SEED = 11
CALIBRATION = {"phases": [{"kind": "lambda_range_calibration", "muscle": 1, "timeout_s": 30}]}
"""Open-loop ramp of muscle 1: stimulation rises steadily, so a stop is visible at once."""
REST = {"phases": [{"kind": "rest", "duration_s": 10}]}
"""Armed at zero pulses: no λ̂ is checked, the eEMG still is."""
STIMULATING_TICKS = 120
"""Ticks into the calibration after which muscle 1 gets pulses (transition ramp + baseline)."""
SLEW_MA = SIMULATION_CHANNEL_LIMITS.max_current_slew_mA_per_pulse


class Rig:
    """A simulated station whose devices are wrapped for fault injection, armed and stimulating."""

    def __init__(
        self,
        *,
        clock: VirtualClock | None = None,
        protocol: dict[str, Any] = CALIBRATION,
        stimulus_locked: bool = False,
        **config: Any,
    ) -> None:
        subject = load_subject_config("nominal")
        plant = true_parameters(subject).plant
        self.clock = clock or VirtualClock()

        def wrap(devices: StationDevices) -> StationDevices:
            self.stimulator = SpyStimulator(devices.stimulator)
            self.emg = FaultyEmg(devices.emg)
            self.angle = FaultyAngle(devices.angle)
            return StationDevices(
                self.stimulator, self.emg, self.angle, stimulus_locked_emg=stimulus_locked
            )

        station = simulated_station(
            subject,
            seed=SEED,
            eemg_mode="feature",
            protocol=session_protocol(subject, protocol, 30.0),
            clock=self.clock,
            supervisor_config=SupervisorConfig.for_plant(plant, **config),
            wrap_devices=wrap,
        )
        self.station = station
        self.runtime = station.runtime
        self.supervisor = station.supervisor
        self.range = self.supervisor.config.angle_range_rad

    def arm(self) -> None:
        future = self.runtime.arm("Dr. Test")
        self.runtime.run_ticks(1)
        future.result(timeout=0)

    def stimulate(self) -> None:
        """Arm and run until muscle 1 is stimulated."""
        self.arm()
        self.runtime.run_ticks(STIMULATING_TICKS)
        assert self.latest("stim_current_mA1") > 0.0

    def tick_clock_missing(self) -> int:
        """Frames the tick clock's watchdog counted missing."""
        return self.runtime.tick_clock.missing_frames

    def latest(self, field: str) -> float:
        record = self.runtime.ring.latest()
        assert record is not None
        return record[field]

    def fault_kinds(self) -> list[str]:
        return [
            event.data["fault"]
            for event in self.runtime.events.drain()
            if event.kind is EventKind.FAULT
        ]

    def assert_latched(self, kind: FaultKind, *, same_tick: bool) -> None:
        """Stopped within one tick: pulses zero (this tick or the next), stop sent, event."""
        if not same_tick:
            self.runtime.run_ticks(1)
        assert self.latest("stim_current_mA1") == 0.0
        assert self.latest("stim_current_mA2") == 0.0
        assert self.latest("armed") == 0.0
        assert self.supervisor.state is SupervisorState.FAULTED
        assert self.stimulator.updates_since_last_stop() == 0
        assert kind.value in self.fault_kinds()
        # No auto re-arm: more ticks stay at zero and send nothing.
        self.runtime.run_ticks(5)
        assert self.latest("stim_current_mA1") == 0.0
        assert self.stimulator.updates_since_last_stop() == 0

    def assert_rearm_starts_at_zero(self) -> None:
        self.arm()
        first = self.latest("stim_current_mA1")
        assert 0.0 <= first <= SLEW_MA  # the guard ramps from zero
        assert self.supervisor.state is SupervisorState.ARMED


def test_sensor_device_error_and_timeout_latch_in_the_same_tick() -> None:
    for error, kind in (
        (DeviceFault("angle sensor unplugged"), FaultKind.SENSOR_ERROR),
        (DeviceTimeout("no angle sample within 30 ms"), FaultKind.SENSOR_TIMEOUT),
    ):
        rig = Rig()
        rig.stimulate()

        def fail(
            _sample: AngleSample, _last: AngleSample | None, e: DeviceError = error
        ) -> AngleSample:
            raise e

        rig.angle.fault = fail
        rig.runtime.run_ticks(1)
        rig.assert_latched(kind, same_tick=True)
        with pytest.raises(ArmRefused, match=kind.value):
            rig.arm()
        rig.angle.fault = None
        rig.runtime.run_ticks(1)
        rig.assert_rearm_starts_at_zero()
        # The angle source's error is its own; the EMG amplifier, which worked, has none.
        assert rig.supervisor.last_errors == {"angle": str(error)}
        status = rig.runtime.device_status()
        assert (status["angle"]["last_error"], status["emg"]["last_error"]) == (str(error), None)


def no_stimulus_frame(_frames: EmgFrames) -> EmgFrames:
    """An amplifier that streams but has no stimulus-locked frame (none was stimulated)."""
    raise DeviceTimeout("no stimulus frame from the EMG amplifier within 0.030 s")


def test_arming_needs_no_eemg_which_is_required_from_the_first_pulses_on() -> None:
    # Before stimulation a real amplifier has no stimulus frame: no error, no condition, on a
    # station that reads it every tick as on one whose ticks wait for its frames.
    for stimulus_locked in (False, True):
        idle = Rig(stimulus_locked=stimulus_locked)
        idle.emg.fault = no_stimulus_frame
        idle.runtime.run_ticks(5)
        assert FaultKind.SENSOR_TIMEOUT not in idle.supervisor.conditions
        assert idle.supervisor.last_errors == {}

    # Arming works without a frame; the arming tick's update sends the first pulse, the next
    # tick still comes from the timer (the grace: no frame is due yet), and from then on the
    # tick clock's watchdog counts each missing frame: N in a row are frames_missing, even
    # while the pulses are zero (a rest, where no λ̂ is checked).
    late = Rig(protocol=REST, stimulus_locked=True)
    n = late.supervisor.config.max_missing_frames
    late.emg.fault = no_stimulus_frame
    late.arm()
    armed_tick = late.runtime.ticks - 1
    grace_ticks = 2  # the arming tick and the timer's tick after it
    late.runtime.run_ticks(grace_ticks + n - 2)
    assert late.supervisor.state is SupervisorState.ARMED
    assert late.tick_clock_missing() == n - 1
    late.runtime.run_ticks(1)
    assert late.supervisor.state is SupervisorState.FAULTED
    (fault,) = late.supervisor.faults
    assert fault.kind is FaultKind.FRAMES_MISSING
    assert fault.tick == armed_tick + grace_ticks + n - 1
    assert fault.message.startswith(f"No stimulus-locked eEMG frame for {n} pulses in a row")
    assert late.latest("armed") == 0.0
    assert late.latest("stim_current_mA1") == 0.0
    assert late.stimulator.updates_since_last_stop() == 0
    # Disarmed, no frame is due: no sensor condition stays behind.
    late.runtime.run_ticks(1)
    assert FaultKind.SENSOR_TIMEOUT not in late.supervisor.conditions


def test_arming_needs_a_streaming_emg_amplifier() -> None:
    rig = Rig()
    rig.emg.fault = no_stimulus_frame
    rig.emg.state_override = DeviceState.STALLED  # no bytes at all: a cable out
    rig.runtime.run_ticks(1)
    assert rig.supervisor.conditions == {FaultKind.SENSOR_TIMEOUT}
    with pytest.raises(ArmRefused, match="sensor_timeout"):
        rig.arm()
    assert rig.supervisor.last_errors.keys() == {"emg"}
    rig.emg.state_override = None  # streaming again
    rig.emg.fault = None
    rig.runtime.run_ticks(1)
    rig.arm()
    assert rig.supervisor.state is SupervisorState.ARMED


@pytest.mark.parametrize(
    ("error", "kind"),
    [
        (DeviceFault("electrode error on channel 1"), FaultKind.STIMULATOR_ERROR),
        (DeviceTimeout("no acknowledgement within 30 ms"), FaultKind.STIMULATOR_TIMEOUT),
    ],
)
def test_stimulator_error_and_timeout(error: DeviceError, kind: FaultKind) -> None:
    rig = Rig()
    rig.stimulate()
    rig.stimulator.fail_update = error
    rig.runtime.run_ticks(1)
    assert rig.stimulator.calls[-1] == "stop"  # the failing tick already sent Stop
    rig.stimulator.fail_update = None
    rig.assert_latched(kind, same_tick=False)
    rig.assert_rearm_starts_at_zero()


def test_device_event_from_the_stimulator() -> None:
    rig = Rig()
    rig.stimulate()
    rig.stimulator.pending_events.append(
        DeviceEvent(1.0, "stimulation_error", "Electrode error on channel 1.")
    )
    rig.runtime.run_ticks(1)  # reported between ticks, handled at the next boundary
    rig.assert_latched(FaultKind.DEVICE_EVENT, same_tick=True)
    rig.assert_rearm_starts_at_zero()


def test_invalid_angle() -> None:
    rig = Rig()
    rig.stimulate()
    rig.angle.fault = lambda sample, _last: replace(sample, valid=False)
    rig.runtime.run_ticks(1)
    rig.assert_latched(FaultKind.ANGLE_INVALID, same_tick=True)
    with pytest.raises(ArmRefused):
        rig.arm()
    rig.angle.fault = None
    rig.runtime.run_ticks(1)
    rig.assert_rearm_starts_at_zero()


def test_stale_angle() -> None:
    rig = Rig()
    rig.stimulate()
    # The sensor keeps delivering its previous sample: its time stamp stops advancing.
    rig.angle.fault = lambda sample, last: last if last is not None else sample
    rig.runtime.run_ticks(1)
    assert rig.supervisor.state is SupervisorState.ARMED  # one repeat is 36 ms old: tolerated
    rig.runtime.run_ticks(1)
    rig.assert_latched(FaultKind.ANGLE_STALE, same_tick=True)


def test_frozen_angle_while_the_sensor_reports_motion() -> None:
    rig = Rig()
    rig.stimulate()
    frozen: dict[str, float | None] = {"theta": None}

    def freeze(sample: AngleSample, _last: AngleSample | None) -> AngleSample:
        if frozen["theta"] is None:
            frozen["theta"] = sample.theta_rad
        return replace(sample, theta_rad=cast(float, frozen["theta"]), theta_dot_rad_s=0.5)

    rig.angle.fault = freeze
    ticks = rig.supervisor.config.frozen_angle_ticks
    assert ticks is not None
    rig.runtime.run_ticks(ticks)  # the first frozen reading is a change; then `ticks` repeats
    assert rig.supervisor.state is SupervisorState.ARMED
    rig.runtime.run_ticks(1)
    rig.assert_latched(FaultKind.ANGLE_FROZEN, same_tick=True)


def test_a_still_arm_is_not_a_frozen_sensor() -> None:
    """At rest the simulated arm sticks (static friction): θ repeats exactly with θ̇ = 0."""
    rig = Rig()
    rig.runtime.run_ticks(50)
    assert rig.supervisor.conditions == frozenset()


def test_lambda_invalid_for_n_pulses() -> None:
    rig = Rig()
    rig.stimulate()
    rig.emg.fault = lambda frames: replace(frames, lambda_features=(None, None))
    n = rig.supervisor.config.lambda_invalid_pulses
    rig.runtime.run_ticks(n - 1)
    assert rig.supervisor.state is SupervisorState.ARMED
    assert rig.latest("lambda_invalid_count1") == n - 1
    rig.runtime.run_ticks(1)
    rig.assert_latched(FaultKind.LAMBDA_INVALID, same_tick=True)


def test_angle_out_of_the_safe_range() -> None:
    rig = Rig()
    rig.stimulate()
    high = rig.range[1]
    rig.angle.fault = lambda sample, _last: replace(sample, theta_rad=high + 0.01)
    rig.runtime.run_ticks(1)
    rig.assert_latched(FaultKind.ANGLE_OUT_OF_RANGE, same_tick=True)
    with pytest.raises(ArmRefused, match="angle_out_of_range"):
        rig.arm()


def test_safe_range_must_lie_inside_the_model_range() -> None:
    plant = true_parameters(load_subject_config("nominal")).plant
    with pytest.raises(ValueError, match="strictly within"):
        SupervisorConfig.for_plant(plant, angle_range_rad=(plant.theta_max2, 0.0))


def test_k_overruns_in_a_row() -> None:
    clock = VirtualClock()
    rig = Rig(clock=clock)
    rig.stimulate()
    k = rig.supervisor.config.max_consecutive_overruns
    slow_ns = round(1.2 * rig.runtime.period_ns)  # a device that takes 43 ms to answer
    rig.angle.on_read = lambda: clock.advance(slow_ns)
    rig.runtime.run_ticks(k - 1)
    assert rig.supervisor.state is SupervisorState.ARMED
    assert rig.runtime.statistics.consecutive_overruns == k - 1
    rig.runtime.run_ticks(1)  # the K-th overrun latches at the end of its tick
    rig.angle.on_read = None
    assert rig.latest("overrun") == 1.0
    rig.assert_latched(FaultKind.OVERRUNS, same_tick=False)
    rig.assert_rearm_starts_at_zero()
    assert rig.runtime.timing_statistics()["overruns"] == k


def test_lost_heartbeat() -> None:
    rig = Rig(heartbeat_timeout_s=0.5)
    rig.arm()  # arming counts as a heartbeat
    last_beat_s = 0.0
    for _ in range(STIMULATING_TICKS):  # a script that keeps calling in keeps stimulation on
        last_beat_s = rig.clock.now_ns() / 1e9
        rig.runtime.heartbeat()
        rig.runtime.run_ticks(1)
    assert rig.supervisor.state is SupervisorState.ARMED
    assert rig.latest("stim_current_mA1") > 0.0
    ticks = 0
    while rig.supervisor.state is SupervisorState.ARMED:
        rig.runtime.run_ticks(1)
        ticks += 1
    # The last heartbeat came before the last armed tick above; the fault is detected at the
    # first tick boundary more than H = 0.5 s later (14 periods = 0.504 s) and the pulses of
    # that very tick are already zero.
    assert ticks == 13
    assert rig.clock.now_ns() / 1e9 - last_beat_s == pytest.approx(0.504)
    rig.assert_latched(FaultKind.HEARTBEAT_LOST, same_tick=True)
    rig.assert_rearm_starts_at_zero()


def test_emergency_stop_jumps_a_queued_backlog() -> None:
    rig = Rig()
    rig.stimulate()
    backlog = [rig.runtime.resume() for _ in range(1000)]
    rig.runtime.emergency_stop("test: UI stop button")
    # Reached the stimulator from this thread, before any queued command ran.
    assert rig.stimulator.calls[-1] == "emergency_stop"
    assert rig.stimulator.emergency_threads == [threading.get_ident()]
    assert not any(future.done() for future in backlog)
    assert rig.supervisor.state is SupervisorState.FAULTED
    rig.assert_latched(FaultKind.EMERGENCY_STOP, same_tick=False)
    assert all(future.done() for future in backlog)
    rig.assert_rearm_starts_at_zero()


def test_runtime_stop_stops_stimulation_for_good() -> None:
    rig = Rig()
    rig.stimulate()
    pending = rig.runtime.arm("Dr. Late")
    rig.runtime.stop("test: process shutdown")
    assert rig.stimulator.calls[-1] == "stop"
    assert rig.supervisor.state is SupervisorState.FAULTED
    kinds = [event.kind for event in rig.runtime.events.drain()]
    assert EventKind.FAULT in kinds
    assert kinds[-1] is EventKind.RUNTIME_STOPPED
    with pytest.raises(RuntimeError, match="stopped"):
        pending.result(timeout=0)
    with pytest.raises(ArmRefused, match="shut down"):
        rig.arm()


def test_arming_needs_a_clinician_and_starts_at_zero() -> None:
    rig = Rig()
    refused = rig.runtime.arm("  ")
    rig.runtime.run_ticks(1)
    with pytest.raises(ArmRefused):
        refused.result(timeout=0)
    rig.runtime.run_ticks(STIMULATING_TICKS)
    assert rig.latest("stim_current_mA1") == 0.0  # never armed: nothing reached the stimulator
    assert "update" not in rig.stimulator.calls
    rig.arm()
    currents = [rig.latest("stim_current_mA1")]  # the tick at whose boundary it armed
    for _ in range(10):
        rig.runtime.run_ticks(1)
        currents.append(rig.latest("stim_current_mA1"))
    assert currents[0] <= SLEW_MA
    assert all(b - a <= SLEW_MA + 1e-9 for a, b in itertools.pairwise(currents))
    events = rig.runtime.events.drain()
    armed = [event for event in events if event.kind is EventKind.ARMED]
    assert armed[0].data["clinician"] == "Dr. Test"
    assert (
        armed[0].data["limits"]["1"]["max_current_mA"] == SIMULATION_CHANNEL_LIMITS.max_current_mA
    )


def test_limit_changes_are_events_and_raising_while_armed_needs_confirmation() -> None:
    rig = Rig()
    rig.arm()
    lower = replace(SIMULATION_CHANNEL_LIMITS, max_current_mA=10.0)
    done = rig.runtime.set_limits({1: lower, 2: lower}, "Dr. Test")
    rig.runtime.run_ticks(1)
    done.result(timeout=0)
    raised = rig.runtime.set_limits({1: SIMULATION_CHANNEL_LIMITS, 2: lower}, "Dr. Test")
    rig.runtime.run_ticks(1)
    with pytest.raises(LimitsRefused):
        raised.result(timeout=0)
    confirmed = rig.runtime.set_limits(
        {1: SIMULATION_CHANNEL_LIMITS, 2: lower}, "Dr. Test", confirm_raise=True
    )
    rig.runtime.run_ticks(1)
    confirmed.result(timeout=0)
    kinds = [event.kind for event in rig.runtime.events.drain()]
    assert kinds.count(EventKind.LIMITS_CHANGED) == 2
    assert kinds.count(EventKind.LIMITS_REFUSED) == 1


def test_stopping_an_unarmed_runtime_latches_without_an_alarm() -> None:
    rig = Rig()
    rig.runtime.run_ticks(3)
    rig.runtime.events.drain()
    rig.runtime.stop("the session ended")
    assert rig.supervisor.state is SupervisorState.FAULTED  # latched for good all the same
    kinds = [event.kind for event in rig.runtime.events.drain()]
    assert EventKind.FAULT not in kinds
    assert EventKind.STIMULATOR_STOPPED in kinds
    with pytest.raises(ArmRefused, match="shut down"):
        rig.arm()
