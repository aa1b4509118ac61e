"""Byte-level emulated Hasomed RehaStim 1 (ScienceMode 1) on a pty, and the shared stimulator core.

:class:`StimulatorEmulator` holds what both RehaStim emulators share: the channel list, the
pulse raster (every main time t1 each active channel delivers its pulse, reported pulse by
pulse to the optional ``on_pulse`` callback and period by period to ``on_period``, which is how
a simulated subject is attached: :mod:`devices.subject_drive`), and the record tests assert
on (every command received, the last pulse per channel, "Stop was received").

:class:`RehaStim1Emulator` speaks SM1-PDF's bytes (docs/devices.md), parsed with
:func:`devices.rehastim1.codec.decode_command`, and answers each command with its 1-byte ack
(SM1-PDF §5.7). Like the real device it has **no link watchdog**: it keeps stimulating at the
last parameters when the host goes away (docs/safety.md), which is the hazard the SM1
session's stop-on-every-exit-path guards against.

**Host-triggered stimuli.** A Single Pulse is delivered (``on_pulse``, the record) the moment
it is decoded. For ``on_period`` the RehaStim 1 emulator groups a *burst* of single pulses
into one stimulus, because the SM1 session's host-triggered mode (``trigger="host"``) sends
one Single Pulse per active channel per control period and a simulated subject must see one
step per period, not one per channel: single pulses on distinct channels, each within
:data:`HOST_BURST_GAP_S` of the previous one, are one stimulus (``t_s`` = the first pulse).
The burst is reported at the first tick more than the gap after its last pulse, when a pulse
repeats a channel or comes later than the gap (that pulse starts the next burst), and at Stop
or Init: at most HOST_BURST_GAP_S + one tick (10 ms) after its last pulse, within the EMG
emulator's trigger latency. A lone single pulse is still one stimulus. While host-triggered
pulses keep coming (the last one less than :data:`HOST_TRIGGER_HOLD_S` ago, no Stop since)
:attr:`stimulating` is true, so a subject is not stepped with zero pulses between two host
ticks; the device itself holds no state, so no pulse follows once the host stops sending.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from control_core.signals import PulseMode
from devices.errors import FrameError
from devices.pty_emulator import PtyEmulator
from devices.rehastim1 import codec as sm1

#: Resolution of the emulated device timers (pulse raster, SM2 Init repetition and watchdog):
#: 5 ms ≪ the 35.5 ms main time and the 500/1200 ms SM2 timers (our choice).
TICK_PERIOD_S = 0.005
#: Single pulses closer than this to the previous one (on distinct channels) are one stimulus:
#: ≫ the ack round trip of one pulse on a pty, ≪ the 36 ms period (our choice; see the module
#: docstring).
HOST_BURST_GAP_S = 0.005
#: :attr:`StimulatorEmulator.stimulating` stays true this long after a host-triggered pulse:
#: longer than a control period plus host jitter (our choice, ≈ 3 × 36 ms).
HOST_TRIGGER_HOLD_S = 0.1

_ACK_OK = 0x01
_IDENT_SHIFT = 5
_IDENT_MASK = 0x03
_START_BIT = 0x80
_BYTES_PER_UPDATE_CHANNEL = 3
_FRAME_LENGTH = {sm1.Command.INIT: 6, sm1.Command.STOP: 1, sm1.Command.SINGLE_PULSE: 4}
_COMMAND_NAMES = {
    sm1.Command.INIT: "init",
    sm1.Command.UPDATE: "update",
    sm1.Command.STOP: "stop",
    sm1.Command.SINGLE_PULSE: "single_pulse",
}


@dataclass(frozen=True, slots=True)
class AppliedPulse:
    """One pulse the emulated device delivered (``t_s`` on the emulator's clock)."""

    t_s: float
    channel: int
    mode: PulseMode
    pulse_width_us: float
    current_mA: float


@dataclass(frozen=True, slots=True)
class ReceivedCommand:
    """One valid command the emulated device received and what it did with it."""

    t_s: float
    name: str
    """"init", "update", "stop", "single_pulse" (SM2 also "init_ack", "watchdog", "get_mode")."""
    detail: object
    accepted: bool


@dataclass(frozen=True, slots=True)
class StimulusPeriod:
    """The pulses one stimulus delivered: a channel-list period, or one burst of single pulses
    (RehaStim 1: a host-triggered tick, see the module docstring; RehaStim 2: one pulse).

    ``t_s`` is the period's *nominal* start on the emulator's clock (the raster
    t_first + n·t1), free of the emulator thread's tick jitter; for single pulses it is the
    time the (first) pulse was delivered.
    """

    t_s: float
    pulses: tuple[AppliedPulse, ...]


PulseCallback = Callable[[AppliedPulse], None]
PeriodCallback = Callable[[StimulusPeriod], None]


class StimulatorEmulator(PtyEmulator):
    """Channel-list state, pulse raster and record shared by the RehaStim emulators.

    Device state is guarded by one re-entrant lock, so tests may call the injection methods
    and read the record from their own thread while the emulator thread serves the pty. The
    callbacks run on the emulator thread with that lock held: they must not wait on anything
    that waits on this emulator.
    """

    def __init__(
        self,
        *,
        on_pulse: PulseCallback | None = None,
        on_period: PeriodCallback | None = None,
        seed: int | None = 0,
        name: str = "stimulator",
        clock: Callable[[], float] = time.monotonic,
        clock_ppm: float = 0.0,
    ) -> None:
        """``clock_ppm``: how fast the device's crystal runs against the host's ``clock``
        (:mod:`devices.device_clock`): the pulse raster's main time is measured on it."""
        super().__init__(
            tick_period_s=TICK_PERIOD_S, seed=seed, name=name, clock=clock, clock_ppm=clock_ppm
        )
        self.on_pulse = on_pulse
        self.on_period = on_period
        self.commands: list[ReceivedCommand] = []
        self.last_pulse: dict[int, AppliedPulse] = {}
        self.pulse_count = 0
        self.decode_errors = 0
        self.stop_received = threading.Event()
        self.state_lock = threading.RLock()
        self._channels: tuple[int, ...] = ()
        self._main_time_s = 0.0
        self._levels: dict[int, tuple[PulseMode, float, float]] = {}
        self._stimulating = False
        self._next_period_s = 0.0
        self._drop_acks: list[str | None] = []
        self._burst: list[AppliedPulse] = []
        self._burst_t_s = 0.0
        self._host_pulse_until_s = -1.0

    # --- what tests read ----------------------------------------------------------------------

    @property
    def stimulating(self) -> bool:
        """Whether the channel list is running (pulses delivered every t1) or the host is
        triggering pulses (one less than HOST_TRIGGER_HOLD_S ago, no Stop since)."""
        with self.state_lock:
            return self._stimulating or self.now() < self._host_pulse_until_s

    @property
    def channels(self) -> tuple[int, ...]:
        """The channels of the current channel list (empty when not initialised)."""
        with self.state_lock:
            return self._channels

    def received(self, name: str) -> list[ReceivedCommand]:
        """The valid commands called ``name`` received so far, oldest first."""
        with self.state_lock:
            return [command for command in self.commands if command.name == name]

    # --- fault injection ----------------------------------------------------------------------

    def drop_next_acks(self, count: int = 1, command: str | None = None) -> None:
        """Swallow the next ``count`` acks (of ``command`` only, e.g. "update", if given)."""
        with self.state_lock:
            self._drop_acks.extend([command] * count)

    # --- for subclasses -----------------------------------------------------------------------

    def tick(self) -> None:
        """Deliver one period of pulses when t1 has elapsed (no catch-up after a gap)."""
        with self.state_lock:
            now = self.now()
            if self._burst and now - self._burst[-1].t_s > HOST_BURST_GAP_S:
                self._close_burst()
            if not self._stimulating or now < self._next_period_s:
                return
            nominal_s = self._next_period_s
            self._next_period_s = max(self._next_period_s + self._main_time_s, now)
            self._deliver(
                nominal_s, [(channel, *self._levels[channel]) for channel in self._channels]
            )

    def _deliver(self, t_s: float, pulses: list[tuple[int, PulseMode, float, float]]) -> None:
        """Deliver one stimulus: (channel, mode, width µs, current mA) per pulse."""
        applied = self._apply_pulses(pulses)
        if self.on_period is not None:
            self.on_period(StimulusPeriod(t_s, applied))

    def _apply_pulses(
        self, pulses: list[tuple[int, PulseMode, float, float]]
    ) -> tuple[AppliedPulse, ...]:
        """Deliver pulses now: the record and ``on_pulse`` (no ``on_period``)."""
        now = self.now()
        applied = tuple(AppliedPulse(now, *pulse) for pulse in pulses)
        for pulse in applied:
            self.last_pulse[pulse.channel] = pulse
            self.pulse_count += 1
            if self.on_pulse is not None:
                self.on_pulse(pulse)
        return applied

    def _deliver_host_triggered(self, pulse: tuple[int, PulseMode, float, float]) -> None:
        """A single pulse now, grouped with its burst for ``on_period`` (module docstring)."""
        (applied,) = self._apply_pulses([pulse])
        if self._burst and (
            applied.t_s - self._burst[-1].t_s > HOST_BURST_GAP_S
            or any(p.channel == applied.channel for p in self._burst)
        ):
            self._close_burst()
        if not self._burst:
            self._burst_t_s = applied.t_s
        self._burst.append(applied)
        self._host_pulse_until_s = applied.t_s + HOST_TRIGGER_HOLD_S

    def _close_burst(self) -> None:
        """Report the pending burst of single pulses as one stimulus (if any)."""
        if not self._burst:
            return
        burst, self._burst = tuple(self._burst), []
        if self.on_period is not None:
            self.on_period(StimulusPeriod(self._burst_t_s, burst))

    def _record(self, name: str, detail: object, accepted: bool = True) -> None:
        self.commands.append(ReceivedCommand(self.now(), name, detail, accepted))
        if name == "stop" and accepted:
            self.stop_received.set()

    def _start_list(self, channels: tuple[int, ...], main_time_s: float) -> None:
        self._close_burst()
        self._channels = channels
        self._main_time_s = main_time_s
        self._levels = {}
        self._stimulating = False

    def _set_levels(self, levels: dict[int, tuple[PulseMode, float, float]]) -> None:
        first = not self._stimulating
        self._levels = levels
        self._stimulating = True
        if first:
            self._next_period_s = self.now()  # the first pulses go out at the next tick

    def _stop_list(self) -> None:
        self._close_burst()
        self._host_pulse_until_s = -1.0
        self._stimulating = False
        self._channels = ()
        self._levels = {}

    def _send_ack(self, name: str, frame: bytes) -> None:
        """Send an ack unless ``drop_next_acks`` asked to swallow it."""
        for index, wanted in enumerate(self._drop_acks):
            if wanted is None or wanted == name:
                del self._drop_acks[index]
                return
        self.send(frame)


class RehaStim1Emulator(StimulatorEmulator):
    """An emulated RehaStim 1 in ScienceMode 1 (no handshake, no watchdog, 1-byte acks)."""

    def __init__(
        self,
        *,
        on_pulse: PulseCallback | None = None,
        on_period: PeriodCallback | None = None,
        seed: int | None = 0,
        clock: Callable[[], float] = time.monotonic,
        clock_ppm: float = 0.0,
    ) -> None:
        super().__init__(
            on_pulse=on_pulse,
            on_period=on_period,
            seed=seed,
            name="rehastim1",
            clock=clock,
            clock_ppm=clock_ppm,
        )
        self._frame = bytearray()
        self._nak_next: list[str | None] = []

    def nak_next(self, count: int = 1, command: str | None = None) -> None:
        """Reject the next ``count`` commands (ack bit 0 clear) without applying them."""
        with self.state_lock:
            self._nak_next.extend([command] * count)

    def on_bytes(self, data: bytes) -> None:
        """Cut the stream at start bytes (bit 7 set) into commands of their Ident's length."""
        with self.state_lock:
            for byte in data:
                if byte & _START_BIT:
                    if self._frame:
                        self.decode_errors += 1  # a new command began before this one ended
                    self._frame = bytearray((byte,))
                elif self._frame:
                    self._frame.append(byte)
                else:
                    self.decode_errors += 1  # continuation byte outside a command
                    continue
                length = self._expected_length()
                if length is None:
                    # An Update before any Init: its length is unknown; reject and resync.
                    self._send_ack("update", bytes((sm1.Command.UPDATE << 6,)))
                    self._frame.clear()
                elif len(self._frame) == length:
                    frame = bytes(self._frame)
                    self._frame.clear()
                    self._execute(frame)

    def _expected_length(self) -> int | None:
        command = sm1.Command((self._frame[0] >> _IDENT_SHIFT) & _IDENT_MASK)
        if command is sm1.Command.UPDATE:
            if not self._channels:
                return None
            return 1 + _BYTES_PER_UPDATE_CHANNEL * len(self._channels)
        return _FRAME_LENGTH[command]

    def _execute(self, frame: bytes) -> None:
        command = sm1.Command((frame[0] >> _IDENT_SHIFT) & _IDENT_MASK)
        name = _COMMAND_NAMES[command]
        ok = True
        try:
            decoded: sm1.DecodedCommand | FrameError = sm1.decode_command(frame)
        except FrameError as error:
            self.decode_errors += 1
            decoded, ok = error, False
        if ok and self._take_nak(name):
            ok = False
        if ok:
            ok = self._apply(decoded)  # type: ignore[arg-type]  # ok: decoded, no FrameError
        self._record(name, decoded, accepted=ok)
        self._send_ack(name, bytes(((command << 6) | (_ACK_OK if ok else 0),)))

    def _take_nak(self, name: str) -> bool:
        for index, wanted in enumerate(self._nak_next):
            if wanted is None or wanted == name:
                del self._nak_next[index]
                return True
        return False

    def _apply(self, command: sm1.DecodedCommand) -> bool:
        if isinstance(command, sm1.InitCommand):
            self._start_list(command.channels, command.main_time_ms / 1000)
            return True
        if isinstance(command, sm1.UpdateCommand):
            if any(p.current_mA > sm1.CURRENT_MAX_MA for p in command.pulses):
                return False  # the wire field allows 127 mA, the device 126 (SM1-PDF Table 1)
            self._set_levels(
                {
                    channel: (PulseMode(p.mode), p.pulse_width_us, p.current_mA)
                    for channel, p in zip(self._channels, command.pulses, strict=True)
                }
            )
            return True
        if isinstance(command, sm1.StopCommand):
            self._stop_list()
            return True
        pulse = (command.channel, PulseMode.SINGLE, command.pulse_width_us, command.current_mA)
        self._deliver_host_triggered(pulse)
        return True
