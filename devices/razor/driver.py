"""Razor IMU driver (AHRS firmware v1.4.2) over a serial port: handshake, reader, gyro samples.

Protocol and parser: :mod:`devices.razor.codec` (docs/devices.md). The handshake is the
firmware's own C++ client's (Razor-FW ``C++/RazorAHRS.cpp``): send ``#s00`` every 200 ms until
``#SYNCH00\\r\\n`` comes back (the board resets when DTR toggles on open, so the first requests
may go unheard), then ``<output mode>#o1#oe0#s01`` and wait for ``#SYNCH01\\r\\n``; in binary
mode the byte after that reply starts a frame. Whenever the parser loses synch (implausible
binary frame) the reader sends a new ``#s<token>`` and the parser resumes at its reply.

For the fused joint angle the station needs the gyro, so the default outputs are the
calibrated sensor streams (``#oscb`` binary, ``#osct`` text); the angle outputs work as well.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from enum import StrEnum

import serial

from devices.interfaces import DeviceAbsent, DeviceFault, WrongDevice
from devices.razor.codec import (
    BAUD_RATE,
    ERRORS_OFF,
    OUTPUT_INTERVAL_S,
    STREAM_ON,
    Angles,
    AnglesAndMotion,
    ParseError,
    RazorOutput,
    RazorParser,
    Sensor,
    SensorVector,
    Synch,
    synch_request,
)
from devices.serial_sensor import SampleBuffer, SerialSensor

#: Interval between synch requests during the handshake and after a lost synch (Razor-FW
#: ``C++/RazorAHRS.cpp`` retries every 200 ms).
SYNCH_RETRY_S = 0.2
#: Token of the first synch request, which only proves that the firmware listens.
PROBE_TOKEN = b"00"
#: No sample for this long = STALLED: 5 output intervals (the notes' "stale" limit for the
#: control loop is 3 intervals = 60 ms; the driver reports, the supervisor decides).
DEFAULT_STALL_TIMEOUT_S = 5 * OUTPUT_INTERVAL_S
#: About 2 s of 50 Hz samples; a consumer that lags further loses the oldest.
BUFFER_SAMPLES = 100
#: Bytes kept while searching for a synch reply during the handshake.
_HANDSHAKE_WINDOW_BYTES = 4096


class RazorMode(StrEnum):
    """Wire format chosen in the station configuration."""

    BINARY = "binary"
    TEXT = "text"


#: The output selected for each mode: calibrated accelerometer, magnetometer and gyro.
SENSOR_OUTPUT = {
    RazorMode.BINARY: RazorOutput.BINARY_SENSORS_CALIBRATED,
    RazorMode.TEXT: RazorOutput.TEXT_SENSORS_CALIBRATED,
}


@dataclass(frozen=True, slots=True)
class ImuSample:
    """One output frame, stamped with the host's monotonic arrival time.

    Angle outputs fill ``angles``; sensor outputs fill ``accel_g`` and ``gyro_rad_s``
    (firmware axes: X forward, Y right, Z down); ``#ox`` fills all three.
    """

    t_s: float
    angles: Angles | None = None
    accel_g: tuple[float, float, float] | None = None
    gyro_rad_s: tuple[float, float, float] | None = None


class RazorImu(SerialSensor):
    """The Razor IMU on ``port`` (57600 8N1); ``read_samples`` drains the decoded frames."""

    device_label = "Razor IMU"

    def __init__(
        self,
        port: str,
        *,
        output: RazorOutput = SENSOR_OUTPUT[RazorMode.BINARY],
        baud_rate: int = BAUD_RATE,
        stall_timeout_s: float = DEFAULT_STALL_TIMEOUT_S,
    ) -> None:
        super().__init__(port, baud_rate=baud_rate, stall_timeout_s=stall_timeout_s)
        self.output = output
        self.parse_errors = 0
        """Malformed lines or implausible binary frames (each costs a resynch in binary)."""
        self.resyncs = 0
        """Synch replies received after the handshake (binary mode only)."""
        self._buffer: SampleBuffer[ImuSample] = SampleBuffer(BUFFER_SAMPLES)
        self._parser = RazorParser(output)
        self._token = 1
        self._synch_sent_s: float | None = None
        self._accel: tuple[float, float, float] | None = None

    @property
    def overflowed(self) -> int:
        """Samples lost because the consumer did not drain them in time."""
        return self._buffer.overflowed

    def read_samples(self, timeout_s: float) -> list[ImuSample]:
        """Every sample since the last call; waits up to ``timeout_s`` for one (else ``[]``)."""
        return self._buffer.drain(timeout_s)

    # --- handshake (calling thread) -----------------------------------------------------------

    def _handshake(self, port: serial.SerialBase, deadline: float) -> None:
        self._parser = RazorParser(self.output)
        self._buffer.clear()
        self._token = 1
        rest = self._await_synch(port, synch_request(PROBE_TOKEN), deadline)
        command = self.output.command + STREAM_ON + ERRORS_OFF
        token = self._next_token()
        rest = self._await_synch(port, command + synch_request(token), deadline, rest)
        # The reply itself goes to the parser: in binary mode it is what aligns the frames.
        self._decode(rest, time.monotonic())
        self.resyncs = 0

    def _await_synch(
        self, port: serial.SerialBase, request: bytes, deadline: float, received: bytes = b""
    ) -> bytes:
        """Send ``request`` every SYNCH_RETRY_S until its reply; the bytes from the reply on."""
        reply = b"#SYNCH" + request[-2:] + b"\r\n"
        window = bytearray(received)
        next_send = time.monotonic()
        timeout_s = deadline - time.monotonic()
        while True:
            now = time.monotonic()
            try:
                if now >= next_send:
                    port.write(request)
                    next_send = now + SYNCH_RETRY_S
                position = window.find(reply)
                if position >= 0:
                    return bytes(window[position:])
                if now >= deadline:
                    break
                data = self._read_some(port)
            except (OSError, serial.SerialException) as error:
                raise DeviceFault(
                    f"{self.port} failed during the handshake: {error} — check the cable"
                ) from None
            self.bytes_received += len(data)
            window += data
            del window[:-_HANDSHAKE_WINDOW_BYTES]
        if self.bytes_received == 0:
            raise DeviceAbsent(
                f"no answer on {self.port} within {timeout_s:.1f} s — is the Razor connected "
                "and powered?"
            )
        raise WrongDevice(
            f"{self.bytes_received} bytes arrived on {self.port} but no reply to "
            f"{request[-4:].decode('ascii', 'replace')!r} within {timeout_s:.1f} s — is it a "
            f"Razor with the AHRS firmware at {self.baud_rate} baud?"
        )

    def _next_token(self) -> bytes:
        token = f"{self._token % 100:02d}".encode("ascii")
        self._token += 1
        return token

    # --- reader thread -----------------------------------------------------------------------

    def _decode(self, data: bytes, t_s: float) -> None:
        for record in self._parser.feed(data):
            if isinstance(record, ParseError):
                self.parse_errors += 1
                self._decode_error(t_s)
            elif isinstance(record, Synch):
                self.resyncs += 1
                self._synch_sent_s = None
            else:
                self._sample(record, t_s)
        if not self._parser.synced and (
            self._synch_sent_s is None or t_s - self._synch_sent_s > SYNCH_RETRY_S
        ):
            self._synch_sent_s = t_s
            self._write(synch_request(self._next_token()))

    def _sample(self, record: object, t_s: float) -> None:
        if isinstance(record, Angles):
            sample = ImuSample(t_s, angles=record)
        elif isinstance(record, AnglesAndMotion):
            sample = ImuSample(
                t_s, angles=record.angles, accel_g=record.accel_g, gyro_rad_s=record.gyro_rad_s
            )
        elif isinstance(record, SensorVector) and record.calibrated:
            vector = (record.x, record.y, record.z)
            if record.sensor is Sensor.ACCEL:
                self._accel = vector
            # The firmware sends accel, mag, gyro in this order: the gyro completes a frame.
            if record.sensor is not Sensor.GYRO:
                return
            sample = ImuSample(t_s, accel_g=self._accel, gyro_rad_s=vector)
        else:
            return  # raw vectors of the "both" outputs, firmware errors, error counts
        self._buffer.put(sample)
        self._mark_valid(t_s)
