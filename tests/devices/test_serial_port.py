"""Opening ports: every error is DeviceAbsent in one line, and a port opens again after a close.

The reconnect tests open an emulator's pty the way ``fes-station devices check`` run twice
does: a second session on the same port after the first one closed.
"""

from __future__ import annotations

import termios
from typing import Any

import pytest
import serial

from devices import serial_port
from devices.interfaces import DeviceAbsent, DeviceState
from devices.rehastim2.session import RehaStim2Session
from devices.serial_port import open_port
from tests.devices.emulated_devices import (
    EVERY_SERIAL_SENSOR,
    EVERY_SESSION,
    PERIOD_S,
    TIMEOUT_S,
    EmulatedSensor,
    EmulatedStimulator,
)

PORT_ERRORS = [
    termios.error(22, "Invalid argument"),
    OSError(5, "Input/output error"),
    ValueError("Invalid parity"),
    serial.SerialException("could not open port"),
]


@pytest.mark.parametrize("case", EVERY_SESSION, ids=[c.name for c in EVERY_SESSION])
def test_a_stimulator_connects_again_after_the_previous_session_closed(
    case: EmulatedStimulator,
) -> None:
    emu = case.emulator(seed=1)
    path = emu.start()
    try:
        for _ in range(3):
            session = case.session(path)
            try:
                session.connect(TIMEOUT_S)
                session.init([1, 2], PERIOD_S, TIMEOUT_S)
                session.update(case.pulses, TIMEOUT_S)
                assert session.state is DeviceState.STIMULATING
            finally:
                session.close()
    finally:
        emu.stop()
    updates = [c for c in emu.commands if c.name == case.pulse_command and c.accepted]
    assert len(updates) >= 3


@pytest.mark.parametrize("case", EVERY_SERIAL_SENSOR, ids=[c.name for c in EVERY_SERIAL_SENSOR])
def test_a_sensor_starts_again_after_it_stopped(case: EmulatedSensor) -> None:
    emu = case.emulator(seed=1)
    sensor = case.driver(emu.start())
    try:
        for _ in range(3):
            sensor.start(TIMEOUT_S)
            assert sensor.state is DeviceState.READY
            sensor.stop()
    finally:
        sensor.stop()
        emu.stop()


@pytest.mark.parametrize("error", PORT_ERRORS, ids=lambda e: type(e).__name__)
def test_every_port_error_is_device_absent_in_one_line(
    monkeypatch: pytest.MonkeyPatch, error: Exception
) -> None:
    def failing(*_args: Any, **_kwargs: Any) -> serial.Serial:
        raise error

    monkeypatch.setattr(serial_port.serial, "serial_for_url", failing)
    session = RehaStim2Session("/dev/ttyUSB7")
    with pytest.raises(DeviceAbsent, match="Cannot open /dev/ttyUSB7 for the RehaStim 2") as info:
        session.connect(0.5)
    assert "\n" not in str(info.value)
    assert type(error).__name__ in str(info.value)
    assert session.state is DeviceState.ABSENT  # not left CONNECTING
    sensor = EVERY_SERIAL_SENSOR[0].driver("/dev/ttyUSB8")
    with pytest.raises(DeviceAbsent, match="Cannot open /dev/ttyUSB8"):
        sensor.start(0.5)
    assert sensor.state is DeviceState.ABSENT


def test_a_refused_parity_change_is_opened_by_way_of_another_baud_rate(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    real = serial.serial_for_url
    calls: list[int] = []

    def refusing(url: str, *, do_not_open: bool = False, **settings: Any) -> serial.Serial:
        calls.append(settings["baudrate"])
        if not do_not_open:  # as tcsetattr on such a pty: EINVAL at the unchanged baud rate
            raise termios.error(22, "Invalid argument")
        return real(url, do_not_open=True, **settings)

    monkeypatch.setattr(serial_port.serial, "serial_for_url", refusing)
    port = open_port("loop://", {"baudrate": 460800, "parity": serial.PARITY_EVEN}, "test")
    try:
        assert port.is_open
        assert (port.baudrate, port.parity) == (460800, serial.PARITY_EVEN)
        assert calls == [460800, 9600]
    finally:
        port.close()
