"""Byte-level emulated Hasomed RehaStim 2 (ScienceMode 2) on a pty.

Behaviour from SM2-PDF as summarised in docs/devices.md, built with the
device→host builders and parsed with the command parsers of :mod:`devices.rehastim2.codec`:

- sends Init (its own packet counter, protocol version ``protocol_version``) every 500 ms until
  the host answers InitAck with result OK;
- 1200 ms watchdog: no valid packet for that long stops stimulation, resets the mode and
  restarts the Init loop (``watchdog_fired`` counts it, ``watchdog_event`` signals it);
- answers each command with its ack, echoing the host's packet number, with result codes for
  wrong mode, parameter errors and unknown commands;
- channel-list mode (Init/Start-update/Stop) and single pulses, with the pulse raster and the
  record of :class:`~devices.rehastim1.emulator.StimulatorEmulator`;
- fault injection on top of the pty base: dropped acks, forced result codes (``reject_next``)
  and StimulationError (``inject_stimulation_error``), which stops stimulation as the device
  does (SM2-PDF §1.3).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

from control_core.signals import PulseMode
from devices.errors import FrameError
from devices.rehastim1.emulator import PeriodCallback, PulseCallback, StimulatorEmulator
from devices.rehastim2 import codec as sm2

# SM2-PDF §2.3 Table 7.
INIT_REPETITION_S = 0.5
WATCHDOG_TIMEOUT_S = 1.2

_NAMES: dict[int, str] = {
    sm2.Command.INIT_ACK: "init_ack",
    sm2.Command.WATCHDOG: "watchdog",
    sm2.Command.GET_STIMULATION_MODE: "get_mode",
    sm2.Command.INIT_CHANNEL_LIST_MODE: "init",
    sm2.Command.START_CHANNEL_LIST_MODE: "update",
    sm2.Command.STOP_CHANNEL_LIST_MODE: "stop",
    sm2.Command.SINGLE_PULSE: "single_pulse",
}


class RehaStim2Emulator(StimulatorEmulator):
    """An emulated RehaStim 2 in ScienceMode 2."""

    def __init__(
        self,
        *,
        on_pulse: PulseCallback | None = None,
        on_period: PeriodCallback | None = None,
        seed: int | None = 0,
        protocol_version: int = sm2.PROTOCOL_VERSION,
        watchdog_timeout_s: float = WATCHDOG_TIMEOUT_S,
        clock: Callable[[], float] = time.monotonic,
        clock_ppm: float = 0.0,
    ) -> None:
        super().__init__(
            on_pulse=on_pulse,
            on_period=on_period,
            seed=seed,
            name="rehastim2",
            clock=clock,
            clock_ppm=clock_ppm,
        )
        self.protocol_version = protocol_version
        self.watchdog_timeout_s = watchdog_timeout_s
        self.watchdog_fired = 0
        self.watchdog_event = threading.Event()
        self.connected_event = threading.Event()
        """Set when the host has answered Init with InitAck OK."""
        self._decoder = sm2.PacketDecoder()
        self._connected = False
        self._mode = sm2.StimulationMode.START
        self._device_packet_number = 0
        self._next_init_s = 0.0  # first Init at the first tick
        self._last_valid_s = 0.0
        self._reject: list[tuple[str | None, sm2.Result]] = []

    # --- what tests read ----------------------------------------------------------------------

    @property
    def connected(self) -> bool:
        """Whether the handshake is done (and the watchdog has not fired since)."""
        with self.state_lock:
            return self._connected

    @property
    def mode(self) -> sm2.StimulationMode:
        """The stimulation mode GetStimulationMode would report."""
        with self.state_lock:
            return self._mode

    # --- fault injection ----------------------------------------------------------------------

    def reject_next(self, result: sm2.Result, count: int = 1, command: str | None = None) -> None:
        """Answer the next ``count`` commands (of ``command`` only, if given) with ``result``
        instead of executing them (e.g. BUSY, TRANSFER_ERROR, PARAMETER_ERROR)."""
        with self.state_lock:
            self._reject.extend([(command, result)] * count)

    def inject_stimulation_error(self, error: sm2.StimulationErrorCode) -> None:
        """The device detects an error: it stops, resets to start mode and reports it."""
        with self.state_lock:
            self._stop_list()
            self._mode = sm2.StimulationMode.START
            self._record("stimulation_error", sm2.StimulationErrorCode(error))
            self.send(sm2.encode_stimulation_error(self._next_device_number(), error))

    # --- pty callbacks ------------------------------------------------------------------------

    def tick(self) -> None:
        """Init repetition, the device watchdog, then the pulse raster."""
        with self.state_lock:
            now = self.now()
            if not self._connected:
                if now >= self._next_init_s:
                    self.send(sm2.encode_init(self._next_device_number(), self.protocol_version))
                    self._next_init_s = now + INIT_REPETITION_S
            elif now - self._last_valid_s > self.watchdog_timeout_s:
                # SM2-PDF §5.2: stimulation stopped, all modes reset, Init restarts.
                self._stop_list()
                self._mode = sm2.StimulationMode.START
                self._connected = False
                self.connected_event.clear()
                self._next_init_s = now
                self.watchdog_fired += 1
                self._record("watchdog_fired", now - self._last_valid_s)
                self.watchdog_event.set()
            super().tick()

    def on_bytes(self, data: bytes) -> None:
        """Decode the host's packets and execute them."""
        with self.state_lock:
            for item in self._decoder.feed(data):
                if isinstance(item, sm2.DecodeError):
                    self.decode_errors += 1
                    continue
                self._last_valid_s = self.now()  # any valid packet feeds the watchdog
                self._execute(item)

    # --- commands -----------------------------------------------------------------------------

    def _execute(self, packet: sm2.Packet) -> None:
        name = _NAMES.get(packet.command)
        if name is None:
            self._record("unknown", packet.command, accepted=False)
            self.send(sm2.encode_unknown_command(self._next_device_number(), packet.command))
            return
        if name == "init_ack":
            self._on_init_ack(packet)
            return
        if not self._connected:
            self._record(name, packet.data, accepted=False)  # ignored before the handshake
            return
        if name == "watchdog":
            self._record(name, None)
            return
        forced = self._take_reject(name)
        try:
            result = forced if forced is not None else self._apply(name, packet.data)
        except FrameError as error:
            self._record(name, error, accepted=False)
            result = sm2.Result.PARAMETER_ERROR
        pn = packet.packet_number
        if name == "get_mode":
            mode = self._mode if result is sm2.Result.OK else None
            self._send_ack(name, sm2.encode_get_stimulation_mode_ack(pn, result, mode))
            return
        builder = {
            "init": sm2.encode_init_channel_list_mode_ack,
            "update": sm2.encode_start_channel_list_mode_ack,
            "stop": sm2.encode_stop_channel_list_mode_ack,
            "single_pulse": sm2.encode_single_pulse_ack,
        }[name]
        self._send_ack(name, builder(pn, result))

    def _on_init_ack(self, packet: sm2.Packet) -> None:
        try:
            result = sm2.parse_result(packet.data)
        except FrameError as error:
            self._record("init_ack", error, accepted=False)
            return
        accepted = result is sm2.Result.OK
        self._record("init_ack", result, accepted=accepted)
        if accepted and not self._connected:
            self._connected = True
            self.connected_event.set()

    def _take_reject(self, name: str) -> sm2.Result | None:
        for index, (wanted, result) in enumerate(self._reject):
            if wanted is None or wanted == name:
                del self._reject[index]
                self._record(name, result, accepted=False)
                return result
        return None

    def _apply(self, name: str, data: bytes) -> sm2.Result:
        """Execute a command the way the device does; returns the ack's result code."""
        if name == "get_mode":
            self._record(name, self._mode)
            return sm2.Result.OK
        if name == "init":
            config = sm2.parse_init_channel_list_mode(data)
            if self._mode is sm2.StimulationMode.STARTED:
                self._record(name, config, accepted=False)
                return sm2.Result.WRONG_MODE
            if not config.channels or config.main_time_ms < sm2.MAIN_TIME_MIN_MS:
                self._record(name, config, accepted=False)
                return sm2.Result.PARAMETER_ERROR
            self._start_list(config.channels, config.main_time_ms / 1000)
            self._mode = sm2.StimulationMode.INITIALISED
            self._record(name, config)
            return sm2.Result.OK
        if name == "update":
            pulses = sm2.parse_start_channel_list_mode(data)
            if self._mode is sm2.StimulationMode.START:
                self._record(name, pulses, accepted=False)
                return sm2.Result.WRONG_MODE
            if len(pulses) != len(self._channels) or any(
                p.current_mA > sm2.CURRENT_MAX_MA or p.pulse_width_us > sm2.PULSE_WIDTH_MAX_US
                for p in pulses
            ):
                self._record(name, pulses, accepted=False)
                return sm2.Result.PARAMETER_ERROR
            self._set_levels(
                {
                    channel: (PulseMode(p.mode), p.pulse_width_us, p.current_mA)
                    for channel, p in zip(self._channels, pulses, strict=True)
                }
            )
            self._mode = sm2.StimulationMode.STARTED
            self._record(name, pulses)
            return sm2.Result.OK
        if name == "stop":
            self._stop_list()
            self._mode = sm2.StimulationMode.START
            self._record(name, None)
            return sm2.Result.OK
        pulse = sm2.parse_single_pulse(data)
        if self._mode is sm2.StimulationMode.STARTED:
            self._record(name, pulse, accepted=False)
            return sm2.Result.WRONG_MODE
        self._record(name, pulse)
        single = (pulse.channel, PulseMode.SINGLE, pulse.pulse_width_us, pulse.current_mA)
        self._deliver(self.now(), [single])
        return sm2.Result.OK

    def _next_device_number(self) -> int:
        number = self._device_packet_number
        self._device_packet_number = (number + 1) % (sm2.PACKET_NUMBER_MAX + 1)
        return number
