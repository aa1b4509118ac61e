"""Configurable framed streams: spec validation, built-in specs, encoder/decoder properties."""

from __future__ import annotations

import dataclasses
import itertools
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from devices.errors import ArgumentRangeError
from devices.framed import checksums
from devices.framed import codec as framing
from devices.framed.codec import (
    ANGLE_ENCODER_INT16_200HZ,
    EMG_INT24_2CH_4KHZ,
    ByteOrder,
    Checksum,
    Frame,
    FrameDecodeError,
    FrameDecoder,
    FrameSpec,
    SampleFormat,
    encode_frame,
)
from devices.framed.driver import FramedEmgAmplifier
from devices.framed.emg_emulator import DEFAULT_M_WAVE_PEAK_V, EmgEmulator, MWaveSource


def _decode_all(spec: FrameSpec, stream: bytes) -> list[Frame | FrameDecodeError]:
    decoder = FrameDecoder(spec)
    return decoder.feed(stream) + decoder.flush()


def _frames(records: list) -> list[Frame]:
    return [r for r in records if isinstance(r, Frame)]


def test_checksum_check_values() -> None:
    assert checksums.crc8_07(b"123456789") == 0xF4
    assert checksums.crc16_xmodem(b"123456789") == 0x31C3
    assert checksums.xor8(b"\x01\x02\x04") == 0x07


def test_emg_spec_layout_and_bandwidth() -> None:
    spec = EMG_INT24_2CH_4KHZ
    # 2 sync + 1 counter + 8 × (2 × 3 + 1 trigger) + 1 CRC-8.
    assert spec.frame_bytes == 60
    assert spec.bytes_per_second == 30_000
    assert spec.min_baud_8n1 == 300_000
    assert spec.min_baud_8n1 * 1.25 < 460_800
    assert spec.scales[0] == pytest.approx(0.02235, rel=1e-3)


def test_emg_frame_golden_bytes() -> None:
    # Hand-assembled from the layout table: counter 0x07, ch0 +1 count, ch1 −1 count, trigger 1 on
    # the first sample; CRC-8 over everything after the sync.
    spec = EMG_INT24_2CH_4KHZ
    lsb = spec.scales[0]
    samples = [(lsb, -lsb)] + [(0.0, 0.0)] * 7
    body = b"\x07" + b"\x00\x00\x01\xff\xff\xff\x01" + b"\x00" * 7 * 7
    expected = b"\xa5\x5a" + body + bytes((checksums.crc8_07(body),))
    triggers = [framing.TRIGGER_STIMULUS_BIT] + [0] * 7
    assert encode_frame(spec, samples, counter=7, triggers=triggers) == expected
    (frame,) = _decode_all(spec, expected)
    assert frame.counter == 7
    assert frame.samples[0] == pytest.approx((lsb, -lsb))
    assert frame.triggers == (1, 0, 0, 0, 0, 0, 0, 0)


def test_angle_encoder_golden_bytes() -> None:
    spec = ANGLE_ENCODER_INT16_200HZ
    # −π/2 rad = −16384 counts = 0xC000, little-endian 00 C0; counter 0x0102 big-endian.
    body = b"\x01\x02\x00\xc0"
    expected = b"\xaa\x55" + body + checksums.crc16_xmodem(body).to_bytes(2, "big")
    assert encode_frame(spec, [(-math.pi / 2,)], counter=0x0102) == expected
    (frame,) = _decode_all(spec, expected)
    assert frame.samples == ((pytest.approx(-math.pi / 2),),)
    assert spec.unit == "rad"


def test_counter_gaps_are_reported() -> None:
    spec = ANGLE_ENCODER_INT16_200HZ
    stream = b"".join(encode_frame(spec, [(0.1,)], counter=c) for c in (65534, 65535, 2))
    assert [f.dropped_frames for f in _decode_all(spec, stream)] == [0, 0, 2]


def test_checksum_error_is_a_record_and_the_next_frame_survives() -> None:
    spec = EMG_INT24_2CH_4KHZ
    good = encode_frame(spec, [(1.0, 2.0)] * 8, counter=1, triggers=[0] * 8)
    bad = bytearray(good)
    bad[10] ^= 0x10
    records = _decode_all(spec, bytes(bad) + good)
    assert records[0] == FrameDecodeError("checksum mismatch", bytes(bad))
    assert _frames(records)[0].counter == 1


@pytest.mark.parametrize(
    ("change", "argument"),
    [
        ({"sample_rate_hz": 0}, "sample_rate_hz"),
        ({"sample_rate_hz": math.inf}, "sample_rate_hz"),
        ({"channel_names": ()}, "channel_names"),
        ({"channel_names": ("a", "a")}, "channel_names"),
        ({"channel_names": ["a", "b"]}, "channel_names"),
        ({"scale": (1.0,)}, "scale"),
        ({"scale": 0.0}, "scale"),
        ({"scale": math.nan}, "scale"),
        ({"sync": b""}, "sync"),
        ({"samples_per_frame": 0}, "samples_per_frame"),
        ({"counter_bytes": 3}, "counter_bytes"),
        ({"sample_format": "int24"}, "sample_format"),
        ({"byte_order": "big"}, "byte_order"),
        ({"checksum": "crc8"}, "checksum"),
        ({"unit": ""}, "unit"),
    ],
)
def test_spec_validation(change: dict, argument: str) -> None:
    with pytest.raises(ArgumentRangeError) as info:
        dataclasses.replace(EMG_INT24_2CH_4KHZ, **change)
    assert info.value.argument == argument


def test_spec_rejects_unknown_fields() -> None:
    with pytest.raises(TypeError, match="baud"):
        FrameSpec(**{**_spec_kwargs(EMG_INT24_2CH_4KHZ), "baud": 460800})


def _spec_kwargs(spec: FrameSpec) -> dict:
    return {f.name: getattr(spec, f.name) for f in dataclasses.fields(spec) if f.init}


@pytest.mark.parametrize(
    ("kwargs", "argument"),
    [
        ({"samples": [(0.0, 0.0)] * 7, "triggers": [0] * 7}, "samples"),
        ({"samples": [(0.0, 0.0)] * 8}, "triggers"),
        ({"samples": [(0.0, 0.0)] * 8, "triggers": [0] * 8, "counter": 256}, "counter"),
        ({"samples": [(1e6, 0.0)] + [(0.0, 0.0)] * 7, "triggers": [0] * 8}, "samples[0][0]"),
        ({"samples": [(0.0, 0.0)] * 8, "triggers": [256] + [0] * 7}, "triggers[0]"),
    ],
)
def test_encoder_rejects_invalid(kwargs: dict, argument: str) -> None:
    with pytest.raises(ArgumentRangeError) as info:
        encode_frame(EMG_INT24_2CH_4KHZ, **kwargs)
    assert info.value.argument == argument


# --- Properties over arbitrary specs ----------------------------------------------------------


@st.composite
def specs(draw: st.DrawFn) -> FrameSpec:
    n_channels = draw(st.integers(1, 4))
    return FrameSpec(
        name="test",
        sample_rate_hz=1000.0,
        channel_names=tuple(f"ch{i}" for i in range(n_channels)),
        sample_format=draw(st.sampled_from(SampleFormat)),
        byte_order=draw(st.sampled_from(ByteOrder)),
        scale=draw(st.sampled_from([1.0, 0.5, 2.0**-10])),
        unit="u",
        sync=draw(st.sampled_from([b"\xa5", b"\xa5\x5a", b"\xaa\x55\x01"])),
        samples_per_frame=draw(st.integers(1, 4)),
        counter_bytes=draw(st.sampled_from([0, 1, 2, 4])),
        trigger=draw(st.booleans()),
        checksum=draw(st.sampled_from([Checksum.XOR8, Checksum.CRC8, Checksum.CRC16])),
    )


@st.composite
def frame_inputs(draw: st.DrawFn, spec: FrameSpec) -> dict:
    bits = 8 * spec.sample_format.size - 1
    limit = 2 ** min(bits, 20)
    counts = st.integers(-limit, limit - 1)
    samples = [
        tuple(draw(counts) * spec.scales[c] for c in range(len(spec.channel_names)))
        for _ in range(spec.samples_per_frame)
    ]
    triggers = [draw(st.integers(0, 255)) for _ in samples] if spec.trigger else None
    counter = draw(st.integers(0, (1 << (8 * spec.counter_bytes)) - 1))
    return {"samples": samples, "triggers": triggers, "counter": counter}


def _chunks(data: st.DataObject, stream: bytes) -> list[bytes]:
    cuts = sorted(data.draw(st.lists(st.integers(0, len(stream)), max_size=10)))
    return [stream[a:b] for a, b in itertools.pairwise([0, *cuts, len(stream)])]


@settings(max_examples=200)
@given(specs(), st.binary(max_size=30), st.data())
def test_frames_round_trip_after_garbage_in_any_chunks(
    spec: FrameSpec, garbage: bytes, data: st.DataObject
) -> None:
    inputs = [data.draw(frame_inputs(spec)) for _ in range(3)]
    stream = garbage + b"".join(encode_frame(spec, **i) for i in inputs)
    decoder = FrameDecoder(spec)
    records = [r for chunk in _chunks(data, stream) for r in decoder.feed(chunk)]
    records += decoder.flush()
    frames = _frames(records)[-3:]
    assert [f.samples for f in frames] == [tuple(map(tuple, i["samples"])) for i in inputs]
    assert [f.triggers for f in frames] == [
        tuple(i["triggers"]) if spec.trigger else None for i in inputs
    ]
    assert records == _decode_all(spec, stream)  # chunking does not change the output


@settings(max_examples=200)
@given(specs(), st.data())
def test_single_bit_flips_never_yield_a_wrong_frame(spec: FrameSpec, data: st.DataObject) -> None:
    inputs = data.draw(frame_inputs(spec))
    frame = encode_frame(spec, **inputs)
    following = encode_frame(spec, **data.draw(frame_inputs(spec)))
    (expected_next,) = _frames(_decode_all(spec, following))
    for index in range(len(frame)):
        for bit in range(8):
            corrupted = bytearray(frame)
            corrupted[index] ^= 1 << bit
            records = _decode_all(spec, bytes(corrupted) + following)
            frames = _frames(records)
            assert [f.samples for f in frames] == [expected_next.samples]
            assert any(isinstance(r, FrameDecodeError) for r in records)


SPEC_FILES = Path(__file__).parents[2] / "data" / "devices"


def test_spec_files_load_into_validated_specs() -> None:
    emg = framing.load_frame_spec(SPEC_FILES / "emg_int16_2ch_4k.toml")
    assert emg == FrameSpec(
        name="example-emg-int16-2ch-4k",
        sample_rate_hz=4000.0,
        channel_names=("emg_anterior_deltoid", "emg_posterior_deltoid"),
        sample_format=SampleFormat.INT16,
        byte_order=ByteOrder.LITTLE,
        scale=0.5,
        unit="uV",
        sync=b"\xa5\x5a",
        samples_per_frame=8,
        counter_bytes=1,
        trigger=True,
        checksum=Checksum.CRC8,
    )
    assert emg.frame_bytes == 2 + 1 + 8 * 5 + 1
    angle = framing.load_frame_spec(SPEC_FILES / "angle_deg_float32.toml")
    assert (angle.sample_format, angle.checksum, angle.samples_per_frame) == (
        SampleFormat.FLOAT32,
        Checksum.XOR8,
        1,
    )


_VALID = {
    "name": "x",
    "sample_rate_hz": 100.0,
    "channel_names": ["a", "b"],
    "sample_format": "int16",
    "byte_order": "big",
    "scale": [1.0, 2.0],
    "unit": "rad",
    "sync": [0x7E],
}


@pytest.mark.parametrize(
    ("change", "key", "message"),
    [
        ({"samples": 8}, "samples", "unknown key; allowed: name, sample_rate_hz"),
        ({"unit": None}, "unit", "missing"),
        ({"sample_format": "int12"}, "sample_format", "int16, int24, int32, float32"),
        ({"checksum": "crc32"}, "checksum", "none, xor8, crc8-07, crc16-xmodem"),
        ({"byte_order": "middle"}, "byte_order", "big, little"),
        ({"sync": "A55A"}, "sync", "array of byte values"),
        ({"sync": [256]}, "sync", "array of byte values"),
        ({"scale": [1.0]}, "scale", "2 of them"),
        ({"counter_bytes": 3}, "counter_bytes", "0, 1, 2 or 4"),
        ({"sample_rate_hz": -1}, "sample_rate_hz", "> 0 Hz"),
    ],
)
def test_spec_mappings_reject_bad_entries_naming_the_key(
    change: dict, key: str, message: str
) -> None:
    data = {k: v for k, v in {**_VALID, **change}.items() if v is not None}
    with pytest.raises(framing.FrameSpecFileError, match=message) as caught:
        framing.frame_spec_from_mapping(data, source="spec.toml")
    assert caught.value.key == key
    assert str(caught.value).startswith(f"spec.toml: {key}: ")


def test_unreadable_and_malformed_spec_files(tmp_path: Path) -> None:
    with pytest.raises(framing.FrameSpecFileError, match="cannot read"):
        framing.load_frame_spec(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("name = \n")
    with pytest.raises(framing.FrameSpecFileError, match="not valid TOML"):
        framing.load_frame_spec(bad)


def test_a_spec_file_stream_round_trips_through_the_emulator_and_driver() -> None:
    spec = framing.load_frame_spec(SPEC_FILES / "emg_int16_2ch_4k.toml")
    emulator = EmgEmulator(spec=spec, source=MWaveSource(noise_rms_V=0.0))
    amplifier = FramedEmgAmplifier(emulator.start(), spec=spec)
    try:
        amplifier.start(2.0)
        frames = amplifier.read_frames(0.3).frames
    finally:
        amplifier.stop()
        emulator.stop()
    first = frames[0]
    assert first is not None
    # The default M-wave peak (2 mV) survives 0.5 µV quantisation.
    assert np.max(np.abs(first)) == pytest.approx(DEFAULT_M_WAVE_PEAK_V[0], abs=1e-6)
