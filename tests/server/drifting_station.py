"""A station whose stimulator keeps its own time, on the virtual clock: pulses, frames, updates.

:class:`DriftingStimulator` runs its channel list on a crystal ``ppm`` parts per million fast
against the runtime's (virtual) clock: pulse k at ``first + k · Ta / (1 + ppm·1e-6)``, each
with the latest update received before it. :class:`DriftingEmg` delivers the frame of pulse k
when it is complete, one device period after the pulse plus the amplifier's delay, as a real
amplifier on the stimulator's trigger does; a blocking read lets the virtual clock run to that
arrival (or to its timeout), so ten minutes of drift take seconds. :class:`ClockAngle` is a
continuous angle sensor stamped with an absolute monotonic-like time.
:meth:`DriftingStimulator.updates_per_pulse` is what the tests assert on: for every pulse after
the first, how many updates arrived since the previous pulse (1: fresh, 0: a missed update, the
pulse repeats; 2 or more: a doubled update, all but the last were never delivered).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from types import TracebackType
from typing import Self

import numpy as np

from control_core.signals import EMG_FRAME_SAMPLES, SAMPLE_PERIOD_S, PulseCommand
from devices.interfaces import (
    AngleSample,
    DeviceEvent,
    DeviceState,
    DeviceTimeout,
    EmgFrames,
)
from devices.simulated.rig import SIMULATED_STIMULATOR_LIMITS
from devices.stimulator_limits import StimulatorLimits
from server.runtime.clock import VirtualClock

FRAME_DELAY_S = 0.015
"""The amplifier's output delay: the EMG emulator's when it follows a stimulator's triggers."""

FIRST_PULSE_DELAY_S = 0.005
"""From the update that starts the channel list to its first pulse (the emulator's raster)."""

ANGLE_CLOCK_OFFSET_S = 5000.0
"""Where the angle sensor's clock stands at virtual time 0: a host's monotonic seconds."""


class DriftingStimulator:
    """A stimulator with its own pulse clock (module docstring); a Stimulator."""

    def __init__(self, clock: VirtualClock, ppm: float) -> None:
        self.clock = clock
        self.device_period_ns = SAMPLE_PERIOD_S * 1e9 / (1.0 + ppm * 1e-6)
        self.first_pulse_ns: float | None = None
        self.stopped_ns = math.inf
        self.updates_ns: list[int] = []
        self._state = DeviceState.ABSENT

    @property
    def state(self) -> DeviceState:
        return self._state

    @property
    def limits(self) -> StimulatorLimits:
        return SIMULATED_STIMULATOR_LIMITS

    def connect(self, timeout_s: float) -> None:
        self._state = DeviceState.READY

    def init(self, channels: Sequence[int], period_s: float, timeout_s: float) -> float:
        return SAMPLE_PERIOD_S

    def update(self, pulses: Mapping[int, PulseCommand], timeout_s: float) -> None:
        now = self.clock.now_ns()
        if self._state is not DeviceState.STIMULATING:
            self._state = DeviceState.STIMULATING
            self.first_pulse_ns = now + FIRST_PULSE_DELAY_S * 1e9
            self.stopped_ns = math.inf
        self.updates_ns.append(now)

    def stop(self, timeout_s: float) -> None:
        if self._state is DeviceState.STIMULATING:
            self._state = DeviceState.READY
            self.stopped_ns = self.clock.now_ns()

    def emergency_stop(self) -> None:
        self.stop(0.0)

    def events(self) -> list[DeviceEvent]:
        return []

    def close(self) -> None:
        self.stop(0.0)

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def pulse_ns(self, k: int) -> float:
        """When pulse k went (or goes) out."""
        assert self.first_pulse_ns is not None
        return self.first_pulse_ns + k * self.device_period_ns

    def pulses_before(self, t_ns: float) -> int:
        """How many pulses went out before ``t_ns``."""
        if self.first_pulse_ns is None or t_ns <= self.first_pulse_ns:
            return 0
        end = min(t_ns, self.stopped_ns)
        return max(math.ceil((end - self.first_pulse_ns) / self.device_period_ns), 0)

    def updates_per_pulse(self) -> np.ndarray:
        """Per pulse k ≥ 1 up to now: the updates received after pulse k−1, up to pulse k."""
        n = self.pulses_before(self.clock.now_ns())
        pulses = np.array([self.pulse_ns(k) for k in range(n)])
        received = np.searchsorted(pulses, np.array(self.updates_ns), side="left")
        return np.bincount(received, minlength=n + 1)[1:n]


class DriftingEmg:
    """The stimulus-locked frames of a :class:`DriftingStimulator` (module docstring)."""

    def __init__(self, clock: VirtualClock, stimulator: DriftingStimulator) -> None:
        self.clock = clock
        self.stimulator = stimulator
        self.lost: set[int] = set()
        """Pulses whose frame never arrives."""
        self.late_s: dict[int, float] = {}
        """Pulses whose frame arrives this much later than it should."""
        self.reads = 0
        self._next = 0
        self._first_pulse_ns: float | None = None
        self._frames = (np.zeros(EMG_FRAME_SAMPLES), np.zeros(EMG_FRAME_SAMPLES))
        self._state = DeviceState.ABSENT

    @property
    def state(self) -> DeviceState:
        return self._state

    @property
    def sample_rate_hz(self) -> float:
        return 4000.0

    def start(self, timeout_s: float) -> None:
        self._state = DeviceState.READY

    def stop(self) -> None:
        self._state = DeviceState.ABSENT

    def arrival_ns(self, k: int) -> float:
        """When the frame of pulse k is complete at the host (inf: never)."""
        stimulator = self.stimulator
        if k in self.lost or stimulator.pulse_ns(k) >= stimulator.stopped_ns:
            return math.inf
        return (
            stimulator.pulse_ns(k)
            + stimulator.device_period_ns
            + (FRAME_DELAY_S + self.late_s.get(k, 0.0)) * 1e9
        )

    def read_frames(self, timeout_s: float) -> EmgFrames:
        """The latest complete frame not read yet; waits up to ``timeout_s`` for one."""
        self.reads += 1
        clock, stimulator = self.clock, self.stimulator
        if stimulator.first_pulse_ns != self._first_pulse_ns:  # a new channel list
            self._first_pulse_ns, self._next = stimulator.first_pulse_ns, 0
        deadline = clock.now_ns() + round(timeout_s * 1e9)
        latest = self._latest_arrived()
        if latest is None:
            upcoming = min(
                (self.arrival_ns(k) for k in range(self._next, stimulator.pulses_before(deadline))),
                default=math.inf,
            )
            if upcoming > deadline:
                clock.sleep_until(deadline)
                raise DeviceTimeout(f"no stimulus frame within {timeout_s:.3f} s")
            clock.sleep_until(math.ceil(upcoming))
            latest = self._latest_arrived()
        assert latest is not None
        self._next = latest + 1
        return EmgFrames(t_s=stimulator.pulse_ns(latest) / 1e9, frames=self._frames)

    def _latest_arrived(self) -> int | None:
        now = self.clock.now_ns()
        arrived = [
            k
            for k in range(self._next, self.stimulator.pulses_before(now))
            if self.arrival_ns(k) <= now
        ]
        return arrived[-1] if arrived else None


class ClockAngle:
    """A continuous angle sensor at rest, stamped on an absolute clock (an AngleSource)."""

    def __init__(self, clock: VirtualClock) -> None:
        self.clock = clock
        self.reads = 0
        self._state = DeviceState.ABSENT

    @property
    def state(self) -> DeviceState:
        return self._state

    def start(self, timeout_s: float) -> None:
        self._state = DeviceState.READY

    def read(self, timeout_s: float) -> AngleSample:
        self.reads += 1
        return AngleSample(ANGLE_CLOCK_OFFSET_S + self.clock.now_ns() / 1e9, 0.0, 0.0)

    def stop(self) -> None:
        self._state = DeviceState.ABSENT
