"""Angle-encoder emulator: the exoskeleton's joint angle as a framed stream on a pty.

Speaks the :class:`devices.framed.codec.FrameSpec` of the configured encoder (default
:data:`devices.framed.codec.ANGLE_ENCODER_INT16_200HZ`): one frame per ``samples_per_frame``
samples, the counter incremented per frame, the angle on channel 0 (other channels 0). The angle
comes from a :data:`JointSignal` — the built-in :class:`SineSignal` or any callback, e.g. one
that reads the simulated subject — evaluated at each sample's nominal time, so the stream's content
is exact even when the emulator thread is late. After a stall the samples that fell due are
skipped with the counter advanced, as a device whose bytes were lost on the link.

:class:`SineSignal` and :data:`JointSignal` are shared with the Razor emulator, so both can be
driven by one motion and the fused angle can be checked against it.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from devices.framed.codec import encode_frame
from devices.framed.spec import ANGLE_ENCODER_INT16_200HZ, FrameSpec, SampleFormat
from devices.pty_emulator import PtyEmulator

#: ``t_s`` (emulator clock, host monotonic seconds) → (θ in rad, θ̇ in rad/s).
JointSignal = Callable[[float], tuple[float, float]]

#: Built-in motion: ±0.5 rad at 0.5 Hz, inside Table I(b)'s range ]−2.61, 1.047[ rad and as
#: slow as the paper's reference profiles (Fig. 7 steps settle within about 2 s).
DEFAULT_AMPLITUDE_RAD = 0.5
DEFAULT_FREQUENCY_HZ = 0.5
#: Emulator ticks per sample period: several samples per tick cut the thread's wake-ups.
_TICK_PERIOD_S = 0.005
#: A tick later than this after the previous one means a stall: skip, do not burst.
_CATCH_UP_LIMIT_S = 0.05


@dataclass(frozen=True)
class SineSignal:
    """θ(t) = offset + A sin(2π f (t − t0)) and its derivative.

    With the default ``t0_s = 0`` two emulators given equal signals agree at every instant
    of the shared monotonic clock.
    """

    amplitude_rad: float = DEFAULT_AMPLITUDE_RAD
    frequency_hz: float = DEFAULT_FREQUENCY_HZ
    offset_rad: float = 0.0
    t0_s: float = 0.0

    def __call__(self, t_s: float) -> tuple[float, float]:
        omega = 2.0 * math.pi * self.frequency_hz
        phase = omega * (t_s - self.t0_s)
        return (
            self.offset_rad + self.amplitude_rad * math.sin(phase),
            self.amplitude_rad * omega * math.cos(phase),
        )


def wrap_angle_rad(theta_rad: float) -> float:
    """θ in [−π, π): what a single-turn absolute encoder reports."""
    return (theta_rad + math.pi) % (2.0 * math.pi) - math.pi


class SampleClock:
    """Which samples of a fixed-rate stream fell due since the last call (shared by emulators).

    ``due(now)`` returns the index range to send; after a gap longer than ``catch_up_limit_s``
    (a stall) the missed indices are skipped, so the receiver sees a counter gap, not a burst.
    """

    def __init__(self, sample_rate_hz: float, catch_up_limit_s: float = _CATCH_UP_LIMIT_S) -> None:
        self.sample_rate_hz = sample_rate_hz
        self.catch_up_limit_s = catch_up_limit_s
        self._t0: float | None = None
        self._last_call: float | None = None
        self.next_index = 0

    def due(self, now: float, multiple: int = 1) -> range:
        """Indices in whole blocks of ``multiple`` samples that fell due by ``now``."""
        if self._t0 is None:
            self._t0 = now
        late = self._last_call is not None and now - self._last_call > self.catch_up_limit_s
        self._last_call = now
        end = int((now - self._t0) * self.sample_rate_hz) + 1
        end -= end % multiple
        if late:
            self.next_index = max(self.next_index, end - multiple)
        start = self.next_index
        self.next_index = max(start, end)
        return range(start, self.next_index)

    def time_of(self, index: int) -> float:
        """Nominal time of sample ``index`` on the emulator clock."""
        assert self._t0 is not None
        return self._t0 + index / self.sample_rate_hz

    def index_of(self, t_s: float) -> int:
        """The sample nearest time ``t_s`` on the emulator clock (inverse of ``time_of``)."""
        assert self._t0 is not None
        return round((t_s - self._t0) * self.sample_rate_hz)

    @property
    def started(self) -> bool:
        """Whether ``due`` was called once, which fixes sample 0's time."""
        return self._t0 is not None


class AngleEncoderEmulator(PtyEmulator):
    """Streams the joint angle of ``signal`` in the framing of ``spec`` (see the module doc)."""

    def __init__(
        self,
        *,
        spec: FrameSpec = ANGLE_ENCODER_INT16_200HZ,
        signal: JointSignal | None = None,
        noise_rad: float = 0.0,
        seed: int = 0,
    ) -> None:
        super().__init__(tick_period_s=_TICK_PERIOD_S, seed=seed, name="angle-encoder")
        self.spec = spec
        self.signal: JointSignal = signal if signal is not None else SineSignal()
        self.noise_rad = noise_rad
        self._noise = np.random.default_rng(seed)
        self._samples = SampleClock(spec.sample_rate_hz)
        self._counter_modulo = 1 << (8 * spec.counter_bytes)

    def tick(self) -> None:
        spf = self.spec.samples_per_frame
        indices = self._samples.due(self.now(), spf)
        zeros = (0.0,) * (len(self.spec.channel_names) - 1)
        for first in range(indices.start, indices.stop, spf):
            samples = []
            for index in range(first, first + spf):
                theta, _ = self.signal(self._samples.time_of(index))
                if self.noise_rad:
                    theta += self.noise_rad * float(self._noise.standard_normal())
                samples.append((self._representable(wrap_angle_rad(theta)), *zeros))
            counter = (first // spf) % self._counter_modulo if self.spec.counter_bytes else 0
            self.send(encode_frame(self.spec, samples, counter=counter))

    def _representable(self, theta_rad: float) -> float:
        """Saturate at the format's last count (π itself rounds one count past int16's top)."""
        if self.spec.sample_format is SampleFormat.FLOAT32:
            return theta_rad
        scale = self.spec.scales[0]
        half = 1 << (8 * self.spec.sample_format.size - 1)
        return min(max(round(theta_rad / scale), -half), half - 1) * scale
