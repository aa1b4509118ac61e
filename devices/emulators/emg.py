"""EMG amplifier emulator: a 4 kHz framed stream with a stimulus-trigger channel, on a pty.

Speaks the :class:`devices.framing.FrameSpec` of the amplifier (default
:data:`devices.framing.EMG_INT24_2CH_4KHZ`: 2 channels, int24, 8 samples and one counter per
frame). Every ``stimulus_period_samples`` samples (default 144 = 36 ms at 4 kHz, the paper's
Ta) the trigger byte of one sample carries :data:`devices.framing.TRIGGER_STIMULUS_BIT`, and the
following samples are the frame a :data:`FrameSource` returns for that stimulus (volts, sample
0 at the stimulus; ``None`` = a flat channel). Samples between frames (a period longer than the
frame) are zeros. Values beyond the format's range saturate, as an ADC does.

Frame sources:

* :class:`MWaveSource` (default): a Hermite–Rodriguez M-wave per channel
  (:func:`devices.simulated.eemg.m_wave_template`, the simulated subject's shape) with a fixed
  peak per channel plus seeded white noise — the amplitude a test can check;
* :class:`SubjectDrive`: the simulated subject's own frames, one ``VirtualSubject.step`` per
  stimulus, with the pulses a callback supplies; it also drives the angle and Razor
  emulators (:meth:`SubjectDrive.joint`) so that all three show one arm;
* any callback ``(stimulus index) -> per-channel frames``.

Samples are generated on the sample clock (:class:`devices.emulators.angle.SampleClock`), so
the rate is exact however the thread is scheduled; after a stall the missed samples are
skipped with the counter advanced (the driver sees a counter gap).
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence

import numpy as np

from control_core.signals import EMG_FRAME_SAMPLES, ChannelPulse, Measurement
from devices.emulators.angle import SampleClock
from devices.emulators.pty import PtyEmulator
from devices.framing import (
    EMG_INT24_2CH_4KHZ,
    TRIGGER_STIMULUS_BIT,
    FrameSpec,
    SampleFormat,
    encode_frame,
)
from devices.simulated import VirtualSubject
from devices.simulated.eemg import m_wave_template

#: Stimulus index → one frame per channel (volts, ``EMG_FRAME_SAMPLES`` long) or None (flat).
FrameSource = Callable[[int], Sequence[np.ndarray | None]]

#: Default M-wave peaks per channel: the nominal subject's anterior and posterior deltoid at
#: full recruitment (devices/simulated/presets/nominal.toml, muscle1/2.emg.m_wave_peak_V).
DEFAULT_M_WAVE_PEAK_V = (2.0e-3, 1.5e-3)
#: Latency and width of the default M-waves (nominal.toml, muscle1.emg).
DEFAULT_M_WAVE_LATENCY_MS = 7.0
DEFAULT_M_WAVE_WIDTH_MS = 2.0
#: Amplifier noise of the nominal subject (nominal.toml, noise_rms_V).
DEFAULT_NOISE_RMS_V = 5.0e-6
#: Emulator tick: 8 samples (one frame of the default spec) are due every 2 ms.
_TICK_PERIOD_S = 0.002
_VOLTS_PER_UNIT = {"V": 1.0, "mV": 1e-3, "uV": 1e-6, "µV": 1e-6}


class MWaveSource:
    """The same M-wave for every stimulus, ``peak_V[c]`` high on channel c, plus white noise."""

    def __init__(
        self,
        peak_V: Sequence[float] = DEFAULT_M_WAVE_PEAK_V,
        *,
        latency_ms: float = DEFAULT_M_WAVE_LATENCY_MS,
        width_ms: float = DEFAULT_M_WAVE_WIDTH_MS,
        noise_rms_V: float = DEFAULT_NOISE_RMS_V,
        seed: int = 0,
    ) -> None:
        self.peak_V = tuple(peak_V)
        self.template = m_wave_template(latency_ms, width_ms)
        self.noise_rms_V = noise_rms_V
        self._rng = np.random.default_rng(seed)

    def __call__(self, stimulus: int) -> list[np.ndarray]:  # noqa: ARG002 (same each time)
        noise = self._rng.standard_normal((len(self.peak_V), EMG_FRAME_SAMPLES))
        return [
            peak * self.template + self.noise_rms_V * noise[c] for c, peak in enumerate(self.peak_V)
        ]


class SubjectDrive:
    """One :class:`VirtualSubject` behind the EMG, angle and Razor emulators.

    The EMG emulator calls :meth:`frames` once per stimulus, which steps the subject with
    ``pulses(stimulus)``; :meth:`joint` returns the latest (θ, θ̇) for the angle and Razor
    emulators (a :data:`JointSignal`; it holds between steps, as the subject is stepped per
    Ta). Thread-safe: the three emulators run on their own threads.
    """

    def __init__(
        self,
        subject: VirtualSubject,
        pulses: Callable[[int], tuple[ChannelPulse, ChannelPulse]],
    ) -> None:
        self.subject = subject
        self.pulses = pulses
        self._lock = threading.Lock()
        self._latest: Measurement | None = None

    def frames(self, stimulus: int) -> tuple[np.ndarray | None, np.ndarray | None]:
        with self._lock:
            self._latest = self.subject.step(self.pulses(stimulus))
            return self._latest.emg_frames

    def joint(self, t_s: float) -> tuple[float, float]:  # noqa: ARG002 (held between steps)
        with self._lock:
            latest = self._latest
        if latest is None:
            theta0 = self.subject.config.mechanics.theta0_rad
            return theta0, self.subject.config.mechanics.theta_dot0_rad_s
        return latest.theta_rad, latest.theta_dot_rad_s


class EmgEmulator(PtyEmulator):
    """Streams stimulus-locked frames from ``source`` in the framing of ``spec``."""

    def __init__(
        self,
        *,
        spec: FrameSpec = EMG_INT24_2CH_4KHZ,
        source: FrameSource | None = None,
        stimulus_period_samples: int = EMG_FRAME_SAMPLES,
        seed: int = 0,
    ) -> None:
        if not spec.trigger:
            raise ValueError(f"spec {spec.name!r} has no trigger channel to mark stimuli")
        if stimulus_period_samples < EMG_FRAME_SAMPLES:
            raise ValueError(
                f"stimulus_period_samples must be ≥ {EMG_FRAME_SAMPLES} (one frame), "
                f"got {stimulus_period_samples}"
            )
        super().__init__(tick_period_s=_TICK_PERIOD_S, seed=seed, name="emg")
        self.spec = spec
        self.source: FrameSource = source if source is not None else MWaveSource(seed=seed)
        self.stimulus_period_samples = stimulus_period_samples
        self.stimuli = 0
        """Stimuli marked so far."""
        self._samples = SampleClock(spec.sample_rate_hz)
        self._n_channels = len(spec.channel_names)
        self._counter_modulo = 1 << (8 * spec.counter_bytes)
        self._units_per_volt = 1.0 / _VOLTS_PER_UNIT[spec.unit]
        self._limits = self._format_limits()
        self._block = np.zeros((self._n_channels, stimulus_period_samples))
        self._block_stimulus = -1

    def tick(self) -> None:
        spf = self.spec.samples_per_frame
        indices = self._samples.due(self.now(), spf)
        for first in range(indices.start, indices.stop, spf):
            samples = []
            triggers = []
            for index in range(first, first + spf):
                stimulus, offset = divmod(index, self.stimulus_period_samples)
                if stimulus != self._block_stimulus:
                    self._load(stimulus)
                samples.append(tuple(self._block[:, offset].tolist()))
                triggers.append(TRIGGER_STIMULUS_BIT if offset == 0 else 0)
            counter = (first // spf) % self._counter_modulo if self.spec.counter_bytes else 0
            self.send(encode_frame(self.spec, samples, counter=counter, triggers=triggers))

    def _load(self, stimulus: int) -> None:
        """Fill the block of ``stimulus`` (spec units, saturated) from the frame source."""
        self._block_stimulus = stimulus
        self._block[:] = 0.0
        for channel, frame in enumerate(self.source(stimulus)):
            if frame is not None:
                self._block[channel, :EMG_FRAME_SAMPLES] = frame
        self._block *= self._units_per_volt
        np.clip(self._block, *self._limits, out=self._block)
        self.stimuli += 1

    def _format_limits(self) -> tuple[float, float]:
        if self.spec.sample_format is SampleFormat.FLOAT32:
            return -np.inf, np.inf
        half = 1 << (8 * self.spec.sample_format.size - 1)
        scale = min(abs(s) for s in self.spec.scales)
        return -(half - 1) * scale, (half - 1) * scale
