"""A device's own clock: the host's clock running some parts per million fast or slow.

A stimulator times its pulses, an amplifier its samples, on a crystal of its own, typically
tens and up to a few hundred ppm off the host's; over a session the two drift apart (200 ppm
is 0.12 s in 10 minutes, three stimulation periods). The byte-level emulators take a
``clock_ppm`` so that a station can be tried against such a device (``fes-station devices
emulate --clock-ppm``): their pulse raster and sample clock then run on :class:`DriftingClock`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

MAX_CLOCK_PPM = 1000.0
"""The largest offset an emulated clock may have: 0.1 %, ten times a poor crystal's."""


def check_clock_ppm(ppm: float) -> float:
    """``ppm`` if it is a finite offset within ±:data:`MAX_CLOCK_PPM`; else ValueError naming it."""
    if not (isinstance(ppm, int | float) and math.isfinite(ppm) and abs(ppm) <= MAX_CLOCK_PPM):
        raise ValueError(f"clock_ppm must be a number within ±{MAX_CLOCK_PPM:g} ppm, got {ppm!r}")
    return float(ppm)


class DriftingClock:
    """Seconds that pass ``1 + ppm·1e-6`` times as fast as the host's, from the host's time at
    construction (so the two agree at first and drift apart at the crystal's rate)."""

    def __init__(self, ppm: float, host: Callable[[], float] = time.monotonic) -> None:
        self.ppm = check_clock_ppm(ppm)
        self._host = host
        self._rate_offset = self.ppm * 1e-6
        self._origin_s = host()

    def __call__(self) -> float:
        host_s = self._host()
        return host_s + (host_s - self._origin_s) * self._rate_offset
