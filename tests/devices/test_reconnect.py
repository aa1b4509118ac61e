"""Devices come back after their process restarts, without a new driver object.

Each test serves the device under a stable name, a symlink to the emulator's pty (as a station
file names a port), kills the emulator, checks that the driver reports the fault, starts a new
emulator behind the same name and re-arms (stimulator: ``init``) or restarts (sensor).
"""

from __future__ import annotations

from pathlib import Path

import pytest

from devices.interfaces import DeviceAbsent, DeviceState
from devices.reconnect import RECONNECT_ATTEMPTS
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


def _point(link: Path, target: str) -> None:
    link.unlink(missing_ok=True)
    link.symlink_to(target)


@pytest.mark.parametrize("case", EVERY_SESSION, ids=[c.name for c in EVERY_SESSION])
def test_a_stimulator_rearms_on_a_restarted_device_under_the_same_port_name(
    case: EmulatedStimulator, tmp_path: Path
) -> None:
    link = tmp_path / "stimulator"
    first = case.emulator(seed=1)
    _point(link, first.start())
    session = case.session(str(link))
    second = case.emulator(seed=2)
    try:
        session.connect(TIMEOUT_S)
        session.init([1, 2], PERIOD_S, TIMEOUT_S)
        session.update(case.pulses, TIMEOUT_S)
        first.disconnect()  # the device process dies: the host's port breaks
        wait_until(lambda: session.state is DeviceState.FAULTED, DETECT_BOUND_S)
        first.stop()
        # Still gone: the re-arm fails with the port's typed error, the state says why.
        link.unlink()
        with pytest.raises(DeviceAbsent, match=f"Cannot open {link}"):
            session.init([1, 2], PERIOD_S, TIMEOUT_S)
        assert session.state is DeviceState.ABSENT
        # Back under the same name: the next re-arm reconnects and stimulation can resume.
        _point(link, second.start())
        session.init([1, 2], PERIOD_S, TIMEOUT_S)
        session.update(case.pulses, TIMEOUT_S)
        assert session.state is DeviceState.STIMULATING
        assert session.counters.reconnects == 1
        # The link's loss is reported once; re-opening it is no error report.
        assert [event.kind for event in session.events()] == ["link_lost"]
    finally:
        session.close()
        first.stop()
        second.stop()
    assert case.pulse_command in [c.name for c in second.commands if c.accepted]


@pytest.mark.parametrize("case", EVERY_SERIAL_SENSOR, ids=[c.name for c in EVERY_SERIAL_SENSOR])
def test_a_sensor_reconnects_to_a_restarted_device_under_the_same_port_name(
    case: EmulatedSensor, tmp_path: Path
) -> None:
    link = tmp_path / case.name
    first = case.emulator(seed=1)
    _point(link, first.start())
    sensor = case.driver(str(link), stall_timeout_s=STALL_TIMEOUT_S)
    second = case.emulator(seed=2)
    try:
        sensor.start(TIMEOUT_S)
        first.disconnect()
        wait_until(lambda: sensor.state is DeviceState.FAULTED, DETECT_BOUND_S)
        first.stop()
        _point(link, second.start())
        sensor.reconnect(TIMEOUT_S)
        assert sensor.state is DeviceState.READY
    finally:
        sensor.stop()
        first.stop()
        second.stop()


def test_reconnecting_to_a_missing_port_gives_up_after_the_bounded_attempts(
    tmp_path: Path,
) -> None:
    case = EVERY_SERIAL_SENSOR[0]
    sensor = case.driver(str(tmp_path / "gone"))
    opened: list[float] = []
    start = sensor.start

    def counting_start(timeout_s: float) -> None:
        opened.append(timeout_s)
        start(timeout_s)

    sensor.start = counting_start  # type: ignore[method-assign]  # count the attempts
    with pytest.raises(DeviceAbsent, match="Cannot open"):
        sensor.reconnect(TIMEOUT_S)
    assert len(opened) == RECONNECT_ATTEMPTS
    assert sensor.state is DeviceState.ABSENT
