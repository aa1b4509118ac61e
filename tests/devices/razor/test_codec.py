"""Razor AHRS stream parser: firmware examples, units, binary synch, tolerance to garbage."""

from __future__ import annotations

import itertools
import json
import math
import struct
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from devices.razor import codec as razor
from devices.razor.codec import RazorOutput, RazorParser

VECTORS = json.loads(
    (Path(__file__).parents[2] / "data" / "devices" / "razor_vectors.json").read_text()
)
TEXT = {v["kind"]: v for v in VECTORS["text"]}


def _parse(data: bytes, output: RazorOutput = RazorOutput.TEXT_ANGLES) -> list:
    parser = RazorParser(output)
    return parser.feed(data) + parser.flush()


def test_ypr_line_from_the_firmware_header() -> None:
    (sample,) = _parse(TEXT["angles_deg"]["line"].encode())
    yaw, pitch, roll = TEXT["angles_deg"]["values"]
    assert sample == razor.Angles(math.radians(yaw), math.radians(pitch), math.radians(roll))
    assert sample.yaw_rad == pytest.approx(-2.483254, abs=1e-6)


def test_yprag_line_units() -> None:
    (sample,) = _parse(TEXT["angles_and_motion"]["line"].encode())
    assert sample.angles.roll_rad == pytest.approx(math.radians(33.52))
    # Accel in firmware counts (256 = 1 g) → g; gyro already rad/s.
    assert sample.accel_g == pytest.approx((0.1 / 256, 0.1 / 256, 1.0 / 256))
    assert sample.gyro_rad_s == (0.01, 0.01, 0.01)


def test_synch_and_firmware_error_lines() -> None:
    records = _parse((TEXT["synch"]["line"] + TEXT["firmware_error"]["line"]).encode())
    assert records == [razor.Synch(b"01"), razor.FirmwareError("!ERR: reading gyro")]


def test_synch_token_may_contain_line_end_bytes() -> None:
    assert _parse(b"#SYNCH\r\n\r\n#YPR=1.00,2.00,3.00\r\n")[0] == razor.Synch(b"\r\n")


def test_sensor_text_lines_are_converted_to_stated_units() -> None:
    records = _parse(b"#A-C=0.00,-256.00,512.00\r\n#M-R=10.00,20.00,30.00\r\n#G-R=14.37,0,-1\r\n")
    accel, mag, gyro = records
    assert (accel.sensor, accel.calibrated, accel.unit) == (razor.Sensor.ACCEL, True, "g")
    assert (accel.x, accel.y, accel.z) == (0.0, -1.0, 2.0)
    assert (mag.sensor, mag.calibrated, (mag.x, mag.y, mag.z)) == (
        razor.Sensor.MAG,
        False,
        (10.0, 20.0, 30.0),
    )
    # ITG-3200: 14.375 counts per °/s (gain 0.06957 °/s per count).
    assert gyro.unit == "rad/s"
    assert gyro.x == pytest.approx(math.radians(14.37 * 0.06957))


def test_error_counts_reply() -> None:
    assert _parse(b"#AMG-ERR:0,3,12\r\n") == [razor.ErrorCounts(0, 3, 12)]


@pytest.mark.parametrize(
    ("line", "fragment"),
    [
        (b"#YPR=nan,1.00,2.00\r\n", "non-finite"),
        (b"#YPR=inf,1.00,2.00\r\n", "non-finite"),
        (b"#YPR=ovf,1.00,2.00\r\n", "non-finite"),
        (b"#YPR=1.00,2.00\r\n", "expected 3"),
        (b"#YPR=1.00,2.00,3.00,4.00\r\n", "expected 3"),
        (b"#YPR=1e3,2.00,3.00\r\n", "non-numeric"),
        (b"#YPR=10.00,95.00,3.00\r\n", "outside the firmware's ranges"),
        (b"#XYZ=1.00,2.00,3.00\r\n", "unknown output key"),
        (b"xx#YPR=1.00,2.00,3.00\r\n", "#KEY="),
        (b"#YPR=1.00,\xff2.00,3.00\r\n", "non-ASCII"),
        (b"#A-C=70000.00,0,0\r\n", "beyond"),
    ],
)
def test_malformed_lines_are_rejected(line: bytes, fragment: str) -> None:
    (record,) = _parse(line + b"#YPR=0.00,0.00,0.00\r\n")[:1]
    assert isinstance(record, razor.ParseError)
    assert fragment in record.reason
    assert record.data == line


def test_overlong_line_is_cut_and_parsing_resumes() -> None:
    records = _parse(b"A" * 500 + b"\r\n#YPR=0.00,0.00,0.00\r\n")
    assert isinstance(records[-1], razor.Angles)
    assert all(isinstance(r, razor.ParseError) for r in records[:-1])


# --- Binary -------------------------------------------------------------------------------------


def test_binary_frame_vector_after_synch() -> None:
    (vector,) = VECTORS["binary_angles"]
    frame = bytes.fromhex(vector["bytes"])
    records = _parse(
        b"#YPR=1.00,2.00,3.00\r\n#SYNCH01\r\n" + frame + frame, RazorOutput.BINARY_ANGLES
    )
    assert isinstance(records[0], razor.ParseError)  # text before the synch reply
    assert records[1] == razor.Synch(b"01")
    yaw, pitch, roll = struct.unpack("<3f", frame)
    expected = razor.Angles(math.radians(yaw), math.radians(pitch), math.radians(roll))
    assert records[2:] == [expected, expected]
    assert expected.yaw_rad == pytest.approx(math.radians(-142.28), abs=1e-6)


def test_binary_frames_are_ignored_until_synch() -> None:
    parser = RazorParser(RazorOutput.BINARY_ANGLES)
    assert not parser.synced
    records = parser.feed(struct.pack("<3f", 1, 2, 3) * 3)
    assert not any(isinstance(r, razor.Angles) for r in records)
    assert not parser.synced


def test_implausible_frame_loses_synch_until_the_next_reply() -> None:
    good = struct.pack("<3f", 10.0, -20.0, 30.0)
    parser = RazorParser(RazorOutput.BINARY_ANGLES)
    records = parser.feed(b"#SYNCH00\r\n" + good + b"\x00" + good + good)
    assert records[:2] == [razor.Synch(b"00"), razor.Angles(*map(math.radians, (10, -20, 30)))]
    assert isinstance(records[2], razor.ParseError)
    assert "synch lost" in records[2].reason
    assert not parser.synced
    assert not any(isinstance(r, razor.Angles) for r in records[3:])
    records = parser.feed(b"#SYNCH01\r\n" + good)
    assert records[-2:] == [razor.Synch(b"01"), razor.Angles(*map(math.radians, (10, -20, 30)))]
    assert parser.synced


def test_synch_reply_and_error_line_between_binary_frames() -> None:
    good = struct.pack("<3f", 1.0, 2.0, 3.0)
    records = _parse(
        b"#SYNCH00\r\n" + good + b"#SYNCH01\r\n" + good + b"!ERR: reading magn\r\n" + good,
        RazorOutput.BINARY_ANGLES,
    )
    kinds = [type(r).__name__ for r in records]
    assert kinds == ["Synch", "Angles", "Synch", "Angles", "FirmwareError", "Angles"]


def test_binary_sensor_frames_both_raw_and_calibrated() -> None:
    raw = struct.pack("<9f", 256, 0, -256, 1, 2, 3, 14.375, 0, 0)
    calibrated = struct.pack("<9f", 0, 256, 0, 4, 5, 6, 0, 0, -14.375)
    records = _parse(b"#SYNCHab\r\n" + raw + calibrated, RazorOutput.BINARY_SENSORS_BOTH)
    vectors = records[1:]
    assert [(v.sensor, v.calibrated) for v in vectors] == [
        (razor.Sensor.ACCEL, False),
        (razor.Sensor.MAG, False),
        (razor.Sensor.GYRO, False),
        (razor.Sensor.ACCEL, True),
        (razor.Sensor.MAG, True),
        (razor.Sensor.GYRO, True),
    ]
    assert (vectors[0].x, vectors[0].z) == (1.0, -1.0)
    assert vectors[2].x == pytest.approx(math.radians(1.000), rel=1e-3)
    assert vectors[5].z == pytest.approx(-math.radians(1.000), rel=1e-3)


def test_nan_binary_frame_is_rejected() -> None:
    records = _parse(
        b"#SYNCH00\r\n" + struct.pack("<3f", math.nan, 0, 0), RazorOutput.BINARY_ANGLES
    )
    assert isinstance(records[1], razor.ParseError)
    assert "non-finite" in records[1].reason


def test_synch_request_and_output_commands() -> None:
    assert razor.synch_request(b"01") == b"#s01"
    assert RazorOutput.BINARY_ANGLES.command == b"#ob"
    assert RazorOutput.BINARY_SENSORS_BOTH.frame_bytes == 72
    with pytest.raises(ValueError, match="2 bytes"):
        razor.synch_request(b"1")


# --- Properties ---------------------------------------------------------------------------------

angles_deg = st.tuples(
    st.floats(-180, 180, width=32), st.floats(-90, 90, width=32), st.floats(-180, 180, width=32)
)


@st.composite
def chunks(draw: st.DrawFn, stream: bytes) -> list[bytes]:
    cuts = sorted(draw(st.lists(st.integers(0, len(stream)), max_size=10)))
    return [stream[a:b] for a, b in itertools.pairwise([0, *cuts, len(stream)])]


@given(st.lists(angles_deg, min_size=1, max_size=8), st.binary(max_size=40), st.data())
def test_binary_stream_round_trips_in_any_chunks(
    frames: list[tuple[float, float, float]], garbage: bytes, data: st.DataObject
) -> None:
    stream = garbage + b"#SYNCH01\r\n" + b"".join(struct.pack("<3f", *f) for f in frames)
    parser = RazorParser(RazorOutput.BINARY_ANGLES)
    records = [r for c in data.draw(chunks(stream)) for r in parser.feed(c)]
    angles = [r for r in records if isinstance(r, razor.Angles)]
    assert angles == [razor.Angles(*map(math.radians, f)) for f in frames]


@pytest.mark.parametrize("junk", [b"#SYNCH", b"#SYNCH0", b"#SYNCH01#", b"x#SYNCH#SYNCH"])
def test_a_synch_reply_right_after_a_false_one_is_found(junk: bytes) -> None:
    frame = (10.0, -20.0, 30.0)
    parser = RazorParser(RazorOutput.BINARY_ANGLES)
    records = parser.feed(junk + b"#SYNCH01\r\n" + struct.pack("<3f", *frame))
    assert [r for r in records if isinstance(r, razor.Synch)] == [razor.Synch(b"01")]
    assert [r for r in records if isinstance(r, razor.Angles)] == [
        razor.Angles(*map(math.radians, frame))
    ]


@given(st.lists(angles_deg, min_size=1, max_size=8), st.binary(max_size=60), st.data())
def test_text_stream_survives_leading_garbage(
    frames: list[tuple[float, float, float]], garbage: bytes, data: st.DataObject
) -> None:
    lines = [f"#YPR={y:.2f},{p:.2f},{r:.2f}\r\n".encode() for y, p, r in frames]
    stream = garbage + b"\r\n" + b"".join(lines)
    parser = RazorParser()
    records = [r for c in data.draw(chunks(stream)) for r in parser.feed(c)]
    angles = [r for r in records if isinstance(r, razor.Angles)]
    assert angles[-len(frames) :] == [
        razor.Angles(*(math.radians(float(f"{v:.2f}")) for v in f)) for f in frames
    ]
