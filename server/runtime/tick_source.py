"""When a tick starts: on the runtime's timer, or on the eEMG frame of the stimulator's last pulse.

The stimulator times its pulses on its own crystal, the host its timer on another: over
minutes they drift apart (200 ppm is 0.12 s in 10 min, three periods), and an update sent on
the host's timer would slip against the pulses: one period gets two updates (the first is
lost), a later one none (a pulse repeats). So, while stimulating on a station whose EMG
amplifier delivers the stimulus-locked frame of every pulse, a tick starts when that frame
arrives: the ticks follow the stimulator's clock, whatever it drifts (docs/architecture.md,
"The tick's clock").

:class:`TickClock` picks the source per tick:

* **frames** (armed, the stimulator running its channel list, and a stimulus-locked amplifier):
  the tick after stimulation began still comes from the timer (its update is for the pulse
  after the first); from then on a tick starts when the frame of the last pulse arrives. The
  host's timer is the watchdog: a frame not there :data:`FRAME_MARGIN_S` after it was due (one
  period after the previous tick) counts as missing, and the tick of its slot runs then without
  it (its λ̂ is invalid; the pipeline holds). The supervisor faults after N missing frames in a
  row (``frames_missing``). A frame whose stimulus (its ``t_s``, stamped where the stream
  marks it) is not at least one period newer than the last frame's for each slot the watchdog
  ticked since came late for such a slot: it is dropped, so no period gets a second update,
  and the next frame is expected one period after it (the ticks follow a device whose phase
  moved).
* **timer** (otherwise): absolute deadlines ``t_next += period``; after an overrun the schedule
  skips to the next free slot, keeping its phase. Not stimulating, a stimulus-locked amplifier
  has nothing to deliver: the tick reads only the continuous sensors. On a station without
  stimulus-locked eEMG (the simulated subject) the amplifier is read in the tick like any
  sensor. When the frames stop (a stop, a fault) the timer continues one period after the last
  tick; when they start, their first tick ends the timer's phase.

The frame-locked tick makes every update reach the stimulator before its next pulse: the frame
of pulse k is complete one period after it (plus the amplifier's delay), so its tick starts
after pulse k+1 and has until pulse k+2, less that delay, for its update.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

from devices.interfaces import DeviceError, DeviceTimeout, EmgAmplifier, EmgFrames
from server.runtime.clock import Clock

FRAME_MARGIN_S = 0.010
"""How late a stimulus-locked frame may arrive after it was expected before it counts as
missing (our choice). The frame of pulse k arrives one period plus the amplifier's delay D
after it, and its update must reach the stimulator before pulse k+2: a frame late by the margin
leaves Ta − D − margin for the tick's work and the update's way to the stimulator: 11 ms with
the emulated amplifier's D = 15 ms, about 20 ms with a USB amplifier's few milliseconds (the
tick's work takes 1-2 ms on an idle host)."""

NO_FRAMES = EmgFrames(t_s=float("nan"), frames=(None, None))
"""The frames of a tick that has none: a missing frame, or not stimulating."""


@dataclass(frozen=True, slots=True)
class TickStart:
    """How one tick began."""

    deadline_ns: int
    """When it was due on the runtime's clock: the timer's deadline, the frame's arrival, or
    the watchdog's deadline for a missing frame. Its device budget counts from here."""
    frames: EmgFrames | None
    """The stimulus-locked frames it runs on (:data:`NO_FRAMES` when missing or not
    stimulating); None: the tick reads the amplifier itself, like any sensor."""
    missing_frames: int = 0
    """Stimulus-locked frames missing in a row, this tick's included (0 when one arrived)."""
    error: DeviceError | None = None
    """Why waiting for the frame failed other than by the watchdog (the tick's sensor error)."""


class TickClock:
    """The runtime's tick source (module docstring); one per runtime, used by its thread only."""

    def __init__(self, clock: Clock, period_ns: int, emg: EmgAmplifier | None) -> None:
        """``emg``: the station's stimulus-locked amplifier, or None (timer ticks only)."""
        self.clock = clock
        self.period_ns = period_ns
        self.emg = emg
        self.frame_ticks = 0
        """Ticks started by a frame."""
        self.missing_frames = 0
        """Frames counted missing (the watchdog started their tick)."""
        self.late_frames = 0
        """Frames that arrived after their slot's tick and were dropped."""
        self._t_next_ns: int | None = None
        self._last_start_ns = 0
        self._following = False
        """Whether the ticks follow the frames (from the tick after stimulation began)."""
        self._last_frame_t_s: float | None = None
        """The stimulus time of the last frame a tick ran on (None: none since stimulation
        began)."""
        self._missing_in_row = 0

    @property
    def following_frames(self) -> bool:
        """Whether the ticks follow the stimulus-locked frames now."""
        return self._following

    def next_tick(self, stimulating: bool) -> TickStart:
        """Wait until the next tick is due and say how it began (``stimulating``: the
        supervisor is armed and the stimulator runs its channel list)."""
        emg = self.emg
        if emg is None or not stimulating:
            self._following = False
            self._missing_in_row = 0
            return self._timer_tick(None if emg is None else NO_FRAMES)
        if not self._following:
            # Stimulation began with the last tick's update: this tick still comes from the
            # timer (its update is for the pulse after the first), then the first pulse's
            # frame starts the next one. Frames left from an earlier stimulation are stale.
            start = self._timer_tick(NO_FRAMES)
            with contextlib.suppress(DeviceError):
                emg.read_frames(0.0)
            self._following = True
            self._last_frame_t_s = None
            return start
        return self._wait_for_frame(emg, self._last_start_ns + self.period_ns)

    def end_tick(self, start: TickStart, end_ns: int) -> int:
        """Account the end of a tick; returns the periods it overran (0: it ended in time)."""
        period = self.period_ns
        next_deadline = start.deadline_ns + period
        missed = 0
        if end_ns > next_deadline:
            missed = (end_ns - next_deadline) // period + 1
        self._last_start_ns = start.deadline_ns
        # The timer skips to the next free slot, keeping its phase; frames never skip (the
        # next is due one period after this tick's, whenever this tick ended).
        self._t_next_ns = next_deadline + missed * period
        return missed

    def _timer_tick(self, frames: EmgFrames | None) -> TickStart:
        clock = self.clock
        if self._t_next_ns is None:
            self._t_next_ns = clock.now_ns() + self.period_ns
        deadline = self._t_next_ns
        clock.sleep_until(deadline)
        return TickStart(deadline, frames)

    def _wait_for_frame(self, emg: EmgAmplifier, expected_ns: int) -> TickStart:
        """The tick of the frame due at ``expected_ns``, or of its slot when it is missing."""
        clock = self.clock
        watchdog_ns = expected_ns + round(FRAME_MARGIN_S * 1e9)
        while True:
            try:
                frames = emg.read_frames(max(watchdog_ns - clock.now_ns(), 0) / 1e9)
            except DeviceTimeout:
                break
            except DeviceError as error:  # a faulted amplifier: this tick's sensor error
                return TickStart(clock.now_ns(), NO_FRAMES, error=error)
            if self._is_late(frames):
                # Its slot had its tick; it still shows where the frames come now (a device
                # whose phase moved): the next one is due a period after it.
                self.late_frames += 1
                expected_ns = clock.now_ns() + self.period_ns
                watchdog_ns = expected_ns + round(FRAME_MARGIN_S * 1e9)
                continue
            self._last_frame_t_s = frames.t_s
            self._missing_in_row = 0
            self.frame_ticks += 1
            return TickStart(clock.now_ns(), frames)
        # Missing: the watchdog starts the tick of its slot, on the frames' phase.
        clock.sleep_until(watchdog_ns)
        self._missing_in_row += 1
        self.missing_frames += 1
        return TickStart(expected_ns, NO_FRAMES, self._missing_in_row)

    def _is_late(self, frames: EmgFrames) -> bool:
        """Whether ``frames`` belong to a slot that had its tick: their stimulus is less than
        one period newer than the last frame's per slot the watchdog ticked since (half a
        period of jitter allowed)."""
        last = self._last_frame_t_s
        if last is None:
            return False
        periods = (frames.t_s - last) / (self.period_ns / 1e9)
        return periods < self._missing_in_row + 0.5
