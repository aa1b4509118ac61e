"""HDF5 export (h5py): one dataset per column, the metadata as attributes, an events table.

Layout (``format`` attribute ``fes-station-hdf5/1``)::

    /                  attrs: format, session_id, subject_code, station_id, state,
                              first_tick, session, protocol, parameter_snapshot, legends
                              (JSON text; legends: :func:`server.code_legends.legends_document`)
    /ticks/<field>     float64 (n,), one per tick-record field; /ticks attrs: columns (order);
                       a coded field's attrs: legend (its name in ``legends``), codes,
                       code_names (the codes and their names, in order)
    /events            compound (t_s f8 = session time [s], kind str, message str,
                       data str = JSON, occurred_at str = UTC ISO 8601 or "")
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from server.code_legends import column_legend, legends_document
from server.export.data import Columns, ExportEvent, SessionMetadata, check_columns

HDF5_FORMAT = "fes-station-hdf5/1"
GZIP_LEVEL = 4
"""Moderate compression: per-tick signals compress well; level 4 keeps exports quick."""


def write_hdf5(
    path: Path, metadata: SessionMetadata, columns: Columns, events: Sequence[ExportEvent]
) -> Path:
    """Write the session to ``path`` (overwritten); returns it."""
    import h5py  # noqa: PLC0415 - imported by the first export, not by every server start

    length = check_columns(columns)
    text = h5py.string_dtype("utf-8")
    event_dtype = np.dtype(
        [("t_s", "<f8"), ("kind", text), ("message", text), ("data", text), ("occurred_at", text)]
    )
    with h5py.File(path, "w") as handle:
        handle.attrs["format"] = HDF5_FORMAT
        handle.attrs["session_id"] = metadata.session_id
        handle.attrs["subject_code"] = metadata.subject_code
        handle.attrs["station_id"] = metadata.station_id
        handle.attrs["state"] = metadata.state
        handle.attrs["first_tick"] = metadata.first_tick
        handle.attrs["session"] = json.dumps(metadata.to_json())
        handle.attrs["protocol"] = json.dumps(metadata.protocol)
        handle.attrs["parameter_snapshot"] = json.dumps(metadata.parameter_snapshot)
        handle.attrs["legends"] = json.dumps(legends_document())
        ticks = handle.create_group("ticks")
        ticks.attrs["columns"] = list(columns)
        for name, values in columns.items():
            dataset = ticks.create_dataset(
                name,
                data=np.asarray(values, dtype=np.float64),
                compression="gzip" if length else None,
                compression_opts=GZIP_LEVEL if length else None,
            )
            coded = column_legend(name)
            if coded is not None:
                legend_name, legend = coded
                dataset.attrs["legend"] = legend_name
                dataset.attrs["codes"] = np.array([float(c.code) for c in legend.codes])
                dataset.attrs["code_names"] = [c.name for c in legend.codes]
        table = np.array(
            [
                (
                    event.t_s,
                    event.kind,
                    event.message,
                    json.dumps(event.data),
                    event.to_json()["occurred_at"] or "",
                )
                for event in events
            ],
            dtype=event_dtype,
        )
        handle.create_dataset("events", data=table)
    return path
