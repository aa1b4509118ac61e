"""The raw eEMG recorder: the frames of the runtime's :class:`EmgRing` into ``emg_chunks``.

A sibling of :class:`~server.recording.recorder.Recorder` with the same two threads, cadence
(a chunk at most every ``chunk_ticks`` ticks ≈ 1 s or ``flush_interval_s``), retries, bounded
buffer and flush on stop; only what a chunk is differs: ticks × 2 muscles × 144 float32
samples (:func:`server.db.recording.append_emg_chunk`). A tick whose frames never reach the
database (ring overrun, buffer full) is saved as NaN frames and named in a
``recording_dropped`` event (``data.stream = "emg"``). A feature-level amplifier delivers no
frames: the ring stays empty and nothing is written.
"""

from __future__ import annotations

import logging

import numpy as np
from sqlalchemy.orm import Session

from control_core.signals import SAMPLE_PERIOD_S
from server.db.recording import append_emg_chunk, last_emg_chunk
from server.recording.recorder import (
    RECORDING_DROPPED,
    Recorder,
    RecorderConfig,
    SessionEvent,
    SessionFactory,
)
from server.runtime.emg_ring import EmgRing
from server.session_clock import SessionClock

logger = logging.getLogger(__name__)

EMG_STREAM = "emg"
"""``data.stream`` of the events this recorder writes."""


class EmgRecorder(Recorder):
    """Records ``ring``'s raw eEMG frames to the session ``session_id``."""

    def __init__(
        self,
        ring: EmgRing,
        session_id: int,
        session_factory: SessionFactory,
        *,
        config: RecorderConfig | None = None,
        session_clock: SessionClock | None = None,
    ) -> None:
        super().__init__(
            ring,
            session_id,
            session_factory,
            config=config,
            start_tick=0,
            session_clock=session_clock,
        )
        self.emg_ring = ring

    def _resume(self, db: Session) -> tuple[int, int]:
        last = last_emg_chunk(db, self.session_id)
        return (0 if last is None else last.sequence + 1), 0

    def _append_chunk(self, db: Session, sequence: int, first: int, rows: np.ndarray) -> None:
        ring = self.emg_ring
        frames = np.asarray(rows, dtype=np.float32).reshape(len(rows), ring.channels, ring.samples)
        append_emg_chunk(
            db,
            session_id=self.session_id,
            sequence=sequence,
            first_tick=self._tick_of(first),
            frames=frames,
            sample_rate_hz=ring.sample_rate_hz,
        )

    def _tick_of(self, sequence: int) -> int:
        first_tick = self.emg_ring.first_tick
        return sequence + (0 if first_tick is None else first_tick)

    def _time_of(self, row: np.ndarray, sequence: int) -> float:  # noqa: ARG002
        return self._tick_of(sequence) * SAMPLE_PERIOD_S

    def _event_dropped(self, first: int, count: int, reason: str, t_s: float) -> None:
        tick = self._tick_of(first)
        message = (
            f"raw eEMG of ticks {tick}..{tick + count - 1} was lost ({reason}); saved as NaN frames"
        )
        logger.error("eEMG recorder of session %d: %s", self.session_id, message)
        self._events.append(
            SessionEvent(
                t_s,
                RECORDING_DROPPED,
                message,
                {"first_tick": tick, "count": count, "reason": reason, "stream": EMG_STREAM},
            )
        )
