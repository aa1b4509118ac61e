"""EMG amplifier emulator: a 4 kHz framed stream with a stimulus-trigger channel, on a pty.

Speaks the :class:`devices.framed.codec.FrameSpec` of the amplifier (default
:data:`devices.framed.codec.EMG_INT24_2CH_4KHZ`: 2 channels, int24, 8 samples and one counter per
frame). At each stimulus the trigger byte of one sample carries
:data:`devices.framed.codec.TRIGGER_STIMULUS_BIT`, and the following ``EMG_FRAME_SAMPLES`` samples
are that stimulus' frame (volts, sample 0 at the stimulus; ``None`` = a flat channel). Samples
outside a frame are zeros; a stimulus that comes before the previous frame ended cuts it, as
on the wire. Values beyond the format's range saturate, as an ADC does.

Where the stimuli come from:

* its own raster (default), as a free-running stand-in: every ``stimulus_period_samples``
  samples (default 144 = 36 ms at 4 kHz, the paper's Ta) a frame from a :data:`FrameSource` —
  :class:`MWaveSource` (a Hermite–Rodriguez M-wave per channel, the simulated subject's shape,
  with a fixed peak plus seeded white noise: the amplitude a test can check) or any callback
  ``(stimulus index) -> per-channel frames``;
* a stimulator's sync output (:meth:`EmgEmulator.follow_triggers`, then
  :meth:`EmgEmulator.trigger`): the stimulus is marked at the sample of its nominal time on
  the shared monotonic clock. The stream is sent ``latency_s`` behind that clock (an
  amplifier's output delay) so that a trigger reported by another thread up to ``latency_s``
  late still lands on its own sample; a later one is marked at the first unsent sample and
  counted in ``late_triggers``. :mod:`devices.subject_drive` uses this to put the
  simulated subject's eEMG under the pulses of the emulated stimulator.

Samples are generated on the sample clock (:class:`devices.framed.angle_emulator.SampleClock`), so
the rate is exact however the thread is scheduled; after a stall the missed samples are
skipped with the counter advanced (the driver sees a counter gap).
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable, Sequence

import numpy as np

from control_core.signals import EMG_FRAME_SAMPLES
from devices.framed.angle_emulator import SampleClock
from devices.framed.codec import (
    EMG_INT24_2CH_4KHZ,
    TRIGGER_STIMULUS_BIT,
    FrameSpec,
    SampleFormat,
    encode_frame,
)
from devices.pty_emulator import PtyEmulator
from devices.simulated.eemg import m_wave_template

#: Per-channel frames (volts, ``EMG_FRAME_SAMPLES`` long) or None (flat) of one stimulus.
StimulusFrames = Sequence[np.ndarray | None]
#: Stimulus index → its frames.
FrameSource = Callable[[int], StimulusFrames]

#: Default M-wave peaks per channel: the nominal subject's anterior and posterior deltoid at
#: full recruitment (devices/simulated/presets/nominal.toml, muscle1/2.emg.m_wave_peak_V).
DEFAULT_M_WAVE_PEAK_V = (2.0e-3, 1.5e-3)
#: Latency and width of the default M-waves (nominal.toml, muscle1.emg).
DEFAULT_M_WAVE_LATENCY_MS = 7.0
DEFAULT_M_WAVE_WIDTH_MS = 2.0
#: Amplifier noise of the nominal subject (nominal.toml, noise_rms_V).
DEFAULT_NOISE_RMS_V = 5.0e-6
#: Output delay when following a stimulator's triggers: covers the stimulator emulator's
#: 5 ms raster resolution plus thread scheduling (Python's 5 ms GIL switch interval), so a
#: trigger reported that late still lands on its nominal sample (our choice).
DEFAULT_TRIGGER_LATENCY_S = 0.015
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


class EmgEmulator(PtyEmulator):
    """Streams stimulus-locked frames in the framing of ``spec`` (see the module docstring)."""

    def __init__(
        self,
        *,
        spec: FrameSpec = EMG_INT24_2CH_4KHZ,
        source: FrameSource | None = None,
        stimulus_period_samples: int = EMG_FRAME_SAMPLES,
        seed: int = 0,
        clock: Callable[[], float] = time.monotonic,
        clock_ppm: float = 0.0,
    ) -> None:
        """``clock_ppm``: how fast the amplifier's crystal runs against the host's ``clock``
        (:mod:`devices.device_clock`): its sample clock, hence its own stimulus raster, runs
        on it."""
        if not spec.trigger:
            raise ValueError(f"spec {spec.name!r} has no trigger channel to mark stimuli")
        if stimulus_period_samples < EMG_FRAME_SAMPLES:
            raise ValueError(
                f"stimulus_period_samples must be ≥ {EMG_FRAME_SAMPLES} (one frame), "
                f"got {stimulus_period_samples}"
            )
        super().__init__(
            tick_period_s=_TICK_PERIOD_S, seed=seed, name="emg", clock=clock, clock_ppm=clock_ppm
        )
        self.spec = spec
        self.source: FrameSource | None = source if source is not None else MWaveSource(seed=seed)
        """The own raster's frames; None once :meth:`follow_triggers` was called."""
        self.stimulus_period_samples = stimulus_period_samples
        self.latency_s = 0.0
        """How far the stream runs behind the emulator clock (see the module docstring)."""
        self.stimuli = 0
        """Stimuli marked so far."""
        self.late_triggers = 0
        """External triggers reported more than ``latency_s`` late (marked late)."""
        self._samples = SampleClock(spec.sample_rate_hz)
        self._n_channels = len(spec.channel_names)
        self._zeros = (0.0,) * self._n_channels
        self._counter_modulo = 1 << (8 * spec.counter_bytes)
        self._units_per_volt = 1.0 / _VOLTS_PER_UNIT[spec.unit]
        self._limits = self._format_limits()
        self._raster_stimulus = 0
        self._raster_index = 0
        self._triggers: deque[tuple[float, StimulusFrames]] = deque()
        self._triggers_lock = threading.Lock()  # trigger() runs on the stimulator's thread
        self._scheduled: deque[tuple[int, np.ndarray]] = deque()
        self._block = np.zeros((self._n_channels, 0))
        self._block_start = 0
        self._last_scheduled = -1

    def follow_triggers(self, latency_s: float = DEFAULT_TRIGGER_LATENCY_S) -> None:
        """Mark stimuli only when :meth:`trigger` reports them (call before ``start``)."""
        if not latency_s >= 0:
            raise ValueError(f"latency_s must be ≥ 0 s, got {latency_s!r}")
        self.source = None
        self.latency_s = latency_s

    def trigger(self, t_s: float, frames: StimulusFrames) -> None:
        """A stimulus at ``t_s`` (emulator clock) with its frames; safe from any thread."""
        with self._triggers_lock:
            self._triggers.append((t_s, frames))

    def tick(self) -> None:
        spf = self.spec.samples_per_frame
        indices = self._samples.due(self.now() - self.latency_s, spf)
        self._schedule(indices)
        for first in range(indices.start, indices.stop, spf):
            samples = []
            triggers = []
            for index in range(first, first + spf):
                trigger = 0
                if self._scheduled and self._scheduled[0][0] <= index:
                    self._block_start, self._block = self._scheduled.popleft()
                    trigger = TRIGGER_STIMULUS_BIT
                    self.stimuli += 1
                offset = index - self._block_start
                if offset < self._block.shape[1]:
                    samples.append(tuple(self._block[:, offset].tolist()))
                else:
                    samples.append(self._zeros)
                triggers.append(trigger)
            counter = (first // spf) % self._counter_modulo if self.spec.counter_bytes else 0
            self.send(encode_frame(self.spec, samples, counter=counter, triggers=triggers))

    def _schedule(self, indices: range) -> None:
        """Queue the stimuli that start among ``indices`` (own raster or reported triggers)."""
        if self.source is not None:
            period = self.stimulus_period_samples
            while self._raster_index < indices.stop:
                # After a stall the skipped stimuli are lost with their samples.
                if self._raster_index >= indices.start:
                    self._queue(self._raster_index, self.source(self._raster_stimulus))
                self._raster_stimulus += 1
                self._raster_index += period
            return
        with self._triggers_lock:
            reported, self._triggers = list(self._triggers), deque()
        for t_s, frames in reported:
            nominal = self._samples.index_of(t_s)
            start = max(nominal, indices.start, self._last_scheduled + 1)
            if start != nominal:
                self.late_triggers += 1
            self._queue(start, frames)

    def _queue(self, start: int, frames: StimulusFrames) -> None:
        """Schedule one stimulus' block (spec units, saturated) to start at sample ``start``."""
        block = np.zeros((self._n_channels, EMG_FRAME_SAMPLES))
        for channel, frame in enumerate(frames):
            if frame is not None:
                block[channel] = frame
        block *= self._units_per_volt
        np.clip(block, *self._limits, out=block)
        self._scheduled.append((start, block))
        self._last_scheduled = start

    def _format_limits(self) -> tuple[float, float]:
        if self.spec.sample_format is SampleFormat.FLOAT32:
            return -np.inf, np.inf
        half = 1 << (8 * self.spec.sample_format.size - 1)
        scale = min(abs(s) for s in self.spec.scales)
        return -(half - 1) * scale, (half - 1) * scale
