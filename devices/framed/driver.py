"""Drivers for framed serial streams (:mod:`devices.framed.codec`): EMG amplifier and angle encoder.

Both devices have no published protocol (docs/devices.md), so a
:class:`devices.framed.codec.FrameSpec` describes the stream and these drivers only add the port,
the reader thread and what the station needs from the samples:

* :class:`FramedEmgAmplifier` (an :class:`devices.interfaces.EmgAmplifier`) cuts the 4 kHz
  stream into stimulus-locked frames of ``EMG_FRAME_SAMPLES`` samples per channel, sample 0 at
  the rising edge of the trigger channel's stimulus bit, in volts (control_core.signals);
* :class:`FramedAngleEncoder` (an :class:`devices.interfaces.AngleSource` on its own, with a
  differentiated rate) delivers the joint angle for :class:`devices.fusion.driver.FusedAngleSource`.

Counter gaps are counted as dropped samples; a stimulus frame with a gap is delivered as
``None`` (the λ-controller holds). Corrupted bytes are discarded by the decoder
(checksum), counted in ``decode_errors``, and the decoder resynchronises on the next header.
The streams need no start command: the devices stream from power-on.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from control_core.signals import EMG_FRAME_SAMPLES
from devices.errors import ArgumentRangeError
from devices.framed.codec import (
    ANGLE_ENCODER_INT16_200HZ,
    EMG_INT24_2CH_4KHZ,
    TRIGGER_STIMULUS_BIT,
    Frame,
    FrameDecodeError,
    FrameDecoder,
    FrameSpec,
)
from devices.interfaces import AngleSample, DeviceFault, DeviceState, DeviceTimeout, EmgFrames
from devices.serial_sensor import SampleBuffer, SerialSensor

#: 30 kB/s of the built-in EMG spec needs ≥ 300 kbaud; 460 800 is the next standard rate
#: (docs/devices.md; FrameSpec.min_baud_8n1).
DEFAULT_EMG_BAUD = 460800
#: 1.6 kB/s of the built-in encoder spec fits any rate; 115 200 is the usual USB-serial default.
DEFAULT_ANGLE_BAUD = 115200
#: No valid frame for this long = STALLED; ≥ 4 stimulation periods of 36 ms, so one lost
#: frame or scheduling hiccup does not flip the state.
DEFAULT_STALL_TIMEOUT_S = 0.15
#: Stimulus frames kept for the consumer: about 1 s at 28 Hz.
EMG_BUFFER_FRAMES = 28
#: Encoder samples kept for the consumer: 1 s at 200 Hz.
ANGLE_BUFFER_SAMPLES = 200

#: Unit of a spec → volts (EMG) or radians (angle).
_VOLTS_PER_UNIT = {"V": 1.0, "mV": 1e-3, "uV": 1e-6, "µV": 1e-6}
_RADIANS_PER_UNIT = {"rad": 1.0, "deg": math.pi / 180.0}


class FramedSensor(SerialSensor):
    """A :class:`SerialSensor` whose bytes go through a :class:`FrameDecoder`."""

    def __init__(
        self, port: str, *, spec: FrameSpec, baud_rate: int, stall_timeout_s: float
    ) -> None:
        super().__init__(port, baud_rate=baud_rate, stall_timeout_s=stall_timeout_s)
        self.spec = spec
        self.decode_errors = 0
        """Discarded stretches of bytes (garbage, checksum mismatches), one per resync."""
        self.discarded_bytes = 0
        self.dropped_frames = 0
        """Frames missing according to the counter."""
        self._decoder = FrameDecoder(spec)

    def start(self, timeout_s: float) -> None:
        self._decoder = FrameDecoder(self.spec)
        super().start(timeout_s)

    def _decode(self, data: bytes, t_s: float) -> None:
        for record in self._decoder.feed(data):
            if isinstance(record, FrameDecodeError):
                self.decode_errors += 1
                self.discarded_bytes += len(record.data)
                self._decode_error(t_s)
                continue
            self.dropped_frames += record.dropped_frames
            self._mark_valid(t_s)
            self._frame(record, t_s)

    def _frame(self, frame: Frame, t_s: float) -> None:
        raise NotImplementedError

    def _raise_if_faulted(self) -> None:
        if self.state is DeviceState.FAULTED:
            raise DeviceFault(
                f"{self.device_label} on {self.port} failed: {self.fault} — check the cable, "
                "then stop and start the device again"
            )


class FramedEmgAmplifier(FramedSensor):
    """An EMG amplifier streaming a FrameSpec with a trigger channel (see the module docstring)."""

    device_label = "EMG amplifier"

    def __init__(
        self,
        port: str,
        *,
        spec: FrameSpec = EMG_INT24_2CH_4KHZ,
        baud_rate: int = DEFAULT_EMG_BAUD,
        stall_timeout_s: float = DEFAULT_STALL_TIMEOUT_S,
        frame_samples: int = EMG_FRAME_SAMPLES,
    ) -> None:
        if not spec.trigger:
            raise ArgumentRangeError(
                "spec", spec.name, "a spec with a trigger channel (stimulus alignment needs it)"
            )
        if spec.unit not in _VOLTS_PER_UNIT:
            raise ArgumentRangeError("spec.unit", spec.unit, ", ".join(_VOLTS_PER_UNIT))
        super().__init__(port, spec=spec, baud_rate=baud_rate, stall_timeout_s=stall_timeout_s)
        self.frame_samples = frame_samples
        self.dropped_samples = 0
        """Samples missing according to the counter, since start."""
        self.superseded_frames = 0
        """Stimulus frames never returned because a newer one arrived before the read."""
        self._to_volts = _VOLTS_PER_UNIT[spec.unit]
        self._n_channels = len(spec.channel_names)
        self._buffer: SampleBuffer[EmgFrames] = SampleBuffer(EMG_BUFFER_FRAMES)
        self._reset_assembly()

    @property
    def sample_rate_hz(self) -> float:
        return self.spec.sample_rate_hz

    def start(self, timeout_s: float) -> None:
        self._buffer.clear()
        self._reset_assembly()
        super().start(timeout_s)

    def read_frames(self, timeout_s: float) -> EmgFrames:
        """The frames of the latest stimulus not yet read; older unread ones are superseded.

        ``dropped_samples`` covers every frame since the previous call, superseded ones too.
        """
        self._raise_if_faulted()
        items = self._buffer.drain(timeout_s)
        if not items:
            self._raise_if_faulted()
            raise DeviceTimeout(
                f"no stimulus frame from the {self.device_label} on {self.port} within "
                f"{timeout_s:.3f} s (state {self.state}) — is stimulation running and the "
                "trigger cable connected?"
            )
        self.superseded_frames += len(items) - 1
        # A superseded frame's dropped samples still count: the caller sees every gap.
        dropped = sum(item.dropped_samples for item in items)
        return dataclasses.replace(items[-1], dropped_samples=dropped)

    def _reset_assembly(self) -> None:
        self._collecting: list[tuple[float, ...]] | None = None
        self._frame_t_s = 0.0
        self._trigger_high = False
        self._pending_dropped = 0
        self._after_gap = False

    def _frame(self, frame: Frame, t_s: float) -> None:
        if frame.dropped_frames:
            lost = frame.dropped_frames * self.spec.samples_per_frame
            self.dropped_samples += lost
            self._pending_dropped += lost
            # The marker state across the gap is unknown; a frame being cut has a hole.
            self._trigger_high = False
            self._after_gap = self._collecting is None
            if self._collecting is not None:
                self._emit(None)
        assert frame.triggers is not None  # the constructor requires a trigger channel
        for values, trigger in zip(frame.samples, frame.triggers, strict=True):
            high = bool(trigger & TRIGGER_STIMULUS_BIT)
            rising = high and not self._trigger_high
            if self._after_gap:
                # Unless a stimulus starts right after the gap, the gap may have hidden one:
                # report its frame as missing rather than let the controller skip a pulse.
                self._after_gap = False
                if not rising:
                    self._emit(None)
            if rising:
                if self._collecting is not None:
                    self._emit(None)  # the next stimulus came before the frame was complete
                self._collecting = []
                self._frame_t_s = t_s
            self._trigger_high = high
            if self._collecting is not None:
                self._collecting.append(values)
                if len(self._collecting) == self.frame_samples:
                    self._emit(self._collecting)

    def _emit(self, samples: list[tuple[float, ...]] | None) -> None:
        if samples is None:
            frames: tuple[np.ndarray | None, ...] = (None,) * self._n_channels
        else:
            block = np.asarray(samples, dtype=np.float64).T * self._to_volts
            frames = tuple(block[channel] for channel in range(self._n_channels))
        self._buffer.put(EmgFrames(self._frame_t_s, frames, self._pending_dropped))
        self._pending_dropped = 0
        self._collecting = None


@dataclass(frozen=True, slots=True)
class EncoderSample:
    """One encoder reading: host arrival time, angle, and the device time since the last one.

    ``dt_s`` comes from the frame counter and the sample rate (a gap makes it longer), so it
    is free of the host's arrival jitter; it is 0 for the first sample after start.
    """

    t_s: float
    theta_rad: float
    dt_s: float


class FramedAngleEncoder(FramedSensor):
    """A joint-angle encoder streaming a FrameSpec; one channel of it is the joint angle."""

    device_label = "angle encoder"

    def __init__(
        self,
        port: str,
        *,
        spec: FrameSpec = ANGLE_ENCODER_INT16_200HZ,
        channel: int = 0,
        baud_rate: int = DEFAULT_ANGLE_BAUD,
        stall_timeout_s: float = DEFAULT_STALL_TIMEOUT_S,
    ) -> None:
        if spec.unit not in _RADIANS_PER_UNIT:
            raise ArgumentRangeError("spec.unit", spec.unit, ", ".join(_RADIANS_PER_UNIT))
        if not 0 <= channel < len(spec.channel_names):
            raise ArgumentRangeError("channel", channel, f"0…{len(spec.channel_names) - 1}")
        super().__init__(port, spec=spec, baud_rate=baud_rate, stall_timeout_s=stall_timeout_s)
        self.channel = channel
        self._to_rad = _RADIANS_PER_UNIT[spec.unit]
        self._period_s = 1.0 / spec.sample_rate_hz
        self._buffer: SampleBuffer[EncoderSample] = SampleBuffer(ANGLE_BUFFER_SAMPLES)
        self._first = True
        self._last: EncoderSample | None = None
        self._previous: EncoderSample | None = None

    def start(self, timeout_s: float) -> None:
        self._buffer.clear()
        self._first = True
        self._last = None
        self._previous = None
        super().start(timeout_s)

    def read_samples(self, timeout_s: float) -> list[EncoderSample]:
        """Every sample since the last call; waits up to ``timeout_s`` for one (else ``[]``)."""
        self._raise_if_faulted()
        samples = self._buffer.drain(timeout_s)
        if samples:
            self._previous = samples[-2] if len(samples) > 1 else self._last
            self._last = samples[-1]
        return samples

    def read(self, timeout_s: float) -> AngleSample:
        """The latest angle; the rate is a backward difference (noisy; prefer the fused source)."""
        if not self.read_samples(timeout_s):
            self._raise_if_faulted()
            raise DeviceTimeout(
                f"no angle from the {self.device_label} on {self.port} within {timeout_s:.3f} s "
                f"(state {self.state}) — is the encoder connected?"
            )
        latest, previous = self._last, self._previous
        assert latest is not None
        if previous is None or latest.dt_s <= 0:
            return AngleSample(latest.t_s, latest.theta_rad, 0.0, valid=False)
        rate = (latest.theta_rad - previous.theta_rad) / latest.dt_s
        return AngleSample(latest.t_s, latest.theta_rad, rate)

    def _frame(self, frame: Frame, t_s: float) -> None:
        gap = frame.dropped_frames * self.spec.samples_per_frame
        for values in frame.samples:
            dt = 0.0 if self._first else (1 + gap) * self._period_s
            self._first = False
            gap = 0
            self._buffer.put(EncoderSample(t_s, values[self.channel] * self._to_rad, dt))
