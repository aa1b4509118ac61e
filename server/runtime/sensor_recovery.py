"""Re-opening a lost sensor before a session arms, never while one stimulates.

A sensor whose link broke (its device process was killed, a USB cable pulled) latches FAULTED
and stays so: nothing reconnects by itself. The stimulator re-opens its link at its next
``init`` (the clinician's arming); the sensors are re-opened here, at the start of the next
session's runtime, i.e. while nothing ticks and nothing is armed. Each sensor that is not
streaming (FAULTED, ABSENT, WRONG_DEVICE) is stopped and started again under the bounded retry
policy of :mod:`devices.reconnect`, all sensors together within :data:`SENSOR_RECOVERY_TIMEOUT_S`
(the arming request's budget). A sensor that is still gone refuses the session with the
device's name and the last attempt's cause; a streaming or merely stalled sensor is left alone
(a stall clears by itself when data resumes, and the supervisor watches it on every tick).
"""

from __future__ import annotations

import time

from devices.interfaces import AngleSource, DeviceError, DeviceState, EmgAmplifier
from devices.reconnect import retry_open
from server.runtime.tick import StationDevices

SENSOR_RECOVERY_TIMEOUT_S = 1.0
"""Bound on re-opening every lost sensor of one arming together."""

_LOST_STATES = frozenset({DeviceState.FAULTED, DeviceState.ABSENT, DeviceState.WRONG_DEVICE})


class SensorNotRecovered(RuntimeError):
    """A lost sensor could not be re-opened: the session cannot arm (the message says which)."""


def recover_sensors(devices: StationDevices, timeout_s: float = SENSOR_RECOVERY_TIMEOUT_S) -> None:
    """Re-open every lost sensor of ``devices`` within ``timeout_s`` in total.

    Call only while no runtime ticks the devices. Raises :class:`SensorNotRecovered` naming the
    first sensor that stayed lost, its state before and the cause.
    """
    deadline = time.monotonic() + timeout_s
    sensors: tuple[tuple[str, EmgAmplifier | AngleSource], ...] = (
        ("EMG amplifier", devices.emg),
        ("angle source", devices.angle),
    )
    for name, sensor in sensors:
        lost = sensor.state
        if lost not in _LOST_STATES:
            continue
        sensor.stop()
        try:
            retry_open(sensor.start, max(0.0, deadline - time.monotonic()), f"the {name}")
        except DeviceError as error:
            raise SensorNotRecovered(
                f"the {name} was {lost.value} and could not be re-opened: {error}"
            ) from error
