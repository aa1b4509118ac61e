"""The DB-reading wrappers: export a saved session in one of the formats."""

from __future__ import annotations

from enum import StrEnum
from pathlib import Path

from sqlalchemy.orm import Session

from server.export.csv_export import write_csv
from server.export.data import load_session
from server.export.edf import write_edf
from server.export.hdf5_export import write_hdf5


class ExportFormat(StrEnum):
    """The file formats a session can be exported to (and their file suffixes)."""

    CSV = "csv"
    HDF5 = "h5"
    EDF = "edf"
    BDF = "bdf"


def export_session(db: Session, session_id: int, path: Path, fmt: ExportFormat) -> list[Path]:
    """Export session ``session_id`` to ``path`` as ``fmt``; returns the files written."""
    data = load_session(db, session_id)
    args = (path, data.metadata, data.columns, data.events)
    if fmt is ExportFormat.CSV:
        return list(write_csv(*args))
    if fmt is ExportFormat.HDF5:
        return [write_hdf5(*args)]
    return [write_edf(*args, bdf=fmt is ExportFormat.BDF)]
