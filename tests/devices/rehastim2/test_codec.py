"""ScienceMode 2 codec: golden vectors from the notes, payload parsers, decoder properties."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from control_core.signals import PulseCommand, PulseMode
from devices.errors import ArgumentRangeError, FrameError
from devices.rehastim2 import codec as sm2

DATA = json.loads(
    (Path(__file__).parents[2] / "data" / "devices" / "sciencemode2_vectors.json").read_text()
)
VECTORS = DATA["vectors"]


def _hex(text: str) -> bytes:
    return bytes.fromhex(text)


def _decode_all(stream: bytes) -> list[sm2.Packet | sm2.DecodeError]:
    decoder = sm2.PacketDecoder()
    return decoder.feed(stream) + decoder.flush()


def _packets(records: list) -> list[sm2.Packet]:
    return [r for r in records if isinstance(r, sm2.Packet)]


def _errors(records: list) -> list[sm2.DecodeError]:
    return [r for r in records if isinstance(r, sm2.DecodeError)]


# --- Golden vectors ---------------------------------------------------------------------------


def test_crc8_check_value() -> None:
    check = DATA["crc8_check"]
    assert sm2.crc8(check["input"].encode()) == int(check["crc"], 16)


@pytest.mark.parametrize("vector", VECTORS, ids=lambda v: v["builder"])
def test_builder_matches_notes(vector: dict) -> None:
    builder = getattr(sm2, vector["builder"])
    args = dict(vector["args"])
    if "pulses" in args:
        args["pulses"] = [tuple(p) for p in args["pulses"]]
    assert builder(**args) == _hex(vector["bytes"])


@pytest.mark.parametrize("vector", VECTORS, ids=lambda v: v["builder"])
def test_encode_packet_matches_notes(vector: dict) -> None:
    frame = sm2.encode_packet(vector["packet_number"], vector["command"], _hex(vector["data"]))
    assert frame == _hex(vector["bytes"])


@pytest.mark.parametrize("vector", VECTORS, ids=lambda v: v["builder"])
def test_decoder_reads_notes_vector(vector: dict) -> None:
    records = _decode_all(_hex(vector["bytes"]))
    assert records == [sm2.Packet(vector["packet_number"], vector["command"], _hex(vector["data"]))]


def test_all_vectors_back_to_back_one_byte_at_a_time() -> None:
    stream = b"".join(_hex(v["bytes"]) for v in VECTORS)
    decoder = sm2.PacketDecoder()
    records = [r for i in range(len(stream)) for r in decoder.feed(stream[i : i + 1])]
    assert [(p.packet_number, p.command) for p in records] == [
        (v["packet_number"], v["command"]) for v in VECTORS
    ]


def test_header_is_read_by_position_when_the_stuffed_crc_is_0x81() -> None:
    # docs/devices.md: CRC 0xD4 → stuffed 0x81, so the header reads F0 81 81 81 5E.
    frame = _hex(next(v for v in VECTORS if v["command"] == 32)["bytes"])
    assert frame[:5] == b"\xf0\x81\x81\x81\x5e"
    (packet,) = _decode_all(frame)
    assert sm2.parse_start_channel_list_mode(packet.data) == (
        PulseCommand(current_mA=20, pulse_width_us=200, mode=PulseMode.SINGLE),
        PulseCommand(current_mA=15, pulse_width_us=250, mode=PulseMode.SINGLE),
    )


def test_header_bytes_equal_to_start_and_stop_values_are_handled() -> None:
    # Stuffed CRC 0xF0 (CRC 0xA5) and 0x0F (CRC 0x5A) inside the header must not split the frame.
    found = {}
    for number in range(256):
        frame = sm2.encode_watchdog(number)
        if frame[2] in (sm2.START_BYTE, sm2.STOP_BYTE):
            found[frame[2]] = (number, frame)
    assert set(found) == {sm2.START_BYTE, sm2.STOP_BYTE}
    for number, frame in found.values():
        assert _decode_all(frame) == [sm2.Packet(number, sm2.Command.WATCHDOG)]


# --- Payload parsers --------------------------------------------------------------------------


def test_ack_payload_parsers() -> None:
    assert sm2.parse_init(b"\x01") == 1
    assert sm2.parse_result(b"\x00") is sm2.Result.OK
    assert sm2.parse_result(b"\xf8") is sm2.Result.BUSY
    assert sm2.parse_result(b"\xff") is sm2.Result.TRANSFER_ERROR
    assert sm2.parse_unknown_command(b"\x63") == 99
    assert sm2.parse_stimulation_error(b"\xff") is sm2.StimulationErrorCode.EMERGENCY_SWITCH
    assert sm2.parse_stimulation_error(b"\xfe") is sm2.StimulationErrorCode.ELECTRODE_ERROR
    assert sm2.parse_get_stimulation_mode_ack(b"\x00\x02") == (
        sm2.Result.OK,
        sm2.StimulationMode.STARTED,
    )
    assert sm2.parse_get_stimulation_mode_ack(b"\xfd") == (sm2.Result.WRONG_MODE, None)


@pytest.mark.parametrize(
    ("parser", "data", "fragment"),
    [
        (sm2.parse_result, b"", "1 data byte"),
        (sm2.parse_result, b"\x05", "unknown result code 5"),
        (sm2.parse_stimulation_error, b"\xfc", "unknown stimulation error -4"),
        (sm2.parse_get_stimulation_mode_ack, b"\x00", "result OK"),
        (sm2.parse_get_stimulation_mode_ack, b"\x00\x03", "unknown stimulation mode 3"),
        (sm2.parse_start_channel_list_mode, b"\x00\x00\xc8", "4 bytes per channel"),
        (sm2.parse_start_channel_list_mode, b"\x03\x00\xc8\x14", "pulse mode 3"),
        (sm2.parse_single_pulse, b"\x08\x00\xc8\x14", "channel index 8"),
    ],
)
def test_parsers_reject_malformed_payloads(parser, data: bytes, fragment: str) -> None:
    with pytest.raises(FrameError, match=fragment):
        parser(data)


def test_command_parsers_read_what_the_builders_write() -> None:
    (init,) = _decode_all(
        sm2.encode_init_channel_list_mode(
            9,
            [1, 2, 6],
            low_frequency_channels=[6],
            low_frequency_factor=3,
            group_time_ms=10.0,
            main_time_ms=1025.0,
        )
    )
    assert sm2.parse_init_channel_list_mode(init.data) == sm2.ChannelListConfig(
        (1, 2, 6), (6,), 3, 10.0, 1025.0, 0
    )
    (pulse,) = _decode_all(sm2.encode_single_pulse(10, 8, 500, 130))
    assert sm2.parse_single_pulse(pulse.data) == sm2.SinglePulse(8, 500, 130)
    (mode_ack,) = _decode_all(
        sm2.encode_get_stimulation_mode_ack(3, sm2.Result.OK, sm2.StimulationMode.INITIALISED)
    )
    assert mode_ack.command == sm2.Command.GET_STIMULATION_MODE_ACK
    assert sm2.parse_get_stimulation_mode_ack(mode_ack.data)[1] is sm2.StimulationMode.INITIALISED
    (unknown,) = _decode_all(sm2.encode_unknown_command(4, 0x55))
    assert sm2.parse_unknown_command(unknown.data) == 0x55
    for builder, command in [
        (sm2.encode_start_channel_list_mode_ack, sm2.Command.START_CHANNEL_LIST_MODE_ACK),
        (sm2.encode_stop_channel_list_mode_ack, sm2.Command.STOP_CHANNEL_LIST_MODE_ACK),
        (sm2.encode_single_pulse_ack, sm2.Command.SINGLE_PULSE_ACK),
    ]:
        (ack,) = _decode_all(builder(5, sm2.Result.PARAMETER_ERROR))
        assert ack.command == command
        assert sm2.parse_result(ack.data) is sm2.Result.PARAMETER_ERROR


# --- Argument validation ----------------------------------------------------------------------


@pytest.mark.parametrize(
    ("call", "argument", "fragment"),
    [
        (lambda: sm2.encode_packet(256, 4), "packet_number", "0…255"),
        (lambda: sm2.encode_packet(0, 4, bytes(61)), "data", "≤ 60"),
        (lambda: sm2.encode_single_pulse(0, 9, 200, 10), "channel", "1…8"),
        (lambda: sm2.encode_single_pulse(0, 1, 19, 10), "pulse.pulse_width_us", "20…500"),
        (lambda: sm2.encode_single_pulse(0, 1, 200, 131), "pulse.current_mA", "0…130"),
        (
            lambda: sm2.encode_start_channel_list_mode(0, [(2, 0, 0, 0), (1, 0, 0, 0)]),
            "pulses[1].channel",
            "increasing",
        ),
        (
            lambda: sm2.encode_init_channel_list_mode(0, [1], group_time_ms=7.5, main_time_ms=35.5),
            "group_time_ms",
            "8.0…",
        ),
        (
            lambda: sm2.encode_init_channel_list_mode(0, [1], group_time_ms=8.0, main_time_ms=19.5),
            "main_time_ms",
            "20.0…1025.0",
        ),
        (
            lambda: sm2.encode_init_channel_list_mode(0, [1], group_time_ms=8.0, main_time_ms=35.7),
            "main_time_ms",
            "nearest valid value is 35.5",
        ),
        (
            lambda: sm2.encode_get_stimulation_mode_ack(0, sm2.Result.OK),
            "mode",
            "exactly when",
        ),
    ],
)
def test_builders_reject_invalid_arguments(call, argument: str, fragment: str) -> None:
    with pytest.raises(ArgumentRangeError, match=fragment) as info:
        call()
    assert info.value.argument == argument


# --- Decoder behaviour ------------------------------------------------------------------------


def test_garbage_before_a_packet_is_one_record() -> None:
    frame = sm2.encode_watchdog(1)
    records = _decode_all(b"\x00\x11\x22" + frame)
    assert records == [
        sm2.DecodeError("bytes outside a packet (no start byte 0xF0)", b"\x00\x11\x22"),
        sm2.Packet(1, sm2.Command.WATCHDOG),
    ]


def test_stray_start_bytes_do_not_swallow_the_next_packet() -> None:
    frame = sm2.encode_stop_channel_list_mode(4)
    for prefix in (b"\xf0", b"\xf0\x81", b"\xf0\x81\x00\x81", b"\xf0\x81\x00\x81\x60\x01"):
        records = _decode_all(prefix + frame)
        assert _packets(records) == [sm2.Packet(4, sm2.Command.STOP_CHANNEL_LIST_MODE)]
        assert b"".join(e.data for e in _errors(records)) == prefix


def test_crc_error_is_reported_and_the_next_packet_survives() -> None:
    bad = bytearray(sm2.encode_watchdog(1))
    bad[5] ^= 0x02  # packet number 1 → 3
    records = _decode_all(bytes(bad) + sm2.encode_watchdog(2))
    assert records == [
        sm2.DecodeError("CRC mismatch", bytes(bad)),
        sm2.Packet(2, sm2.Command.WATCHDOG),
    ]


def test_any_escaped_byte_is_unstuffed_by_the_key_and_the_encoder_stays_strict() -> None:
    # 0x81 0x11 escapes 0x44, which needs no escape; a liberal decoder accepts it.
    body = b"\x01\x04\x81\x11"
    stream = bytes((0xF0, 0x81, sm2.crc8(body) ^ 0x55, 0x81, len(body) ^ 0x55)) + body + b"\x0f"
    assert _decode_all(stream) == [sm2.Packet(1, sm2.Command.WATCHDOG, b"\x44")]
    assert sm2.stuff(b"\x44\x0a") == b"\x44\x0a"
    assert sm2.stuff(b"\x55") == b"\x81\x00"


@pytest.mark.parametrize(
    ("stream", "reason"),
    [
        (b"\xf0\x80\x00\x81\x57\x01\x04\x0f", "header without stuffing byte"),
        (b"\xf0\x81\x5c\x81\x54\x01\x0f", "length 1 outside"),
        (b"\xf0\x81\x5c\x81\x57\x01\x55\x0f", "unescaped special byte 0x55"),
        (b"\xf0\x81\x5c\x81\x57\x01\x81\x0f", "0x81 at the end of the body"),
        (b"\xf0\x81\x5c\x81\x57\x01\x04\x00", "no stop byte"),
        (b"\xf0\x81\xf6\x81\x57\x81\x00\x0f", "packet without a command byte"),
    ],
)
def test_structural_errors_are_records(stream: bytes, reason: str) -> None:
    records = _decode_all(stream)
    assert not _packets(records)
    assert reason in records[0].reason
    assert b"".join(e.data for e in records) == stream


def test_packet_split_at_the_stuffed_crc_0x81_waits_for_the_rest() -> None:
    frame = _hex(next(v for v in VECTORS if v["command"] == 32)["bytes"])
    decoder = sm2.PacketDecoder()
    assert decoder.feed(frame[:3]) == []
    assert decoder.feed(frame[3:-1]) == []
    assert _packets(decoder.feed(frame[-1:]))[0].packet_number == 3


# --- Properties ---------------------------------------------------------------------------------

packets = st.builds(
    sm2.Packet,
    st.integers(0, 255),
    st.integers(0, 255),
    st.binary(max_size=sm2.MAX_DATA_BYTES),
)
# Special values are over-represented so that stuffing is exercised on every field.
special_heavy_bytes = st.lists(
    st.one_of(st.sampled_from(sorted(sm2.SPECIAL_BYTES)), st.integers(0, 255)), max_size=40
).map(bytes)


def _encode(packet: sm2.Packet) -> bytes:
    return sm2.encode_packet(packet.packet_number, packet.command, packet.data)


@st.composite
def split(draw: st.DrawFn, stream: bytes) -> list[bytes]:
    cuts = sorted(draw(st.lists(st.integers(0, len(stream)), max_size=12)))
    edges = [0, *cuts, len(stream)]
    return [stream[a:b] for a, b in itertools.pairwise(edges)]


@given(st.lists(packets, min_size=1, max_size=5), st.data())
def test_packets_round_trip_in_random_chunks(items: list[sm2.Packet], data: st.DataObject) -> None:
    stream = b"".join(_encode(p) for p in items)
    decoder = sm2.PacketDecoder()
    records = [r for chunk in data.draw(split(stream)) for r in decoder.feed(chunk)]
    assert records == items
    assert decoder.flush() == []


@settings(max_examples=400)
@given(packets, special_heavy_bytes, st.data())
def test_packet_is_found_after_arbitrary_garbage(
    packet: sm2.Packet, garbage: bytes, data: st.DataObject
) -> None:
    stream = garbage + _encode(packet)
    decoder = sm2.PacketDecoder()
    records = [r for chunk in data.draw(split(stream)) for r in decoder.feed(chunk)]
    records += decoder.flush()
    assert _packets(records)[-1] == packet
    # Output does not depend on chunking: one-shot decoding gives the same records.
    assert records == _decode_all(stream)


@given(st.lists(st.one_of(packets.map(_encode), special_heavy_bytes), max_size=6), st.data())
def test_every_byte_is_accounted_for_exactly_once(parts: list[bytes], data: st.DataObject) -> None:
    stream = b"".join(parts)
    decoder = sm2.PacketDecoder()
    records = [r for chunk in data.draw(split(stream)) for r in decoder.feed(chunk)]
    records += decoder.flush()
    rebuilt = b"".join(r.data if isinstance(r, sm2.DecodeError) else _encode(r) for r in records)
    assert rebuilt == stream


@settings(max_examples=400)
@given(packets)
def test_every_single_bit_flip_is_rejected(packet: sm2.Packet) -> None:
    frame = _encode(packet)
    for index in range(len(frame)):
        for bit in range(8):
            corrupted = bytearray(frame)
            corrupted[index] ^= 1 << bit
            records = _decode_all(bytes(corrupted))
            assert _packets(records) == []
            assert _errors(records)


@settings(max_examples=400)
@given(packets, packets)
def test_a_bit_flip_never_costs_the_following_packet(first: sm2.Packet, second: sm2.Packet) -> None:
    frame, following = _encode(first), _encode(second)
    for index in range(len(frame)):
        for bit in range(8):
            corrupted = bytearray(frame)
            corrupted[index] ^= 1 << bit
            assert _packets(_decode_all(bytes(corrupted) + following)) == [second]
