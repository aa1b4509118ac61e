"""Frame specs: the validated description of a framed sensor stream, the built-in specs and
spec files (TOML). The layout they describe, and its decoding, are in :mod:`devices.framed.codec`.

Kept apart from the codec so that reading a station configuration (which names specs) imports
no numpy: ``fes-station serve`` reads its station before it listens.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import Any, Literal

from devices.errors import ArgumentRangeError
from devices.framed.checksums import Checksum

#: Serial bits per byte with 8N1 framing (start + 8 data + stop).
BITS_PER_BYTE_8N1 = 10
TRIGGER_STIMULUS_BIT = 0x01


class SampleFormat(Enum):
    """Channel value encoding; ``value`` is (name, size in bytes)."""

    INT16 = ("int16", 2)
    INT24 = ("int24", 3)
    INT32 = ("int32", 4)
    FLOAT32 = ("float32", 4)

    @property
    def size(self) -> int:
        return self.value[1]


class ByteOrder(Enum):
    _value_: Literal["big", "little"]  # what int.to_bytes/from_bytes take
    BIG = "big"
    LITTLE = "little"


_COUNTER_SIZES = (0, 1, 2, 4)


@dataclass(frozen=True)
class FrameSpec:
    """A framed stream, validated on construction (see the module docstring for the layout).

    ``scale`` converts a channel value to ``unit`` (one entry per channel, or one number for
    all). Unknown fields are rejected by the dataclass constructor.
    """

    name: str
    sample_rate_hz: float
    channel_names: tuple[str, ...]
    sample_format: SampleFormat
    byte_order: ByteOrder
    scale: tuple[float, ...] | float
    unit: str
    sync: bytes
    samples_per_frame: int = 1
    counter_bytes: int = 0
    trigger: bool = False
    checksum: Checksum = Checksum.NONE
    _scales: tuple[float, ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ArgumentRangeError("name", self.name, "a non-empty string")
        rate = self.sample_rate_hz
        if isinstance(rate, bool) or not isinstance(rate, int | float) or not 0 < rate < math.inf:
            raise ArgumentRangeError("sample_rate_hz", rate, "a finite number > 0 Hz")
        names = self.channel_names
        if (
            not isinstance(names, tuple)
            or not names
            or not all(isinstance(n, str) and n for n in names)
            or len(set(names)) != len(names)
        ):
            raise ArgumentRangeError("channel_names", names, "a tuple of distinct non-empty names")
        if not isinstance(self.sample_format, SampleFormat):
            raise ArgumentRangeError("sample_format", self.sample_format, "a SampleFormat")
        if not isinstance(self.byte_order, ByteOrder):
            raise ArgumentRangeError("byte_order", self.byte_order, "a ByteOrder")
        scales = self.scale if isinstance(self.scale, tuple) else (self.scale,) * len(names)
        if len(scales) != len(names) or not all(
            isinstance(s, int | float) and not isinstance(s, bool) and math.isfinite(s) and s != 0
            for s in scales
        ):
            raise ArgumentRangeError(
                "scale", self.scale, f"a finite non-zero number, or {len(names)} of them"
            )
        object.__setattr__(self, "_scales", tuple(float(s) for s in scales))
        if not isinstance(self.unit, str) or not self.unit:
            raise ArgumentRangeError("unit", self.unit, "a non-empty unit string, e.g. 'uV'")
        if not isinstance(self.sync, bytes) or not self.sync:
            raise ArgumentRangeError("sync", self.sync, "one or more header bytes")
        if isinstance(self.samples_per_frame, bool) or not isinstance(self.samples_per_frame, int):
            raise ArgumentRangeError("samples_per_frame", self.samples_per_frame, "an integer ≥ 1")
        if self.samples_per_frame < 1:
            raise ArgumentRangeError("samples_per_frame", self.samples_per_frame, "an integer ≥ 1")
        if self.counter_bytes not in _COUNTER_SIZES or isinstance(self.counter_bytes, bool):
            raise ArgumentRangeError("counter_bytes", self.counter_bytes, "0, 1, 2 or 4")
        if not isinstance(self.trigger, bool):
            raise ArgumentRangeError("trigger", self.trigger, "True or False")
        if not isinstance(self.checksum, Checksum):
            raise ArgumentRangeError("checksum", self.checksum, "a Checksum")

    @property
    def scales(self) -> tuple[float, ...]:
        """Per-channel scale, physical unit per count."""
        return self._scales

    @property
    def sample_block_bytes(self) -> int:
        return len(self.channel_names) * self.sample_format.size + int(self.trigger)

    @property
    def frame_bytes(self) -> int:
        return (
            len(self.sync)
            + self.counter_bytes
            + self.samples_per_frame * self.sample_block_bytes
            + self.checksum.size
        )

    @property
    def bytes_per_second(self) -> float:
        return self.frame_bytes * self.sample_rate_hz / self.samples_per_frame

    @property
    def min_baud_8n1(self) -> float:
        """Lowest 8N1 baud rate that carries the stream (choose a standard rate ≥ 1.25× this)."""
        return self.bytes_per_second * BITS_PER_BYTE_8N1


#: Placeholder EMG amplifier: 2 channels at 4 kHz, 24-bit big-endian, stimulus-trigger byte,
#: 8 samples (2 ms) per 60-byte frame = 30 kB/s ≈ 300 kbaud, so 460 800 baud has 35 % margin
#: (docs/devices.md). Scale 4.5 V / 24 / (2²³ − 1) = 0.02235 µV per count is the Cyton ADS1299
#: formula at gain 24 (Cyton-Doc), to be replaced by the PhysioSense data sheet once known.
EMG_INT24_2CH_4KHZ = FrameSpec(
    name="generic-emg-int24-2ch-4k",
    sample_rate_hz=4000.0,
    channel_names=("emg_anterior_deltoid", "emg_posterior_deltoid"),
    sample_format=SampleFormat.INT24,
    byte_order=ByteOrder.BIG,
    scale=4.5e6 / 24 / (2**23 - 1),
    unit="uV",
    sync=b"\xa5\x5a",
    samples_per_frame=8,
    counter_bytes=1,
    trigger=True,
    checksum=Checksum.CRC8,
)

#: Placeholder absolute angle encoder for the exoskeleton's horizontal shoulder joint: 200 Hz,
#: int16 little-endian over one turn (2π / 2¹⁶ rad per count, ±π), 16-bit counter, CRC-16.
ANGLE_ENCODER_INT16_200HZ = FrameSpec(
    name="generic-angle-encoder-int16-200hz",
    sample_rate_hz=200.0,
    channel_names=("shoulder_horizontal_angle",),
    sample_format=SampleFormat.INT16,
    byte_order=ByteOrder.LITTLE,
    scale=2 * math.pi / 2**16,
    unit="rad",
    sync=b"\xaa\x55",
    counter_bytes=2,
    checksum=Checksum.CRC16,
)


#: The built-in stream descriptions, by the name used in the station configuration
#: (``driver = "framed-emg:<name>"`` / ``"framed-angle:<name>"``).
BUILTIN_SPECS: dict[str, FrameSpec] = {
    spec.name: spec for spec in (EMG_INT24_2CH_4KHZ, ANGLE_ENCODER_INT16_200HZ)
}


def builtin_spec(name: str) -> FrameSpec:
    """The built-in FrameSpec called ``name``; the error lists the known names."""
    try:
        return BUILTIN_SPECS[name]
    except KeyError:
        raise ArgumentRangeError("spec", name, ", ".join(sorted(BUILTIN_SPECS))) from None


# --- Specs from TOML files --------------------------------------------------------------------


class FrameSpecFileError(ValueError):
    """A frame-spec file is invalid; ``key`` names the entry to fix."""

    def __init__(self, source: str, key: str, reason: str) -> None:
        super().__init__(f"{source}: {key}: {reason}")
        self.source = source
        self.key = key
        self.reason = reason


#: The fields a spec file may set (every init field of FrameSpec) and the required ones.
_SPEC_KEYS = tuple(f.name for f in dataclasses.fields(FrameSpec) if f.init)
_REQUIRED_SPEC_KEYS = tuple(
    f.name
    for f in dataclasses.fields(FrameSpec)
    if f.init and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
)
#: Enum-valued fields by the names a file uses for them.
_SPEC_ENUMS: dict[str, dict[str, Enum]] = {
    "sample_format": {member.value[0]: member for member in SampleFormat},
    "byte_order": {member.value: member for member in ByteOrder},
    "checksum": {member.value[0]: member for member in Checksum},
}


def load_frame_spec(path: str | Path) -> FrameSpec:
    """Read and validate a frame-spec TOML file; errors name the file and the key."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as error:
        raise FrameSpecFileError(str(path), "file", f"cannot read it: {error.strerror}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise FrameSpecFileError(str(path), "file", f"not valid TOML: {error}") from None
    return frame_spec_from_mapping(data, source=str(path))


def frame_spec_from_mapping(data: Mapping[str, Any], *, source: str = "mapping") -> FrameSpec:
    """A :class:`FrameSpec` from parsed TOML (see the module docstring for the keys)."""
    for key in data:
        if key not in _SPEC_KEYS:
            raise FrameSpecFileError(source, key, f"unknown key; allowed: {', '.join(_SPEC_KEYS)}")
    for key in _REQUIRED_SPEC_KEYS:
        if key not in data:
            raise FrameSpecFileError(source, key, "missing; every spec names it")
    values = dict(data)
    for key, members in _SPEC_ENUMS.items():
        if key in values:
            if values[key] not in members:
                raise FrameSpecFileError(
                    source, key, f"must be one of {', '.join(members)}, got {values[key]!r}"
                )
            values[key] = members[values[key]]
    sync = values["sync"]
    if not isinstance(sync, list) or not all(
        isinstance(b, int) and not isinstance(b, bool) and 0 <= b <= 0xFF for b in sync
    ):
        raise FrameSpecFileError(
            source, "sync", f"must be an array of byte values, e.g. [0xA5, 0x5A], got {sync!r}"
        )
    values["sync"] = bytes(sync)
    for key in ("channel_names", "scale"):
        if isinstance(values.get(key), list):
            values[key] = tuple(values[key])
    try:
        return FrameSpec(**values)
    except ArgumentRangeError as error:
        raise FrameSpecFileError(source, error.argument, str(error)) from None
