"""The decode-error limit: the policy on its own, then every stimulator session and sensor."""

from __future__ import annotations

import pytest

from devices.decode_error_limit import (
    DECODE_ERROR_WINDOW_S,
    MAX_CONSECUTIVE_DECODE_ERRORS,
    MAX_DECODE_ERRORS_IN_WINDOW,
    DecodeErrorLimit,
)
from devices.interfaces import DeviceState
from devices.razor.driver import SENSOR_OUTPUT, RazorImu, RazorMode
from devices.serial_sensor import SerialSensor
from tests.devices.emulated_devices import (
    DETECT_BOUND_S,
    EVERY_SERIAL_SENSOR,
    EVERY_SESSION,
    PERIOD_S,
    STALL_TIMEOUT_S,
    TIMEOUT_S,
    EmulatedSensor,
    EmulatedStimulator,
)
from tests.waiting import wait_until

# --- the policy ---------------------------------------------------------------------------


def test_the_tenth_consecutive_error_faults_and_a_valid_record_ends_the_run() -> None:
    limit = DecodeErrorLimit()
    t_s = 0.0
    for _ in range(MAX_CONSECUTIVE_DECODE_ERRORS - 1):
        t_s += 0.2  # slow enough for the window: only the run counts
        assert limit.error(t_s) is None
    limit.valid()
    for _ in range(MAX_CONSECUTIVE_DECODE_ERRORS - 1):
        t_s += 0.2
        assert limit.error(t_s) is None
    reason = limit.error(t_s + 0.2)
    assert reason == "10 consecutive stretches of received bytes formed no valid frame"


def test_25_errors_within_the_window_fault_even_between_valid_records() -> None:
    limit = DecodeErrorLimit()
    spacing_s = DECODE_ERROR_WINDOW_S / MAX_DECODE_ERRORS_IN_WINDOW * 0.9
    reasons = []
    for index in range(MAX_DECODE_ERRORS_IN_WINDOW):
        limit.valid()
        reasons.append(limit.error(index * spacing_s))
    assert reasons[:-1] == [None] * (MAX_DECODE_ERRORS_IN_WINDOW - 1)
    assert reasons[-1] is not None
    assert reasons[-1].startswith("25 decode errors within 0.86 s")


def test_24_errors_per_window_between_valid_records_never_fault() -> None:
    limit = DecodeErrorLimit()
    spacing_s = DECODE_ERROR_WINDOW_S / (MAX_DECODE_ERRORS_IN_WINDOW - 1)
    for index in range(10 * MAX_DECODE_ERRORS_IN_WINDOW):
        limit.valid()
        assert limit.error(index * spacing_s * 1.001) is None


@pytest.mark.parametrize(
    "arguments",
    [{"max_consecutive": 0}, {"max_in_window": 0}, {"window_s": 0.0}],
)
def test_limits_must_be_positive(arguments: dict) -> None:
    with pytest.raises(ValueError, match="decode-error limits must be positive"):
        DecodeErrorLimit(**arguments)


# --- on the devices -------------------------------------------------------------------------

#: One error record per start byte: the header's fixed 0x81 is missing (ScienceMode 2), and not
#: an acknowledgement byte (ScienceMode 1).
STIMULATOR_GARBAGE = b"\xf0" * 40


@pytest.mark.parametrize("case", EVERY_SESSION, ids=[c.name for c in EVERY_SESSION])
def test_a_corrupt_link_stops_stimulation_and_latches_faulted(case: EmulatedStimulator) -> None:
    emu = case.emulator(seed=1)
    session = case.session(emu.start())
    try:
        session.connect(TIMEOUT_S)
        session.init([1, 2], PERIOD_S, TIMEOUT_S)
        session.update(case.pulses, TIMEOUT_S)
        emu.stop_received.clear()
        emu.send(STIMULATOR_GARBAGE)
        wait_until(lambda: session.state is DeviceState.FAULTED, DETECT_BOUND_S)
        assert emu.stop_received.wait(DETECT_BOUND_S)
        events = session.events()
        assert [e.kind for e in events if e.kind == "decode_errors"] == ["decode_errors"]
        assert "consecutive stretches" in events[-1].message
        assert session.counters.decode_errors >= MAX_CONSECUTIVE_DECODE_ERRORS
    finally:
        session.close()
        emu.stop()


SENSOR_GARBAGE = {
    # A false sync header every 12 bytes: each candidate frame fails its checksum.
    "emg": (b"\xa5\x5a" + b"\x00" * 10) * 60,
    "angle-encoder": (b"\xaa\x55" + b"\x00" * 10) * 60,
    # Text output, one malformed line each. (In binary output one implausible frame loses
    # synch and the parser skips everything until the next synch reply: garbage there ends in
    # STALLED, not in a run of error records.)
    "razor": b"#A-C=nan,0,0\r\n" * 60,
}


@pytest.mark.parametrize("case", EVERY_SERIAL_SENSOR, ids=[c.name for c in EVERY_SERIAL_SENSOR])
def test_a_corrupt_stream_latches_the_sensor_faulted(case: EmulatedSensor) -> None:
    emu = case.emulator(seed=1)
    path = emu.start()
    sensor: SerialSensor
    if case.name == "razor":
        sensor = RazorImu(
            path, output=SENSOR_OUTPUT[RazorMode.TEXT], stall_timeout_s=STALL_TIMEOUT_S
        )
    else:
        sensor = case.driver(path, stall_timeout_s=STALL_TIMEOUT_S)
    try:
        sensor.start(TIMEOUT_S)
        emu.send(SENSOR_GARBAGE[case.name])
        wait_until(lambda: sensor.state is DeviceState.FAULTED, DETECT_BOUND_S)
        assert sensor.fault is not None
        assert "the link is corrupt" in sensor.fault
    finally:
        sensor.stop()
        emu.stop()
