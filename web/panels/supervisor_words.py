"""The supervisor's state in words (the meanings the exports and the live stream's legends give)."""

from __future__ import annotations

from server.code_legends import LEGENDS
from server.station_service import StationStatus

SUPERVISOR_MEANINGS = {str(code.code): code.meaning for code in LEGENDS["supervisor_state"].codes}


def supervisor_words(status: StationStatus) -> str:
    """e.g. ``faulted: a fault latched stimulation off; disarm, then re-arm``."""
    meaning = SUPERVISOR_MEANINGS.get(status.supervisor, "unknown state")
    return f"{status.supervisor}: {meaning}"


def faults_words(status: StationStatus) -> str:
    """The latched faults' messages, or that there are none."""
    return "; ".join(status.faults) if status.faults else "no fault"
