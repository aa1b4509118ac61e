"""Configurable framed serial streams for sensors without a public protocol (EMG, angle sensors).

The EMG amplifier (TU Berlin "PhysioSense") and the exoskeleton angle sensors have no published
protocol (docs/devices.md), so their streams are described by a
:class:`~devices.framed.spec.FrameSpec` — a frozen, validated dataclass — and handled by one
encoder (for emulators and tests) and one incremental decoder. A real device becomes a new spec;
a device with a structure this layout cannot express (stuffing, footer, variable length) becomes
one small subclass of :class:`FrameDecoder` overriding :meth:`FrameDecoder._valid_candidates` and/or
:meth:`FrameDecoder._parse`.

Byte layout of one frame (all fields fixed-size, no stuffing)::

    +------+---------+------------------------------------------------+----------+
    | sync | counter | samples_per_frame × sample block               | checksum |
    +------+---------+------------------------------------------------+----------+
    sample block = channel_0 | channel_1 | … | channel_{n-1} | [trigger]

=============  =================  ========================================================
Field          Size (bytes)       Meaning
=============  =================  ========================================================
sync           ``len(sync)`` ≥ 1  fixed header; the decoder searches for it to (re)synchronise
counter        0, 1, 2 or 4       frame counter, unsigned big-endian, wraps; gaps are reported
channel value  2, 3, 4 or 4       ``int16``/``int24``/``int32`` two's complement or ``float32``,
                                  in the spec's byte order; physical = value × ``scale[ch]``
trigger        0 or 1             per-sample status bits; bit 0 = stimulation pulse marker
checksum       0, 1, 1 or 2       none / XOR-8 / CRC-8 (poly 0x07, init 0) / CRC-16/XMODEM
                                  (poly 0x1021, init 0, big-endian) over counter … last sample
=============  =================  ========================================================

Without a checksum the sync header is the only protection: a corrupted frame is accepted. Use a
checksum for anything that feeds the control loop.

A spec can also be a TOML file (:func:`~devices.framed.spec.load_frame_spec`): one key per
FrameSpec field, enums by name, ``sync`` as an array of byte values; unknown keys are errors that
name the key (``tests/data/devices/emg_int16_2ch_4k.toml`` is an example)::

    name = "lab-emg-int16-2ch-4k"
    sample_rate_hz = 4000.0
    channel_names = ["emg_anterior_deltoid", "emg_posterior_deltoid"]
    sample_format = "int16"          # int16 | int24 | int32 | float32
    byte_order = "little"            # big | little
    scale = 0.5                      # unit per count: one number, or one per channel
    unit = "uV"
    sync = [0xA5, 0x5A]
    samples_per_frame = 8            # optional, default 1
    counter_bytes = 1                # optional: 0, 1, 2 or 4 (default 0)
    trigger = true                   # optional, default false
    checksum = "crc8-07"             # optional: none | xor8 | crc8-07 | crc16-xmodem
"""

from __future__ import annotations

import bisect
import math
import struct
from collections.abc import Sequence
from dataclasses import dataclass
from itertools import repeat
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from devices.errors import ArgumentRangeError
from devices.framed.candidates import checksums_match, sync_positions
from devices.framed.spec import (
    ByteOrder,
    FrameSpec,
    SampleFormat,
)
from devices.stream_decoding import MAX_DISCARD_RECORD_BYTES, DiscardedBytes


@dataclass(frozen=True)
class Frame:
    """One decoded frame: ``samples[i][ch]`` in the spec's unit, per-sample ``triggers``.

    ``dropped_frames`` counts the frames missing before this one according to the counter
    (0 for the first frame or without a counter).
    """

    counter: int | None
    samples: tuple[tuple[float, ...], ...]
    triggers: tuple[int, ...] | None
    dropped_frames: int


class FrameDecodeError(NamedTuple):
    """Bytes the decoder discarded, and why. Returned by :class:`FrameDecoder`, never raised.

    A named tuple, not a dataclass: noise with a false sync header every few bytes yields one
    per header, and tuples of a string and bytes are the cheapest record to make and to
    collect (the garbage collector stops tracking them).
    """

    reason: str
    data: bytes


def _value_limits(sample_format: SampleFormat) -> tuple[int, int]:
    bits = 8 * sample_format.size
    return -(1 << (bits - 1)), (1 << (bits - 1)) - 1


def encode_frame(
    spec: FrameSpec,
    samples: Sequence[Sequence[float]],
    *,
    counter: int = 0,
    triggers: Sequence[int] | None = None,
) -> bytes:
    """Encode ``samples_per_frame`` samples given in physical units (for emulators and tests).

    Integer formats round to the nearest count; a value beyond the format's range raises
    :class:`ArgumentRangeError` (the emulated device would clip, which would hide a test bug).
    """
    n_channels = len(spec.channel_names)
    if len(samples) != spec.samples_per_frame or any(len(s) != n_channels for s in samples):
        raise ArgumentRangeError(
            "samples",
            samples,
            f"{spec.samples_per_frame} samples of {n_channels} channel values each",
        )
    if spec.trigger != (triggers is not None) or (
        triggers is not None and len(triggers) != spec.samples_per_frame
    ):
        raise ArgumentRangeError(
            "triggers", triggers, f"{spec.samples_per_frame} values if the spec has a trigger"
        )
    counter_max = (1 << (8 * spec.counter_bytes)) - 1
    if isinstance(counter, bool) or not isinstance(counter, int) or not 0 <= counter <= counter_max:
        raise ArgumentRangeError("counter", counter, f"an integer 0…{counter_max}")
    body = bytearray(counter.to_bytes(spec.counter_bytes, "big"))
    low, high = _value_limits(spec.sample_format)
    order = spec.byte_order.value
    for index, sample in enumerate(samples):
        for channel, (value, scale) in enumerate(zip(sample, spec.scales, strict=True)):
            raw = value / scale
            if not math.isfinite(raw):
                raise ArgumentRangeError(f"samples[{index}][{channel}]", value, "a finite number")
            if spec.sample_format is SampleFormat.FLOAT32:
                body += struct.pack("<f" if order == "little" else ">f", raw)
                continue
            count = round(raw)
            if not low <= count <= high:
                raise ArgumentRangeError(
                    f"samples[{index}][{channel}]",
                    value,
                    f"{low * scale:.6g}…{high * scale:.6g} {spec.unit}",
                )
            body += count.to_bytes(spec.sample_format.size, order, signed=True)
        if triggers is not None:
            trigger = triggers[index]
            if isinstance(trigger, bool) or not isinstance(trigger, int) or not 0 <= trigger <= 255:
                raise ArgumentRangeError(f"triggers[{index}]", trigger, "an integer 0…255")
            body.append(trigger)
    return spec.sync + bytes(body) + spec.checksum.compute(bytes(body))


_OUTSIDE = "bytes outside a frame (no sync header)"
_FRAME, _FAILED, _INCOMPLETE = 0, 1, 2
"""What a candidate the decoder visits is: a frame, a failed check, or not yet complete."""


class FrameDecoder:
    """Incremental decoder: ``feed(bytes) -> list[Frame | FrameDecodeError]``, never raises.

    Searches for the sync header, takes ``frame_bytes`` bytes and checks the checksum. On a
    mismatch it abandons only the header's first byte and searches again from the next byte, so
    a real frame overlapping a false sync match is not lost. Discarded bytes are reported as one
    record when the next candidate header is found (or by :meth:`flush`), which makes the output
    independent of how the stream is split into chunks.
    """

    failure_reason = "checksum mismatch"
    """What a candidate that failed :meth:`_valid_candidates` is reported as."""
    all_at_once_bytes = 4096
    """Buffers at least this long are walked with numpy over all candidates at once, shorter
    ones (what one serial read brings) in Python, for which numpy's fixed cost per call is
    larger than the work."""

    def __init__(self, spec: FrameSpec) -> None:
        self.spec = spec
        self._buffer = bytearray()
        self._discards: DiscardedBytes[FrameDecodeError] = DiscardedBytes(FrameDecodeError)
        self._last_counter: int | None = None
        self._sample_offsets = [
            len(spec.sync) + spec.counter_bytes + i * spec.sample_block_bytes
            for i in range(spec.samples_per_frame)
        ]
        if spec.sample_format is SampleFormat.FLOAT32:
            order = "<" if spec.byte_order is ByteOrder.LITTLE else ">"
            self._float = struct.Struct(f"{order}{len(spec.channel_names)}f")

    def feed(self, data: bytes) -> list[Frame | FrameDecodeError]:
        """Add received bytes; return every frame and error record completed by them.

        Every candidate of the buffer (a sync header) and its check are found at once
        (:meth:`_walk`); the walk from candidate to candidate then only decides, in order,
        which become frames and which are reported, and the consumed bytes are dropped once
        per call, so one call costs time linear in its input however much garbage it holds.
        Consecutive failed candidates, each reported up to the next one, become their records
        in one step.
        """
        buf = self._buffer
        buf += data
        out: list[Frame | FrameDecodeError] = []
        frame_size = self.spec.frame_bytes
        held = bytes(buf)  # numpy reads and slices this copy; ``buf`` stays resizable
        visited, kinds, run_ends = self._walk(held)
        discards = self._discards
        position = 0
        i = 0
        while i < len(visited):
            start = visited[i]
            if start > position:
                discards.add(buf, position, start, _OUTSIDE, out)
            discards.flush(out)
            kind = kinds[i]
            if kind == _INCOMPLETE:  # kept for the next call
                position = start
                break
            if kind == _FRAME:
                out.append(self._parse(held[start : start + frame_size]))
                position = start + frame_size
                i += 1
                continue
            end = run_ends[i]
            if end > i:  # failed candidates each followed within one record by the next one
                runs = map(held.__getitem__, map(slice, visited[i:end], visited[i + 1 : end + 1]))
                # The named tuples made by tuple.__new__, in C: the class's own __new__ is a
                # Python function, a fifth of the cost of noise with a false header every half
                # frame.
                records = zip(repeat(self.failure_reason), runs)
                out.extend(map(tuple.__new__, repeat(FrameDecodeError), records))
                position = visited[end]
                i = end
                continue
            discards.add(buf, start, start + 1, self.failure_reason, out)
            position = start + 1
            i += 1
        else:
            # Keep a possible partial header at the end of the buffer.
            end = max(position, len(held) - len(self.spec.sync) + 1)
            if end > position:
                discards.add(buf, position, end, _OUTSIDE, out)
            position = end
        del buf[:position]
        return out

    def flush(self) -> list[FrameDecodeError]:
        """End of stream: report whatever is still buffered as discarded."""
        out: list[FrameDecodeError] = []
        self._discards.add(
            self._buffer, 0, len(self._buffer), "incomplete frame at end of stream", out
        )
        self._buffer.clear()
        self._discards.flush(out)
        return out

    def _walk(self, held: bytes) -> tuple[list[int], list[int], list[int]]:
        """The candidates the walk of :meth:`feed` visits, in order, up to the first that is
        incomplete: their positions, their kinds and, per candidate, where its run of failed
        candidates each reported up to the next one ends (itself if it starts none).

        The walk visits a frame's candidate and resumes at the frame's end, so candidates
        inside a frame are never visited; after a failed candidate it resumes one byte
        further, at the next candidate. So the frames are the valid candidates taken greedily
        from the start, and every other candidate outside them is visited as failed.
        """
        if len(held) < self.all_at_once_bytes:
            return self._walk_one_at_a_time(held)
        spec = self.spec
        frame_size = spec.frame_bytes
        array = np.frombuffer(held, dtype=np.uint8)
        starts = sync_positions(array, spec.sync)
        n_complete = int(np.searchsorted(starts, len(held) - frame_size, side="right"))
        valid = np.zeros(len(starts), dtype=bool)
        valid[:n_complete] = self._valid_candidates(array, starts[:n_complete])
        frames: list[int] = []
        free = 0
        for start in starts[valid].tolist():
            if start >= free:
                frames.append(start)
                free = start + frame_size
        framed = np.asarray(frames, dtype=starts.dtype)
        before = np.maximum(np.searchsorted(framed, starts, side="right") - 1, 0)
        frame_start = framed[before] if len(framed) else starts
        indices = np.flatnonzero((starts <= frame_start) | (starts >= frame_start + frame_size))
        kinds = np.where(valid[indices], _FRAME, _FAILED)
        incomplete = np.flatnonzero(indices >= n_complete)
        if len(incomplete):
            indices, kinds = indices[: incomplete[0] + 1], kinds[: incomplete[0] + 1]
            kinds[-1] = _INCOMPLETE
        visited = starts[indices]
        followed = np.zeros(len(visited), dtype=bool)
        followed[:-1] = np.diff(visited) < MAX_DISCARD_RECORD_BYTES
        stops = np.append(np.flatnonzero((kinds != _FAILED) | ~followed), len(visited))
        run_ends = stops[np.searchsorted(stops, np.arange(len(visited)))]
        return visited.tolist(), kinds.tolist(), run_ends.tolist()

    def _walk_one_at_a_time(self, held: bytes) -> tuple[list[int], list[int], list[int]]:
        """:meth:`_walk` in Python, for a short buffer (a serial read's few frames), where
        numpy's cost per call would outweigh the work; no run of failed candidates is made in
        one step."""
        sync, frame_size = self.spec.sync, self.spec.frame_bytes
        starts = []
        start = held.find(sync)
        while start >= 0:
            starts.append(start)
            start = held.find(sync, start + 1)
        n_complete = bisect.bisect_right(starts, len(held) - frame_size)
        array = np.frombuffer(held, dtype=np.uint8)
        valid = self._valid_candidates(array, np.array(starts[:n_complete], dtype=np.intp))
        visited: list[int] = []
        kinds: list[int] = []
        free = 0
        for k, start in enumerate(starts):
            if start < free:  # inside the last frame
                continue
            visited.append(start)
            if k >= n_complete:
                kinds.append(_INCOMPLETE)
                break
            if valid[k]:
                kinds.append(_FRAME)
                free = start + frame_size
            else:
                kinds.append(_FAILED)
        return visited, kinds, list(range(len(visited)))

    def _valid_candidates(
        self, array: NDArray[np.uint8], starts: NDArray[np.intp]
    ) -> NDArray[np.bool_]:
        """Per complete candidate frame at ``starts`` of the buffer ``array``: whether it is
        valid (its checksum matches), all at once. A failed one is reported with
        :attr:`failure_reason`."""
        spec = self.spec
        return checksums_match(
            array,
            starts,
            body_offset=len(spec.sync),
            frame_bytes=spec.frame_bytes,
            checksum=spec.checksum,
        )

    def _parse(self, frame: bytes) -> Frame:
        spec = self.spec
        counter = None
        dropped = 0
        if spec.counter_bytes:
            start = len(spec.sync)
            counter = int.from_bytes(frame[start : start + spec.counter_bytes], "big")
            if self._last_counter is not None:
                dropped = (counter - self._last_counter - 1) % (1 << (8 * spec.counter_bytes))
            self._last_counter = counter
        width, order = spec.sample_format.size, spec.byte_order.value
        n_channels = len(spec.channel_names)
        samples = []
        triggers = []
        for offset in self._sample_offsets:
            if spec.sample_format is SampleFormat.FLOAT32:
                raw: Sequence[float] = self._float.unpack_from(frame, offset)
            else:
                raw = [
                    int.from_bytes(frame[o : o + width], order, signed=True)
                    for o in range(offset, offset + n_channels * width, width)
                ]
            samples.append(tuple(r * s for r, s in zip(raw, spec.scales, strict=True)))
            if spec.trigger:
                triggers.append(frame[offset + n_channels * width])
        return Frame(counter, tuple(samples), tuple(triggers) if spec.trigger else None, dropped)
