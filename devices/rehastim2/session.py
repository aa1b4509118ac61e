"""ScienceMode 2 session: a Hasomed RehaStim 2 behind devices.interfaces.Stimulator.

Protocol facts are from SM2-PDF as summarised in docs/devices.md; the packets are
built and parsed by :mod:`devices.rehastim2.codec` (pure codec). The session adds what the codec
cannot: the handshake, the keep-alive, acknowledgement matching and the state machine.

- **Handshake** (SM2-PDF §3.5): the device repeats Init every 500 ms until the host answers
  InitAck with the same packet number. A version other than 1 is answered with "incompatible
  version" and raises WrongDevice; bytes that never form an Init raise WrongDevice; silence
  raises DeviceAbsent.
- **Keep-alive** (§2.3): the device stops stimulating and restarts its Init loop after 1200 ms
  without a valid packet. When nothing was written for KEEPALIVE_PERIOD_S the session thread
  sends GetStimulationMode: it feeds the device watchdog *and*, unlike Watchdog, is answered,
  so a silent device is noticed (STALLED) even when idle, and a device that stopped on its own
  is noticed (FAULTED).
- **Acks** are matched by packet number and ack command; late, duplicated or mismatched acks are
  counted and ignored, never accepted for another command.
- **StimulationError** and an unsolicited Init (device reset, e.g. its watchdog fired) latch
  FAULTED with a DeviceEvent.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from typing import Any

import serial

from control_core.signals import PulseCommand
from devices.errors import ArgumentRangeError
from devices.interfaces import (
    DeviceAbsent,
    WrongDevice,
)
from devices.rehastim2 import codec as sm2
from devices.stimulator_limits import StimulatorLimits
from devices.stimulator_session import (
    READ_POLL_S,
    WRITE_TIMEOUT_S,
    CommandRejected,
    Request,
    SerialStimulatorSession,
    wire_pulse,
)

# --- Serial settings (SM2-PDF §2.1 Table 4) ---------------------------------------------------
BAUD_RATE = 460_800

# --- Timing (SM2-PDF §2.3 Table 7) ------------------------------------------------------------
INIT_REPETITION_S = 0.5
DEVICE_WATCHDOG_S = 1.2
MAX_RESPONSE_TIME_S = 0.1
#: Ack deadline: the device's maximum response time plus USB/scheduling margin (our choice).
ACK_DEADLINE_S = MAX_RESPONSE_TIME_S + 0.05
#: Keep-alive when idle: 3× margin on the 1200 ms device watchdog (docs/devices.md).
KEEPALIVE_PERIOD_S = 0.4
#: Group time t2 for doublets/triplets: the firmware minimum (SM2-PDF §4.3).
DEFAULT_GROUP_TIME_MS = sm2.GROUP_TIME_MIN_MS

_ACK_OF = {
    sm2.Command.GET_STIMULATION_MODE: sm2.Command.GET_STIMULATION_MODE_ACK,
    sm2.Command.INIT_CHANNEL_LIST_MODE: sm2.Command.INIT_CHANNEL_LIST_MODE_ACK,
    sm2.Command.START_CHANNEL_LIST_MODE: sm2.Command.START_CHANNEL_LIST_MODE_ACK,
    sm2.Command.STOP_CHANNEL_LIST_MODE: sm2.Command.STOP_CHANNEL_LIST_MODE_ACK,
}
_ACKS = frozenset(_ACK_OF.values())
#: Results worth a resend of an idempotent command (SM2-PDF §5.1: transfer error, busy).
_TRANSIENT = frozenset({sm2.Result.TRANSFER_ERROR, sm2.Result.BUSY})

_RESULT_HINTS = {
    sm2.Result.TRANSFER_ERROR: "the device received a damaged packet; check the USB cable",
    sm2.Result.PARAMETER_ERROR: "the device refused the parameters (range or channel count)",
    sm2.Result.WRONG_MODE: "the device is in the wrong mode; stop and initialise again",
    sm2.Result.INCOMPATIBLE_VERSION: "incompatible protocol version; check the firmware",
    sm2.Result.BUSY: "the device was busy; it did not finish the previous command",
}

_STIMULATION_ERROR_HINTS = {
    sm2.StimulationErrorCode.EMERGENCY_SWITCH: (
        "The emergency switch of the RehaStim 2 was pressed or is not connected. Check the "
        "quick-stop cable and release the switch, then initialise again."
    ),
    sm2.StimulationErrorCode.ELECTRODE_ERROR: (
        "Electrode error on the RehaStim 2. Check electrode contact, gel and cables, then "
        "initialise again."
    ),
    sm2.StimulationErrorCode.STIMULATION_MODULE_ERROR: (
        "Stimulation module error on the RehaStim 2. Switch it off and on; if it persists, "
        "contact Hasomed service."
    ),
}


def nearest_main_time_ms(period_s: float) -> float:
    """The SM2 main time t1 (code·0.5 ms + 1 ms) nearest ``period_s``; refuses out of range."""
    allowed = f"{sm2.MAIN_TIME_MIN_MS / 1000}…{sm2.MAIN_TIME_MAX_MS / 1000} s"
    if not isinstance(period_s, int | float) or not math.isfinite(period_s):
        raise ArgumentRangeError("period_s", period_s, allowed)
    code = round((period_s * 1000 - sm2.MAIN_TIME_OFFSET_MS) / sm2.TIME_STEP_MS)
    main_time_ms = code * sm2.TIME_STEP_MS + sm2.MAIN_TIME_OFFSET_MS
    if not sm2.MAIN_TIME_MIN_MS <= main_time_ms <= sm2.MAIN_TIME_MAX_MS:
        raise ArgumentRangeError("period_s", period_s, allowed)
    return main_time_ms


class RehaStim2Session(SerialStimulatorSession):
    """A RehaStim 2 in ScienceMode 2 on ``url`` (``/dev/ttyUSB0``, a pty path, any pyserial URL).

    ``clock`` (seconds) drives ack deadlines and the keep-alive schedule; ``group_time_ms`` is
    t2 for doublets and triplets.
    """

    ack_deadline_s = ACK_DEADLINE_S
    device_name = "RehaStim 2"

    def __init__(
        self,
        url: str,
        *,
        clock: Callable[[], float] = time.monotonic,
        group_time_ms: float = DEFAULT_GROUP_TIME_MS,
        keepalive_period_s: float = KEEPALIVE_PERIOD_S,
    ) -> None:
        super().__init__(url, clock=clock)
        self.group_time_ms = group_time_ms
        self.keepalive_period_s = keepalive_period_s
        self._decoder = sm2.PacketDecoder()
        self._packet_number = 0

    # --- protocol hooks ---------------------------------------------------------------------------

    @property
    def limits(self) -> StimulatorLimits:
        return sm2.LIMITS

    def _open_settings(self) -> dict[str, Any]:
        return {
            "baudrate": BAUD_RATE,
            "bytesize": serial.EIGHTBITS,
            "parity": serial.PARITY_EVEN,
            "stopbits": serial.STOPBITS_ONE,
            "rtscts": False,
            "timeout": READ_POLL_S,
            "write_timeout": WRITE_TIMEOUT_S,
        }

    def _handshake(self, port: serial.SerialBase, timeout_s: float) -> None:
        """Wait for the device's Init and answer it (SM2-PDF §3.5); real-time bounded.

        Bytes that arrived before the port was opened are discarded first: a device left
        unanswered repeats Init every INIT_REPETITION_S, and answering a stale one would leave
        the newer ones behind it to be read as the device restarting.
        """
        deadline = time.monotonic() + timeout_s
        port.reset_input_buffer()  # type: ignore[attr-defined]  # every port serial_for_url opens has it; SerialBase's stub not
        decoder = sm2.PacketDecoder()
        received = 0
        while time.monotonic() < deadline:
            data = port.read(port.in_waiting or 1)  # type: ignore[attr-defined]  # every port serial_for_url opens has it; SerialBase's stub not
            received += len(data)
            for item in decoder.feed(data):
                if isinstance(item, sm2.DecodeError):
                    self.counters.decode_errors += 1
                    continue
                if item.command != sm2.Command.INIT:
                    continue  # e.g. a late ack of a previous session
                version = sm2.parse_init(item.data)
                if version != sm2.PROTOCOL_VERSION:
                    port.write(
                        sm2.encode_init_ack(item.packet_number, sm2.Result.INCOMPATIBLE_VERSION)
                    )
                    raise WrongDevice(
                        f"The stimulator on {self.url} speaks ScienceMode 2 protocol version "
                        f"{version}; this station supports version {sm2.PROTOCOL_VERSION}. "
                        "Check the RehaStim 2 firmware version."
                    )
                port.write(sm2.encode_init_ack(item.packet_number, sm2.Result.OK))
                return
        if received:
            raise WrongDevice(
                f"{received} bytes arrived on {self.url} within {timeout_s:.1f} s but no "
                "ScienceMode 2 Init. Is this a RehaStim 1 (ScienceMode 1) or another device?"
            )
        raise DeviceAbsent(
            f"No RehaStim 2 answered on {self.url} within {timeout_s:.1f} s. Check that it is "
            "switched on and that ScienceMode2 is selected in its start screen, and the USB "
            f"cable. (It repeats Init every {INIT_REPETITION_S * 1000:.0f} ms.)"
        )

    def _on_bytes(self, data: bytes) -> None:
        for item in self._decoder.feed(data):
            if isinstance(item, sm2.DecodeError):
                self._decode_error()  # resync is the decoder's job
            else:
                self._decoded()
                self._on_packet(item)

    def _stop_request(self, name: str) -> Request:
        return self._request(
            name,
            sm2.Command.STOP_CHANNEL_LIST_MODE,
            sm2.encode_stop_channel_list_mode,
            deadline_s=self._now() + DEVICE_WATCHDOG_S,
            idempotent=True,
            on_ok=self._after_stop,
        )

    def _final_stop_frame(self) -> bytes:
        return sm2.encode_stop_channel_list_mode(0)

    def _link_lost_hint(self) -> str:
        return (
            f"The RehaStim 2 stops by its own watchdog within {DEVICE_WATCHDOG_S:.1f} s; "
            "check that stimulation has ended."
        )

    def _idle(self, now_s: float) -> None:
        if now_s - self._last_write_s < self.keepalive_period_s:
            return
        self.counters.keepalives_sent += 1
        request = self._request(
            "keep-alive (GetStimulationMode)",
            sm2.Command.GET_STIMULATION_MODE,
            sm2.encode_get_stimulation_mode,
            deadline_s=now_s + self.keepalive_period_s,
            idempotent=False,
        )
        with self._lock:
            self._queue.append(request)

    # --- request builders ---------------------------------------------------------------------

    def _init_request(
        self, channels: tuple[int, ...], period_s: float, timeout_s: float
    ) -> tuple[Request, float]:
        main_time_ms = nearest_main_time_ms(period_s)
        # Validate now, in the caller's thread, so a bad argument never reaches the queue.
        sm2.encode_init_channel_list_mode(
            0, channels, group_time_ms=self.group_time_ms, main_time_ms=main_time_ms
        )

        def build(packet_number: int) -> bytes:
            return sm2.encode_init_channel_list_mode(
                packet_number,
                channels,
                group_time_ms=self.group_time_ms,
                main_time_ms=main_time_ms,
            )

        request = self._request(
            "InitChannelListMode",
            sm2.Command.INIT_CHANNEL_LIST_MODE,
            build,
            deadline_s=self._now() + timeout_s,
            idempotent=True,
        )
        return request, main_time_ms / 1000

    def _update_request(
        self, pulses: Sequence[tuple[int, PulseCommand]], timeout_s: float
    ) -> Request:
        entries = [
            (channel, int(command.mode), *wire_pulse(sm2.LIMITS, f"pulses[{channel}]", command))
            for channel, command in pulses
        ]
        sm2.encode_start_channel_list_mode(0, entries)  # validates in the caller's thread

        def on_ok(_value: Any) -> None:
            self._stimulating = True

        return self._request(
            "StartChannelListMode",
            sm2.Command.START_CHANNEL_LIST_MODE,
            lambda packet_number: sm2.encode_start_channel_list_mode(packet_number, entries),
            deadline_s=self._now() + timeout_s,
            idempotent=True,
            on_ok=on_ok,
        )

    def _request(
        self,
        name: str,
        command: sm2.Command,
        encode: Callable[[int], bytes],
        *,
        deadline_s: float,
        idempotent: bool,
        on_ok: Callable[[Any], None] | None = None,
    ) -> Request:
        ack = _ACK_OF[command]

        def build() -> tuple[bytes, Any]:
            # Called with the session lock held: packet numbers are unique and increasing.
            packet_number = self._packet_number
            self._packet_number = (self._packet_number + 1) % (sm2.PACKET_NUMBER_MAX + 1)
            return encode(packet_number), (packet_number, ack)

        return Request(name, build, deadline_s=deadline_s, idempotent=idempotent, on_ok=on_ok)

    # --- received packets -----------------------------------------------------------------------

    def _on_packet(self, packet: sm2.Packet) -> None:
        command = packet.command
        if command in _ACKS:
            key = (packet.packet_number, command)
            request = self._take_inflight(lambda r: r.key == key)
            if request is not None:
                self._on_ack(request, packet)
        elif command == sm2.Command.STIMULATION_ERROR:
            self._on_stimulation_error(packet)
        elif command == sm2.Command.INIT:
            self._latch_fault(
                "device_reset",
                "The RehaStim 2 restarted (its watchdog fired or it was reset); stimulation "
                "is off. Reconnect and initialise again.",
            )
        elif command == sm2.Command.UNKNOWN_COMMAND:
            self._add_event(
                "unknown_command",
                f"The RehaStim 2 did not know command {packet.data.hex()}: check the firmware.",
            )
        else:
            self.counters.unmatched_acks += 1

    def _on_ack(self, request: Request, packet: sm2.Packet) -> None:
        try:
            if packet.command == sm2.Command.GET_STIMULATION_MODE_ACK:
                result, mode = sm2.parse_get_stimulation_mode_ack(packet.data)
            else:
                result, mode = sm2.parse_result(packet.data), None
        except sm2.FrameError as error:
            self.counters.decode_errors += 1
            self._retry_or_fail(request, CommandRejected(f"malformed ack: {error}", -1))
            return
        if result is not sm2.Result.OK:
            rejection = CommandRejected(
                f"The RehaStim 2 rejected {request.name}: {_RESULT_HINTS.get(result, result.name)}"
                f" (result {int(result)}).",
                int(result),
            )
            if result in _TRANSIENT:
                self._retry_or_fail(request, rejection)
            else:
                self._finish(request, error=rejection)
            return
        if mode is not None:
            self._check_mode(mode)
        self._settle(request, mode)

    def _check_mode(self, mode: sm2.StimulationMode) -> None:
        """A keep-alive answer that contradicts the session means the device stopped by itself."""
        if self._stimulating and mode is not sm2.StimulationMode.STARTED:
            self._latch_fault(
                "device_stopped",
                f"The RehaStim 2 reports mode {mode.name} while the session was stimulating: it "
                "stopped on its own. Check the device display, then initialise again.",
            )

    def _on_stimulation_error(self, packet: sm2.Packet) -> None:
        try:
            code = sm2.parse_stimulation_error(packet.data)
            message = _STIMULATION_ERROR_HINTS[code]
            kind = f"stimulation_error:{code.name.lower()}"
        except sm2.FrameError:
            message = (
                f"The RehaStim 2 reported an unknown stimulation error ({packet.data.hex()}) and "
                "stopped. Check the device display."
            )
            kind = "stimulation_error:unknown"
        self._latch_fault(kind, message)
