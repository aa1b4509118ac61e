"""``examples/scripted_session.py`` run as a researcher runs it: a subprocess against a real
``fes-station serve`` (simulated devices, its own data directory, free loopback ports), with
accounts made by ``fes-station users create``."""

from __future__ import annotations

import csv
import io
import json
import os
import subprocess
import sys
import zipfile
from collections.abc import Iterator
from itertools import groupby
from pathlib import Path
from typing import Any

import httpx
import pytest

from control_core.parameters import parameter_set_to_mapping
from devices.simulated import load_subject_config
from devices.station import DEFAULT_SUBJECT
from server.simulation import true_parameters
from tests.server.api_settings import PASSWORD
from tests.server.serve_process import FES_STATION, Served, serving

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "examples" / "scripted_session.py"
MODEL = ROOT / "examples" / "simulated-subject-model.json"
CLINICIAN, RESEARCHER = "ana", "rosa"

RUN_DEADLINE_S = 180.0
"""Bound on one run of the example (about 30 s: the session's 27 s of protocol in real time)."""

LEVELS = [0.0, 0.1, 0.0, -0.1, 0.0]
STEP_S = 3.0
"""The example's default profile: θ_ref levels [rad], each held for STEP_S."""
PERIOD_S = 0.036

SETTLED_S = 2.0
"""When θ_nom has settled: the nominal response of the controller's poles (−3 and −4 rad/s)
to a step has 1 − 4e^(−3t) + 3e^(−4t) of it left, under 1 % after 2 s."""
TRACKING_TOLERANCE_RAD = 0.02
"""How far θ may stay from a level once θ_nom has settled: the simulated subject's friction,
fatigue and sensor noise, which the model does not know, left at most 0.0032 rad in our runs;
0.02 rad (1.1°, a fifth of a step) allows for late ticks on a loaded machine yet fails a θ
that did not follow (an error of 0.1 rad)."""


@pytest.fixture(scope="module")
def station(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Served]:
    """A station with a clinician and a researcher account, made as its administrator does."""
    home = tmp_path_factory.mktemp("station")
    for username, role in ((CLINICIAN, "clinician"), (RESEARCHER, "researcher")):
        subprocess.run(
            [*FES_STATION, "users", "create", "--username", username, "--role", role,
             "--password-stdin", "--data-dir", str(home / "var")],
            input=PASSWORD, text=True, check=True, capture_output=True,
        )  # fmt: skip
    with serving(home, "example-station") as served:
        yield served


def run_example(
    served: Served, *args: str, username: str = CLINICIAN, password: str = PASSWORD
) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, str(EXAMPLE), "--url", served.base_url, "--username", username, *args],
        env={**os.environ, "FES_PASSWORD": password},
        capture_output=True,
        text=True,
        timeout=RUN_DEADLINE_S,
        check=False,
        cwd=served.data_dir.parent,  # where its default --out goes
    )


def api_get(served: Served, path: str) -> Any:
    """``path`` read by the clinician over the station's API."""
    with httpx.Client(base_url=f"{served.base_url}/api/v1") as http:
        login = http.post("/auth/token", data={"username": CLINICIAN, "password": PASSWORD})
        headers = {"Authorization": f"Bearer {login.json()['access_token']}"}
        response = http.get(path, headers=headers)
    assert response.status_code == 200, response.text
    return response.json()


def test_the_model_file_is_the_simulated_stations_subject() -> None:
    station_subject = true_parameters(load_subject_config(DEFAULT_SUBJECT))
    assert json.loads(MODEL.read_text()) == parameter_set_to_mapping(station_subject)


def test_help_names_every_option_and_where_the_password_comes_from() -> None:
    result = subprocess.run(
        [sys.executable, str(EXAMPLE), "--help"], capture_output=True, text=True, check=False
    )
    assert result.returncode == 0, result.stderr
    for option in ("--url", "--username", "--subject", "--model", "--protocol", "--out"):
        assert option in result.stdout
    assert "--password" not in result.stdout
    assert "$FES_PASSWORD" in result.stdout


@pytest.mark.slow
def test_a_scripted_session_runs_the_stored_profile_and_downloads_its_recording(
    station: Served, tmp_path: Path
) -> None:
    out = tmp_path / "out"
    result = run_example(station, "--subject", "P-EX-1", "--model", str(MODEL), "--out", str(out))
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    assert lines[:4] == [
        "subject P-EX-1: registered",
        "set-up v1: saved",
        f"model identification v1: saved from {MODEL}",
        "reference profile scripted-steps v1: saved",
    ]
    session_id = int(lines[4].removeprefix("session ").removesuffix(": created"))
    assert f"session {session_id}: finished (the protocol completed)" in lines
    progress = [line for line in lines if " s  angle_control " in line]
    assert len(progress) >= 10  # one line a second of the 15 s of angle control
    archive = out / f"session-{session_id}-csv.zip"
    assert lines[-1].startswith(f"export: {archive} (")

    # The server's record: ended by its protocol, which played the stored profile.
    session = api_get(station, f"/sessions/{session_id}")
    assert (session["state"], session["end_reason"]) == ("finished", "the protocol completed")
    assert session["parameter_snapshot"]["protocol_profiles"] == {
        "phases[3].reference": {"name": "scripted-steps", "version": 1}
    }
    # It ran with a heartbeat the script kept alive: no fault (heartbeat_lost) below.
    assert session["parameter_snapshot"]["heartbeat_timeout_s"] == 3.0

    with zipfile.ZipFile(archive) as bundle:
        assert sorted(bundle.namelist()) == [
            f"session-{session_id}.csv",
            f"session-{session_id}.json",
        ]
        rows = list(csv.DictReader(io.TextIOWrapper(bundle.open(f"session-{session_id}.csv"))))
        sidecar = json.loads(bundle.read(f"session-{session_id}.json"))

    # Every tick of the run was recorded, in order.
    assert [float(row["tick"]) for row in rows] == [float(n) for n in range(len(rows))]
    phase_names = {code["code"]: code["name"] for code in sidecar["legends"]["phase"]["codes"]}
    phases = [name for name, _ in groupby(phase_names[float(row["phase"])] for row in rows)]
    assert phases[-4:] == ["lambda_gain_tuning", "rest", "angle_control", "rest"]
    angle_control = [row for row in rows if phase_names[float(row["phase"])] == "angle_control"]
    assert abs(len(angle_control) - len(LEVELS) * STEP_S / PERIOD_S) <= 1

    # θ_ref is the stored profile, each level for its 3 s. The first level is the hand-over:
    # the closed loop blends in (bumpless, about 1.2 s) from where the rest left the arm. On
    # every later level θ follows once the nominal response has settled.
    held = [
        (level, list(group))
        for level, group in groupby(angle_control, key=lambda row: float(row["theta_ref"]))
    ]
    assert [level for level, _ in held] == LEVELS
    assert all(abs(len(ticks) - STEP_S / PERIOD_S) <= 1 for _, ticks in held)
    assert float(held[0][1][-1]["blend"]) == 1.0
    for level, ticks in held[1:]:
        settled = [float(row["theta"]) for row in ticks[round(SETTLED_S / PERIOD_S) :]]
        assert max(abs(theta - level) for theta in settled) < TRACKING_TOLERANCE_RAD, level

    # The events: armed, protocol started, protocol ended without a failure, in that order.
    events = {event["kind"]: event for event in sidecar["events"]}
    assert events["armed"]["data"]["clinician"] == CLINICIAN
    assert events["protocol_loaded"]["data"]["phases"] == [
        "lambda_range_calibration", "lambda_gain_tuning", "rest", "angle_control", "rest",
    ]  # fmt: skip
    assert events["protocol_ended"]["data"]["failure"] is None
    assert events["armed"]["t_s"] < events["protocol_loaded"]["t_s"]
    assert events["protocol_loaded"]["t_s"] < events["protocol_ended"]["t_s"]
    assert "fault" not in events
    assert f"[protocol_ended] {events['protocol_ended']['message']}" in result.stdout


def test_a_refused_request_prints_the_servers_detail_and_changes_nothing_after_it(
    station: Served, tmp_path: Path
) -> None:
    args = ["--subject", "P-EX-2", "--model", str(MODEL), "--out", str(tmp_path)]
    # 0.9 rad is beyond the model's safe range (θmax1 = 1.047 rad less the supervisor's margin).
    result = run_example(station, *args, "--levels", "0,0.9")
    assert result.returncode == 1
    assert result.stdout.splitlines() == [
        "subject P-EX-2: registered",
        "set-up v1: saved",
        f"model identification v1: saved from {MODEL}",
    ]
    assert result.stderr == (
        "error: POST /api/v1/reference-profiles: 422 body.definition: the angle reaches "
        "0 .. 0.9 rad; it must stay strictly within the subject's safe range -2.2443 .. 0.6813 "
        "rad\n"
    )

    # A second run reuses what the first saved; still no profile, so still no session.
    again = run_example(station, *args, "--levels", "0,0.9")
    assert again.returncode == 1
    assert again.stdout.splitlines() == [
        "subject P-EX-2: already registered",
        "set-up v1: reused (same limits)",
        "model identification v1: reused",
    ]
    assert all(session["subject_code"] != "P-EX-2" for session in api_get(station, "/sessions"))

    wrong = run_example(station, *args, password="not the password")
    assert (wrong.returncode, wrong.stdout) == (1, "")
    assert wrong.stderr == (
        "error: POST /api/v1/auth/token: 401 "
        "incorrect username or password, or the account is deactivated\n"
    )


def test_a_refused_arming_ends_the_session_it_created(station: Served) -> None:
    # The subject's set-up is a clinician's to save: a clinician's run saves it and the model,
    # then stops at a profile beyond the safe range.
    clinician = run_example(station, "--subject", "P-EX-3", "--model", str(MODEL), "--levels", "9")
    assert clinician.returncode == 1
    assert "set-up v1: saved" in clinician.stdout
    # Twice: the second run reuses the profile the first stored.
    for saved in ("saved", "reused"):
        result = run_example(
            station, "--subject", "P-EX-3", "--profile", "small-steps", "--levels", "0,0.05",
            username=RESEARCHER,
        )  # fmt: skip
        assert result.returncode == 1
        lines = result.stdout.splitlines()
        assert lines[:4] == [
            "subject P-EX-3: already registered",
            "set-up v1: reused (same limits)",
            "model identification v1: reused",
            f"reference profile small-steps v1: {saved}",
        ]
        session_id = int(lines[4].removeprefix("session ").removesuffix(": created"))
        assert result.stderr.startswith(f"error: POST /api/v1/sessions/{session_id}/arm: 403 ")
        session = api_get(station, f"/sessions/{session_id}")
        assert (session["state"], session["end_reason"]) == (
            "aborted",
            f"stopped by {RESEARCHER} before it was armed",
        )
