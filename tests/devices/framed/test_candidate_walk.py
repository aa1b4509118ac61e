"""The frame decoder that checks all candidates at once decodes exactly as one that checks
them one at a time.

The reference below is the decoder's earlier scan, kept here as the specification: search the
sync header from the current position, check the checksum of the frame it starts in Python,
abandon one byte on a mismatch. Both get the same streams (valid frames, headers with wrong
checksums, overlapping and truncated headers, noise, runs of garbage longer than one error
record) in the same chunks, and must return the same records, error records included.
"""

from __future__ import annotations

import itertools

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from devices.framed.candidates import checksums_match, sync_positions
from devices.framed.checksums import Checksum
from devices.framed.codec import (
    EMG_INT24_2CH_4KHZ,
    ByteOrder,
    Frame,
    FrameDecodeError,
    FrameDecoder,
    FrameSpec,
    SampleFormat,
    encode_frame,
)
from devices.stream_decoding import MAX_DISCARD_RECORD_BYTES

OUTSIDE = "bytes outside a frame (no sync header)"


class OneCandidateAtATime(FrameDecoder):
    """The reference: one ``find`` and one Python checksum per candidate."""

    def feed(self, data: bytes) -> list[Frame | FrameDecodeError]:
        buf = self._buffer
        buf += data
        out: list[Frame | FrameDecodeError] = []
        spec = self.spec
        sync, frame_size, checksum = spec.sync, spec.frame_bytes, spec.checksum
        position = 0
        size = len(buf)
        while position < size:
            start = buf.find(sync, position)
            if start != position:
                end = start if start >= 0 else max(position, size - len(sync) + 1)
                self._discards.add(buf, position, end, OUTSIDE, out)
                position = end
                if start < 0:
                    break
                continue
            self._discards.flush(out)
            if size - position < frame_size:
                break
            frame = bytes(buf[position : position + frame_size])
            body = frame[len(sync) : frame_size - checksum.size]
            if checksum.compute(body) != frame[frame_size - checksum.size :]:
                self._discards.add(buf, position, position + 1, "checksum mismatch", out)
                position += 1
                continue
            out.append(self._parse(frame))
            position += frame_size
        del buf[:position]
        return out


@st.composite
def specs(draw: st.DrawFn) -> FrameSpec:
    n_channels = draw(st.integers(1, 2))
    return FrameSpec(
        name="walk",
        sample_rate_hz=1000.0,
        channel_names=tuple(f"ch{i}" for i in range(n_channels)),
        sample_format=draw(st.sampled_from(SampleFormat)),
        byte_order=draw(st.sampled_from(ByteOrder)),
        scale=1.0,
        unit="u",
        # Repeating headers overlap themselves: "\xaa\xaa\xaa" holds two candidates.
        sync=draw(st.sampled_from([b"\xa5", b"\xa5\x5a", b"\xaa\xaa", b"\xaa\x55\x01"])),
        samples_per_frame=draw(st.integers(1, 3)),
        counter_bytes=draw(st.sampled_from([0, 1, 2])),
        trigger=draw(st.booleans()),
        checksum=draw(st.sampled_from(Checksum)),
    )


@st.composite
def pieces(draw: st.DrawFn, spec: FrameSpec) -> bytes:
    """One piece of a stream: a frame, a frame with a wrong byte, a header, part of a frame,
    noise, or a run of filler (after a header or not) about as long as one or two error
    records."""
    n_channels = len(spec.channel_names)
    frame = encode_frame(
        spec,
        [[float(draw(st.integers(-100, 100))) for _ in range(n_channels)]] * spec.samples_per_frame,
        counter=draw(st.integers(0, 255 if spec.counter_bytes else 0)),
        triggers=[draw(st.integers(0, 1))] * spec.samples_per_frame if spec.trigger else None,
    )
    kind = draw(st.sampled_from(["frame", "corrupt", "sync", "cut", "noise", "run"]))
    if kind == "frame":
        return frame
    if kind == "corrupt":
        at = draw(st.integers(0, len(frame) - 1))
        return frame[:at] + bytes([frame[at] ^ draw(st.integers(1, 255))]) + frame[at + 1 :]
    if kind == "sync":
        return spec.sync * draw(st.integers(1, 3))
    if kind == "cut":
        return frame[: draw(st.integers(1, len(frame) - 1))]
    if kind == "noise":
        return draw(st.binary(max_size=40))
    # Zeros would pass a checksum (theirs is zero): a header, then filler that fails it.
    header = draw(st.sampled_from([b"", spec.sync]))
    filler = draw(st.sampled_from([b"\x01", spec.sync[:1]]))
    near = MAX_DISCARD_RECORD_BYTES + draw(st.integers(-3, 3))
    return header + filler * draw(st.sampled_from([near, 2 * near]))


def _both(spec: FrameSpec, chunks: list[bytes], *, all_at_once: bool = False) -> tuple[list, list]:
    """The records of the decoder and of the reference; ``all_at_once``: the decoder walks
    even a short buffer with numpy (by default it walks those in Python)."""
    new, old = FrameDecoder(spec), OneCandidateAtATime(spec)
    if all_at_once:
        new.all_at_once_bytes = 0
    new_records = [r for chunk in chunks for r in new.feed(chunk)] + list(new.flush())
    old_records = [r for chunk in chunks for r in old.feed(chunk)] + list(old.flush())
    return new_records, old_records


@settings(max_examples=300)
@given(specs(), st.data(), st.booleans())
def test_all_at_once_decodes_like_one_candidate_at_a_time(
    spec: FrameSpec, data: st.DataObject, all_at_once: bool
) -> None:
    stream = b"".join(data.draw(st.lists(pieces(spec), max_size=12)))
    cuts = sorted(data.draw(st.lists(st.integers(0, len(stream)), max_size=6)))
    chunks = [stream[a:b] for a, b in itertools.pairwise([0, *cuts, len(stream)])]
    new_records, old_records = _both(spec, chunks, all_at_once=all_at_once)
    # repr: a float32 channel may decode garbage to NaN, which equals nothing, itself included
    assert repr(new_records) == repr(old_records)


def test_noise_with_a_false_header_every_half_frame_decodes_like_the_reference() -> None:
    spec = EMG_INT24_2CH_4KHZ
    noise = bytearray(np.random.default_rng(5).integers(0, 256, 200_000, dtype=np.uint8))
    for at in range(0, len(noise) - 1, spec.frame_bytes // 2):
        noise[at : at + 2] = spec.sync
    frame = encode_frame(spec, [[1.0, -2.0]] * 8, counter=7, triggers=[1] + [0] * 7)
    stream = bytes(noise[:100_000]) + frame + bytes(noise[100_000:])
    new_records, old_records = _both(spec, [stream[:150_001], stream[150_001:]])
    assert new_records == old_records
    assert sum(isinstance(r, Frame) for r in new_records) >= 1
    assert sum(isinstance(r, FrameDecodeError) for r in new_records) > 6000  # one per header


def test_sync_positions_include_overlapping_headers() -> None:
    data = np.frombuffer(b"\xaa\xaa\xaa\x00\xaa\xaa", dtype=np.uint8)
    assert sync_positions(data, b"\xaa\xaa").tolist() == [0, 1, 4]
    assert sync_positions(data[:1], b"\xaa\xaa").tolist() == []


def test_checksums_of_all_candidates_match_the_per_frame_checksums() -> None:
    rng = np.random.default_rng(9)
    data = rng.integers(0, 256, 5000, dtype=np.uint8)
    starts = np.arange(0, 5000 - 12, 7)
    for checksum in Checksum:
        body_end = 12 - checksum.size
        for start in starts[::3]:  # make every third candidate valid
            body = bytes(data[start + 2 : start + body_end])
            data[start + body_end : start + 12] = np.frombuffer(
                checksum.compute(body) or b"", dtype=np.uint8
            )
        frames = [bytes(data[s : s + 12]) for s in starts]
        expected = [checksum.compute(f[2:body_end]) == f[body_end:] for f in frames]
        found = checksums_match(data, starts, body_offset=2, frame_bytes=12, checksum=checksum)
        assert found.tolist() == expected
        if checksum is not Checksum.NONE:
            assert 0 < sum(expected) < len(expected)
