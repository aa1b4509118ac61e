"""Recording (docs/architecture.md): the recorder thread from the ring buffer to the database."""

from server.recording.emg import EmgRecorder
from server.recording.recorder import (
    RECORDING_DROPPED,
    RECORDING_EVENT_KINDS,
    RECORDING_FAULT,
    RECORDING_OUTAGE,
    RUNTIME_CLOCK_FIELD,
    Recorder,
    RecorderConfig,
    RecorderStats,
    SessionEvent,
    save_events,
)

__all__ = [
    "RECORDING_DROPPED",
    "RECORDING_EVENT_KINDS",
    "RECORDING_FAULT",
    "RECORDING_OUTAGE",
    "RUNTIME_CLOCK_FIELD",
    "EmgRecorder",
    "Recorder",
    "RecorderConfig",
    "RecorderStats",
    "SessionEvent",
    "save_events",
]
