"""Exports read back: CSV (+ JSON sidecar) and HDF5 exactly; EDF+/BDF+ parsed field by field
against the specifications (edfplus.info: EDF header, EDF+ §2.1.3, §2.2.1-2.2.4, BDF+) by a
reader written from them (tests/server/edf_reader.py), not from the writer, and read by an
independent library (edfio); and the DB-reading wrapper on SQLite and PostgreSQL."""

from __future__ import annotations

import csv
import json
from datetime import UTC, datetime
from pathlib import Path

import edfio
import h5py
import numpy as np
import pytest
from sqlalchemy.orm import Session, sessionmaker

from control_core.pipeline import PHASE_CODES
from devices.simulated import load_subject_config
from server.code_legends import legends_document
from server.db.models import SessionState, StimulationSession, User
from server.db.recording import append_emg_chunk, append_recording_chunk
from server.db.repository import add_event, transition_session
from server.export import (
    ExportEvent,
    ExportFormat,
    SessionMetadata,
    export_session,
    write_csv,
    write_edf,
    write_hdf5,
)
from server.export.edf import DEFAULT_SIGNALS
from server.simulation import run_session
from tests.server.edf_reader import TAL, field_text, parse_edf
from tests.server.recordings import open_session

TA_S = 0.036
LOST_TICK = 5
SNAPSHOT = {"Ta_s": TA_S, "controller": {"d": 0.5, "Tr_s": 0.3}}
METADATA = SessionMetadata(
    session_id=7,
    subject_code="S-001",
    station_id="station-a",
    state="finished",
    protocol={"kind": "default"},
    parameter_snapshot=SNAPSHOT,
    created_at=datetime(2026, 3, 2, 9, 0, tzinfo=UTC),
    started_at=datetime(2026, 3, 2, 9, 1, 30, tzinfo=UTC),
)
EVENTS = [
    ExportEvent(0.5, "armed", "armed by therapist", {"tick": 13}),
    ExportEvent(3.0, "fault", "λ̂ invalid\tfor 3 pulses", {"muscle": 1}),
    ExportEvent(4.25, "recording_dropped", "", None),
]


@pytest.fixture(scope="module")
def columns() -> dict[str, np.ndarray]:
    """20 s of a simulated session, with one lost tick (a NaN row, as the recorder saves it)."""
    result = run_session(load_subject_config("nominal"), seed=5, eemg_mode="feature", duration_s=20)
    table = {name: values.copy() for name, values in result.columns.items()}
    for values in table.values():
        values[LOST_TICK] = np.nan
    return table


def test_csv_reads_back_exactly_with_its_metadata(
    tmp_path: Path, columns: dict[str, np.ndarray]
) -> None:
    ticks, sidecar = write_csv(tmp_path / "session.csv", METADATA, columns, EVENTS)
    with ticks.open(newline="") as handle:
        rows = list(csv.reader(handle))
    assert rows[0] == list(columns)
    values = np.array([[float(value) for value in row] for row in rows[1:]])
    np.testing.assert_array_equal(values, np.column_stack(list(columns.values())))
    document = json.loads(sidecar.read_text())
    assert document["ticks_file"] == "session.csv"
    assert document["columns"] == list(columns)
    assert document["session"]["parameter_snapshot"] == SNAPSHOT
    assert document["session"]["started_at"] == "2026-03-02T09:01:30+00:00"
    assert document["events"] == [event.to_json() for event in EVENTS]
    assert document["legends"] == legends_document()
    assert document["legends"]["phase"]["codes"][3]["name"] == "angle_control"


def test_hdf5_reads_back_exactly_with_its_metadata(
    tmp_path: Path, columns: dict[str, np.ndarray]
) -> None:
    path = write_hdf5(tmp_path / "session.h5", METADATA, columns, EVENTS)
    with h5py.File(path, "r") as handle:
        assert list(handle["ticks"].attrs["columns"]) == list(columns)
        for name, values in columns.items():
            np.testing.assert_array_equal(handle["ticks"][name][()], values)
        assert handle.attrs["subject_code"] == "S-001"
        assert json.loads(handle.attrs["parameter_snapshot"]) == SNAPSHOT
        assert json.loads(handle.attrs["session"]) == METADATA.to_json()
        assert json.loads(handle.attrs["legends"]) == legends_document()
        phase = handle["ticks"]["phase"].attrs
        every_phase = [0.0, 1.0, 2.0, 3.0, 4.0, 5.0]  # idle … identification
        assert (phase["legend"], list(phase["codes"])) == ("phase", every_phase)
        assert list(phase["code_names"])[3] == "angle_control"
        assert "legend" not in handle["ticks"]["theta"].attrs
        events = handle["events"][()]
    assert [
        (row["t_s"], row["kind"].decode(), row["message"].decode(), json.loads(row["data"]))
        for row in events
    ] == [(event.t_s, event.kind, event.message, event.data) for event in EVENTS]


# --- the EDF+/BDF+ exports against the specifications ------------------------------------


@pytest.mark.parametrize("bdf", [False, True], ids=["edf+", "bdf+"])
def test_edf_and_bdf_files_follow_the_specification(
    tmp_path: Path, columns: dict[str, np.ndarray], bdf: bool
) -> None:
    sample_bytes, dmin, dmax = (3, -8388608, 8388607) if bdf else (2, -32768, 32767)
    path = write_edf(tmp_path / "session.edf", METADATA, columns, EVENTS, bdf=bdf)
    parsed = parse_edf(path.read_bytes(), sample_bytes)
    header, signals = parsed["header"], parsed["signals"]

    assert header["version"] == (b"\xffBIOSEMI" if bdf else b"0       ")
    assert field_text(header["reserved"]).startswith("BDF+C" if bdf else "EDF+C")
    assert field_text(header["patient"]) == "S-001 X X X"  # code, sex, birthdate, name
    assert field_text(header["recording"]).startswith("Startdate 02-MAR-2026 session-7 X ")
    assert field_text(header["startdate"]) == "02.03.26"
    assert field_text(header["starttime"]) == "09.01.30"
    duration = float(header["duration"])
    per_record = round(duration / TA_S)
    assert (duration, per_record) == (1.008, 28)  # whole ticks per record, about 1 s
    ticks = len(columns["t"])
    assert int(header["records"]) == -(-ticks // per_record)

    labels = [field_text(signal["label"]) for signal in signals]
    assert labels == [*DEFAULT_SIGNALS, "BDF Annotations" if bdf else "EDF Annotations"]
    units = {label: field_text(s["dimension"]) for label, s in zip(labels, signals, strict=True)}
    assert (units["theta"], units["charge_nC1"], units["lambda_hat1"]) == ("rad", "nC", "")
    for name, signal, digital in zip(DEFAULT_SIGNALS, signals, parsed["samples"], strict=False):
        assert (int(signal["dmin"]), int(signal["dmax"])) == (dmin, dmax)
        assert int(signal["samples"]) == per_record
        pmin, pmax = float(signal["pmin"]), float(signal["pmax"])
        assert pmin < pmax
        step = (pmax - pmin) / (dmax - dmin)
        physical = pmin + (digital - dmin) * step
        original = columns[name]
        finite = np.isfinite(original)
        assert np.abs(physical[:ticks][finite] - original[finite]).max() <= step
        assert (digital[:ticks][~finite] == dmin).all()  # the lost tick: no data
        assert (digital[ticks:] == dmin).all()  # the last record's padding

    annotation = signals[-1]
    assert (int(annotation["dmin"]), int(annotation["dmax"])) == (dmin, dmax)
    found: list[tuple[float, str]] = []
    for record, tal_bytes in enumerate(parsed["tals"]):
        # EDF+ §2.2.4: the first TAL of every record keeps its start time and has no text.
        keeping, rest = tal_bytes.split(b"\x14\x14\x00", 1)
        assert float(keeping) == pytest.approx(record * duration)
        assert keeping[:1] == b"+"
        # EDF+ §2.2.2: TALs follow one another, each ending in \x00; the rest is \x00 padding.
        tals = rest.rstrip(b"\x00").split(b"\x00") if rest.strip(b"\x00") else []
        for tal in tals:
            match = TAL.fullmatch(tal)
            assert match is not None, tal
            found.append((round(float(match.group(1)), 6), match.group(3).decode("utf-8")))

    assert sorted(found) == _expected_annotations(columns)


def _expected_annotations(columns: dict[str, np.ndarray]) -> list[tuple[float, str]]:
    """(onset s, text) of every annotation the export of ``columns`` and EVENTS must hold."""
    phase_names = {code: phase.value for phase, code in PHASE_CODES.items()}
    phase = columns["phase"]
    changes = np.flatnonzero(np.r_[True, phase[1:] != phase[:-1]])  # NaN differs from all
    expected: list[tuple[float, str]] = [
        (tick * TA_S, f"phase {phase_names.get(phase[tick], '?')}") for tick in changes
    ]
    start_s = columns["t"][0]
    (armed_row,) = np.flatnonzero(columns["tick"] == 13)  # placed by its tick, not its t_s
    expected += [
        (armed_row * TA_S, "armed: armed by therapist"),
        (3.0 - start_s, "fault: λ̂ invalid for 3 pulses"),
        (4.25 - start_s, "recording_dropped"),
        (len(columns["t"]) * TA_S, "end of recorded data"),
    ]
    return sorted((round(onset, 6), text) for onset, text in expected)


@pytest.mark.parametrize("bdf", [False, True], ids=["edf+", "bdf+"])
def test_edf_and_bdf_files_read_back_by_an_independent_reader(
    tmp_path: Path, columns: dict[str, np.ndarray], bdf: bool
) -> None:
    """edfio, a maintained EDF+/BDF+ library, reads what was recorded from both files."""
    path = write_edf(tmp_path / "session.edf", METADATA, columns, EVENTS, bdf=bdf)
    read = edfio.read_bdf(path) if bdf else edfio.read_edf(path)

    assert isinstance(read, edfio.Bdf if bdf else edfio.Edf)
    assert read.reserved == ("BDF+C" if bdf else "EDF+C")
    assert read.startdatetime == datetime(2026, 3, 2, 9, 1, 30)
    assert read.patient.code == "S-001"
    assert read.labels == DEFAULT_SIGNALS  # the annotation signal is not among them
    ticks = len(columns["t"])
    for name in DEFAULT_SIGNALS:
        signal = read.get_signal(name)
        assert signal.sampling_frequency == pytest.approx(1.0 / TA_S)
        assert signal.physical_dimension == {"theta": "rad", "theta_ref": "rad"}.get(
            name, "nC" if name.startswith("charge") else ""
        )
        step = (signal.physical_max - signal.physical_min) / (
            signal.digital_max - signal.digital_min
        )
        original = columns[name]
        finite = np.isfinite(original)
        data = signal.data
        assert np.abs(data[:ticks][finite] - original[finite]).max() <= step
        # The lost tick and the last record's padding are the digital minimum: no data.
        assert data[:ticks][~finite] == pytest.approx(signal.physical_min)
        assert data[ticks:] == pytest.approx(np.full(len(data) - ticks, signal.physical_min))
    found = sorted((round(note.onset, 6), note.text) for note in read.annotations)
    assert found == _expected_annotations(columns)


def test_a_saved_session_exports_in_every_format(
    tmp_path: Path,
    session_factory: sessionmaker[Session],
    clinician: User,
    subject_code: str,
    columns: dict[str, np.ndarray],
) -> None:
    session_id = open_session(session_factory, clinician, subject_code)
    names = list(columns)
    table = np.column_stack(list(columns.values()))
    with session_factory.begin() as db:
        stim_session = db.get_one(StimulationSession, session_id)
        for state in (SessionState.ARMED, SessionState.RUNNING, SessionState.FINISHED):
            transition_session(db, stim_session, state, actor=clinician)
        for sequence, first in enumerate(range(0, len(table), 27)):
            append_recording_chunk(
                db,
                session_id=session_id,
                sequence=sequence,
                first_tick=first,
                column_names=names,
                values=table[first : first + 27],
            )
        armed_at = datetime(2026, 3, 2, 9, 1, 31, 250000, tzinfo=UTC)
        add_event(
            db,
            session_id=session_id,
            t_s=1.0,
            kind="armed",
            data={"tick": 27},
            occurred_at=armed_at,
        )
        frames = np.sin(np.arange(len(table) * 2 * 144, dtype=np.float32) / 7.0) * 1e-3
        frames = frames.reshape(len(table), 2, 144)
        for sequence, first in enumerate(range(0, len(table), 27)):
            append_emg_chunk(
                db,
                session_id=session_id,
                sequence=sequence,
                first_tick=first,
                frames=frames[first : first + 27],
                sample_rate_hz=4000.0,
            )
    with session_factory() as db:
        written = {
            fmt: export_session(db, session_id, tmp_path / f"s.{fmt}", fmt) for fmt in ExportFormat
        }

    assert [path.name for path in written[ExportFormat.CSV]] == ["s.csv", "s.json"]
    document = json.loads((tmp_path / "s.json").read_text())
    assert document["session"]["state"] == "finished"
    assert document["session"]["parameter_snapshot"] == {"Ta_s": 0.036}
    assert document["events"] == [
        {
            "t_s": 1.0,
            "kind": "armed",
            "message": "",
            "data": {"tick": 27},
            "occurred_at": "2026-03-02T09:01:31.250000+00:00",
        }
    ]
    with h5py.File(tmp_path / "s.h5", "r") as handle:
        assert handle.attrs["session_id"] == session_id
        np.testing.assert_array_equal(handle["ticks"]["theta"][()], columns["theta"])
        [event] = handle["events"][()]
        assert (event["t_s"], event["occurred_at"].decode()) == (1.0, armed_at.isoformat())
    for fmt, sample_bytes in ((ExportFormat.EDF, 2), (ExportFormat.BDF, 3)):
        parsed = parse_edf((tmp_path / f"s.{fmt}").read_bytes(), sample_bytes)
        assert field_text(parsed["header"]["patient"]).startswith(subject_code)
        assert any(b"armed" in tal for tal in parsed["tals"])
    for fmt, sample_bytes in ((ExportFormat.EMG_EDF, 2), (ExportFormat.EMG_BDF, 3)):
        (path,) = written[fmt]
        assert path.name == f"s.{fmt.value}"
        parsed = parse_edf(path.read_bytes(), sample_bytes)
        labels = [field_text(signal["label"]) for signal in parsed["signals"]]
        assert labels[:2] == ["eEMG muscle 1", "eEMG muscle 2"]
        assert [int(signal["samples"]) for signal in parsed["signals"][:2]] == [28 * 144] * 2
        assert any(b"armed" in tal for tal in parsed["tals"])
