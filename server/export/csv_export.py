"""CSV export: one row per tick, a header of field names, and a JSON sidecar.

The sidecar (same name, ``.json``) holds what a CSV cannot: the session, the parameter
snapshot, the protocol, the legends of the coded columns (``legends``: code -> name and
meaning, :mod:`server.code_legends`) and the event log (CSV alone has no metadata).
Values are written with Python's shortest round-trip representation, so reading them back
gives the recorded float64 exactly (lost ticks read back as ``nan``).
"""

from __future__ import annotations

import csv
import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from server.export.data import (
    Columns,
    ExportEvent,
    SessionMetadata,
    check_columns,
    metadata_document,
)

CSV_FORMAT = "fes-station-csv/1"


def sidecar_path(path: Path) -> Path:
    """Where the metadata of the CSV file ``path`` goes."""
    return path.with_suffix(".json")


def write_csv(
    path: Path, metadata: SessionMetadata, columns: Columns, events: Sequence[ExportEvent]
) -> tuple[Path, Path]:
    """Write ``path`` (the ticks) and its sidecar; returns both paths."""
    check_columns(columns)
    names = list(columns)
    table = np.column_stack([np.asarray(columns[name], dtype=np.float64) for name in names])
    with path.open("w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle)
        writer.writerow(names)
        writer.writerows([repr(value) for value in row] for row in table.tolist())
    document = {"format": CSV_FORMAT, "ticks_file": path.name}
    document |= metadata_document(metadata, names, events)
    sidecar = sidecar_path(path)
    sidecar.write_text(json.dumps(document, indent=2, allow_nan=False), encoding="utf-8")
    return path, sidecar
