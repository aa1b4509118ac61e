"""Wrappers around a station's devices: they pass every call through, record what the control
thread asked of the stimulator (and on which thread), and inject faults on demand."""

from __future__ import annotations

import threading
from collections.abc import Callable, Mapping, Sequence
from types import TracebackType
from typing import Self

from control_core.signals import PulseCommand
from devices.interfaces import (
    AngleSample,
    AngleSource,
    DeviceError,
    DeviceEvent,
    DeviceState,
    EmgAmplifier,
    EmgFrames,
    Stimulator,
)
from devices.stimulator_limits import StimulatorLimits


class SpyStimulator:
    """A stimulator wrapper that records every call (and its thread) and injects failures."""

    def __init__(self, inner: Stimulator) -> None:
        self.inner = inner
        self.calls: list[str] = []
        self.emergency_threads: list[int] = []
        self.fail_update: DeviceError | None = None
        self.pending_events: list[DeviceEvent] = []

    @property
    def state(self) -> DeviceState:
        return self.inner.state

    def connect(self, timeout_s: float) -> None:
        self.inner.connect(timeout_s)

    def init(self, channels: Sequence[int], period_s: float, timeout_s: float) -> float:
        self.calls.append("init")
        return self.inner.init(channels, period_s, timeout_s)

    def update(self, pulses: Mapping[int, PulseCommand], timeout_s: float) -> None:
        self.calls.append("update")
        if self.fail_update is not None:
            raise self.fail_update
        self.inner.update(pulses, timeout_s)

    @property
    def limits(self) -> StimulatorLimits:
        return self.inner.limits

    def stop(self, timeout_s: float) -> None:
        self.calls.append("stop")
        self.inner.stop(timeout_s)

    def emergency_stop(self) -> None:
        self.calls.append("emergency_stop")
        self.emergency_threads.append(threading.get_ident())
        self.inner.emergency_stop()

    def events(self) -> list[DeviceEvent]:
        events, self.pending_events = self.pending_events, []
        return events

    def close(self) -> None:
        self.inner.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def updates_since_last_stop(self) -> int:
        stops = [i for i, call in enumerate(self.calls) if call in ("stop", "emergency_stop")]
        return self.calls[stops[-1] + 1 :].count("update") if stops else -1


class FaultyAngle:
    """An angle source wrapper: ``fault`` rewrites (or replaces) the real sample."""

    def __init__(self, inner: AngleSource) -> None:
        self.inner = inner
        self.fault: Callable[[AngleSample, AngleSample | None], AngleSample] | None = None
        self.on_read: Callable[[], None] | None = None
        self._last: AngleSample | None = None

    @property
    def state(self) -> DeviceState:
        return self.inner.state

    def start(self, timeout_s: float) -> None:
        self.inner.start(timeout_s)

    def read(self, timeout_s: float) -> AngleSample:
        if self.on_read is not None:
            self.on_read()
        sample = self.inner.read(timeout_s)
        if self.fault is not None:
            sample = self.fault(sample, self._last)
        self._last = sample
        return sample

    def stop(self) -> None:
        self.inner.stop()


class FaultyEmg:
    """An EMG wrapper: ``fault`` rewrites the frames (or raises)."""

    def __init__(self, inner: EmgAmplifier) -> None:
        self.inner = inner
        self.fault: Callable[[EmgFrames], EmgFrames] | None = None
        self.state_override: DeviceState | None = None
        """The state to report instead of the real one (e.g. STALLED: not streaming)."""

    @property
    def state(self) -> DeviceState:
        return self.inner.state if self.state_override is None else self.state_override

    @property
    def sample_rate_hz(self) -> float:
        return self.inner.sample_rate_hz

    def start(self, timeout_s: float) -> None:
        self.inner.start(timeout_s)

    def read_frames(self, timeout_s: float) -> EmgFrames:
        frames = self.inner.read_frames(timeout_s)
        return frames if self.fault is None else self.fault(frames)

    def stop(self) -> None:
        self.inner.stop()
