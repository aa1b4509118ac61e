"""ScienceMode 2 (Hasomed RehaStim 2) packet codec — pure functions and a decoder, no I/O.

Source: "ScienceMode2 – RehaStim2 Stimulation Device, Description and Protocol" v1.24, 2012-12-12
(repository ``ScienceMode/ScienceMode2``), cited as *SM2-PDF*, as summarised and checked in
docs/devices.md.

Packet layout (SM2-PDF §2.2, Tables 5–6)::

    F0 | 81 | CRC ^ 55 | 81 | LEN ^ 55 | packet_number | command | data (≤ 60 bytes) | 0F
    ^start  '-- header: always 4 bytes --'  '--------- stuffed body (LEN bytes) ---------'  ^stop

- Any of the special values F0 (start), 0F (stop), 81 (stuffing byte) and 55 (stuffing key) in
  the packet number, command or data is sent as ``81, value ^ 55``.
- CRC is CRC-8 (polynomial x⁸ + x² + x + 1 = 0x07, initial value 0, no reflection, no final XOR)
  over the *stuffed* body; LEN is the number of *stuffed* body bytes.
- Multi-byte fields are sent MSB first, as the SM2-PDF field tables show (its §2.2 says
  "little endian", which contradicts the tables and the public implementations).

The decoder reads the 4 header bytes by position — a stuffed CRC or length byte may itself be
0x81, 0xF0 or 0x0F — then exactly LEN body bytes, then expects the stop byte.
"""

from __future__ import annotations

from collections.abc import Collection, Sequence
from dataclasses import dataclass
from enum import IntEnum

from control_core.signals import PulseCommand, PulseMode
from devices.codec_arguments import channel_mask, check_int, check_pulse, time_code
from devices.errors import ArgumentRangeError, FrameError
from devices.framed.checksums import crc8_07
from devices.stimulator_limits import CHANNEL_LIST_PULSES, StimulatorLimits
from devices.stream_decoding import DiscardedBytes

# --- Framing constants (SM2-PDF §2.2, Table 5) ----------------------------------------------
START_BYTE = 0xF0
STOP_BYTE = 0x0F
STUFFING_BYTE = 0x81
STUFFING_KEY = 0x55
SPECIAL_BYTES = frozenset({START_BYTE, STOP_BYTE, STUFFING_BYTE, STUFFING_KEY})
#: "data < 61 bytes" (SM2-PDF §2.2).
MAX_DATA_BYTES = 60
#: Packet number and command plus data, every byte stuffed in the worst case.
MAX_STUFFED_BODY = 2 * (2 + MAX_DATA_BYTES)
_HEADER_BYTES = 4
PACKET_NUMBER_MAX = 0xFF

# --- Device limits (SM2-PDF Table 1, §4.3) --------------------------------------------------
CHANNEL_MIN = 1
CHANNEL_MAX = 8
CURRENT_MAX_MA = 130
#: The protocol's units are the resolution in ScienceMode 2: 1 mA and 1 µs (SM2-PDF §4.3).
CURRENT_STEP_MA = 1
#: 0…500 µs on the wire; the firmware raises widths below 20 µs to 20 µs (SM2-PDF §4.3), so we
#: refuse 1…19 µs rather than let the device deliver something other than what was asked.
PULSE_WIDTH_MIN_US = 20
PULSE_WIDTH_MAX_US = 500
PULSE_WIDTH_STEP_US = 1
LOW_FREQUENCY_FACTOR_MAX = 7
#: t2 = code·0.5 ms + 1.5 ms, code one byte; firmware minimum 8 ms (SM2-PDF §4.3).
GROUP_TIME_OFFSET_MS = 1.5
GROUP_TIME_MIN_MS = 8.0
GROUP_TIME_MAX_MS = 255 * 0.5 + GROUP_TIME_OFFSET_MS
#: t1 = code·0.5 ms + 1 ms, code 0…2048 (0 = one-shot mode, not offered: SM2-PDF §1.3 and §4.3
#: disagree on its code). Minimum 20 ms = the 50 Hz maximum of SM2-PDF Table 1.
MAIN_TIME_OFFSET_MS = 1.0
MAIN_TIME_MIN_MS = 20.0
MAIN_TIME_MAX_MS = 2048 * 0.5 + MAIN_TIME_OFFSET_MS
TIME_STEP_MS = 0.5

#: What a RehaStim 2 delivers in ScienceMode 2 (SM2-PDF Table 1, §4.3; single, doublet and
#: triplet pulses).
LIMITS = StimulatorLimits(
    device="RehaStim 2 (ScienceMode 2)",
    max_current_mA=CURRENT_MAX_MA,
    current_step_mA=CURRENT_STEP_MA,
    max_pulse_width_us=PULSE_WIDTH_MAX_US,
    pulse_width_step_us=PULSE_WIDTH_STEP_US,
    min_pulse_width_us=PULSE_WIDTH_MIN_US,
    pulses_per_period=CHANNEL_LIST_PULSES,
)

#: Protocol version the device announces in its Init packet (SM2-PDF §3.1, notes vector).
PROTOCOL_VERSION = 1


class Command(IntEnum):
    """Command byte values of the stimulation subset (SM2-PDF §3)."""

    INIT = 1
    INIT_ACK = 2
    UNKNOWN_COMMAND = 3
    WATCHDOG = 4
    GET_STIMULATION_MODE = 10
    GET_STIMULATION_MODE_ACK = 11
    INIT_CHANNEL_LIST_MODE = 30
    INIT_CHANNEL_LIST_MODE_ACK = 31
    START_CHANNEL_LIST_MODE = 32
    START_CHANNEL_LIST_MODE_ACK = 33
    STOP_CHANNEL_LIST_MODE = 34
    STOP_CHANNEL_LIST_MODE_ACK = 35
    SINGLE_PULSE = 36
    SINGLE_PULSE_ACK = 37
    STIMULATION_ERROR = 38


class Result(IntEnum):
    """Result codes of the acks, signed int8 on the wire (SM2-PDF §5.1)."""

    OK = 0
    TRANSFER_ERROR = -1
    PARAMETER_ERROR = -2
    WRONG_MODE = -3
    MOTOMED_CONNECTION_ERROR = -4
    INCOMPATIBLE_VERSION = -5
    INVALID_MOTOMED_TRAINER = -6
    MOTOMED_BUSY = -7
    BUSY = -8


class StimulationMode(IntEnum):
    """Mode reported by GetStimulationModeAck (SM2-PDF §4.2)."""

    START = 0
    INITIALISED = 1
    STARTED = 2


class StimulationErrorCode(IntEnum):
    """Payload of the unsolicited StimulationError packet (SM2-PDF §4.3)."""

    EMERGENCY_SWITCH = -1  # activated or not connected
    ELECTRODE_ERROR = -2
    STIMULATION_MODULE_ERROR = -3


@dataclass(frozen=True)
class Packet:
    """One ScienceMode 2 packet, unstuffed."""

    packet_number: int
    command: int
    data: bytes = b""

    def __post_init__(self) -> None:
        check_int("packet_number", self.packet_number, 0, PACKET_NUMBER_MAX)
        check_int("command", self.command, 0, 0xFF)
        if not isinstance(self.data, bytes) or len(self.data) > MAX_DATA_BYTES:
            raise ArgumentRangeError("data", self.data, f"bytes of length ≤ {MAX_DATA_BYTES}")


@dataclass(frozen=True)
class DecodeError:
    """Bytes the decoder discarded, and why. Returned by :class:`PacketDecoder`, never raised.

    Consecutive discarded bytes form one record, so the records and the packets together account
    for every byte fed to the decoder exactly once.
    """

    reason: str
    data: bytes


@dataclass(frozen=True)
class ChannelListConfig:
    """Payload of InitChannelListMode (SM2-PDF §4.3), channels numbered 1–8, times in ms."""

    channels: tuple[int, ...]
    low_frequency_channels: tuple[int, ...]
    low_frequency_factor: int
    group_time_ms: float
    main_time_ms: float
    channel_execution: int


@dataclass(frozen=True)
class SinglePulse:
    """Payload of SinglePulse, channel numbered 1–8."""

    channel: int
    pulse_width_us: int
    current_mA: int


# --- CRC and stuffing -----------------------------------------------------------------------


def crc8(data: bytes) -> int:
    """The SM2 checksum: CRC-8, polynomial 0x07, init 0, no reflection ("123456789" → 0xF4)."""
    return crc8_07(data)


def stuff(data: bytes) -> bytes:
    """Escape every special byte as ``81, value ^ 55`` (SM2-PDF §2.2)."""
    out = bytearray()
    for byte in data:
        if byte in SPECIAL_BYTES:
            out += bytes((STUFFING_BYTE, byte ^ STUFFING_KEY))
        else:
            out.append(byte)
    return bytes(out)


def _unstuff(body: bytes) -> bytes:
    """Inverse of :func:`stuff`, liberal: the byte after any 0x81 is XORed with the key (the
    body was already checked by the decoder's scan)."""
    out = bytearray()
    escaped = False
    for byte in body:
        if escaped:
            out.append(byte ^ STUFFING_KEY)
            escaped = False
        elif byte == STUFFING_BYTE:
            escaped = True
        else:
            out.append(byte)
    return bytes(out)


def encode_packet(packet_number: int, command: int, data: bytes = b"") -> bytes:
    """Frame, stuff and checksum one packet (SM2-PDF §2.2)."""
    Packet(packet_number, command, data)  # validates the arguments
    body = stuff(bytes((packet_number, command)) + data)
    return bytes(
        (
            START_BYTE,
            STUFFING_BYTE,
            crc8(body) ^ STUFFING_KEY,
            STUFFING_BYTE,
            len(body) ^ STUFFING_KEY,
            *body,
            STOP_BYTE,
        )
    )


# --- Argument validation ------------------------------------------------------------------------


def _check_channel(argument: str, value: object) -> int:
    return check_int(argument, value, CHANNEL_MIN, CHANNEL_MAX, " (channel number)")


def _check_pulse(argument: str, pulse_width_us: object, current_mA: object) -> tuple[int, int]:
    return check_pulse(
        argument,
        pulse_width_us,
        current_mA,
        width_min_us=PULSE_WIDTH_MIN_US,
        width_max_us=PULSE_WIDTH_MAX_US,
        current_max_mA=CURRENT_MAX_MA,
        hint="The firmware would deliver 20 µs; send 0 µs and 0 mA for no pulse",
    )


def _time_code(argument: str, time_ms: object, offset_ms: float, low: float, high: float) -> int:
    return time_code(argument, time_ms, offset_ms, low, high, TIME_STEP_MS)


def _channels_of(mask: int) -> tuple[int, ...]:
    return tuple(c for c in range(CHANNEL_MIN, CHANNEL_MAX + 1) if mask >> (c - 1) & 1)


def _int8(value: int) -> int:
    return value & 0xFF


def _signed(byte: int) -> int:
    return byte - 0x100 if byte & 0x80 else byte


# --- Builders: PC → device ------------------------------------------------------------------


def encode_init_ack(packet_number: int, result: Result = Result.OK) -> bytes:
    """Answer the device's Init, echoing its packet number (SM2-PDF §3.1, §3.5)."""
    return encode_packet(packet_number, Command.INIT_ACK, bytes((_int8(Result(result)),)))


def encode_watchdog(packet_number: int) -> bytes:
    """Keep-alive; the device stops stimulating after 1200 ms without a valid packet (§2.3)."""
    return encode_packet(packet_number, Command.WATCHDOG)


def encode_get_stimulation_mode(packet_number: int) -> bytes:
    """Ask the device which stimulation mode it is in (SM2-PDF §4.2)."""
    return encode_packet(packet_number, Command.GET_STIMULATION_MODE)


def encode_init_channel_list_mode(
    packet_number: int,
    channels: Collection[int],
    *,
    low_frequency_channels: Collection[int] = (),
    low_frequency_factor: int = 0,
    group_time_ms: float,
    main_time_ms: float,
) -> bytes:
    """InitChannelListMode (SM2-PDF §4.3) with fixed 1.5 ms channel slots.

    ``group_time_ms`` is t2 (doublet/triplet spacing, ≥ 8 ms), ``main_time_ms`` t1 (the period,
    20…1025 ms; 35.5 ms ≈ 28.17 Hz). Channel execution 1 ("as fast as possible") is documented
    as not implemented in the firmware and therefore not offered.
    """
    active = [_check_channel("channels[]", channel) for channel in channels]
    if not active or len(set(active)) != len(active):
        raise ArgumentRangeError(
            "channels", tuple(channels), "one or more distinct channel numbers 1…8"
        )
    low_frequency = [_check_channel("low_frequency_channels[]", c) for c in low_frequency_channels]
    if len(set(low_frequency)) != len(low_frequency) or not set(low_frequency) <= set(active):
        raise ArgumentRangeError(
            "low_frequency_channels",
            tuple(low_frequency_channels),
            f"distinct channels that are also in channels={sorted(active)}",
        )
    factor = check_int("low_frequency_factor", low_frequency_factor, 0, LOW_FREQUENCY_FACTOR_MAX)
    group_code = _time_code(
        "group_time_ms", group_time_ms, GROUP_TIME_OFFSET_MS, GROUP_TIME_MIN_MS, GROUP_TIME_MAX_MS
    )
    main_code = _time_code(
        "main_time_ms", main_time_ms, MAIN_TIME_OFFSET_MS, MAIN_TIME_MIN_MS, MAIN_TIME_MAX_MS
    )
    data = bytes(
        (
            factor,
            channel_mask(active),
            channel_mask(low_frequency),
            group_code,
            main_code >> 8,
            main_code & 0xFF,
            0,
        )
    )
    return encode_packet(packet_number, Command.INIT_CHANNEL_LIST_MODE, data)


def encode_start_channel_list_mode(
    packet_number: int, pulses: Sequence[tuple[int, int, int, int]]
) -> bytes:
    """StartChannelListMode — starts *and* updates stimulation (SM2-PDF §4.3).

    ``pulses`` holds ``(channel, mode, pulse_width_us, current_mA)`` for every initialised
    channel in increasing channel order (the device takes the channel from the position).
    Updates sent faster than t1 may be dropped by the device (SM2-PDF §1.3).
    """
    if not pulses:
        raise ArgumentRangeError("pulses", pulses, "one entry per active channel (1…8 entries)")
    data = bytearray()
    previous = 0
    for index, entry in enumerate(pulses):
        name = f"pulses[{index}]"
        if len(entry) != 4:
            raise ArgumentRangeError(name, entry, "(channel, mode, pulse_width_us, current_mA)")
        channel, mode, pulse_width_us, current_mA = entry
        _check_channel(f"{name}.channel", channel)
        if channel <= previous:
            raise ArgumentRangeError(
                f"{name}.channel", channel, f"a channel above {previous} (increasing order)"
            )
        previous = channel
        mode_value = check_int(f"{name}.mode", mode, 0, PulseMode.TRIPLET, " (0/1/2)")
        width, current = _check_pulse(name, pulse_width_us, current_mA)
        data += bytes((mode_value, width >> 8, width & 0xFF, current))
    return encode_packet(packet_number, Command.START_CHANNEL_LIST_MODE, bytes(data))


def encode_stop_channel_list_mode(packet_number: int) -> bytes:
    """StopChannelListMode (SM2-PDF §4.3)."""
    return encode_packet(packet_number, Command.STOP_CHANNEL_LIST_MODE)


def encode_single_pulse(
    packet_number: int, channel: int, pulse_width_us: int, current_mA: int
) -> bytes:
    """SinglePulse on ``channel`` 1–8 (sent as index 0–7; SM2-PDF §4.3)."""
    index = _check_channel("channel", channel) - 1
    width, current = _check_pulse("pulse", pulse_width_us, current_mA)
    data = bytes((index, width >> 8, width & 0xFF, current))
    return encode_packet(packet_number, Command.SINGLE_PULSE, data)


# --- Builders: device → PC (for emulators and tests) -----------------------------------------


def encode_init(packet_number: int, version: int = PROTOCOL_VERSION) -> bytes:
    """The device's Init, repeated every 500 ms until answered (SM2-PDF §3.1, §2.3)."""
    return encode_packet(
        packet_number, Command.INIT, bytes((check_int("version", version, 0, 255),))
    )


def encode_unknown_command(packet_number: int, command: int) -> bytes:
    """The device's answer to a command byte it does not know (SM2-PDF §3.2)."""
    return encode_packet(
        packet_number, Command.UNKNOWN_COMMAND, bytes((check_int("command", command, 0, 255),))
    )


def encode_get_stimulation_mode_ack(
    packet_number: int, result: Result, mode: StimulationMode | None = None
) -> bytes:
    """GetStimulationModeAck: result, then the mode if the result is OK (SM2-PDF §4.2)."""
    result = Result(result)
    if (result is Result.OK) != (mode is not None):
        raise ArgumentRangeError("mode", mode, "a StimulationMode exactly when result is OK")
    data = bytes((_int8(result),)) + (bytes((StimulationMode(mode),)) if mode is not None else b"")
    return encode_packet(packet_number, Command.GET_STIMULATION_MODE_ACK, data)


def _encode_result_ack(packet_number: int, command: Command, result: Result) -> bytes:
    return encode_packet(packet_number, command, bytes((_int8(Result(result)),)))


def encode_init_channel_list_mode_ack(packet_number: int, result: Result = Result.OK) -> bytes:
    """InitChannelListModeAck (SM2-PDF §4.3)."""
    return _encode_result_ack(packet_number, Command.INIT_CHANNEL_LIST_MODE_ACK, result)


def encode_start_channel_list_mode_ack(packet_number: int, result: Result = Result.OK) -> bytes:
    """StartChannelListModeAck (SM2-PDF §4.3)."""
    return _encode_result_ack(packet_number, Command.START_CHANNEL_LIST_MODE_ACK, result)


def encode_stop_channel_list_mode_ack(packet_number: int, result: Result = Result.OK) -> bytes:
    """StopChannelListModeAck: 0 stopped, −1 transfer error (SM2-PDF §4.3)."""
    return _encode_result_ack(packet_number, Command.STOP_CHANNEL_LIST_MODE_ACK, result)


def encode_single_pulse_ack(packet_number: int, result: Result = Result.OK) -> bytes:
    """SinglePulseAck (SM2-PDF §4.3)."""
    return _encode_result_ack(packet_number, Command.SINGLE_PULSE_ACK, result)


def encode_stimulation_error(packet_number: int, error: StimulationErrorCode) -> bytes:
    """Unsolicited StimulationError; the device has already stopped (SM2-PDF §1.3, §4.3)."""
    return encode_packet(
        packet_number, Command.STIMULATION_ERROR, bytes((_int8(StimulationErrorCode(error)),))
    )


# --- Payload parsers --------------------------------------------------------------------------


def _expect_length(name: str, data: bytes, length: int) -> None:
    if len(data) != length:
        raise FrameError(f"{name} carries {length} data byte(s), got {len(data)}")


def _result(byte: int) -> Result:
    try:
        return Result(_signed(byte))
    except ValueError:
        raise FrameError(f"unknown result code {_signed(byte)}") from None


def parse_result(data: bytes) -> Result:
    """Result of InitAck and of the InitChannelListMode/StartChannelListMode/
    StopChannelListMode/SinglePulse acks (one signed byte, SM2-PDF §5.1)."""
    _expect_length("a result ack", data, 1)
    return _result(data[0])


def parse_init(data: bytes) -> int:
    """Protocol version announced by the device's Init (SM2-PDF §3.1)."""
    _expect_length("Init", data, 1)
    return data[0]


def parse_unknown_command(data: bytes) -> int:
    """The command byte the device did not know (SM2-PDF §3.2)."""
    _expect_length("UnknownCommand", data, 1)
    return data[0]


def parse_get_stimulation_mode_ack(data: bytes) -> tuple[Result, StimulationMode | None]:
    """Result and, if OK, the stimulation mode (SM2-PDF §4.2)."""
    if not data:
        raise FrameError("GetStimulationModeAck carries a result byte")
    result = _result(data[0])
    if result is not Result.OK:
        _expect_length("GetStimulationModeAck with an error result", data, 1)
        return result, None
    _expect_length("GetStimulationModeAck with result OK", data, 2)
    try:
        return result, StimulationMode(data[1])
    except ValueError:
        raise FrameError(f"unknown stimulation mode {data[1]}") from None


def parse_stimulation_error(data: bytes) -> StimulationErrorCode:
    """Which error stopped the stimulation (SM2-PDF §4.3)."""
    _expect_length("StimulationError", data, 1)
    try:
        return StimulationErrorCode(_signed(data[0]))
    except ValueError:
        raise FrameError(f"unknown stimulation error {_signed(data[0])}") from None


def parse_init_channel_list_mode(data: bytes) -> ChannelListConfig:
    """Payload of InitChannelListMode, as an emulated device reads it (SM2-PDF §4.3)."""
    _expect_length("InitChannelListMode", data, 7)
    factor, active, low, group_code, main_msb, main_lsb, execution = data
    return ChannelListConfig(
        channels=_channels_of(active),
        low_frequency_channels=_channels_of(low),
        low_frequency_factor=factor,
        group_time_ms=group_code * TIME_STEP_MS + GROUP_TIME_OFFSET_MS,
        main_time_ms=((main_msb << 8) | main_lsb) * TIME_STEP_MS + MAIN_TIME_OFFSET_MS,
        channel_execution=execution,
    )


def parse_start_channel_list_mode(data: bytes) -> tuple[PulseCommand, ...]:
    """Payload of StartChannelListMode: 4 bytes per active channel (SM2-PDF §4.3)."""
    if not data or len(data) % 4:
        raise FrameError(f"StartChannelListMode carries 4 bytes per channel, got {len(data)}")
    pulses = []
    for offset in range(0, len(data), 4):
        mode, msb, lsb, current = data[offset : offset + 4]
        if mode > PulseMode.TRIPLET:
            raise FrameError(f"pulse mode {mode} is not 0, 1 or 2")
        pulses.append(
            PulseCommand(current_mA=current, pulse_width_us=(msb << 8) | lsb, mode=PulseMode(mode))
        )
    return tuple(pulses)


def parse_single_pulse(data: bytes) -> SinglePulse:
    """Payload of SinglePulse (channel index 0–7 on the wire, SM2-PDF §4.3)."""
    _expect_length("SinglePulse", data, 4)
    index, msb, lsb, current = data
    if index >= CHANNEL_MAX:
        raise FrameError(f"channel index {index} is not 0…7")
    return SinglePulse(channel=index + 1, pulse_width_us=(msb << 8) | lsb, current_mA=current)


# --- Incremental decoder ----------------------------------------------------------------------

_WAIT = "wait"


class PacketDecoder:
    """Incremental packet decoder: ``feed(bytes) -> list[Packet | DecodeError]``, never raises.

    After a start byte it reads the 4 header bytes by position, then LEN stuffed body bytes, the
    stop byte, and checks the CRC. A candidate that fails any check (header markers, length,
    unescaped special byte in the body, misplaced stop byte, CRC, missing command byte) is
    abandoned at its start byte only, and the search for the next start byte resumes right after
    it: a stray 0xF0 in front of a real packet can then never swallow that packet. Discarded
    bytes are reported as one record, with the reason of the first failure, when the next start
    byte (or :meth:`flush`) ends the run, so packets and records together account for every byte
    exactly once and the output does not depend on how the stream is split into chunks.

    Liberal in what it accepts: the byte after a stuffing byte is un-stuffed by the key whatever
    it is, so a client that escapes more bytes than the four special ones (pyScienceMode also
    escapes 0x0A as ``81 5F``) is understood; :func:`stuff` escapes exactly the four. The scan
    runs by offset and drops the consumed bytes once per call, so one call costs time linear in
    its input.
    """

    def __init__(self) -> None:
        self._buffer = bytearray()
        self._discards: DiscardedBytes[DecodeError] = DiscardedBytes(DecodeError)

    def feed(self, data: bytes) -> list[Packet | DecodeError]:
        """Add received bytes; return every packet and error record completed by them."""
        buf = self._buffer
        buf += data
        out: list[Packet | DecodeError] = []
        position = 0
        size = len(buf)
        while position < size:
            start = buf.find(START_BYTE, position)
            if start != position:
                end = size if start < 0 else start
                self._discards.add(
                    buf, position, end, "bytes outside a packet (no start byte 0xF0)", out
                )
                position = end
                continue
            self._discards.flush(out)
            verdict = self._examine(position)
            if verdict == _WAIT:
                break
            if isinstance(verdict, str):
                # Abandon the start byte only; the bytes up to the next one join its record.
                following = buf.find(START_BYTE, position + 1)
                end = size if following < 0 else following
                self._discards.add(buf, position, end, verdict, out)
                position = end
            else:
                packet, length = verdict
                out.append(packet)
                position += length
        del buf[:position]
        return out

    def flush(self) -> list[DecodeError]:
        """End of stream: report whatever is still buffered as discarded."""
        out: list[DecodeError] = []
        self._discards.add(
            self._buffer, 0, len(self._buffer), "incomplete packet at end of stream", out
        )
        self._buffer.clear()
        self._discards.flush(out)
        return out

    def _examine(self, at: int) -> str | tuple[Packet, int]:
        """Judge the candidate packet at offset ``at`` of the buffer (a start byte).

        Returns ``"wait"`` when more bytes are needed, the reason why the candidate is invalid,
        or ``(packet, length in bytes)``. Checks run in stream order, so the verdict does not
        depend on how much of a longer stream is already buffered.
        """
        buf = self._buffer
        size = len(buf)
        if size - at < 1 + _HEADER_BYTES:
            if (size - at > 1 and buf[at + 1] != STUFFING_BYTE) or (
                size - at > 3 and buf[at + 3] != STUFFING_BYTE
            ):
                return "header without stuffing byte 0x81 at its fixed positions"
            return _WAIT
        if buf[at + 1] != STUFFING_BYTE or buf[at + 3] != STUFFING_BYTE:
            return "header without stuffing byte 0x81 at its fixed positions"
        length = buf[at + 4] ^ STUFFING_KEY
        if not 2 <= length <= MAX_STUFFED_BODY:
            return f"length {length} outside 2…{MAX_STUFFED_BODY}"
        body_end = at + 1 + _HEADER_BYTES + length
        available = min(body_end, size)
        position = at + 1 + _HEADER_BYTES
        while position < available:
            byte = buf[position]
            if byte == STUFFING_BYTE:
                if position + 1 >= body_end:
                    return "stuffing byte 0x81 at the end of the body"
                position += 2
                continue
            if byte in SPECIAL_BYTES:
                return f"unescaped special byte 0x{byte:02X} in the body"
            position += 1
        if size <= body_end:
            return _WAIT
        if buf[body_end] != STOP_BYTE:
            return f"no stop byte 0x0F after {length} body bytes"
        body = bytes(buf[at + 1 + _HEADER_BYTES : body_end])
        if crc8(body) != buf[at + 2] ^ STUFFING_KEY:
            return "CRC mismatch"
        content = _unstuff(body)
        if len(content) < 2:
            return "packet without a command byte"
        if len(content) - 2 > MAX_DATA_BYTES:
            return f"more than {MAX_DATA_BYTES} data bytes"
        return Packet(content[0], content[1], content[2:]), body_end + 1 - at
