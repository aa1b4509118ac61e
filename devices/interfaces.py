"""The small interfaces every device of the station implements (docs/architecture.md).

Real drivers (ScienceMode 1/2 over serial, the EMG amplifier, the Razor IMU, the exoskeleton's
angle sensors), the byte-level emulators behind them, and the simulated subject all implement
these same protocols, chosen by configuration (the BrainFlow/MNE-LSL pattern). The
runtime sees nothing else.

Rules that hold for every implementation:

* nothing ever hangs: every call that waits takes a timeout and raises :class:`DeviceTimeout`
  when it runs out;
* a device reports its :class:`DeviceState`; a fault is latched in ``FAULTED`` until ``close``;
* a stimulator used as a context manager stops stimulation on every exit path
  (docs/safety.md: ScienceMode 1 has no link watchdog).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from enum import StrEnum
from types import TracebackType
from typing import TYPE_CHECKING, Protocol, Self, runtime_checkable

from control_core.signals import PulseCommand
from devices.stimulator_limits import StimulatorLimits

if TYPE_CHECKING:  # in annotations only: the station's configuration imports this, not numpy
    import numpy as np


class DeviceState(StrEnum):
    """Lifecycle of a device connection, as shown to the therapist."""

    ABSENT = "absent"
    """No port, or nothing answers on it."""
    WRONG_DEVICE = "wrong_device"
    """Something answers, but not the expected device or protocol."""
    CONNECTING = "connecting"
    READY = "ready"
    """Connected and initialised: a stimulator that is not stimulating, or a streaming sensor."""
    STIMULATING = "stimulating"
    """A stimulator with an active channel list (stimulators only)."""
    STALLED = "stalled"
    """Connected, but data or acknowledgements stopped arriving in time."""
    FAULTED = "faulted"
    """A latched fault: stimulation is off; ``close`` and reconnect to recover."""


class DeviceError(Exception):
    """Base class of device failures; the message tells the user what to check."""


class DeviceAbsent(DeviceError):
    """The port cannot be opened, or nothing answers on it."""


class WrongDevice(DeviceError):
    """The device on the port is not the one configured."""


class DeviceTimeout(DeviceError):
    """A reply, acknowledgement or sample did not arrive within its deadline."""


class DeviceFault(DeviceError):
    """The device reported an error (e.g. electrode error, emergency switch) or the link broke."""


@dataclass(frozen=True, slots=True)
class DeviceEvent:
    """Something a device reported asynchronously (e.g. a ScienceMode 2 StimulationError)."""

    t_s: float
    kind: str
    message: str


@runtime_checkable
class Stimulator(Protocol):
    """A current-controlled multi-channel stimulator (RehaStim 1/2 or a stand-in).

    Channels are numbered from 1. ``limits`` is what it can deliver (range, resolution, pulse
    modes); ``init`` sets up channel-list mode with the period nearest ``period_s`` the device
    supports (returned); ``update`` sets every listed channel's next pulses, exactly as given (a
    value off ``limits`` is refused, never rounded); ``stop`` ends stimulation;
    ``emergency_stop`` bypasses anything queued. There is no other way to stimulate: every
    pulse goes through ``update``, after the stimulation guard.
    """

    @property
    def state(self) -> DeviceState: ...

    @property
    def limits(self) -> StimulatorLimits: ...

    def connect(self, timeout_s: float) -> None: ...

    def init(self, channels: Sequence[int], period_s: float, timeout_s: float) -> float: ...

    def update(self, pulses: Mapping[int, PulseCommand], timeout_s: float) -> None: ...

    def stop(self, timeout_s: float) -> None: ...

    def emergency_stop(self) -> None: ...

    def events(self) -> list[DeviceEvent]:
        """Drain the events reported since the last call."""
        ...

    def close(self) -> None: ...

    def __enter__(self) -> Self: ...

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None: ...


@dataclass(frozen=True, slots=True)
class EmgFrames:
    """The stimulus-locked eEMG of one stimulation period: one frame per muscle channel.

    ``frames[i]`` is None when channel i delivered no valid frame (gap, dead channel). A
    feature-level stand-in (the simulated subject's cheap mode) delivers the recruitment
    estimates themselves in ``lambda_features`` instead (None = invalid).
    """

    t_s: float
    frames: tuple[np.ndarray | None, ...]
    dropped_samples: int = 0
    lambda_features: tuple[float | None, ...] | None = None


@runtime_checkable
class EmgAmplifier(Protocol):
    """An EMG amplifier delivering stimulus-aligned frames (from a trigger channel)."""

    @property
    def state(self) -> DeviceState: ...

    @property
    def sample_rate_hz(self) -> float: ...

    def start(self, timeout_s: float) -> None: ...

    def read_frames(self, timeout_s: float) -> EmgFrames:
        """The frames of the latest stimulus; raises DeviceTimeout when none arrives in time."""
        ...

    def stop(self) -> None: ...


@dataclass(frozen=True, slots=True)
class AngleSample:
    """Joint angle and its rate at a time stamp (host monotonic seconds or virtual time)."""

    t_s: float
    theta_rad: float
    theta_dot_rad_s: float
    valid: bool = True


@runtime_checkable
class AngleSource(Protocol):
    """The joint angle theta and its rate (exoskeleton sensors fused with the IMU, or stand-ins)."""

    @property
    def state(self) -> DeviceState: ...

    def start(self, timeout_s: float) -> None: ...

    def read(self, timeout_s: float) -> AngleSample:
        """The latest sample; raises DeviceTimeout when none arrives in time."""
        ...

    def stop(self) -> None: ...
