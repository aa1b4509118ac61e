"""The DB-reading wrappers: export a saved session in one of the formats."""

from __future__ import annotations

from enum import StrEnum
from pathlib import Path

from sqlalchemy.orm import Session

from server.db.recording import read_emg
from server.export.csv_export import write_csv
from server.export.data import load_session
from server.export.edf import write_edf
from server.export.emg_edf import write_emg_edf
from server.export.hdf5_export import write_hdf5


class ExportFormat(StrEnum):
    """The file formats a session can be exported to (and their file suffixes)."""

    CSV = "csv"
    HDF5 = "h5"
    EDF = "edf"
    BDF = "bdf"
    EMG_EDF = "emg.edf"
    """The raw eEMG frames at 4 kHz as EDF+ (16-bit), with the session's annotations."""
    EMG_BDF = "emg.bdf"
    """The raw eEMG frames at 4 kHz as BDF+ (24-bit), with the session's annotations."""


RAW_EMG_FORMATS = frozenset({ExportFormat.EMG_EDF, ExportFormat.EMG_BDF})
"""The formats of the raw eEMG (``emg_chunks``) rather than the per-tick recording."""


def export_session(db: Session, session_id: int, path: Path, fmt: ExportFormat) -> list[Path]:
    """Export session ``session_id`` to ``path`` as ``fmt``; returns the files written."""
    data = load_session(db, session_id)
    if fmt in RAW_EMG_FORMATS:
        emg = read_emg(db, session_id)
        bdf = fmt is ExportFormat.EMG_BDF
        return [write_emg_edf(path, data.metadata, emg, data.events, data.columns, bdf=bdf)]
    args = (path, data.metadata, data.columns, data.events)
    if fmt is ExportFormat.CSV:
        return list(write_csv(*args))
    if fmt is ExportFormat.HDF5:
        return [write_hdf5(*args)]
    return [write_edf(*args, bdf=fmt is ExportFormat.BDF)]
