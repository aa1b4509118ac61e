"""One tick of the station: measurement -> pipeline -> guard -> stimulator -> record.

One tick is one path: the same :class:`StationTick` serves every executor: the
real-time runtime (wall clock), the headless runtime and the offline simulation (virtual
clock, as fast as possible). It touches only the device interfaces, the pure pipeline and the
stimulation guard; the record it returns is a flat mapping of floats with the fixed schema
:data:`TICK_FIELDS` (the pipeline's signals, then what the guard let through). Its time ``t``
is session time on every kind of device (:meth:`StationTick.measure`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from control_core.pipeline import RECORD_FIELDS, ControlPipeline, Setpoints, StepResult
from control_core.signals import Measurement, PulseCommand
from devices.interfaces import (
    AngleSource,
    DeviceError,
    EmgAmplifier,
    EmgFrames,
    Stimulator,
)
from server.runtime.clock import Clock, MonotonicClock
from server.safety.guard import StimulationGuard

GUARD_FIELDS = (
    "stim_current_mA1",
    "stim_current_mA2",
    "stim_pulse_width_us1",
    "stim_pulse_width_us2",
    "guard_limited1",
    "guard_limited2",
)
"""What reached the stimulator per muscle, and whether a limit changed the request."""

TICK_FIELDS = RECORD_FIELDS + GUARD_FIELDS

DEVICE_BUDGET_NS = 30_000_000
"""How long a tick's device calls may take together, from its deadline: its sensor reads and
its stimulator update share this one budget (each gets what the earlier ones left), so a
silent device faults the tick inside the 36 ms period instead of stretching it."""

UPDATE_RESERVE_NS = 8_000_000
"""The part of the device budget the sensor reads leave to the stimulator's update: they end
this long before the budget does, so a sensor that waits for its data (the EMG amplifier for a
stimulus frame) cannot take the acknowledgement's time. An update's acknowledgement over a
pty took p50 0.8 ms, p99 5 ms (1000 updates on the RehaStim 2 emulator process, both under
SCHED_FIFO, a 2-CPU host at load 7); a RehaStim 2 on USB answers within about a millisecond."""

UPDATE_ACK_MIN_S = 0.1
"""The least time an update waits for its acknowledgement, whatever is left of the budget:
the longest a RehaStim 2 may take to answer (ScienceMode 2's MaxResponseTime). A late
acknowledgement then overruns the tick, and the overrun rule (K in a row) judges a link that
stays slow, instead of one late answer faulting the session: on the host above, 6 of 1000
acknowledgements took 9-103 ms. A link that breaks fails the update at once, as before."""


@dataclass(frozen=True, slots=True)
class StationDevices:
    """The devices of one station and which stimulator channel drives which muscle."""

    stimulator: Stimulator
    emg: EmgAmplifier
    angle: AngleSource
    channels: tuple[int, int] = (1, 2)
    """Stimulator channel of muscle 1 (anterior) and of muscle 2 (posterior deltoid)."""
    stimulus_locked_emg: bool = False
    """The amplifier streams each pulse's frame on the stimulator's clock (a real or emulated
    amplifier on the stimulator's trigger): while stimulating, ticks start on its frames
    (:mod:`server.runtime.tick_source`). False: it answers each read at once (the simulated
    subject)."""


@dataclass(frozen=True, slots=True)
class SensorReadings:
    """One tick's measurement and, per source, the read that failed (None: it succeeded).

    A failed source leaves only its own part of the measurement invalid: no eEMG frames for
    the EMG amplifier, an invalid angle (the pipeline holds the last one) for the angle source.
    """

    measurement: Measurement
    emg_error: DeviceError | None = None
    angle_error: DeviceError | None = None


class StationTick:
    """Runs ticks of a pipeline on a set of devices behind the stimulation guard."""

    def __init__(
        self,
        devices: StationDevices,
        pipeline: ControlPipeline,
        guard: StimulationGuard,
        clock: Clock | None = None,
    ) -> None:
        self.devices = devices
        self.pipeline = pipeline
        self.guard = guard
        self.clock: Clock = clock if clock is not None else MonotonicClock()
        """The clock of the device budget (the runtime's)."""
        self.origin_ns = self.clock.now_ns()
        """Session time 0 on that clock: when this tick (its session's runtime) was built."""
        self._angle_offset_s: float | None = None
        """Session time minus the angle source's own time stamp (fixed at the first read)."""
        self._last_angle_t_s = 0.0
        """The session time of the last angle read (a failed read's measurement keeps it)."""

    def budget_end_ns(self, deadline_ns: int | None = None) -> int:
        """When this tick's device budget ends: :data:`DEVICE_BUDGET_NS` after its deadline
        (default: now), so a late tick has less left."""
        start = self.clock.now_ns() if deadline_ns is None else deadline_ns
        return start + DEVICE_BUDGET_NS

    def remaining_s(self, budget_end_ns: int) -> float:
        """The device budget left, in seconds (0.0 once spent: a call then only takes what
        is already there)."""
        return max(budget_end_ns - self.clock.now_ns(), 0) / 1e9

    def read_sensors(self, budget_end_ns: int, frames: EmgFrames | None = None) -> SensorReadings:
        """Read the sensors of this tick within the budget less :data:`UPDATE_RESERVE_NS`;
        each failure is that source's own (:class:`SensorReadings`).

        ``frames``: the stimulus-locked frames the tick began with
        (:class:`~server.runtime.tick_source.TickStart`); None: read the amplifier now, then
        the angle source. The measurement's time is session time: the angle source's own time
        stamps (host monotonic seconds of a driver, the simulated subject's time) shifted so
        that the first read is at its tick's deadline since :attr:`origin_ns`; the sample
        clock's steps, and so the staleness of a sample, are kept.
        """
        reads_end_ns = budget_end_ns - UPDATE_RESERVE_NS
        emg_error = angle_error = None
        if frames is None:
            try:
                frames = self.devices.emg.read_frames(self.remaining_s(reads_end_ns))
            except DeviceError as error:
                emg_error, frames = error, EmgFrames(math.nan, (None, None))
        try:
            angle = self.devices.angle.read(self.remaining_s(reads_end_ns))
        except DeviceError as error:
            angle_error = error
        if angle_error is None:
            if self._angle_offset_s is None:
                deadline_ns = budget_end_ns - DEVICE_BUDGET_NS
                self._angle_offset_s = (deadline_ns - self.origin_ns) / 1e9 - angle.t_s
            t_s = angle.t_s + self._angle_offset_s
            theta, theta_dot, valid = angle.theta_rad, angle.theta_dot_rad_s, angle.valid
        else:
            t_s, theta, theta_dot, valid = self._last_angle_t_s, math.nan, math.nan, False
        self._last_angle_t_s = t_s
        first, second = (*frames.frames, None, None)[:2]
        features = frames.lambda_features
        measurement = Measurement(
            t_s=t_s,
            theta_rad=theta,
            theta_dot_rad_s=theta_dot,
            emg_frames=(first, second),
            angle_valid=valid,
            lambda_features=None if features is None else (features[0], features[1]),
        )
        return SensorReadings(measurement, emg_error, angle_error)

    def measure(self, budget_end_ns: int, frames: EmgFrames | None = None) -> Measurement:
        """The sensors of this tick as the pipeline's Measurement; the first failed read
        raises (:meth:`read_sensors` reports each instead)."""
        readings = self.read_sensors(budget_end_ns, frames)
        error = readings.emg_error or readings.angle_error
        if error is not None:
            raise error
        return readings.measurement

    def step(self, setpoints: Setpoints) -> dict[str, float]:
        """One tick starting now; returns its record (keys :data:`TICK_FIELDS`)."""
        end = self.budget_end_ns()
        return self.actuate(self.pipeline.step(self.measure(end), setpoints), budget_end_ns=end)

    def actuate(
        self, result: StepResult, *, budget_end_ns: int, send: bool = True
    ) -> dict[str, float]:
        """Guard the pipeline's commands, complete its record, then send them (if ``send``)
        with what is left of the tick's device budget, at least :data:`UPDATE_ACK_MIN_S`.

        The record (``result.record``, completed in place to :data:`TICK_FIELDS`) is filled
        before the stimulator is called, so a tick whose update raises still has its record.
        ``send=False`` is the supervisor's latched state (docs/safety.md): the guard still runs
        (disarmed, it lets nothing through) but a stopped stimulator is not addressed.
        """
        channel1, channel2 = self.devices.channels
        pulse1, pulse2 = result.commands.pulses
        requested = {
            channel1: PulseCommand(
                current_mA=pulse1.current_mA, pulse_width_us=pulse1.pulse_width_us
            ),
            channel2: PulseCommand(
                current_mA=pulse2.current_mA, pulse_width_us=pulse2.pulse_width_us
            ),
        }
        guarded = self.guard.apply(requested)
        limited = {channel for channel, _ in guarded.limited}
        sent1, sent2 = guarded.pulses[channel1], guarded.pulses[channel2]
        record = result.record
        record["stim_current_mA1"] = sent1.current_mA
        record["stim_current_mA2"] = sent2.current_mA
        record["stim_pulse_width_us1"] = sent1.pulse_width_us
        record["stim_pulse_width_us2"] = sent2.pulse_width_us
        record["guard_limited1"] = 1.0 if channel1 in limited else 0.0
        record["guard_limited2"] = 1.0 if channel2 in limited else 0.0
        if send:
            timeout_s = max(self.remaining_s(budget_end_ns), UPDATE_ACK_MIN_S)
            self.devices.stimulator.update(guarded.pulses, timeout_s)
        return record
