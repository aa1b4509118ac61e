"""SparkFun 9DOF Razor IMU with the Razor AHRS firmware (v1.4.2 / v1.4.2.1) — stream parser, no I/O.

Source: ``Razor-AHRS/razor-9dof-ahrs``, ``Arduino/Razor_AHRS/Razor_AHRS.ino`` (header comment,
constants) and ``Output.ino`` (output formats), cited as *Razor-FW*; docs/devices.md.
Serial link: 57600 baud 8N1, no flow control; one output frame every 20 ms (50 Hz).

Outputs understood, and the units of the samples produced from them:

=============================  ==========================================  =====================
Firmware output                Bytes on the wire                           Sample (units)
=============================  ==========================================  =====================
``#ot`` angles, text           ``#YPR=y,p,r\\r\\n`` (degrees, 2 decimals)   :class:`Angles` (rad)
``#ox`` angles + motion, text  ``#YPRAG=y,p,r,ax,ay,az,gx,gy,gz\\r\\n``     :class:`AnglesAndMotion`
                               (deg; accel 256 = 1 g; gyro rad/s)          (rad, g, rad/s)
``#osct``/``#osrt``/``#osbt``  ``#A-C=x,y,z`` ``#M-C=…`` ``#G-C=…`` lines  :class:`SensorVector`
                               (``-R`` raw); "both" = raw then calibrated
``#ob`` angles, binary         3 × float32 little-endian = 12 bytes        :class:`Angles` (rad)
``#oscb``/``#osrb``            9 × float32 LE = 36 bytes: acc, mag, gyr    3 × SensorVector
``#osbb``                      72 bytes: raw 36 then calibrated 36         6 × SensorVector
``#s<xy>`` synch request       reply ``#SYNCH<xy>\\r\\n``                   :class:`Synch`
``#oe1`` errors on             ``!ERR: reading <sensor>\\r\\n``             :class:`FirmwareError`
``#oec`` error counts          ``#AMG-ERR:a,m,g\\r\\n``                     :class:`ErrorCounts`
=============================  ==========================================  =====================

Sensor units: accelerometer in g (firmware counts / 256, the firmware's "1G reference"; raw
values are uncalibrated), gyroscope in rad/s (counts × 0.06957 °/s, the ITG-3200 gain; the
calibrated value has the averaged offset removed), magnetometer in firmware units (raw counts, or
calibrated values scaled to about 100 = calibrated field strength). Angles follow the firmware's
axes (X forward, Y right, Z down; yaw clockwise, pitch nose-up, roll right-wing-down).

Binary output has no header: as the firmware's C++ client does, the host sends ``#s<xy>`` and the
byte after ``#SYNCH<xy>\\r\\n`` starts a frame. The parser stays in step by checking every frame
(finite values, angles within their atan2/asin ranges, sensors within ±65536 counts); an
implausible frame loses synch, and the parser then waits for the next synch reply — the driver
should send a new synch request when :attr:`RazorParser.synced` turns false.
"""

from __future__ import annotations

import math
import re
import struct
from dataclasses import dataclass
from enum import Enum

from devices.stream_decoding import DiscardedBytes

# --- Firmware constants (Razor-FW Razor_AHRS.ino) -------------------------------------------
BAUD_RATE = 57600
OUTPUT_INTERVAL_S = 0.020
#: "1G reference" in accelerometer counts (``GRAVITY``).
ACCEL_COUNTS_PER_G = 256.0
#: ITG-3200 gain in °/s per count (``GYRO_GAIN``).
GYRO_GAIN_DEG_S_PER_COUNT = 0.06957
#: Euler angle ranges produced by the firmware's atan2/asin (DCM ``Euler_angles``), in degrees,
#: with a margin for float32 rounding of ±180.
YAW_ROLL_LIMIT_DEG = 180.01
PITCH_LIMIT_DEG = 90.01
#: Plausibility bound for sensor values: int16 ADC readings scaled by factors near 1.
SENSOR_ABS_MAX = 65536.0
#: Longest text line we wait for; the longest firmware line (#YPRAG) is about 100 bytes.
MAX_LINE_BYTES = 160
#: Unsynchronised binary bytes are reported in records of at most this size.

SYNCH_PREFIX = b"#SYNCH"
_SYNCH_REPLY_BYTES = len(SYNCH_PREFIX) + 2 + 2
_LINE_END = b"\r\n"
_ERROR_PREFIX = b"!ERR"
_NUMBER = re.compile(r"[-+]?\d+(?:\.\d*)?")

# Host commands (Razor-FW header comment); they need no newline and may be concatenated.
STREAM_OFF = b"#o0"
STREAM_ON = b"#o1"
ERRORS_OFF = b"#oe0"
ERRORS_ON = b"#oe1"
REQUEST_FRAME = b"#f"


def synch_request(token: bytes) -> bytes:
    """``#s<xy>``: ask for the reply ``#SYNCH<xy>\\r\\n`` (``token`` = 2 arbitrary bytes)."""
    if len(token) != 2:
        raise ValueError(f"a synch token is exactly 2 bytes, got {token!r}; use e.g. b'01'")
    return b"#s" + token


class RazorOutput(Enum):
    """Output formats; ``value`` is (command to select it, binary frame size or 0 for text)."""

    TEXT_ANGLES = (b"#ot", 0)
    TEXT_ANGLES_AND_MOTION = (b"#ox", 0)
    TEXT_SENSORS_CALIBRATED = (b"#osct", 0)
    TEXT_SENSORS_RAW = (b"#osrt", 0)
    TEXT_SENSORS_BOTH = (b"#osbt", 0)
    BINARY_ANGLES = (b"#ob", 12)
    BINARY_SENSORS_CALIBRATED = (b"#oscb", 36)
    BINARY_SENSORS_RAW = (b"#osrb", 36)
    BINARY_SENSORS_BOTH = (b"#osbb", 72)

    @property
    def command(self) -> bytes:
        return self.value[0]

    @property
    def frame_bytes(self) -> int:
        return self.value[1]


class Sensor(Enum):
    ACCEL = "A"
    MAG = "M"
    GYRO = "G"


_SENSOR_UNITS = {Sensor.ACCEL: "g", Sensor.MAG: "firmware units", Sensor.GYRO: "rad/s"}


@dataclass(frozen=True)
class Angles:
    """Yaw, pitch, roll in rad (firmware axes)."""

    yaw_rad: float
    pitch_rad: float
    roll_rad: float


@dataclass(frozen=True)
class AnglesAndMotion:
    """The ``#YPRAG`` line: angles (rad), calibrated acceleration (g), gyro rates (rad/s)."""

    angles: Angles
    accel_g: tuple[float, float, float]
    gyro_rad_s: tuple[float, float, float]


@dataclass(frozen=True)
class SensorVector:
    """One sensor's x, y, z; ``unit`` is g (accel), rad/s (gyro) or firmware units (mag)."""

    sensor: Sensor
    calibrated: bool
    x: float
    y: float
    z: float

    @property
    def unit(self) -> str:
        return _SENSOR_UNITS[self.sensor]


@dataclass(frozen=True)
class Synch:
    """Reply to a synch request; in binary mode the next byte starts a frame."""

    token: bytes


@dataclass(frozen=True)
class FirmwareError:
    """``!ERR: …`` message from the firmware (a sensor could not be read)."""

    message: str


@dataclass(frozen=True)
class ErrorCounts:
    """``#AMG-ERR`` reply: sensor read errors since start-up."""

    accel: int
    mag: int
    gyro: int


@dataclass(frozen=True)
class ParseError:
    """Bytes that could not be parsed, and why. Returned by the parser, never raised."""

    reason: str
    data: bytes


Sample = Angles | AnglesAndMotion | SensorVector | Synch | FirmwareError | ErrorCounts


def _is_partial(buf: bytearray, at: int, prefix: bytes, complete_length: int) -> bool:
    """True if ``buf[at:]`` may still become a complete ``prefix``-led item of that length."""
    return len(buf) - at < complete_length and prefix.startswith(bytes(buf[at : at + len(prefix)]))


class _MalformedError(Exception):
    """Internal: a line failed a check; carries the reason."""


def _angles_from_degrees(yaw: float, pitch: float, roll: float) -> Angles:
    if not (
        abs(yaw) <= YAW_ROLL_LIMIT_DEG
        and abs(pitch) <= PITCH_LIMIT_DEG
        and abs(roll) <= YAW_ROLL_LIMIT_DEG
    ):
        raise _MalformedError(f"angles ({yaw}, {pitch}, {roll})° outside the firmware's ranges")
    return Angles(math.radians(yaw), math.radians(pitch), math.radians(roll))


def _sensor_vector(sensor: Sensor, calibrated: bool, values: tuple[float, ...]) -> SensorVector:
    if any(abs(v) > SENSOR_ABS_MAX for v in values):
        raise _MalformedError(f"{sensor.name} values {values} beyond ±{SENSOR_ABS_MAX:g} counts")
    if sensor is Sensor.ACCEL:
        values = tuple(v / ACCEL_COUNTS_PER_G for v in values)
    elif sensor is Sensor.GYRO:
        values = tuple(math.radians(v * GYRO_GAIN_DEG_S_PER_COUNT) for v in values)
    return SensorVector(sensor, calibrated, *values)


def _numbers(text: str, count: int) -> tuple[float, ...]:
    fields = text.split(",")
    if len(fields) != count:
        raise _MalformedError(f"expected {count} comma-separated values, got {len(fields)}")
    # Strict pattern: the firmware prints "-142.28"; "nan", "inf" and "ovf" are rejected.
    if not all(_NUMBER.fullmatch(field) for field in fields):
        raise _MalformedError(f"non-numeric or non-finite value in {text!r}")
    return tuple(float(field) for field in fields)


def _parse_line(line: bytes) -> Sample:
    try:
        text = line.decode("ascii")
    except UnicodeDecodeError:
        raise _MalformedError("non-ASCII bytes in a text line") from None
    if text.startswith("!ERR"):
        return FirmwareError(text)
    if text.startswith("#AMG-ERR:"):
        counts = _numbers(text.removeprefix("#AMG-ERR:"), 3)
        if not all(c.is_integer() and c >= 0 for c in counts):
            raise _MalformedError("error counts must be non-negative integers")
        return ErrorCounts(*(int(c) for c in counts))
    if not text.startswith("#") or "=" not in text:
        raise _MalformedError("a line must look like #KEY=v1,v2,…")
    key, _, values = text[1:].partition("=")
    if key == "YPR":
        return _angles_from_degrees(*_numbers(values, 3))
    if key == "YPRAG":
        v = _numbers(values, 9)
        accel = _sensor_vector(Sensor.ACCEL, True, v[3:6])
        if any(abs(g) > SENSOR_ABS_MAX for g in v[6:9]):
            raise _MalformedError(f"gyro rates {v[6:9]} rad/s are implausible")
        return AnglesAndMotion(
            _angles_from_degrees(*v[:3]), (accel.x, accel.y, accel.z), (v[6], v[7], v[8])
        )
    if len(key) == 3 and key[1] == "-" and key[0] in "AMG" and key[2] in "CR":
        return _sensor_vector(Sensor(key[0]), key[2] == "C", _numbers(values, 3))
    raise _MalformedError(f"unknown output key {key!r}")


class RazorParser:
    """Incremental parser: ``feed(bytes) -> list[Sample | ParseError]``, never raises.

    Text mode: line based; malformed lines (garbage, wrong field count, NaN/inf/ovf, angles out
    of range) become :class:`ParseError` records and parsing resumes at the next line. Binary
    mode: frames are read only after a synch reply (see the module docstring); synch replies and
    ``!ERR`` lines interleaved with binary frames are recognised because their first bytes, read
    as float32, are far outside every plausible value.
    """

    def __init__(self, output: RazorOutput = RazorOutput.TEXT_ANGLES) -> None:
        self._output = output
        self._buffer = bytearray()
        self._synced = output.frame_bytes == 0
        self._discards: DiscardedBytes[ParseError] = DiscardedBytes(ParseError)
        #: Bytes at the buffer's start already parsed in the current :meth:`feed`.
        self._consumed = 0

    @property
    def output(self) -> RazorOutput:
        return self._output

    @property
    def synced(self) -> bool:
        """False while a binary stream waits for a synch reply (send :func:`synch_request`)."""
        return self._synced

    def feed(self, data: bytes) -> list[Sample | ParseError]:
        """Add received bytes; return every sample and error record completed by them.

        The scan runs by offset (a line is searched for its newline over at most
        :data:`MAX_LINE_BYTES` bytes) and drops the consumed bytes once per call, so one call
        costs time linear in its input.
        """
        buf = self._buffer
        buf += data
        out: list[Sample | ParseError] = []
        binary = self._output.frame_bytes > 0
        position: int | None = 0
        while position is not None and position < len(buf):
            if _is_partial(buf, position, SYNCH_PREFIX, _SYNCH_REPLY_BYTES):
                break
            if buf.startswith(SYNCH_PREFIX, position):
                position = self._synch_reply(position, out)
            elif binary and not self._synced:
                position = self._skip_to_synch(position, out)
            elif binary and _is_partial(buf, position, _ERROR_PREFIX, len(_ERROR_PREFIX)):
                break
            elif binary and not buf.startswith(_ERROR_PREFIX, position):
                position = self._binary_frame(position, out)
            else:
                position = self._text_line(position, out)
        del buf[: self._consumed]
        self._consumed = 0
        return out

    def flush(self) -> list[ParseError]:
        """End of stream: report whatever is still buffered."""
        out: list[Sample | ParseError] = []
        self._discard(0, len(self._buffer), out)
        self._buffer.clear()
        self._discards.flush(out)
        return [record for record in out if isinstance(record, ParseError)]

    def _consume(self, end: int) -> int:
        """Mark ``buffer[:end]`` consumed (deleted at the end of :meth:`feed`); returns ``end``."""
        self._consumed = end
        return end

    def _synch_reply(self, at: int, out: list[Sample | ParseError]) -> int:
        """Consume the complete synch reply at offset ``at``."""
        self._discards.flush(out)
        reply = bytes(self._buffer[at : at + _SYNCH_REPLY_BYTES])
        if reply.endswith(_LINE_END):
            out.append(Synch(reply[len(SYNCH_PREFIX) : len(SYNCH_PREFIX) + 2]))
            self._synced = True
            return self._consume(at + _SYNCH_REPLY_BYTES)
        # Not a reply, but a real one may start inside these bytes (junk that ends in "#SYNCH"
        # before the reply): drop only the bytes before the next "#".
        next_start = reply.find(b"#", 1)
        end = at + (next_start if next_start > 0 else _SYNCH_REPLY_BYTES)
        out.append(ParseError("synch reply not ended by \\r\\n", bytes(self._buffer[at:end])))
        return self._consume(end)

    def _skip_to_synch(self, at: int, out: list[Sample | ParseError]) -> int | None:
        """Unsynchronised binary stream: drop bytes up to the next synch reply, if any."""
        buf = self._buffer
        position = buf.find(SYNCH_PREFIX, at + 1)
        # Keep a possible partial "#SYNCH" at the end of the buffer for the next feed.
        keep_from = position if position >= 0 else max(at + 1, len(buf) - len(SYNCH_PREFIX))
        self._discard(at, keep_from, out)
        self._consume(keep_from)
        return keep_from if position >= 0 else None

    def _discard(self, start: int, end: int, out: list[Sample | ParseError]) -> None:
        self._discards.add(
            self._buffer, start, end, "binary stream outside synch (no synch reply yet)", out
        )

    def _binary_frame(self, at: int, out: list[Sample | ParseError]) -> int | None:
        size = self._output.frame_bytes
        if len(self._buffer) - at < size:
            return None
        frame = bytes(self._buffer[at : at + size])
        values = struct.unpack(f"<{size // 4}f", frame)
        try:
            if not all(math.isfinite(v) for v in values):
                raise _MalformedError("non-finite value")
            if self._output is RazorOutput.BINARY_ANGLES:
                samples: list[Sample] = [_angles_from_degrees(*values)]
            else:
                samples = []
                for block in range(size // 36):
                    calibrated = self._output is RazorOutput.BINARY_SENSORS_CALIBRATED or block == 1
                    for index, sensor in enumerate(Sensor):
                        offset = 9 * block + 3 * index
                        samples.append(
                            _sensor_vector(sensor, calibrated, values[offset : offset + 3])
                        )
        except _MalformedError as error:
            out.append(ParseError(f"synch lost, implausible binary frame: {error}", frame))
            self._synced = False
            return self._consume(at + size)
        out.extend(samples)
        return self._consume(at + size)

    def _text_line(self, at: int, out: list[Sample | ParseError]) -> int | None:
        buf = self._buffer
        end = buf.find(b"\n", at, at + MAX_LINE_BYTES + 1)
        if end < 0:
            if len(buf) - at > MAX_LINE_BYTES:
                out.append(ParseError("line too long", bytes(buf[at : at + MAX_LINE_BYTES])))
                return self._consume(at + MAX_LINE_BYTES)
            return None
        raw = bytes(buf[at : end + 1])
        self._consume(end + 1)
        line = raw.rstrip(b"\r\n")
        try:
            result = _parse_line(line)
        except _MalformedError as error:
            out.append(ParseError(str(error), raw))
            return end + 1
        out.append(result)
        return end + 1
