"""Serial sensor drivers: Razor IMU, framed EMG amplifier, framed angle encoder, fused angle.

Each driver opens its port with ``serial.serial_for_url``, decodes on a reader thread into a
bounded buffer and implements :mod:`devices.interfaces` (STYLE.md, Home Assistant: codec in
``devices.razor`` / ``devices.framing``, driver here, emulator in ``devices.emulators``).
"""

from devices.sensors.framed import (
    BUILTIN_SPECS,
    EncoderSample,
    FramedAngleEncoder,
    FramedEmgAmplifier,
    builtin_spec,
)
from devices.sensors.fused import FusedAngleSource, parse_gyro_axis
from devices.sensors.razor import ImuSample, RazorImu, RazorMode
from devices.sensors.serial_sensor import SampleBuffer, SerialSensor

__all__ = [
    "BUILTIN_SPECS",
    "EncoderSample",
    "FramedAngleEncoder",
    "FramedEmgAmplifier",
    "FusedAngleSource",
    "ImuSample",
    "RazorImu",
    "RazorMode",
    "SampleBuffer",
    "SerialSensor",
    "builtin_spec",
    "parse_gyro_axis",
]
