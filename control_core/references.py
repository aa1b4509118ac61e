"""Reference signals: the shapes a protocol plays, evaluated per tick, and the studies' profiles.

A protocol's references (θ_ref of angle control, Td and Tcc_d of torque control) are the
shapes below: pure functions of the time since the phase began, evaluated one tick at a time
(``value_at(t)``), so nothing is allocated for a phase's whole duration. Each shape also knows the
closed interval its values stay in (``bounds()``), which is how a protocol's angles are checked
against the subject's safe range without sampling them. Their JSON form (field names, units,
maxima) is defined once, in ``server.protocol_schemas``.

The built-in profiles imitate the paper's studies: torques like Figs. 5-6 (fast reversals of
Td, which activate the constraints, and a co-contraction step) and angle steps of growing size
like Fig. 7; :func:`to_sample_grid` puts a study's table onto the Ta grid.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

# A time stamp within this fraction of Ta of k*Ta counts as sample k ("up to rounding").
ON_GRID_TOLERANCE = 1e-6


@dataclass(frozen=True, slots=True)
class Reference:
    """Reference signals sampled at t = t0 + k Ta, k = 0 .. n-1."""

    t: np.ndarray
    signals: dict[str, np.ndarray]

    def __len__(self) -> int:
        return len(self.t)


def _piecewise(t: np.ndarray, knots: Sequence[tuple[float, float]]) -> np.ndarray:
    """Piecewise-linear interpolation through (time, value) knots, constant outside."""
    times, values = zip(*knots, strict=True)
    return np.interp(t, times, values)


def default_torque_reference(Ta: float, duration_s: float = 8.0) -> Reference:
    """Td and Tcc_d like the paper's Figs. 5-6 (normalised torques in -0.5 .. 0.6).

    Ramps, holds and quick reversals of Td (a muscle cannot relax as fast as Td falls, so the
    constraints r_i >= 0 become active), a sine, and a co-contraction rise from 0 to 0.1 at
    4 s, so the second half tests tracking of Td and Tcc_d together. Every demand is reachable
    with r_i <= 1 when the extension is on, as in Fig. 6.
    """
    t = np.arange(round(duration_s / Ta) + 1) * Ta
    Td = _piecewise(
        t,
        [
            (0.5, 0.0),
            (1.0, 0.5),
            (2.0, 0.5),
            (2.4, -0.4),
            (3.0, -0.4),
            (3.3, 0.0),
            (6.0, 0.0),
            (6.3, 0.55),
            (7.0, 0.55),
            (7.3, -0.2),
        ],
    )
    sine = (t >= 3.5) & (t < 6.0)
    Td = np.where(sine, 0.3 * np.sin(2.0 * np.pi * 0.8 * (t - 3.5)), Td)
    Tcc_d = _piecewise(t, [(4.0, 0.0), (4.3, 0.1)])
    return Reference(t=t, signals={"Td": Td, "Tcc_d": Tcc_d})


def default_angle_reference(Ta: float, step_s: float = 3.0) -> Reference:
    """A step sequence of growing size like Fig. 7: 0, +0.05, 0, -0.05, ... up to +-0.2 rad.

    +0.2 rad is near the largest angle the Table I(b) adductor can hold at full recruitment
    (ks1 theta_max1 / (Km + ks1) = 0.22 rad), so the last steps show saturation.
    """
    levels = [0.0]
    for size in (0.05, 0.1, 0.15, 0.2):
        levels += [size, 0.0, -size, 0.0]
    n_per_step = round(step_s / Ta)
    theta_ref = np.repeat(np.asarray(levels, dtype=float), n_per_step)
    t = np.arange(len(theta_ref)) * Ta
    return Reference(t=t, signals={"theta_ref": theta_ref})


def on_sample_grid(t: np.ndarray, Ta: float) -> bool:
    """True when t = k Ta for consecutive k, up to rounding: use the samples as they are."""
    k = t / Ta
    rounded = np.round(k)
    return bool(
        np.all(np.abs(k - rounded) <= ON_GRID_TOLERANCE) and np.all(np.diff(rounded) == 1.0)
    )


def to_sample_grid(t: np.ndarray, signals: dict[str, np.ndarray], Ta: float) -> Reference:
    """Put a reference onto the Ta grid starting at t[0].

    A reference already on the grid is used sample for sample; any other is resampled with a
    zero-order hold (each grid point takes the last given sample at or before it), up to the
    last given time. ``t`` must be strictly increasing (checked by the caller's parser).
    """
    if on_sample_grid(t, Ta):
        return Reference(t=np.round(t / Ta) * Ta, signals={k: v.copy() for k, v in signals.items()})
    n = int(np.floor((t[-1] - t[0]) / Ta * (1.0 + ON_GRID_TOLERANCE))) + 1
    grid = t[0] + np.arange(n) * Ta
    index = np.searchsorted(t, grid + ON_GRID_TOLERANCE * Ta, side="right") - 1
    return Reference(t=grid, signals={k: v[index] for k, v in signals.items()})


class ReferenceShape(Protocol):
    """A reference signal as a pure function of the time t [s] since its phase began."""

    def value_at(self, t: float) -> float:
        """The reference at time ``t`` >= 0."""
        ...

    def bounds(self) -> tuple[float, float]:
        """(lowest, highest) value over all t >= 0, found without sampling."""
        ...


@dataclass(frozen=True, slots=True)
class Constant:
    """r(t) = value."""

    value: float

    def value_at(self, t: float) -> float:  # noqa: ARG002  # the same at every t
        return self.value

    def bounds(self) -> tuple[float, float]:
        return self.value, self.value


@dataclass(frozen=True, slots=True)
class Steps:
    """Each level held for ``step_duration_s`` in turn, the last one to the phase's end
    (the angle steps of the paper's Fig. 7)."""

    levels: tuple[float, ...]
    step_duration_s: float

    def value_at(self, t: float) -> float:
        index = int(t / self.step_duration_s + ON_GRID_TOLERANCE)
        return self.levels[min(index, len(self.levels) - 1)]

    def bounds(self) -> tuple[float, float]:
        return min(self.levels), max(self.levels)


@dataclass(frozen=True, slots=True)
class Sine:
    """r(t) = offset + amplitude · sin(2π f (t - start_s) + phase_rad) from ``start_s`` on;
    ``offset`` before."""

    amplitude: float
    frequency_hz: float
    offset: float = 0.0
    phase_rad: float = 0.0
    start_s: float = 0.0

    def value_at(self, t: float) -> float:
        if t < self.start_s:
            return self.offset
        angle = 2.0 * math.pi * self.frequency_hz * (t - self.start_s) + self.phase_rad
        return self.offset + self.amplitude * math.sin(angle)

    def bounds(self) -> tuple[float, float]:
        swing = abs(self.amplitude)
        return self.offset - swing, self.offset + swing


@dataclass(frozen=True, slots=True)
class Ramp:
    """``start`` until ``start_s``, linearly to ``end`` in ``ramp_duration_s``, then ``end``."""

    start: float
    end: float
    ramp_duration_s: float
    start_s: float = 0.0

    def value_at(self, t: float) -> float:
        fraction = min(max((t - self.start_s) / self.ramp_duration_s, 0.0), 1.0)
        return self.start + fraction * (self.end - self.start)

    def bounds(self) -> tuple[float, float]:
        return min(self.start, self.end), max(self.start, self.end)


@dataclass(frozen=True, slots=True)
class Trapezoid:
    """From ``start_s`` on, ``repetitions`` times: rise from ``low`` to ``high`` in
    ``rise_s``, hold ``hold_s``, fall back in ``fall_s``, rest at ``low`` for ``rest_s``;
    ``low`` before and after."""

    low: float
    high: float
    rise_s: float
    hold_s: float
    fall_s: float
    rest_s: float = 0.0
    repetitions: int = 1
    start_s: float = 0.0

    @property
    def period_s(self) -> float:
        return self.rise_s + self.hold_s + self.fall_s + self.rest_s

    def value_at(self, t: float) -> float:
        local = t - self.start_s
        if local < 0.0 or local >= self.repetitions * self.period_s:
            return self.low
        local = math.fmod(local, self.period_s)
        if local < self.rise_s:
            fraction = local / self.rise_s
        elif local <= self.rise_s + self.hold_s:
            fraction = 1.0
        elif local < self.rise_s + self.hold_s + self.fall_s:
            fraction = 1.0 - (local - self.rise_s - self.hold_s) / self.fall_s
        else:
            fraction = 0.0
        return self.low + fraction * (self.high - self.low)

    def bounds(self) -> tuple[float, float]:
        return min(self.low, self.high), max(self.low, self.high)


@dataclass(frozen=True, slots=True)
class Samples:
    """(t_s, value) pairs, t_s strictly increasing from 0, each value held until the next
    time (a zero-order hold), the last one to the phase's end."""

    t_s: tuple[float, ...]
    values: tuple[float, ...]

    def value_at(self, t: float) -> float:
        index = bisect.bisect_right(self.t_s, t + ON_GRID_TOLERANCE) - 1
        return self.values[max(index, 0)]

    def bounds(self) -> tuple[float, float]:
        return min(self.values), max(self.values)
