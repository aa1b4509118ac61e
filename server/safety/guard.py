"""The stimulation guard: the one place where pulse commands are limited (DESIGN.md §6.2).

Every pulse the station sends passes here, on its way from the control pipeline to a
stimulator. Limits are data, evaluated in one place (STYLE.md, opensourceleg):

* device limits (:class:`DeviceLimits`: current range and step, pulse-width range and the
  smallest non-zero width) contain
* the clinician's per-subject, per-channel limits (:class:`ChannelLimits`: current, pulse width,
  charge per pulse, and the largest *increase* of current and pulse width per pulse).

Requests beyond a limit are clamped *and reported* (:class:`GuardResult.limited`), never
silently. Decreases are never slew-limited: less stimulation is always allowed at once. A
channel that is not in the limits table is refused (no pulse). Until :meth:`arm` and after
:meth:`disarm` every pulse is zero, and arming starts from zero (DESIGN.md §6.1): the slew limit
then ramps stimulation up.

Devices notes §5.3 (layered limits, start at zero, slew limits) are the source of the rules.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields

from control_core.errors import ParameterError
from devices.interfaces import PulseCommand


def _positive(name: str, value: float) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not value > 0:
        raise ParameterError(name, f"must be a number > 0, got {value!r}")
    return float(value)


def _as_floats(limits: object) -> None:
    """Store every field as a float: the pulses computed from them go to JSON and the DB."""
    for field in fields(limits):  # type: ignore[arg-type]
        object.__setattr__(limits, field.name, float(getattr(limits, field.name)))


@dataclass(frozen=True, slots=True)
class DeviceLimits:
    """What a stimulator can deliver (its manual's figures; devices.sciencemode1/2 constants)."""

    max_current_mA: float
    max_pulse_width_us: float
    min_pulse_width_us: float = 0.0
    """Smallest non-zero pulse width; shorter requests become no pulse (never longer)."""
    current_step_mA: float = 0.0
    """Current resolution; requests are rounded down to it (0 = continuous)."""

    def __post_init__(self) -> None:
        _positive("max_current_mA", self.max_current_mA)
        _positive("max_pulse_width_us", self.max_pulse_width_us)
        if not 0.0 <= self.min_pulse_width_us <= self.max_pulse_width_us:
            raise ParameterError("min_pulse_width_us", "must lie within 0 .. max_pulse_width_us")
        if not 0.0 <= self.current_step_mA <= self.max_current_mA:
            raise ParameterError("current_step_mA", "must lie within 0 .. max_current_mA")
        _as_floats(self)


@dataclass(frozen=True, slots=True)
class ChannelLimits:
    """The clinician's limits for one channel of one subject (all > 0)."""

    max_current_mA: float
    max_pulse_width_us: float
    max_charge_nC: float
    max_current_increase_mA_per_pulse: float
    max_pulse_width_increase_us_per_pulse: float

    def __post_init__(self) -> None:
        for field in fields(self):
            _positive(field.name, getattr(self, field.name))
        _as_floats(self)


@dataclass(frozen=True, slots=True)
class GuardResult:
    """The pulses to send, and every limit that changed a request (channel, reason)."""

    pulses: dict[int, PulseCommand]
    limited: tuple[tuple[int, str], ...]


OFF = PulseCommand(pulse_width_us=0.0, current_mA=0.0)


class StimulationGuard:
    """Limits, slew and arming for every channel. State: armed, and the last pulse per channel."""

    def __init__(self, device: DeviceLimits, channels: Mapping[int, ChannelLimits]) -> None:
        self.device = device
        self.channels = dict(channels)
        self.armed = False
        self._last = dict.fromkeys(self.channels, OFF)

    def arm(self) -> None:
        """Allow stimulation, starting from zero on every channel."""
        self._last = dict.fromkeys(self.channels, OFF)
        self.armed = True

    def disarm(self) -> None:
        """No pulse from now on, until :meth:`arm` (every fault and stop ends here)."""
        self.armed = False
        self._last = dict.fromkeys(self.channels, OFF)

    def apply(self, requested: Mapping[int, PulseCommand]) -> GuardResult:
        """The pulses that may be sent for ``requested``; unlisted channels of the table get 0."""
        limited: list[tuple[int, str]] = []
        pulses: dict[int, PulseCommand] = {}
        for channel in requested:
            if channel not in self.channels:
                limited.append((channel, "channel has no clinician limits: no pulse"))
        for channel, limits in self.channels.items():
            wanted = requested.get(channel, OFF)
            if not self.armed:
                if wanted.current_mA > 0.0 and wanted.pulse_width_us > 0.0:
                    limited.append((channel, "not armed"))
                pulses[channel] = OFF
                continue
            pulse, reasons = self._limit(channel, limits, wanted)
            limited += [(channel, reason) for reason in reasons]
            pulses[channel] = pulse
        self._last = {channel: pulses[channel] for channel in self.channels}
        return GuardResult(pulses=pulses, limited=tuple(limited))

    def _limit(
        self, channel: int, limits: ChannelLimits, wanted: PulseCommand
    ) -> tuple[PulseCommand, list[str]]:
        device, last = self.device, self._last[channel]
        reasons: list[str] = []
        current, width = wanted.current_mA, wanted.pulse_width_us
        if not (math.isfinite(current) and math.isfinite(width)) or current < 0 or width < 0:
            return OFF, [f"invalid request ({current} mA, {width} us): no pulse"]

        def clamp(value: float, bound: float, reason: str) -> float:
            if value > bound:
                reasons.append(reason)
                return bound
            return value

        current = clamp(current, device.max_current_mA, "device current limit")
        current = clamp(current, limits.max_current_mA, "clinician current limit")
        current = clamp(
            current, last.current_mA + limits.max_current_increase_mA_per_pulse, "current slew"
        )
        width = clamp(width, device.max_pulse_width_us, "device pulse-width limit")
        width = clamp(width, limits.max_pulse_width_us, "clinician pulse-width limit")
        width = clamp(
            width,
            last.pulse_width_us + limits.max_pulse_width_increase_us_per_pulse,
            "pulse-width slew",
        )
        if current * width > limits.max_charge_nC:
            reasons.append("clinician charge limit")
            width = limits.max_charge_nC / current
        if device.current_step_mA > 0.0:
            current = math.floor(current / device.current_step_mA + 1e-9) * device.current_step_mA
        if 0.0 < width < device.min_pulse_width_us:
            reasons.append("below the device's shortest pulse: no pulse")
            width = 0.0
        if current == 0.0 or width == 0.0:
            return OFF, reasons
        return PulseCommand(pulse_width_us=width, current_mA=current, mode=wanted.mode), reasons
