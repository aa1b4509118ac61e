"""``fes-station identify``: a session CSV in the export's format (written by the exporter from
a simulated record) in, identification.json and the held-out figure out; poor records exit 1
with the reason, bad files exit 2 naming the column."""

from __future__ import annotations

import json
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pytest

from control_core.identification import IdentificationRecord
from control_core.parameters import PRESETS
from fes_station.cli import main
from server.export.csv_export import write_csv
from server.export.data import SessionMetadata
from tests.control_core.identification_records import simulated_record

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
TABLE_1B = PRESETS["table-1b"].plant
OPEN_LOOP_ROWS = 40
"""Rows before the λ-loops close (a calibration): the command must leave them out."""

METADATA = SessionMetadata(
    session_id=3,
    subject_code="S-003",
    station_id="station-a",
    state="finished",
    protocol={"kind": "identification"},
    parameter_snapshot={},
    created_at=datetime(2026, 3, 2, 9, 0, tzinfo=UTC),
)


def _export(record: IdentificationRecord, path: Path) -> Path:
    """The record as the session export's CSV, after ``OPEN_LOOP_ROWS`` open-loop rows."""
    lead = np.zeros(OPEN_LOOP_ROWS)
    n = OPEN_LOOP_ROWS + record.n_samples
    valid1 = np.isfinite(record.lambda_hat1)
    columns = {
        "t": np.arange(n) * record.Ta,
        "closed_loop": np.concatenate((lead, np.ones(record.n_samples))),
        "theta": np.concatenate((lead, record.theta)),
        "theta_dot": np.concatenate((lead, record.velocity())),
        "lambda_hat1": np.concatenate((lead + 0.9, np.where(valid1, record.lambda_hat1, 0.0))),
        "lambda_hat2": np.concatenate((lead + 0.9, record.lambda_hat2)),
        "lambda_valid1": np.concatenate((lead + 1.0, valid1.astype(float))),
        "lambda_valid2": np.ones(n),
        "r_lambda1": np.concatenate((lead, record.r_lambda1)),
        "r_lambda2": np.concatenate((lead, record.r_lambda2)),
    }
    write_csv(path, METADATA, columns, [])
    return path


def test_identify_writes_the_parameters_and_the_figure(tmp_path: Path, capsys) -> None:
    recording = _export(simulated_record(TABLE_1B, seed=21), tmp_path / "session.csv")
    assert main(["identify", str(recording), "--out", str(tmp_path / "out")]) == 0
    document = json.loads((tmp_path / "out" / "identification.json").read_text())
    fields = ["Km_J", "Rm_J", "theta_max1", "theta_max2", "ks1_J", "ks2_J", "a", "b1", "b2"]
    assert list(document)[: len(fields) + 1] == [*fields, "quality"]
    assert document["Km_J"] == pytest.approx(TABLE_1B.Km_J, rel=0.05)
    assert document["Rm_J"] == pytest.approx(TABLE_1B.Rm_J, rel=0.05)
    assert document["b1"] == pytest.approx(TABLE_1B.b1, abs=0.02)
    assert document["quality"]["verdict"] == "good"
    assert document["source"]["first_row"] == OPEN_LOOP_ROWS
    assert document["source"]["velocity"] == "measured"
    assert (tmp_path / "out" / "identification.png").read_bytes()[:8] == PNG_SIGNATURE
    assert "verdict: good" in capsys.readouterr().out


def test_a_record_without_muscle_2_exits_1_with_the_reason(tmp_path: Path, capsys) -> None:
    record = simulated_record(TABLE_1B, segments=("1", "1", "1"), seed=4)
    recording = _export(record, tmp_path / "session.csv")
    assert main(["identify", str(recording), "--out", str(tmp_path / "out")]) == 1
    document = json.loads((tmp_path / "out" / "identification.json").read_text())
    assert document["Km_J"] is None
    assert document["quality"]["verdict"] == "redo"
    assert not (tmp_path / "out" / "identification.png").exists()
    assert "verdict: redo — muscle 2 was not excited" in capsys.readouterr().out


def test_a_missing_column_exits_2_naming_it(tmp_path: Path, capsys) -> None:
    recording = tmp_path / "bad.csv"
    recording.write_text("t,theta,r_lambda1,r_lambda2,lambda_hat1\n0,0,0,0,0\n")
    assert main(["identify", str(recording), "--out", str(tmp_path / "out")]) == 2
    assert "field 'lambda_hat2': missing column" in capsys.readouterr().err
