"""ScienceMode 1 session: a Hasomed RehaStim 1 behind devices.interfaces.Stimulator.

Protocol facts are from SM1-PDF as summarised in docs/devices.md; commands are
built by :mod:`devices.rehastim1.codec` (pure codec).

ScienceMode 1 has no handshake, no packet numbers and **no link watchdog**: the device keeps
stimulating at the last parameters until it receives Stop (docs/safety.md). Therefore:

- ``connect`` probes the device by sending Stop and waiting for its ack (0x81): this both proves
  that a RehaStim 1 answers and ends any stimulation a crashed earlier session left running;
- Stop is sent on every exit path the session can reach: ``close``, context exit, a failed
  ``update``, a stall, garbage collection and interpreter exit (docs/safety.md);
- acks (one byte: Ident of the command, bit 0 = accepted) are matched to the oldest command in
  flight with the same Ident. Without sequence numbers a *late* ack of a timed-out command
  cannot be told from the ack of its resend; that is harmless because a resend is identical.
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import replace
from typing import Any, Literal

import serial

from control_core.signals import PulseCommand, PulseMode
from devices.errors import ArgumentRangeError, FrameError
from devices.interfaces import (
    DeviceAbsent,
    DeviceError,
    DeviceFault,
    DeviceTimeout,
    WrongDevice,
)
from devices.rehastim1 import codec as sm1
from devices.stimulator_limits import StimulatorLimits
from devices.stimulator_session import (
    READ_POLL_S,
    WRITE_TIMEOUT_S,
    CommandCancelled,
    CommandRejected,
    Request,
    SerialStimulatorSession,
    wire_pulse,
)

# --- Serial settings (SM1-PDF §5.1 Table 2) ----------------------------------------------------
BAUD_RATE = 115_200

#: Ack deadline: SM1-README gives 2 ms command latency; the rest is margin for the FTDI latency
#: timer (16 ms by default) and scheduling (our choice).
ACK_DEADLINE_S = 0.05
#: The Stop ack (Ident 2, accepted) that answers the connection probe (SM1-PDF §5.7).
STOP_ACK = (sm1.Command.STOP << 6) | 0x01

Trigger = Literal["device", "host"]
#: ``device``: channel-list mode (the device times the pulses); ``host``: host-triggered single
#: pulses, one per channel per update (see the module docstring).
TRIGGERS: tuple[Trigger, ...] = ("device", "host")

#: Host trigger: one Single Pulse command per channel per update, so single pulses only.
HOST_TRIGGER_LIMITS = replace(
    sm1.LIMITS,
    device="RehaStim 1 (ScienceMode 1, host trigger)",
    pulses_per_period={PulseMode.SINGLE: 1},
)

#: SM1-README: command latency 2 ms (the device's time from a command to its ack).
COMMAND_LATENCY_S = 0.002
#: Bytes of one Single Pulse command and of its ack (SM1-PDF §5.6, §5.7).
SINGLE_PULSE_BYTES = 4
ACK_BYTES = 1
#: Host trigger: the period must be at least this many times the tick's wire + latency time,
#: leaving the rest for USB latency, host jitter and the control computation (our choice).
HOST_TICK_BUDGET_FACTOR = 2.0


def bits_per_byte(settings: dict[str, Any]) -> float:
    """Line bits per byte for pyserial ``settings``: start + data + parity + stop bits."""
    parity = 0 if settings.get("parity", serial.PARITY_NONE) == serial.PARITY_NONE else 1
    return 1 + settings.get("bytesize", serial.EIGHTBITS) + parity + settings.get("stopbits", 1)


def host_tick_bytes(n_pulses: int) -> int:
    """Bytes the host writes in one host-triggered tick of ``n_pulses`` pulses."""
    return n_pulses * SINGLE_PULSE_BYTES


def host_tick_time_s(n_pulses: int, baud_rate: float, bits: float = 11) -> float:
    """Shortest duration of one host-triggered tick: per pulse, its 4 bytes out, the device
    latency and the 1-byte ack back (stop-and-wait), at ``baud_rate`` with ``bits`` per byte."""
    per_byte_s = bits / baud_rate
    return n_pulses * ((SINGLE_PULSE_BYTES + ACK_BYTES) * per_byte_s + COMMAND_LATENCY_S)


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


class _HostPulse(Request):
    """One host-triggered Single Pulse; ``tick`` = all pulses of its update, in order."""

    tick: tuple[Request, ...] = ()


class RehaStim1Session(SerialStimulatorSession):
    """A RehaStim 1 in ScienceMode 1 on ``url`` (``/dev/ttyUSB0``, a pty path, any pyserial URL).

    ``clock`` (seconds) drives the ack deadlines. ``group_time_ms`` (t2, only relevant for
    doublets and triplets) defaults to the shortest the channel list allows. ``trigger``:
    ``"device"`` (channel-list mode) or ``"host"`` (host-triggered single pulses; module
    docstring).
    """

    ack_deadline_s = ACK_DEADLINE_S
    device_name = "RehaStim 1"

    def __init__(
        self,
        url: str,
        *,
        clock: Callable[[], float] = time.monotonic,
        group_time_ms: float | None = None,
        trigger: Trigger = "device",
    ) -> None:
        if trigger not in TRIGGERS:
            raise ArgumentRangeError("trigger", trigger, " or ".join(TRIGGERS))
        super().__init__(url, clock=clock)
        self.group_time_ms = group_time_ms
        self.trigger: Trigger = trigger

    # --- host trigger -----------------------------------------------------------------------------

    def update(self, pulses: Mapping[int, PulseCommand], timeout_s: float) -> None:
        """Device trigger: one Update. Host trigger: this period's single pulses, now.

        As in device mode, a refused or failed update sends Stop before it raises.
        """
        if self.trigger == "device":
            super().update(pulses, timeout_s)
            return
        try:
            self._require_armed("update")
            if set(self._channels) != set(pulses):
                raise ArgumentRangeError(
                    "pulses",
                    sorted(pulses),
                    f"exactly the initialised channels {list(self._channels)}",
                )
            built = [
                self._host_pulse_request(channel, pulses[channel], timeout_s)
                for channel in self._channels
            ]  # every channel validated before the first pulse is queued
            requests = [request for request in built if request is not None]
            for request in requests:
                request.tick = tuple(requests)
            self._call_in_order(requests, timeout_s)
            with self._lock:
                if not self._initialised:  # a Stop overtook the last ack
                    raise CommandCancelled("update superseded by Stop")
                self._stimulating = True
        except CommandCancelled:
            raise  # a Stop already went out, or the session is disarmed
        except BaseException:
            with contextlib.suppress(DeviceError):
                self._priority_stop("stop after a failed update")
            raise

    def _host_pulse_request(
        self, channel: int, command: PulseCommand, timeout_s: float
    ) -> _HostPulse | None:
        """The channel's Single Pulse, or None for a zero pulse (0 µs or 0 mA: nothing sent).

        The only way to a Single Pulse command: it is built from an ``update``'s commands, which
        come from the stimulation guard; there is no public single-pulse call.
        """
        if command.mode is not PulseMode.SINGLE:
            raise ArgumentRangeError(
                f"pulses[{channel}].mode",
                command.mode,
                "PulseMode.SINGLE",
                "Host-triggered stimulation sends Single Pulse commands; use trigger='device' "
                "for doublets and triplets",
            )
        width, current = wire_pulse(HOST_TRIGGER_LIMITS, f"pulses[{channel}]", command)
        frame = sm1.encode_single_pulse(channel, width, current)  # refuses 1…19 µs
        if width == 0 or current == 0:
            return None
        return _HostPulse(
            f"Single pulse (host trigger, channel {channel})",
            lambda: (frame, sm1.Command.SINGLE_PULSE),
            deadline_s=self._now() + timeout_s,
            idempotent=False,  # never resent: a resend could deliver a second pulse
        )

    def _retry_or_fail(self, request: Request, error: DeviceError) -> None:
        """A host-triggered pulse failed: its tick's later pulses never reach the wire.

        Runs on the session thread, so no later pulse of the tick is sent in between.
        """
        if isinstance(request, _HostPulse):
            with self._lock:
                rest = [r for r in request.tick if r is not request and not r.done.is_set()]
                for later in rest:
                    later.cancelled = True
            for later in rest:
                self._finish(
                    later, error=CommandCancelled(f"{later.name} cancelled: {request.name} failed")
                )
        super()._retry_or_fail(request, error)

    def _call_in_order(self, requests: Sequence[Request], timeout_s: float) -> None:
        """Queue ``requests`` together (sent one by one, each after the previous ack) and wait
        for all of them within ``timeout_s`` (real time, as ``_call``)."""
        if not requests:
            return
        with self._lock:
            if self._fault is not None:
                raise DeviceFault(f"{requests[0].name} refused: {self._fault}")
            self._queue.extend(requests)
        self._wake()
        deadline = time.monotonic() + timeout_s
        for request in requests:
            if not request.done.wait(max(0.0, deadline - time.monotonic())):
                with self._lock:
                    for pending in requests:
                        pending.cancelled = True  # if still queued it is never sent
                raise DeviceTimeout(
                    f"The {self.device_name} did not acknowledge {request.name} within "
                    f"{timeout_s:.3f} s. Check the USB cable and that the device is in "
                    "ScienceMode."
                )
            if request.error is not None:
                with self._lock:
                    for pending in requests:
                        pending.cancelled = True
                raise request.error

    def _host_init_request(
        self, channels: tuple[int, ...], period_s: float
    ) -> tuple[Request, float]:
        if not channels or len(set(channels)) != len(channels):
            raise ArgumentRangeError(
                "channels", channels, "one or more distinct channel numbers 1…8"
            )
        for channel in channels:
            if isinstance(channel, bool) or not isinstance(channel, int):
                raise ArgumentRangeError("channels[]", channel, "1…8 (channel number)")
            if not sm1.CHANNEL_MIN <= channel <= sm1.CHANNEL_MAX:
                raise ArgumentRangeError("channels[]", channel, "1…8 (channel number)")
        if (
            isinstance(period_s, bool)
            or not isinstance(period_s, int | float)
            or not math.isfinite(period_s)
            or period_s <= 0
        ):
            raise ArgumentRangeError("period_s", period_s, "a positive number of seconds")
        settings = self._open_settings()
        baud_rate = settings["baudrate"]
        tick_s = host_tick_time_s(len(channels), baud_rate, bits_per_byte(settings))
        shortest_s = HOST_TICK_BUDGET_FACTOR * tick_s
        if period_s < shortest_s:
            raise ArgumentRangeError(
                "period_s",
                period_s,
                f"≥ {shortest_s * 1000:.1f} ms for {len(channels)} host-triggered channels",
                f"One tick is {host_tick_bytes(len(channels))} bytes out and "
                f"{len(channels) * ACK_BYTES} ack bytes back at {baud_rate} baud plus "
                f"{COMMAND_LATENCY_S * 1000:.0f} ms device latency per pulse = "
                f"{tick_s * 1000:.2f} ms; the period must be ≥ {HOST_TICK_BUDGET_FACTOR:g}× "
                "that. Use fewer channels, a longer period or trigger='device'",
            )
        request = self._stop_request("Stop (host-trigger init: no channel list running)")
        return request, float(period_s)

    # --- protocol hooks ---------------------------------------------------------------------------

    @property
    def limits(self) -> StimulatorLimits:
        return HOST_TRIGGER_LIMITS if self.trigger == "host" else sm1.LIMITS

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
                self._decode_error()  # not an ack: noise or corruption
                continue
            self._decoded()
            request = self._take_inflight(lambda r, command=ack.command: r.key == command)  # type: ignore[misc]  # mypy infers no lambda with a default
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
        if self.trigger == "host":
            return self._host_init_request(channels, period_s)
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
                (channel, int(command.mode), *wire_pulse(sm1.LIMITS, f"pulses[{channel}]", command))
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
