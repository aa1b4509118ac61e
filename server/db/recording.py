"""Crash-safe chunked recordings: every tick's record, as compressed float64 blocks.

The recorder commits one chunk per transaction, so a crash loses at most the chunk being written,
and the chunks already saved are complete and self-describing (column names, first tick, count).
"""

from __future__ import annotations

import zlib
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from sqlalchemy import select
from sqlalchemy.orm import Session

from server.db.errors import NotFoundError, RecordingError
from server.db.models import EmgChunk, RecordingChunk, StimulationSession

PAYLOAD_DTYPE = np.dtype("<f8")  # little-endian float64, whatever the host's byte order
# Fast compression: the recorder must keep up with the 36 ms tick on a small station PC.
ZLIB_LEVEL = 1


def encode_payload(values: NDArray[np.float64]) -> bytes:
    """Compress a (ticks × columns) float64 block, row-major."""
    return zlib.compress(np.ascontiguousarray(values, dtype=PAYLOAD_DTYPE).tobytes(), ZLIB_LEVEL)


def decode_payload(payload: bytes, tick_count: int, column_count: int) -> NDArray[np.float64]:
    """The (ticks × columns) block of a chunk; zlib's checksum detects a corrupted payload."""
    try:
        raw = zlib.decompress(payload)
    except zlib.error as error:
        raise RecordingError(f"corrupted recording chunk ({error})") from None
    values = np.frombuffer(raw, dtype=PAYLOAD_DTYPE)
    if values.size != tick_count * column_count:
        raise RecordingError(
            f"chunk holds {values.size} values, "
            f"expected {tick_count} ticks × {column_count} columns"
        )
    return values.reshape(tick_count, column_count).astype(np.float64)


def last_recording_chunk(db: Session, session_id: int) -> RecordingChunk | None:
    """The newest chunk of ``session_id``'s recording (where the next one must continue)."""
    return db.scalar(
        select(RecordingChunk)
        .where(RecordingChunk.session_id == session_id)
        .order_by(RecordingChunk.sequence.desc())
        .limit(1)
    )


def append_recording_chunk(
    db: Session,
    *,
    session_id: int,
    sequence: int,
    first_tick: int,
    column_names: Sequence[str],
    values: ArrayLike,
) -> RecordingChunk:
    """Append the next chunk of a session's recording (commit it right after, on its own).

    The chunk must continue the recording exactly: ``sequence`` one past the last chunk's,
    ``first_tick`` right after its last tick, and the same columns. Anything else means records
    were lost or duplicated, which :class:`RecordingError` reports instead of hiding.
    """
    block = np.asarray(values, dtype=np.float64)
    names = list(column_names)
    if block.ndim != 2 or block.shape[0] == 0 or block.shape[1] != len(names):
        raise RecordingError(
            f"values must be (ticks >= 1) × {len(names)} columns, got shape {block.shape}"
        )
    if len(set(names)) != len(names):
        raise RecordingError(f"duplicate column names in {names}")
    previous = last_recording_chunk(db, session_id)
    if previous is None:
        if db.get(StimulationSession, session_id) is None:
            raise NotFoundError(f"no session {session_id}")
        expected_sequence, expected_tick = 0, first_tick
    else:
        expected_sequence = previous.sequence + 1
        expected_tick = previous.first_tick + previous.tick_count
        if names != previous.column_names:
            raise RecordingError(
                f"chunk {sequence} has columns {names}, the recording has {previous.column_names}"
            )
    if (sequence, first_tick) != (expected_sequence, expected_tick):
        raise RecordingError(
            f"session {session_id}: expected chunk {expected_sequence} starting at tick "
            f"{expected_tick}, got chunk {sequence} starting at tick {first_tick}"
        )
    chunk = RecordingChunk(
        session_id=session_id,
        sequence=sequence,
        first_tick=first_tick,
        tick_count=block.shape[0],
        column_names=names,
        payload=encode_payload(block),
    )
    db.add(chunk)
    db.flush()
    return chunk


@dataclass(frozen=True, slots=True)
class Recording:
    """A session's recording read back: ``values[i]`` is tick ``first_tick + i``."""

    column_names: list[str]
    first_tick: int
    values: NDArray[np.float64]

    def column(self, name: str) -> NDArray[np.float64]:
        """One signal over the whole recording."""
        return self.values[:, self.column_names.index(name)]


def read_recording(db: Session, session_id: int) -> Recording:
    """Every saved chunk of ``session_id``, concatenated in tick order."""
    chunks = list(
        db.scalars(
            select(RecordingChunk)
            .where(RecordingChunk.session_id == session_id)
            .order_by(RecordingChunk.sequence)
        )
    )
    if not chunks:
        raise NotFoundError(f"session {session_id} has no recording")
    columns = chunks[0].column_names
    blocks = [decode_payload(chunk.payload, chunk.tick_count, len(columns)) for chunk in chunks]
    return Recording(
        column_names=columns, first_tick=chunks[0].first_tick, values=np.concatenate(blocks)
    )


# --- raw eEMG frames -------------------------------------------------------------------------

EMG_PAYLOAD_DTYPE = np.dtype("<f4")  # little-endian float32, whatever the host's byte order


def encode_emg_payload(frames: NDArray[np.float32]) -> bytes:
    """Compress a (ticks × channels × samples) float32 block, row-major."""
    block = np.ascontiguousarray(frames, dtype=EMG_PAYLOAD_DTYPE)
    return zlib.compress(block.tobytes(), ZLIB_LEVEL)


def decode_emg_payload(
    payload: bytes, ticks: int, channels: int, samples: int
) -> NDArray[np.float32]:
    """The (ticks × channels × samples) float32 block of an EMG chunk."""
    try:
        raw = zlib.decompress(payload)
    except zlib.error as error:
        raise RecordingError(f"corrupted eEMG chunk ({error})") from None
    values = np.frombuffer(raw, dtype=EMG_PAYLOAD_DTYPE)
    if values.size != ticks * channels * samples:
        raise RecordingError(
            f"eEMG chunk holds {values.size} samples, "
            f"expected {ticks} ticks × {channels} channels × {samples} samples"
        )
    return values.reshape(ticks, channels, samples).astype(np.float32)


def last_emg_chunk(db: Session, session_id: int) -> EmgChunk | None:
    """The newest eEMG chunk of ``session_id`` (where the next one must continue)."""
    return db.scalar(
        select(EmgChunk)
        .where(EmgChunk.session_id == session_id)
        .order_by(EmgChunk.sequence.desc())
        .limit(1)
    )


def append_emg_chunk(
    db: Session,
    *,
    session_id: int,
    sequence: int,
    first_tick: int,
    frames: ArrayLike,
    sample_rate_hz: float,
) -> EmgChunk:
    """Append the next chunk of a session's raw eEMG (commit it right after, on its own).

    ``frames`` is (ticks × channels × samples). Like :func:`append_recording_chunk`, the chunk
    must continue the saved ones exactly (``sequence``, ``first_tick``) with the same shape of
    frame and sample rate; anything else is a :class:`RecordingError`.
    """
    block = np.asarray(frames, dtype=np.float32)
    if block.ndim != 3 or 0 in block.shape:
        raise RecordingError(
            f"frames must be (ticks >= 1) × channels × samples, got shape {block.shape}"
        )
    if not sample_rate_hz > 0:
        raise RecordingError(f"sample rate must be > 0 Hz, got {sample_rate_hz}")
    ticks, channels, samples = block.shape
    previous = last_emg_chunk(db, session_id)
    if previous is None:
        if db.get(StimulationSession, session_id) is None:
            raise NotFoundError(f"no session {session_id}")
        expected_sequence, expected_tick = 0, first_tick
    else:
        expected_sequence = previous.sequence + 1
        expected_tick = previous.first_tick + previous.tick_count
        saved = (previous.channel_count, previous.samples_per_frame, previous.sample_rate_hz)
        if (channels, samples, sample_rate_hz) != saved:
            raise RecordingError(
                f"eEMG chunk {sequence} has {channels} channels × {samples} samples at "
                f"{sample_rate_hz} Hz, the recording has {saved[0]} × {saved[1]} at {saved[2]} Hz"
            )
    if (sequence, first_tick) != (expected_sequence, expected_tick):
        raise RecordingError(
            f"session {session_id}: expected eEMG chunk {expected_sequence} starting at tick "
            f"{expected_tick}, got chunk {sequence} starting at tick {first_tick}"
        )
    chunk = EmgChunk(
        session_id=session_id,
        sequence=sequence,
        first_tick=first_tick,
        tick_count=ticks,
        channel_count=channels,
        samples_per_frame=samples,
        sample_rate_hz=float(sample_rate_hz),
        payload=encode_emg_payload(block),
    )
    db.add(chunk)
    db.flush()
    return chunk


@dataclass(frozen=True, slots=True)
class EmgRecording:
    """A session's raw eEMG read back: ``frames[i, c]`` is muscle ``c + 1`` at tick
    ``first_tick + i`` (sample 0 = its stimulus; NaN = no frame)."""

    first_tick: int
    sample_rate_hz: float
    frames: NDArray[np.float32]

    @property
    def ticks(self) -> int:
        return self.frames.shape[0]

    @property
    def channels(self) -> int:
        return self.frames.shape[1]

    @property
    def samples_per_frame(self) -> int:
        return self.frames.shape[2]


def has_emg(db: Session, session_id: int) -> bool:
    """Whether ``session_id`` has any raw eEMG saved."""
    return last_emg_chunk(db, session_id) is not None


def read_emg(db: Session, session_id: int) -> EmgRecording:
    """Every saved eEMG chunk of ``session_id``, concatenated in tick order."""
    chunks = list(
        db.scalars(
            select(EmgChunk).where(EmgChunk.session_id == session_id).order_by(EmgChunk.sequence)
        )
    )
    if not chunks:
        raise NotFoundError(f"session {session_id} has no raw eEMG recording")
    blocks = [
        decode_emg_payload(c.payload, c.tick_count, c.channel_count, c.samples_per_frame)
        for c in chunks
    ]
    return EmgRecording(
        first_tick=chunks[0].first_tick,
        sample_rate_hz=chunks[0].sample_rate_hz,
        frames=np.concatenate(blocks),
    )
