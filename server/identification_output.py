"""Identification from a recorded session: its rows read into an identification record, the
result written as ``identification.json`` and a figure of measured against simulated θ.

The recording is the session export's CSV (server.export.csv_export: one row per tick, the
pipeline record's columns). The rows identified are the longest unbroken run of closed-loop
rows (``closed_loop`` = 1; every row when the column is absent) within the optional time window,
among the rows of an identification phase when the recording has some: the model's λ-loops
(eq. 7) hold only while the λ-controllers run, and the phase's excitation is what the fit needs.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from control_core.identification import IdentificationRecord, IdentificationResult
from control_core.pipeline import PHASE_CODES, PipelinePhase
from control_core.signals import SAMPLE_PERIOD_S
from server.input_error import InputError

REQUIRED_COLUMNS = ("theta", "r_lambda1", "r_lambda2", "lambda_hat1", "lambda_hat2")
OPTIONAL_COLUMNS = ("t", "theta_dot", "lambda_valid1", "lambda_valid2", "closed_loop")


def identification_columns(source: Path | str, names: Sequence[str]) -> list[str]:
    """The columns of ``names`` the identification reads (an InputError names a missing
    required one; ``source`` names the recording in it)."""
    for name in REQUIRED_COLUMNS:
        if name not in names:
            raise InputError(source, "missing column", line=1, field=name)
    return [name for name in (*REQUIRED_COLUMNS, *OPTIONAL_COLUMNS) if name in names]


PHASE_COLUMN = "phase"
"""The pipeline phase of each row: its code (a session export) or its name (a simulated
session's ``result.csv``); read as the code."""
_PHASE_NAMES = {phase.value: code for phase, code in PHASE_CODES.items()}


def _value(name: str, text: str) -> float:
    if name == PHASE_COLUMN and text.strip() in _PHASE_NAMES:
        return _PHASE_NAMES[text.strip()]
    return float(text)


def read_recording_csv(path: Path) -> dict[str, np.ndarray]:
    """The identification's columns of a session CSV (``nan`` = a lost tick), by name, and
    :data:`PHASE_COLUMN` if it has one."""
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as error:
        raise InputError(path, f"cannot read the file: {error}") from None
    reader = csv.reader(text.splitlines())
    header = [name.strip() for name in next(reader, [])]
    names = identification_columns(path, header)
    if PHASE_COLUMN in header:
        names.append(PHASE_COLUMN)
    wanted = {name: header.index(name) for name in names}
    values: dict[str, list[float]] = {name: [] for name in wanted}
    for line, row in enumerate(reader, start=2):
        if not row:
            continue
        if len(row) != len(header):
            raise InputError(path, f"expected {len(header)} values, got {len(row)}", line=line)
        for name, index in wanted.items():
            try:
                values[name].append(_value(name, row[index]))
            except ValueError:
                raise InputError(
                    path, f"not a number: {row[index].strip()!r}", line=line, field=name
                ) from None
    return {name: np.asarray(column, dtype=np.float64) for name, column in values.items()}


@dataclass(frozen=True, slots=True)
class SelectedRows:
    """The record of the rows identified and where they lie in the recording."""

    record: IdentificationRecord
    first_row: int
    """Index (0-based, header excluded) of the record's row 0 in the recording."""


def _longest_run(mask: np.ndarray) -> tuple[int, int]:
    """[start, stop) of the longest run of True in ``mask`` ((0, 0) if none)."""
    edges = np.diff(np.concatenate(([0], mask.astype(np.int8), [0])))
    starts, stops = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    if starts.size == 0:
        return 0, 0
    best = int(np.argmax(stops - starts))
    return int(starts[best]), int(stops[best])


def select_rows(
    path: Path | str,
    columns: Mapping[str, np.ndarray],
    *,
    start_s: float | None = None,
    end_s: float | None = None,
    phases: np.ndarray | None = None,
) -> SelectedRows:
    """The identification record of the recording's rows (module docstring); ``path`` names
    the recording in an InputError, whose line is that of the session's CSV export.

    ``phases``: the pipeline's phase code of each row; when some rows are of an
    identification phase, only those are taken (its excitation is what the fit needs)."""
    n = columns["theta"].size
    mask = np.ones(n, dtype=bool)
    if phases is not None:
        identifying = phases == PHASE_CODES[PipelinePhase.IDENTIFICATION]
        if identifying.any():
            mask &= identifying
    if "closed_loop" in columns:
        mask &= columns["closed_loop"] == 1.0
    if start_s is not None or end_s is not None:
        if "t" not in columns:
            raise InputError(path, "a time window needs the column 't'", field="t")
        t = columns["t"]
        mask &= (t >= (-math.inf if start_s is None else start_s)) & (
            t <= (math.inf if end_s is None else end_s)
        )
    first, stop = _longest_run(mask)
    if stop == first:
        raise InputError(path, "no closed-loop rows in the time window", field="closed_loop")
    rows = slice(first, stop)
    for name in ("theta", "theta_dot", "r_lambda1", "r_lambda2"):
        if name in columns:
            lost = ~np.isfinite(columns[name][rows])
            if lost.any():
                line = first + int(np.argmax(lost)) + 2  # 1-based, after the header
                raise InputError(
                    path, "a lost tick inside the identified rows", line=line, field=name
                )
    lambdas = []
    for i in (1, 2):
        lam = columns[f"lambda_hat{i}"][rows].copy()
        if f"lambda_valid{i}" in columns:
            lam[columns[f"lambda_valid{i}"][rows] != 1.0] = np.nan
        lambdas.append(lam)
    Ta = SAMPLE_PERIOD_S
    if "t" in columns and stop - first > 1:
        Ta = float(np.median(np.diff(columns["t"][rows])))
    record = IdentificationRecord(
        theta=columns["theta"][rows],
        r_lambda1=columns["r_lambda1"][rows],
        r_lambda2=columns["r_lambda2"][rows],
        lambda_hat1=lambdas[0],
        lambda_hat2=lambdas[1],
        theta_dot=columns["theta_dot"][rows] if "theta_dot" in columns else None,
        Ta=Ta,
    )
    return SelectedRows(record, first)


def write_identification(
    out: Path, result: IdentificationResult, selected: SelectedRows, source: str
) -> tuple[Path, Path | None]:
    """DIR/identification.json (the parameter-file fields, ``quality`` and the rows used) and,
    when the model was simulated, DIR/identification.png; returns both paths."""
    out.mkdir(parents=True, exist_ok=True)
    document = result.to_dict()
    record = selected.record
    document["source"] = {
        "recording": source,
        "first_row": selected.first_row,
        "rows": record.n_samples,
        "Ta": record.Ta,
        "velocity": "measured" if record.theta_dot is not None else "from the angle",
    }
    json_path = out / "identification.json"
    json_path.write_text(json.dumps(document, indent=2, allow_nan=False), encoding="utf-8")
    if result.validation_theta.size == 0:
        return json_path, None
    figure_path = out / "identification.png"
    _held_out_figure(result, selected, figure_path)
    return json_path, figure_path


def held_out_traces(
    result: IdentificationResult, selected: SelectedRows
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t, measured θ, simulated θ) of the held-out rows, t in s of the recording (row 0 at
    0): what the figure draws."""
    first = selected.first_row + result.validation_start
    t = (first + np.arange(result.validation_theta.size)) * selected.record.Ta
    return t, result.validation_theta, result.validation_simulated


def _held_out_figure(result: IdentificationResult, selected: SelectedRows, path: Path) -> None:
    import matplotlib as mpl  # noqa: PLC0415 - only a run that draws loads matplotlib

    mpl.use("Agg")  # files only: no display on a station server or in CI
    import matplotlib.pyplot as plt  # noqa: PLC0415

    t, measured, simulated = held_out_traces(result, selected)
    quality = result.quality
    fig, axes = plt.subplots(figsize=(9.0, 3.6), layout="constrained")
    axes.plot(t, measured, label="measured θ", linewidth=1.0)
    axes.plot(
        t,
        simulated,
        label="simulated θ (identified model)",
        linewidth=1.0,
        linestyle="--",
    )
    axes.set_xlabel("t [s]")
    axes.set_ylabel("θ [rad]")
    nrmse = "–" if quality.nrmse is None else f"{quality.nrmse:.3f}"
    axes.set_title(f"held-out rows: NRMSE {nrmse}, verdict {quality.verdict.value}")
    axes.legend(fontsize="small", loc="upper left", bbox_to_anchor=(1.01, 1.0))
    axes.grid(alpha=0.3)
    fig.savefig(path, dpi=130)
    plt.close(fig)
