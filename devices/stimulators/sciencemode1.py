"""ScienceMode 1 session: a Hasomed RehaStim 1 behind devices.interfaces.Stimulator.

Protocol facts are from SM1-PDF as summarised in notes/devices-safety.md §1.1; commands are
built by :mod:`devices.sciencemode1` (pure codec).

ScienceMode 1 has no handshake, no packet numbers and **no link watchdog**: the device keeps
stimulating at the last parameters until it receives Stop (notes §1.1, §5.2). Therefore:

- ``connect`` probes the device by sending Stop and waiting for its ack (0x81): this both proves
  that a RehaStim 1 answers and ends any stimulation a crashed earlier session left running;
- Stop is sent on every exit path the session can reach: ``close``, context exit, a failed
  ``update``, a stall, garbage collection and interpreter exit (DESIGN.md §6.5);
- acks (one byte: Ident of the command, bit 0 = accepted) are matched to the oldest command in
  flight with the same Ident. Without sequence numbers a *late* ack of a timed-out command
  cannot be told from the ack of its resend; that is harmless because a resend is identical.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from typing import Any

import serial

from devices import sciencemode1 as sm1
from devices.errors import ArgumentRangeError, FrameError
from devices.interfaces import DeviceAbsent, PulseCommand, WrongDevice
from devices.stimulators._session import (
    READ_POLL_S,
    WRITE_TIMEOUT_S,
    CommandRejected,
    Request,
    SerialStimulatorSession,
    wire_value,
)

# --- Serial settings (SM1-PDF §5.1 Table 2) ----------------------------------------------------
BAUD_RATE = 115_200

#: Ack deadline: SM1-README gives 2 ms command latency; the rest is margin for the FTDI latency
#: timer (16 ms by default) and scheduling (our choice).
ACK_DEADLINE_S = 0.05
#: The Stop ack (Ident 2, accepted) that answers the connection probe (SM1-PDF §5.7).
STOP_ACK = (sm1.Command.STOP << 6) | 0x01


def nearest_main_time_ms(period_s: float) -> float:
    """The SM1 main time t1 (code·0.5 ms + 1 ms) nearest ``period_s``; refuses out of range."""
    allowed = f"{sm1.MAIN_TIME_MIN_MS / 1000}…{sm1.MAIN_TIME_MAX_MS / 1000} s"
    if not isinstance(period_s, int | float) or not math.isfinite(period_s):
        raise ArgumentRangeError("period_s", period_s, allowed)
    code = round((period_s * 1000 - sm1.MAIN_TIME_OFFSET_MS) / sm1.TIME_STEP_MS)
    main_time_ms = code * sm1.TIME_STEP_MS + sm1.MAIN_TIME_OFFSET_MS
    if not sm1.MAIN_TIME_MIN_MS <= main_time_ms <= sm1.MAIN_TIME_MAX_MS:
        raise ArgumentRangeError("period_s", period_s, allowed)
    return main_time_ms


def shortest_group_time_ms(channels: Sequence[int]) -> float:
    """t2 ≥ 1.5 ms per channel of the busier module, ≥ 3 ms, on the 0.5 ms grid (SM1-PDF §4)."""
    per_module = max(
        len(sm1.MODULE_A_CHANNELS.intersection(channels)),
        len(sm1.MODULE_B_CHANNELS.intersection(channels)),
    )
    needed = max(sm1.GROUP_TIME_MIN_MS, sm1.CHANNEL_SLOT_MS * per_module)
    return math.ceil(needed / sm1.TIME_STEP_MS) * sm1.TIME_STEP_MS


class RehaStim1Session(SerialStimulatorSession):
    """A RehaStim 1 in ScienceMode 1 on ``url`` (``/dev/ttyUSB0``, a pty path, any pyserial URL).

    ``clock`` (seconds) drives the ack deadlines. ``group_time_ms`` (t2, only relevant for
    doublets and triplets) defaults to the shortest the channel list allows.
    """

    ack_deadline_s = ACK_DEADLINE_S
    device_name = "RehaStim 1"

    def __init__(
        self,
        url: str,
        *,
        clock: Callable[[], float] = time.monotonic,
        group_time_ms: float | None = None,
    ) -> None:
        super().__init__(url, clock=clock)
        self.group_time_ms = group_time_ms

    # --- protocol hooks ---------------------------------------------------------------------------

    def _open_settings(self) -> dict[str, Any]:
        return {
            "baudrate": BAUD_RATE,
            "bytesize": serial.EIGHTBITS,
            "parity": serial.PARITY_NONE,
            "stopbits": serial.STOPBITS_TWO,
            "rtscts": True,
            "timeout": READ_POLL_S,
            "write_timeout": WRITE_TIMEOUT_S,
        }

    def _handshake(self, port: serial.SerialBase, timeout_s: float) -> None:
        """Probe with Stop; the 0x81 ack proves a RehaStim 1 is there and not stimulating."""
        deadline = time.monotonic() + timeout_s
        next_probe = time.monotonic()
        while time.monotonic() < deadline:
            if time.monotonic() >= next_probe:
                port.write(sm1.encode_stop())
                next_probe = time.monotonic() + ACK_DEADLINE_S
            data = port.read(1)
            if not data:
                continue
            if data[0] == STOP_ACK:
                return
            raise WrongDevice(
                f"The device on {self.url} answered Stop with 0x{data[0]:02X}, not the "
                f"ScienceMode 1 ack 0x{STOP_ACK:02X}. Is this a RehaStim 2 (ScienceMode 2) or "
                "another device?"
            )
        raise DeviceAbsent(
            f"No RehaStim 1 answered on {self.url} within {timeout_s:.1f} s. Check that it is "
            "switched on, that the program ScienceMode is active on the device, and the USB cable."
        )

    def _on_bytes(self, data: bytes) -> None:
        for byte in data:
            try:
                ack = sm1.decode_ack(byte)
            except FrameError:
                self.counters.decode_errors += 1  # not an ack: noise or corruption
                continue
            request = self._take_inflight(lambda r, command=ack.command: r.key == command)
            if request is None:
                continue
            if ack.ok:
                self._settle(request)
            else:
                self._retry_or_fail(
                    request,
                    CommandRejected(
                        f"The RehaStim 1 rejected {request.name} (checksum or parameter error). "
                        "Check the USB cable; if it persists, check the stimulation settings.",
                        byte,
                    ),
                )

    def _stop_request(self, name: str) -> Request:
        return self._request(
            name,
            sm1.Command.STOP,
            sm1.encode_stop(),
            timeout_s=1.0,
            idempotent=True,
            on_ok=self._after_stop,
        )

    def _final_stop_frame(self) -> bytes:
        return sm1.encode_stop()

    def _link_lost_hint(self) -> str:
        return (
            "The RehaStim 1 has no link watchdog and may still be stimulating: press its "
            "emergency stop now."
        )

    # --- request builders ---------------------------------------------------------------------

    def _init_request(
        self, channels: tuple[int, ...], period_s: float, timeout_s: float
    ) -> tuple[Request, float]:
        main_time_ms = nearest_main_time_ms(period_s)
        group_time_ms = (
            self.group_time_ms
            if self.group_time_ms is not None
            else shortest_group_time_ms(channels)
        )
        frame = sm1.encode_init(channels, group_time_ms=group_time_ms, main_time_ms=main_time_ms)
        request = self._request(
            "Init (channel list mode)",
            sm1.Command.INIT,
            frame,
            timeout_s=timeout_s,
            idempotent=True,
        )
        return request, main_time_ms / 1000

    def _update_request(
        self, pulses: Sequence[tuple[int, PulseCommand]], timeout_s: float
    ) -> Request:
        frame = sm1.encode_update(
            [
                (
                    channel,
                    int(command.mode),
                    wire_value(
                        f"pulses[{channel}].pulse_width_us",
                        command.pulse_width_us,
                        sm1.PULSE_WIDTH_MAX_US,
                        "µs",
                    ),
                    wire_value(
                        f"pulses[{channel}].current_mA",
                        command.current_mA,
                        sm1.CURRENT_MAX_MA,
                        "mA",
                    ),
                )
                for channel, command in pulses
            ]
        )

        def on_ok(_value: Any) -> None:
            self._stimulating = True

        return self._request(
            "Update (channel list mode)",
            sm1.Command.UPDATE,
            frame,
            timeout_s=timeout_s,
            idempotent=True,
            on_ok=on_ok,
        )

    def _single_pulse_request(
        self, channel: int, pulse_width_us: float, current_mA: float, timeout_s: float
    ) -> Request:
        frame = sm1.encode_single_pulse(
            channel,
            wire_value("pulse_width_us", pulse_width_us, sm1.PULSE_WIDTH_MAX_US, "µs"),
            wire_value("current_mA", current_mA, sm1.CURRENT_MAX_MA, "mA"),
        )
        return self._request(
            "Single pulse",
            sm1.Command.SINGLE_PULSE,
            frame,
            timeout_s=timeout_s,
            idempotent=False,
        )

    def _request(
        self,
        name: str,
        command: sm1.Command,
        frame: bytes,
        *,
        timeout_s: float,
        idempotent: bool,
        on_ok: Callable[[Any], None] | None = None,
    ) -> Request:
        return Request(
            name,
            lambda: (frame, command),
            deadline_s=self._now() + timeout_s,
            idempotent=idempotent,
            on_ok=on_ok,
        )
